"""What an experiment file under ``configs/`` builds: :class:`ExperimentConfig` (model, data, training,
evaluation callbacks) from ``get_config()`` and, for the quick-start job, :class:`JobConfig` from
``get_job()``; and the two readers of such files.

Config files import this module, ``brs_jax.networks.ModelConfig`` and ``brs_jax.data.DataConfig``, never the
trainer or a command-line module, so the classes they build are the ones ``python -m brs_jax.train`` and
``python -m brs_jax.quickstart`` check against.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

from brs_jax import config as config_lib
from brs_jax.data import DataConfig
from brs_jax.models.act import ACTConfig
from brs_jax.models.rgb_dp import RGBDPConfig
from brs_jax.networks import ModelConfig

JOB_PREFIX = "job."


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation and run control. Defaults are the released code's (``wbvima_spec.md`` d)."""

    num_steps: int = 300_000  # optimizer steps of the whole run
    batch_size: int = 256  # global batch, split over all devices of all processes
    lr: float = 7e-4
    lr_min: float = 5e-6  # the warm-up's start and the cosine's floor (lr_cosine_min)
    warmup_steps: int = 1000  # linear, np.linspace(lr_min/lr, 1, warmup_steps)
    cosine_steps: int = 300_000  # the cosine ends here (warm-up included), then lr stays at lr_min
    weight_decay: float = 0.1  # decoupled (AdamW), only where networks.weight_decay_mask is True
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    grad_clip: float = 1.0  # global L2 norm; 0 turns clipping off
    ema: bool = False  # keep an exponential moving average of the weights (exported by default)
    ema_decay: float = 0.999
    seed: int = 0  # parameter init, diffusion noise, dropout (the loader has its own data.seed)
    log_every: int = 10  # train metrics to TensorBoard/CSV every this many steps
    val_every: int = 1000  # validation loss and sampled-action L1 every this many steps; 0 = never
    val_batches: int = 0  # validation batches per validation; 0 = the whole validation split
    checkpoint_every: int = 1000  # also saved: every validation step, the last step, on Ctrl-C
    keep: int = 3  # latest checkpoints kept
    keep_best: int = 1  # checkpoints with the lowest val/l1 kept in addition
    async_checkpoint: bool = True  # write checkpoints in the background

    def __post_init__(self) -> None:
        positive = ("batch_size", "lr", "lr_min", "log_every", "checkpoint_every", "keep")
        bad = [f"{k}={getattr(self, k)}" for k in positive if not getattr(self, k) > 0]
        bad += [
            f"{k}={getattr(self, k)}"
            for k in ("num_steps", "warmup_steps", "val_every", "val_batches", "keep_best", "grad_clip")
            if getattr(self, k) < 0
        ]
        if bad:
            raise config_lib.ConfigError(
                f"train: {', '.join(bad)} out of range (batch_size, lr, lr_min, log_every, checkpoint_every "
                "and keep must be > 0; the other counts >= 0)"
            )
        if self.cosine_steps <= self.warmup_steps:
            raise config_lib.ConfigError(
                f"train.cosine_steps ({self.cosine_steps}) must exceed train.warmup_steps ({self.warmup_steps}): "
                "it counts the warm-up too"
            )
        if not 0.0 <= self.ema_decay < 1.0:
            raise config_lib.ConfigError(f"train.ema_decay must be in [0, 1), got {self.ema_decay}")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Evaluation callbacks (e.g. simulated rollouts) run on the current inference bundle every ``every``
    steps. Each entry of ``hooks`` is ``"package.module:factory"`` with ``factory(ExperimentConfig, workdir)
    -> brs_jax.train.EvalHook``; the metrics a hook returns are logged as ``eval/<name>``."""

    every: int = 0  # 0 = never
    hooks: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.every < 0:
            raise config_lib.ConfigError(f"eval.every must be >= 0, got {self.every}")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """One training run: what model, on what data, trained how. The model config's type is its family
    (``models.heads.policy_head``): ``ModelConfig`` for WB-VIMA and its ablations, ``RGBDPConfig`` for RGB-DP,
    ``ACTConfig`` for ACT."""

    model: ModelConfig | RGBDPConfig | ACTConfig = dataclasses.field(default_factory=ModelConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)


@dataclasses.dataclass(frozen=True)
class JobConfig:
    """The quick-start job around the training run: what to collect and how to evaluate."""

    task: str = "wipe_table"  # simulated task (brs_jax.sim.TASKS)
    demos: int = 400  # successful expert demonstrations to collect
    collect_batch: int = 16  # environments per collection batch
    collect_seed: int = 0  # first collection episode seed (episode i: seed + i)
    eval_episodes: int = 64  # episodes per controller
    eval_batch: int = 32  # environments per evaluation batch
    eval_seed: int = 100_000  # first evaluation episode seed, far from the collector's
    videos: int = 2  # episodes per controller rendered to MP4
    vision_check: bool = False  # also evaluate the policy with shuffled and zeroed clouds (brs_jax.evaluate)

    def __post_init__(self) -> None:
        for name in ("demos", "collect_batch", "eval_episodes", "eval_batch"):
            if getattr(self, name) < 1:
                raise config_lib.ConfigError(f"job.{name} must be >= 1, got {getattr(self, name)}")
        if self.videos < 0:
            raise config_lib.ConfigError(f"job.videos must be >= 0, got {self.videos}")


def load_experiment(path: str | Path, overrides: Sequence[str] = ()) -> ExperimentConfig:
    """``get_config()`` of an experiment file with ``path=value`` overrides applied."""
    cfg = config_lib.load_config_file(path)
    if not isinstance(cfg, ExperimentConfig):
        raise config_lib.ConfigError(
            f"{path}: get_config() must return a brs_jax.experiment.ExperimentConfig, got {type(cfg).__name__}"
        )
    return config_lib.apply_overrides(cfg, overrides)


def load_job(path: str | Path, overrides: Sequence[str] = ()) -> tuple[JobConfig, ExperimentConfig]:
    """``(get_job(), get_config())`` of an experiment file, ``job.*`` overrides applied to the first and the
    others to the second. A file without ``get_job`` gets the default :class:`JobConfig`."""
    path = Path(path)
    job_over = [o[len(JOB_PREFIX) :] for o in overrides if o.startswith(JOB_PREFIX)]
    exp_over = [o for o in overrides if not o.startswith(JOB_PREFIX)]
    experiment = load_experiment(path, exp_over)
    module = config_lib.import_config_module(path)  # load_experiment checked that it imports
    job = module.get_job() if hasattr(module, "get_job") else JobConfig()
    if not isinstance(job, JobConfig):
        raise config_lib.ConfigError(
            f"{path}: get_job() must return a brs_jax.experiment.JobConfig, got {type(job).__name__}"
        )
    return config_lib.apply_overrides(job, job_over), experiment
