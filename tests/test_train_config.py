"""The experiment config: files under configs/, overrides, JSON round trip, what may change on resume."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from brs_jax import config as config_lib
from brs_jax.experiment import ExperimentConfig, TrainConfig, load_experiment
from brs_jax.train import resume_conflicts

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.mark.parametrize("name", sorted(p.stem for p in CONFIGS.glob("*.py")))
def test_config_files_load_and_round_trip_through_json(name):
    """Every experiment file under configs/ builds, and its config survives the JSON round trip."""
    cfg = load_experiment(CONFIGS / f"{name}.py")
    assert isinstance(cfg, ExperimentConfig) and hash(cfg)
    assert config_lib.from_dict(ExperimentConfig, config_lib.to_dict(cfg)) == cfg


def test_config_files_import_neither_the_trainer_nor_a_command_line_module():
    """Config files build brs_jax.experiment's classes; importing brs_jax.train or brs_jax.quickstart from
    one would make ``python -m`` of that module check against a second copy of the classes."""
    script = (
        "import sys; from pathlib import Path; from brs_jax.experiment import load_job\n"
        f"for p in sorted(Path({str(CONFIGS)!r}).glob('*.py')): load_job(p)\n"
        "print(sorted(m for m in ('brs_jax.train', 'brs_jax.quickstart', 'brs_jax.ablation') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_wbvima_is_the_reference_recipe():
    t = load_experiment(CONFIGS / "wbvima.py").train
    assert (t.lr, t.weight_decay, t.betas, t.eps, t.batch_size) == (7e-4, 0.1, (0.9, 0.999), 1e-8, 256)
    assert (t.warmup_steps, t.cosine_steps, t.lr_min, t.grad_clip, t.ema) == (1000, 300_000, 5e-6, 1.0, False)


def test_overrides_reach_every_section_and_unknown_fields_list_the_valid_ones():
    cfg = load_experiment(
        CONFIGS / "smoke.py", ["train.lr=1e-3", "model.embed_dim=64", "eval.hooks=('a:b',)"]
    )
    assert (cfg.train.lr, cfg.model.embed_dim, cfg.eval.hooks) == (1e-3, 64, ("a:b",))
    with pytest.raises(config_lib.ConfigError, match=r"train\.warmup_steps"):
        load_experiment(CONFIGS / "smoke.py", ["train.warmup=3"])


def test_out_of_range_training_fields_are_refused():
    with pytest.raises(config_lib.ConfigError, match="log_every=0"):
        TrainConfig(log_every=0)
    with pytest.raises(config_lib.ConfigError, match="cosine_steps"):
        TrainConfig(warmup_steps=10, cosine_steps=10)
    with pytest.raises(config_lib.ConfigError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)


def test_resume_allows_run_control_changes_only():
    saved = config_lib.to_dict(load_experiment(CONFIGS / "smoke.py"))
    ok = load_experiment(CONFIGS / "smoke.py", ["train.num_steps=99", "train.keep=9", "eval.every=3"])
    assert resume_conflicts(saved, ok) == []
    bad = load_experiment(CONFIGS / "smoke.py", ["train.seed=1", "data.num_points=32", "train.num_steps=99"])
    assert resume_conflicts(saved, bad) == ["data.num_points: 64 -> 32", "train.seed: 0 -> 1"]
