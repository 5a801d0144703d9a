"""Training the image baselines through ``brs_jax.train``: the data windows follow the model config (ACT's
chunk of ``chunk_size`` actions, one observation step), every family validates (its loss with
``train=False`` and the L1 of the actions it would take) and resumes bitwise, and the CPU recipes
``configs/{rgb_dp,act}_lift_box_cpu.py`` take the simulator's images and train on a tiny image collection."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import numpy as np
import pytest

from brs_jax import config as config_lib
from brs_jax import diffusion, layout, networks, sim
from brs_jax.data import DataConfig, TrainLoader
from brs_jax.data.synthetic import SYNTHETIC_TASK, write_synthetic_training_file
from brs_jax.experiment import ExperimentConfig, TrainConfig, load_experiment
from brs_jax.metrics import read_csv
from brs_jax.models import act, heads, rgb_dp
from brs_jax.train import VAL_LOSS_NAME, model_windows, train
from tests.fixtures.small_image_models import SMALL_ACT, SMALL_RGB_DP, count_specs

ROOT = Path(__file__).resolve().parents[1]
RECIPES = {
    "rgb_dp": ROOT / "configs" / "rgb_dp_lift_box_cpu.py",
    "act": ROOT / "configs" / "act_lift_box_cpu.py",
}
# ACT with a chunk and window that are not DataConfig's defaults (8, 2): the loader must take the model's.
TINY = {"rgb_dp": SMALL_RGB_DP, "act": dataclasses.replace(SMALL_ACT, chunk_size=12)}


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """Six short synthetic episodes with every camera's images (32 × 64), point clouds too (as the
    simulator's demonstrations); 20 % of them held out."""
    root = tmp_path_factory.mktemp("family_data")
    path = root / "images.h5"
    write_synthetic_training_file(
        path, seed=3, num_demos=6, lengths=[9, 11, 10, 12, 9, 10], num_points=(8, 16), images=(32, 64)
    )
    return {"file": str(path), "cache": str(root / "cache")}


def _experiment(model, images, workdir_steps: int, **train_kw) -> ExperimentConfig:
    data = DataConfig(paths=(images["file"],), task=SYNTHETIC_TASK, num_points=16, val_fraction=0.2,
                      cameras=model.cameras, cache_dir=images["cache"], progress=False)  # fmt: skip
    tc = TrainConfig(num_steps=workdir_steps, batch_size=4, lr=1e-3, lr_min=1e-4, warmup_steps=1, cosine_steps=100,
                     log_every=1, val_every=2, val_batches=2, checkpoint_every=2, async_checkpoint=False,
                     **train_kw)  # fmt: skip
    return ExperimentConfig(model=model, data=data, train=tc)


def _val_rows(workdir: Path) -> dict[tuple[int, str], float]:
    return {
        (int(r["step"]), r["name"]): float(r["value"])
        for r in read_csv(workdir / "metrics.csv")
        if r["name"].startswith("val/")
    }


def test_the_data_windows_are_the_models(images):
    cfg = model_windows(_experiment(TINY["act"], images, 1))
    assert (cfg.data.obs_window, cfg.data.action_horizon) == (1, 12)
    with TrainLoader(cfg.data, 4) as loader:
        b = loader.batch(0)
    assert b["actions"].shape == (4, 1, 12, layout.ACTION_DIM) and b["obs"]["image/head"].shape == (
        4,
        1,
        32,
        64,
        3,
    )
    assert not b["pad_mask"].all()  # 12 > every episode's remaining steps near its end: padded and masked
    rgb = model_windows(_experiment(dataclasses.replace(SMALL_RGB_DP, action_horizon=16), images, 1))
    assert (rgb.data.obs_window, rgb.data.action_horizon) == (2, 16)
    # A data value that contradicts the model is refused, naming both.
    bad = config_lib.replace_path(_experiment(TINY["act"], images, 1), "data.action_horizon", 50)
    with pytest.raises(config_lib.ConfigError, match=r"data\.action_horizon=50, but the act model reads 12"):
        model_windows(bad)
    # The point-cloud model's pad mode is the data's too.
    wb = model_windows(ExperimentConfig(model=networks.ModelConfig(pcd_pads="repeat")))
    assert wb.data.pcd_pads == "repeat"


# ACT only: resuming is the trainer's, the same for every family (WB-VIMA's: test_train_run.py), and RGB-DP's
# validation shares WB-VIMA's diffusion path; its validation metrics are checked by the recipe test below.
@pytest.mark.parametrize("family", ["act"])
def test_family_validates_and_resumes_bitwise(family, images, tmp_path):
    """4 steps straight vs 2 steps then a resume to 4: the same params and the same validation metrics
    (val/<loss>, val/l1 and its parts) at steps 2 and 4."""
    model = TINY[family]
    straight = train(_experiment(model, images, 4), tmp_path / "straight")
    train(_experiment(model, images, 2), tmp_path / "resumed")
    resumed = train(_experiment(model, images, 4), tmp_path / "resumed", resume=True)
    assert straight.step == resumed.step == 4
    for a, b in zip(
        jax.tree.leaves(straight.state.params), jax.tree.leaves(resumed.state.params), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    rows = _val_rows(tmp_path / "straight")
    names = {f"val/{VAL_LOSS_NAME[family]}", "val/l1"} | {f"val/l1_{k}" for k in layout.ACTION_KEYS}
    names |= {"val/kl"} if family == "act" else set()
    assert {name for _, name in rows} == names
    assert {step for step, _ in rows} == {2, 4}
    assert all(math.isfinite(v) for v in rows.values())
    assert rows == _val_rows(tmp_path / "resumed")
    assert math.isclose(
        rows[4, "val/l1"], sum(rows[4, f"val/l1_{k}"] for k in layout.ACTION_KEYS), rel_tol=1e-5
    )

    if family == "act":
        # ACT's val/l1 is its deterministic chunk against the held-out chunks, in numpy.
        cfg = model_windows(_experiment(model, images, 4))
        with TrainLoader(cfg.data, 4, "val", norm_stats=straight.norm_stats) as loader:
            batches = [loader.batch(i) for i in range(min(2, loader.steps_per_epoch))]
        err = count = 0.0
        for b in batches:
            pred = np.asarray(act.act(model, straight.state.params, b["obs"], jax.random.key(0)))
            mask = b["pad_mask"][:, -1]
            err += np.sum(np.abs(pred - b["actions"][:, -1]).sum(-1) * mask)
            count += mask.sum()
        np.testing.assert_allclose(rows[4, "val/l1"], model.chunk_size * err / count, rtol=1e-4)


def test_evaluation_hooks_of_image_families_are_refused_clearly(images, tmp_path):
    cfg = _experiment(SMALL_RGB_DP, images, 1)
    cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, every=1, hooks=("x.y:z",)))
    with pytest.raises(config_lib.ConfigError, match=r"evaluation hooks run WB-VIMA bundles only"):
        train(cfg, tmp_path / "run")


# --- the CPU recipes ---------------------------------------------------------------------------------------
def _sim_image_sizes() -> dict[str, tuple[int, int]]:
    """(H, W) of each camera's image on lift_box: the sensor's ray grids, (width, height) there."""
    pc = sim.default_config("lift_box").pointcloud
    (hw, hh), (ww, wh) = pc.head_rays, pc.wrist_rays
    return {"head": (hh, hw), "left_wrist": (wh, ww), "right_wrist": (wh, ww)}


@pytest.mark.parametrize("family", sorted(RECIPES))
def test_recipe_takes_the_simulators_images_and_states_its_size(family):
    module = config_lib.import_config_module(RECIPES[family])
    cfg = load_experiment(RECIPES[family])
    head = heads.policy_head(cfg.model)
    assert head.family == family and cfg.data.cameras == cfg.model.cameras
    assert (
        cfg.train.batch_size == 32
        and len(cfg.model.resnet.blocks) == 4
        and set(cfg.model.resnet.blocks) == {2}
    )
    # The batch the loader will give, at the simulator's image sizes, passes the model (shapes only).
    sizes = _sim_image_sizes()
    cfg = model_windows(cfg)
    b, t_o, t_a = 2, cfg.data.obs_window, cfg.data.action_horizon
    batch = {
        "obs": {"prop": jax.ShapeDtypeStruct((b, t_o, layout.PROP_DIM), np.float32)}
        | {
            layout.image_key(c): jax.ShapeDtypeStruct((b, t_o, *sizes[c], 3), np.float32)
            for c in cfg.model.cameras
        },
        "actions": jax.ShapeDtypeStruct((b, t_o, t_a, layout.ACTION_DIM), np.float32),
        "pad_mask": jax.ShapeDtypeStruct((b, t_o, t_a), bool),
    }
    params = jax.eval_shape(lambda k: head.init(cfg.model, k), jax.random.key(0))
    loss, _ = jax.eval_shape(lambda p, x: head.loss(cfg.model, p, x, jax.random.key(0)), params, batch)
    chunk = jax.eval_shape(lambda p, o: head.act(cfg.model, p, o, jax.random.key(0)), params, batch["obs"])
    assert loss.shape == () and chunk.shape == (b, t_a, layout.ACTION_DIM)
    # The docstring states the parameter count.
    n = count_specs({"rgb_dp": rgb_dp, "act": act}[family].param_specs(cfg.model))
    assert f"{n:,}" in module.__doc__, n


# Narrower and shallower than the recipe (compile time), everything else as it is: cameras, windows,
# chunk, validation, optimiser.
_TINY_OVERRIDES = {
    "rgb_dp": ["model.resnet.widths=(8,8,8,8)", "model.resnet.blocks=(1,1,1,1)"],
    "act": ["model.resnet.widths=(8,8,8,8)", "model.resnet.blocks=(1,1,1,1)", "model.enc_layers=1",
            "model.dec_layers=1"],
}  # fmt: skip


@pytest.mark.parametrize("family", sorted(RECIPES))
def test_recipe_trains_a_few_steps_with_validation(family, tmp_path):
    data = tmp_path / "lift.h5"
    write_synthetic_training_file(
        data, num_demos=4, lengths=[12] * 4, num_points=(256, 512), images=(40, 64),
        task_spec=sim.make("lift_box").task_spec,
    )  # fmt: skip
    cfg = load_experiment(
        RECIPES[family],
        [*_TINY_OVERRIDES[family], "train.num_steps=2", "train.batch_size=4", "train.log_every=1",
         "train.val_every=2", "train.val_batches=1", "train.checkpoint_every=2", "data.val_fraction=0.25",
         f"data.paths=('{data}',)", f"data.cache_dir={tmp_path / 'cache'}", "data.progress=false"],
    )  # fmt: skip
    result = train(cfg, tmp_path / "run")
    assert result.step == 2
    rows = read_csv(tmp_path / "run" / "metrics.csv")
    losses = [float(r["value"]) for r in rows if r["name"] == "train/loss"]
    val = {r["name"]: float(r["value"]) for r in rows if r["name"].startswith("val/")}
    assert len(losses) == 2 and all(math.isfinite(x) for x in losses)
    assert {f"val/{VAL_LOSS_NAME[family]}", "val/l1"} <= set(val) and all(map(math.isfinite, val.values()))


def test_chunk_l1_is_the_reference_formula():
    """``diffusion.chunk_l1`` (every family's val/l1) against a loop over the real actions: per key
    T_a · Σ |pred − gt| / (number of real actions)."""
    rng = np.random.default_rng(0)
    pred, gt = rng.normal(size=(2, 3, 5, layout.ACTION_DIM)), rng.normal(size=(2, 3, 5, layout.ACTION_DIM))
    mask = rng.random((2, 3, 5)) < 0.7
    out = jax.device_get(diffusion.chunk_l1(pred, gt, mask))
    for k in layout.ACTION_KEYS:
        sl = layout.ACTION_SLICES[k]
        total = sum(np.abs(pred[i][sl] - gt[i][sl]).sum() for i in np.ndindex(mask.shape) if mask[i])
        np.testing.assert_allclose(out[f"l1_{k}"], 5 * total / mask.sum(), rtol=1e-5)
    np.testing.assert_allclose(out["l1"], sum(out[f"l1_{k}"] for k in layout.ACTION_KEYS), rtol=1e-6)
