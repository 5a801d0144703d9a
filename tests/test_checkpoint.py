"""The orbax checkpoint store (retention, exact restore, item layout) and the inference bundle format."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from brs_jax import checkpoint
from brs_jax.checkpoint import (
    Bundle,
    CheckpointError,
    CheckpointStore,
    abstract_tree,
    load_bundle,
    save_bundle,
)
from brs_jax.layout import REFERENCE_TASKS
from brs_jax.networks import ModelConfig
from brs_jax.normalize import NormStats


def _tree(rng):
    params = {
        "a": jnp.asarray(rng.normal(size=(4, 3)), jnp.float32),
        "b": {"c": jnp.arange(5, dtype=jnp.int32)},
    }
    opt_state = optax.adamw(1e-3).init(params)  # NamedTuples inside, as the real train state
    return params, opt_state


def _equal(x, y):
    return all(
        jax.tree.leaves(jax.tree.map(lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))), x, y))
    )


def test_store_keeps_latest_and_best_and_restores_exactly(tmp_path, rng):
    params, opt_state = _tree(rng)
    store = CheckpointStore(tmp_path, keep=2, keep_best=1)
    val = {1: 0.5, 3: 0.1, 5: 0.3}  # validation ran on odd steps; step 3 is the best
    for step in range(1, 7):
        p = jax.tree.map(lambda x, k=step: x + k, params)
        store.save(
            step,
            {"params": p, "train_state": {"opt_state": opt_state, "step": jnp.int32(step)}},
            {"config": {"step": step}, "loader": {"next_step": step}},
            metrics={"val/l1": val[step]} if step in val else None,
        )
    assert not store.save(6, {"params": params}, {})  # an existing step is never overwritten
    store.wait()
    assert store.all_steps() == [3, 5, 6] and store.best_step() == 3 and store.latest_step() == 6
    repl = jax.sharding.NamedSharding(
        jax.sharding.Mesh(np.array(jax.devices()), ("data",)), jax.sharding.PartitionSpec()
    )
    targets = abstract_tree(
        {"params": params, "train_state": {"opt_state": opt_state, "step": jnp.int32(0)}}, repl
    )
    got = store.restore_arrays(5, targets)
    assert _equal(got["params"], jax.tree.map(lambda x: x + 5, params))
    assert _equal(got["train_state"]["opt_state"], opt_state)
    assert type(got["train_state"]["opt_state"][0]) is type(opt_state[0])
    assert got["params"]["a"].sharding == repl
    assert store.read_json(5, "loader") == {"next_step": 5}
    with pytest.raises(CheckpointError, match=r"available steps: \[3, 5, 6\]"):
        store.read_json(4, "config")
    store.close()
    # A second, read-only store (as export uses) sees the same steps and restores onto one device.
    ro = CheckpointStore(tmp_path, read_only=True)
    assert ro.all_steps() == [3, 5, 6] and ro.best_step() == 3
    assert _equal(ro.restore_single_device(6, "params"), jax.tree.map(lambda x: x + 6, params))
    ro.close()


def test_read_only_store_of_a_missing_workdir_fails_loudly(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoints"):
        CheckpointStore(tmp_path / "nothing", read_only=True)


def _bundle(rng):
    params, _ = _tree(rng)
    stats = NormStats.reference(REFERENCE_TASKS["put_items_onto_shelves"], source="test")
    return Bundle(params=params, model_config=ModelConfig(), norm_stats=stats, meta={"step": 7, "ema": False})


def test_bundle_round_trip(tmp_path, rng):
    b = _bundle(rng)
    save_bundle(tmp_path / "b", b)
    got = load_bundle(tmp_path / "b")
    assert _equal(got.params, b.params) and isinstance(got.params["a"], jax.Array)
    assert got.model_config == b.model_config
    assert got.norm_stats.differences(b.norm_stats) == []
    assert got.meta["step"] == 7 and got.meta["version"] == checkpoint.BUNDLE_VERSION
    with pytest.raises(CheckpointError, match="already exists"):
        save_bundle(tmp_path / "b", b)
    save_bundle(tmp_path / "b", b, overwrite=True)


def test_bundle_rejects_other_versions_and_non_bundles(tmp_path, rng):
    with pytest.raises(CheckpointError, match="not a brs_jax bundle"):
        load_bundle(tmp_path)
    path = save_bundle(tmp_path / "b", _bundle(rng))
    meta_file = next((path / "meta").iterdir())
    meta = json.loads(meta_file.read_text())
    meta["version"] = checkpoint.BUNDLE_VERSION + 1
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="version"):
        load_bundle(path)


def _fake_run(workdir, rng, *, ema):
    """A workdir as the trainer leaves it (toy arrays; the real config and stats as JSON items)."""
    from brs_jax import config as config_lib
    from brs_jax.experiment import load_experiment

    cfg = load_experiment(Path(__file__).resolve().parents[1] / "configs" / "smoke.py")
    stats = NormStats.reference(REFERENCE_TASKS["clean_the_toilet"], source="test")
    params, opt_state = _tree(rng)
    store = CheckpointStore(workdir, keep=5)
    for step in (1, 2, 3):
        arrays = {
            "params": jax.tree.map(lambda x, k=step: x + k, params),
            "train_state": {"opt_state": opt_state},
        }
        if ema:
            arrays["ema_params"] = jax.tree.map(lambda x, k=step: x + 10 * k, params)
        json_items = {
            "config": config_lib.to_dict(cfg),
            "norm_stats": stats.to_dict(),
            "loader": {"next_step": step},
        }
        store.save(step, arrays, json_items, metrics={"val/l1": {1: 3.0, 2: 1.0, 3: 2.0}[step]})
    store.close()
    return params, cfg


def test_export_picks_ema_by_default_and_the_requested_step(tmp_path, rng):
    from brs_jax.export import main as export_main

    params, cfg = _fake_run(tmp_path / "run", rng, ema=True)
    b = checkpoint.export_bundle(tmp_path / "run", tmp_path / "latest")
    assert b.meta["step"] == 3 and b.meta["ema"] is True
    assert _equal(load_bundle(tmp_path / "latest").params, jax.tree.map(lambda x: x + 30, params))
    assert load_bundle(tmp_path / "latest").model_config == cfg.model
    assert (
        export_main(
            ["--workdir", str(tmp_path / "run"), "--out", str(tmp_path / "raw"), "--no-ema", "--step", "1"]
        )
        == 0
    )
    assert _equal(load_bundle(tmp_path / "raw").params, jax.tree.map(lambda x: x + 1, params))
    assert export_main(["--workdir", str(tmp_path / "run"), "--out", str(tmp_path / "best"), "--best"]) == 0
    assert load_bundle(tmp_path / "best").meta["step"] == 2  # lowest val/l1
    with pytest.raises(CheckpointError, match="available steps"):
        checkpoint.export_bundle(tmp_path / "run", tmp_path / "x", step=7)


def test_store_without_best_tracking_keeps_latest_and_logs_no_metric_warning(tmp_path, caplog):
    store = CheckpointStore(tmp_path, keep=2, keep_best=0, async_save=False)
    params, _ = _tree(np.random.default_rng(0))
    with caplog.at_level("WARNING"):
        for step in (1, 2, 3):
            store.save(step, {"params": params}, {"config": {"step": step}})
    store.close()
    assert not [r for r in caplog.records if "tracked_metric" in r.getMessage()]
    assert store.all_steps() == [2, 3]
    assert store.best_step() is None
