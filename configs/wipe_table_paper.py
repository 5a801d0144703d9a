"""wipe_table at the paper's scale: the released WB-VIMA (``configs/wbvima.py``, goal instead of point cloud),
the released training recipe (batch 256, 300k steps, AdamW 7e-4, cosine, clip 1.0), 100,000 demonstrations
(the paper's ablation trained on 100,000 cuRobo trajectories; ours are the scripted expert's) and the
paper's 100 evaluation rollouts.

Command (the quick-start job at this scale; resumable, rerun it to continue)::

    python -m brs_jax.quickstart --config configs/wipe_table_paper.py --workdir runs/wipe_table_paper

Expected runtime — an estimate, no full run was made:

* this 2-core CPU: collection ≈ 4.5 h (measured: 400 demonstrations in 109 s including ≈ 40 s of
  compilation, so ≈ 0.17 s per demonstration); training ≈ 5.2–5.5 days (measured 1.49–1.58 s per step at batch 256,
  2026-12-13, load ≈ 6, so 300k steps ≈ 124–131 h); evaluation ≈ 5 min (3 × 100 episodes).
* one GPU: not measured (no GPU was available to this task).

Expected result: not measured. What the quick-start recipe (a smaller model, 400 demonstrations, 4000 steps)
reaches on the same task: docs/quickstart.md "Expected output".
"""

from brs_jax.data import DataConfig
from brs_jax.experiment import ExperimentConfig, JobConfig, TrainConfig
from brs_jax.networks import ModelConfig


def get_config() -> ExperimentConfig:
    model = ModelConfig(obs_modality="goal")  # the released architecture, goal + proprioception
    # data.paths: set by brs_jax.quickstart to the collected file; the reference's 90/10 split
    data = DataConfig(val_fraction=0.1)
    train = TrainConfig(val_every=10_000, val_batches=50, checkpoint_every=10_000)  # released recipe
    return ExperimentConfig(model=model, data=data, train=train)


def get_job() -> JobConfig:
    return JobConfig(
        task="wipe_table",
        demos=100_000,
        collect_batch=64,
        eval_episodes=100,
        eval_batch=50,
        eval_seed=1_000_000,
    )
