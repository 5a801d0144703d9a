"""Smoke run: a tiny WB-VIMA (the reference architecture with narrow layers, one transformer layer, a
one-level UNet per part, 64 points) for 4 steps, with validation and checkpoints every 2 steps. The training
tests use it; it is also the quickest check that an installation and a dataset work end to end.

Command (any BRS training file works; synthetic data for a first try)::

    python -c "from brs_jax.data.synthetic import write_synthetic_training_file as w; w('/tmp/syn.h5', num_demos=6, lengths=[20] * 6)"
    python -m brs_jax.train --config configs/smoke.py --workdir /tmp/smoke data.paths='("/tmp/syn.h5",)'

Expected runtime on the 2-core CPU (measured 2026-12-13, load 3.5-5 from other jobs): 46 s with a cold
compilation cache, 10 s once the train and validation programs are cached.
Expected result (losses, val/l1, checkpoints on the synthetic data above): docs/training.md "Measured runs of the small configs".
"""

from brs_jax.data import DataConfig
from brs_jax.data.synthetic import SYNTHETIC_TASK
from brs_jax.experiment import ExperimentConfig, TrainConfig
from brs_jax.networks import ModelConfig

NUM_POINTS = 64


def get_config() -> ExperimentConfig:
    model = ModelConfig(
        num_points=NUM_POINTS,
        embed_dim=32,
        prop_hidden_dim=32,
        pointnet_hidden_dim=32,
        n_head=2,
        n_layer=1,
        n_positions=16,
        diffusion_step_embed_dim=16,
        unet_down_dims=(16,),  # one UNet level: about half the compile time of two
        num_inference_steps=4,
    )
    data = DataConfig(task=SYNTHETIC_TASK, num_points=NUM_POINTS, val_fraction=0.25, progress=False)
    train = TrainConfig(
        num_steps=4, batch_size=4, log_every=1, val_every=2, val_batches=1, checkpoint_every=2
    )
    return ExperimentConfig(model=model, data=data, train=train)
