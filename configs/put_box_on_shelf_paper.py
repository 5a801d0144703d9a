"""put_box_on_shelf at the paper's scale: the released WB-VIMA (``configs/wbvima.py``: 4096-point clouds,
PointNet + proprioception, autoregressive whole-body decoding) with the released training recipe (batch
256, 300k steps), trained on 200 expert demonstrations (the paper's real-world tasks used 98–138) and
evaluated on 100 rollouts.

Command (the quick-start job at this scale; resumable, rerun it to continue)::

    python -m brs_jax.quickstart --config configs/put_box_on_shelf_paper.py --workdir runs/box_paper

Expected runtime — an estimate, no full run was made:

* this 2-core CPU: training ≈ 31–41 days (``benchmarks/bench_train.py``: 9.0–11.8 s per step at batch 256
  with 4096 points, load 3.3–5.8; see ``configs/wbvima.py``); collection ≈ 20–30 min (the expert ran 32
  episodes in 183 s including compilation; ~175 steps each); evaluation ≈ 40 min (3 × 100 episodes of 300
  steps; ``benchmarks/bench_sim.py`` measured 17.8 ms per environment and step for the ray-cast point cloud
  and 136 control steps/s of physics at batch 64, load ≈ 6).
* one GPU: not measured (no GPU was available to this task).

Disk: ≈ 65 kB per step (4096 points × (xyz float32 + rgb + mask)) × ~175 steps × 200 demonstrations ≈ 2.3 GB.
Expected result: not measured.
"""

from brs_jax.data import DataConfig
from brs_jax.experiment import ExperimentConfig, JobConfig, TrainConfig
from brs_jax.networks import ModelConfig


def get_config() -> ExperimentConfig:
    model = ModelConfig()  # the released architecture (7.5 M parameters), point clouds
    data = DataConfig(val_fraction=0.1)  # paths: set by brs_jax.quickstart; the reference's 90/10 split
    train = TrainConfig(val_every=10_000, val_batches=50, checkpoint_every=10_000)  # released recipe
    return ExperimentConfig(model=model, data=data, train=train)


def get_job() -> JobConfig:
    return JobConfig(
        task="put_box_on_shelf", demos=200, collect_batch=16, eval_episodes=100, eval_batch=25,
        eval_seed=1_000_000, videos=4,
    )  # fmt: skip
