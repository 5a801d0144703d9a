"""Quickstart, the embedded main job: WB-VIMA on the simulated ``wipe_table`` task (state-based: the goal and
the proprioception, no point cloud), trained on expert demonstrations collected by the job itself.

Command (collect → train → export → evaluate; ``scripts/quickstart.sh`` also sets up the venv first)::

    python -m brs_jax.quickstart --workdir runs/quickstart

Training alone, on a file from ``python -m brs_jax.sim.collect --task wipe_table``::

    python -m brs_jax.train --config configs/quickstart.py --workdir runs/qs_train data.paths='("data/wipe_table.h5",)'

Runtime and result (measured per machine kind, with the load): docs/quickstart.md "Expected output" and the
README's quick start; runs so far took 7 min 50 s to 17 min 38 s on 2-core CPUs.
"""

from brs_jax.data import DataConfig
from brs_jax.experiment import ExperimentConfig, JobConfig, TrainConfig
from brs_jax.networks import ModelConfig


def get_config() -> ExperimentConfig:
    model = ModelConfig(
        obs_modality="goal",
        embed_dim=64,
        n_head=4,
        prop_hidden_dim=64,
        goal_hidden_dim=64,
        diffusion_step_embed_dim=32,
        # One UNet level: with T_a = 8 two down-sampling levels (8 → 4 → 2) trained ~10× slower here.
        unet_down_dims=(64,),
        # Sampling only (training does not read it): 50 DDIM steps instead of the reference's 16 leave less
        # residual noise in the joint targets; wipe_table's contact criterion is sensitive to it.
        num_inference_steps=50,
    )
    data = DataConfig(val_fraction=0.05)  # paths: set by brs_jax.quickstart to the collected file
    train = TrainConfig(
        num_steps=4000,
        batch_size=32,
        lr=1e-3,
        lr_min=1e-5,
        warmup_steps=100,
        cosine_steps=4000,
        ema=True,
        ema_decay=0.995,
        log_every=100,
        val_every=0,
        checkpoint_every=1000,
    )
    return ExperimentConfig(model=model, data=data, train=train)


def get_job() -> JobConfig:
    return JobConfig(
        task="wipe_table", demos=400, eval_episodes=64, eval_batch=32, eval_seed=100_000, videos=2
    )
