"""The visuomotor recipe (configs/lift_box_pointcloud_cpu.py) and its ablation (configs/ablation_lift_box.py):
the job and the model agree with the task's sensor, the task hides the box from proprioception, and the
recipe trains a few steps on a file with the task's layout."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import numpy as np
import pytest

from brs_jax import ablation, layout, sim
from brs_jax import config as config_lib
from brs_jax.data.synthetic import write_synthetic_training_file
from brs_jax.experiment import load_job
from brs_jax.metrics import read_csv
from brs_jax.train import train

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "configs" / "lift_box_pointcloud_cpu.py"


def test_recipe_reads_the_sensor_cloud_as_it_is():
    job, cfg = load_job(RECIPE)
    assert job.task == "lift_box" and job.vision_check and job.eval_episodes >= 100
    sensor = sim.default_config("lift_box").pointcloud
    # One cloud size end to end: the simulated fusion output, the loader and the PointNet.
    assert sensor.num_points == cfg.data.num_points == cfg.model.num_points
    assert cfg.model.obs_modality == "pointcloud" and cfg.model.use_color
    assert (cfg.model.obs_fusion, cfg.model.action_decoding) == ("attention", "autoregressive")


@pytest.mark.parametrize("task", sorted(sim.TASKS))
def test_make_without_a_config_builds_the_tasks_default(task):
    # lift_box derives from put_box_on_shelf: its own defaults, not its parent's.
    assert sim.make(task).config == sim.default_config(task)


def test_lift_box_randomises_the_box_beyond_what_proprioception_shows():
    c = sim.default_config("lift_box")
    assert c.box_x[1] - c.box_x[0] >= 0.4 and c.box_y[1] - c.box_y[0] >= 0.4 and c.box_yaw > 0
    env = sim.make("lift_box")
    reset = jax.jit(env.reset)
    a, b = reset(jax.random.key(0)), reset(jax.random.key(1))
    # Different boxes, identical proprioception at the start: only the cloud tells them apart.
    assert not np.allclose(
        a.data.qpos[env.box_qadr : env.box_qadr + 2], b.data.qpos[env.box_qadr : env.box_qadr + 2]
    )
    for k in layout.PROP_KEYS:
        np.testing.assert_allclose(a.obs[k], b.obs[k], atol=1e-5, err_msg=k)
    assert not np.allclose(a.obs[layout.POINTCLOUD_XYZ], b.obs[layout.POINTCLOUD_XYZ])
    assert env.sub_tasks == ("reached", "grasped", "lifted")
    assert a.obs[layout.POINTCLOUD_XYZ].shape == (c.pointcloud.num_points, 3)


def test_recipe_trains_a_few_steps(tmp_path):
    env = sim.make("lift_box")
    _, cfg = load_job(
        RECIPE, ["train.num_steps=3", "train.log_every=1", "train.checkpoint_every=3", "data.progress=false"]
    )
    data = tmp_path / "lift.h5"
    n = cfg.data.num_points
    write_synthetic_training_file(
        data, num_demos=3, lengths=[20] * 3, num_points=(n // 2, n), task_spec=env.task_spec
    )
    cfg = config_lib.replace_path(cfg, "data.paths", (str(data),))
    cfg = config_lib.replace_path(cfg, "data.cache_dir", str(tmp_path / "cache"))
    result = train(cfg, tmp_path / "run")
    assert result.step == 3
    losses = [
        float(r["value"]) for r in read_csv(tmp_path / "run" / "metrics.csv") if r["name"] == "train/loss"
    ]
    assert len(losses) == 3 and all(math.isfinite(x) for x in losses)


@pytest.mark.parametrize("variant", ["wbvima", "no_ar", "no_attn", "dp3"])
def test_ablation_on_lift_box_switches_one_recipe(variant):
    spec = ablation.load_spec(ROOT / "configs" / "ablation_lift_box.py")
    _, recipe = load_job(RECIPE)
    assert spec.task == "lift_box" and len(spec.seeds) >= 3 and spec.eval_episodes >= 100
    model = spec.run_config(variant, 0, ("x.h5",)).model
    want = {
        "wbvima": ("autoregressive", "attention", True),
        "no_ar": ("flat", "attention", True),
        "no_attn": ("autoregressive", "concat_mlp", True),
        "dp3": ("flat", "concat_mlp", False),
    }[variant]
    assert (model.action_decoding, model.obs_fusion, model.use_color) == want
    # Everything else is the recipe's.
    switched = dataclasses.replace(
        recipe.model, action_decoding=want[0], obs_fusion=want[1], use_color=want[2]
    )
    assert model == switched
