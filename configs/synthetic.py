"""Synthetic: a small WB-VIMA (the reference architecture at a quarter of its width, 512-point clouds)
trained for 1000 steps at batch 32, a first real training run that fits a CPU.

Command (synthetic BRS data; any BRS training file works the same way)::

    python -c "from brs_jax.data.synthetic import write_synthetic_training_file as w; w('runs/synthetic.h5', num_demos=24, lengths=[60] * 24, num_points=(400, 512))"
    python -m brs_jax.train --config configs/synthetic.py --workdir runs/synthetic data.paths='("runs/synthetic.h5",)'
    python -m brs_jax.export --workdir runs/synthetic --out runs/synthetic_bundle

Expected runtime (measured twice on the 2-core CPU, 2026-12-13, cold compilation cache, other jobs running at
load 4-6): 211 s and 337 s wall, 158 s and 147 s of CPU time (so ≈ 2.5 min on a quiet machine), 1.3 GB peak
memory.
Expected result (losses, val/l1, checkpoints on the synthetic data above): docs/training.md "Measured runs of the small configs".
"""

from brs_jax.data import DataConfig
from brs_jax.data.synthetic import SYNTHETIC_TASK
from brs_jax.experiment import ExperimentConfig, TrainConfig
from brs_jax.networks import ModelConfig

NUM_POINTS = 512


def get_config() -> ExperimentConfig:
    model = ModelConfig(
        num_points=NUM_POINTS,
        embed_dim=64,
        prop_hidden_dim=64,
        pointnet_hidden_dim=64,
        diffusion_step_embed_dim=32,
        unet_down_dims=(32, 64),
    )
    data = DataConfig(task=SYNTHETIC_TASK, num_points=NUM_POINTS)
    train = TrainConfig(
        num_steps=1000,
        batch_size=32,
        lr=1e-3,
        lr_min=1e-5,
        warmup_steps=100,
        cosine_steps=1000,
        log_every=10,
        val_every=250,
        val_batches=4,
        checkpoint_every=250,
    )
    return ExperimentConfig(model=model, data=data, train=train)
