"""WB-VIMA from point clouds on the CPU: the visuomotor recipe on ``lift_box`` (drive to a box that only the
point cloud shows, squat, squeeze it between both grippers, stand up with it; docs/visuomotor.md).

The released model's structure at a width the 2-core CPU trains in minutes: the PointNet on the colored
egocentric cloud (512 points, hidden width 64), proprioception MLP, the causal transformer with readout
tokens, autoregressive whole-body UNet heads (one level, width 64), DDIM 16 at inference. How these numbers
were chosen: docs/visuomotor.md "How the recipe was found".

Command (collect → train → export → evaluate, with the vision check; resumable, rerun to continue)::

    python -m brs_jax.quickstart --config configs/lift_box_pointcloud_cpu.py --workdir runs/lift_box

Training alone, on a file from ``python -m brs_jax.sim.collect --task lift_box``::

    python -m brs_jax.train --config configs/lift_box_pointcloud_cpu.py --workdir runs/lb_train \\
        data.paths='("data/lift_box.h5",)'

Runtime: ≈ 32 min for the whole job on the 2-core CPU (measured 2026-12-17; each stage and its load:
docs/visuomotor.md "The recipe"). Result (entire-task success, the vision check): docs/visuomotor.md "Result".
"""

from brs_jax.data import DataConfig
from brs_jax.experiment import ExperimentConfig, JobConfig, TrainConfig
from brs_jax.networks import ModelConfig

NUM_POINTS = 512  # = the simulated sensor's output (LiftBoxConfig.pointcloud.num_points): no second subsample
NUM_STEPS = 6000


def get_config() -> ExperimentConfig:
    model = ModelConfig(
        obs_modality="pointcloud",
        num_points=NUM_POINTS,
        pointnet_hidden_dim=64,
        embed_dim=64,
        n_head=4,
        prop_hidden_dim=64,
        diffusion_step_embed_dim=32,
        unet_down_dims=(64,),
        # Without this the policy copies the measured base velocity (the last command) and never looks
        # where the box is: docs/visuomotor.md "What did not work".
        prop_exclude=("odom/base_velocity",),
    )
    data = DataConfig(num_points=NUM_POINTS, val_fraction=0.05)  # paths: set by brs_jax.quickstart
    train = TrainConfig(
        num_steps=NUM_STEPS,
        batch_size=32,
        lr=1e-3,
        lr_min=1e-5,
        warmup_steps=100,
        cosine_steps=NUM_STEPS,
        ema=True,
        ema_decay=0.995,
        log_every=100,
        val_every=0,
        checkpoint_every=1000,
    )
    return ExperimentConfig(model=model, data=data, train=train)


def get_job() -> JobConfig:
    return JobConfig(
        task="lift_box",
        demos=400,
        collect_batch=32,
        eval_episodes=100,
        eval_batch=50,
        eval_seed=100_000,
        videos=2,
        vision_check=True,
    )
