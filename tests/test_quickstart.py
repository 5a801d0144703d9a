"""The quick-start job's configuration: the shipped file, the routing of overrides, and its errors.

The job's stages are the collector, trainer, exporter and evaluator, each tested in its own module; the
whole job is timed end to end by its must-show run (docs/quickstart.md), which is too long for a test.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from brs_jax import config as config_lib
from brs_jax import experiment, quickstart, sim

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "quickstart.py"


def test_the_shipped_job_is_a_wipe_table_run_evaluated_away_from_the_demonstration_seeds():
    job, exp = experiment.load_job(CONFIG)
    assert job.task in sim.TASKS
    assert exp.model.obs_modality == "goal"  # wipe_table is state-based
    # Demonstrations use seeds collect_seed …; evaluation episodes must not be among them (at most twice
    # as many attempts as demos are made).
    assert job.eval_seed >= job.collect_seed + 2 * job.demos + job.collect_batch


def test_overrides_reach_the_job_and_the_experiment(tmp_path):
    job, exp = experiment.load_job(CONFIG, ["job.demos=7", "train.num_steps=11", "job.eval_seed=5"])
    assert (job.demos, job.eval_seed, exp.train.num_steps) == (7, 5, 11)
    with pytest.raises(config_lib.ConfigError, match="demos"):
        experiment.load_job(CONFIG, ["job.demos=0"])
    with pytest.raises(config_lib.ConfigError, match="eval_episodes"):
        experiment.load_job(CONFIG, ["job.eval_episode=3"])  # unknown field: the valid ones are listed


def test_a_file_without_get_job_gets_the_default_job(tmp_path):
    smoke = Path(__file__).resolve().parents[1] / "configs" / "smoke.py"
    job, _ = experiment.load_job(smoke)
    assert job == experiment.JobConfig()


def test_cli_prints_the_resolved_config_and_rejects_bad_overrides(capsys, tmp_path):
    assert quickstart.main(["--workdir", str(tmp_path), "--print-config", "job.videos=0"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["job"]["videos"] == 0 and out["experiment"]["model"]["obs_modality"] == "goal"
    assert quickstart.main(["--workdir", str(tmp_path), "job.videos=-1"]) == 2
    assert "job.videos" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing started
