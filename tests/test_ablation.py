"""The baselines and ablations as config switches (configs/ablation_wipe.py, configs/dp3.py) and the
ablation runner's bookkeeping (brs_jax/ablation.py)."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from brs_jax import ablation, config, diffusion, layout, networks
from brs_jax.train import build_programs, make_mesh, step_key

ROOT = Path(__file__).resolve().parents[1]
ABLATION_CONFIG = ROOT / "configs" / "ablation_wipe.py"
# Narrow layers so that each variant compiles in seconds; the switches are the configs' own.
TINY = (
    "model.embed_dim=16",
    "model.prop_hidden_dim=16",
    "model.goal_hidden_dim=16",
    "model.pointnet_hidden_dim=16",
    "model.n_head=2",
    "model.n_layer=1",
    "model.n_positions=16",
    "model.diffusion_step_embed_dim=16",
    "model.unet_down_dims=(16,)",
    "model.fusion_hidden_dims=(32,32)",
    "model.num_inference_steps=2",
    "model.num_points=32",
    "train.batch_size=4",
)


def _spec() -> ablation.AblationSpec:
    return ablation.load_spec(ABLATION_CONFIG, TINY)


def _variant_configs() -> dict[str, object]:
    spec = _spec()
    out = {name: spec.run_config(name, 0, ("unused.h5",)) for name in spec.variants}
    out["dp3_pointcloud"] = config.apply_overrides(config.load_config_file(ROOT / "configs" / "dp3.py"), TINY)
    return out


def test_ablation_config_defines_the_papers_variants():
    spec = ablation.load_spec(ABLATION_CONFIG)
    assert set(spec.variants) == {"wbvima", "no_ar", "no_attn", "dp3"}
    assert len(spec.seeds) == 5 and len(set(spec.seeds)) == 5
    assert spec.eval_episodes == 100
    switches = {
        name: (
            spec.run_config(name, 0, ("x.h5",)).model.action_decoding,
            spec.run_config(name, 0, ("x.h5",)).model.obs_fusion,
        )
        for name in spec.variants
    }
    assert switches == {
        "wbvima": ("autoregressive", "attention"),
        "no_ar": ("flat", "attention"),
        "no_attn": ("autoregressive", "concat_mlp"),
        "dp3": ("flat", "concat_mlp"),
    }
    # Every run of one seed shares the data split and batch order; seeds differ.
    a, b = spec.run_config("wbvima", 3, ("x.h5",)), spec.run_config("dp3", 3, ("x.h5",))
    assert (
        (a.train.seed, a.data.seed, a.data.paths)
        == (b.train.seed, b.data.seed, b.data.paths)
        == (3, 3, ("x.h5",))
    )
    dp3 = config.load_config_file(ROOT / "configs" / "dp3.py").model
    assert (dp3.action_decoding, dp3.obs_fusion, dp3.use_color, dp3.fusion_hidden_dims) == (
        "flat",
        "concat_mlp",
        False,
        (512, 512),
    )


@pytest.mark.parametrize("name", ["wbvima", "no_ar", "no_attn", "dp3", "dp3_pointcloud"])
def test_every_variant_builds_trains_a_step_and_samples(name):
    cfg = _variant_configs()[name]
    m = cfg.model
    programs = build_programs(cfg, make_mesh(jax.devices()[:1]))
    state = programs.init(jax.random.key_data(jax.random.key(0)))
    heads = state.params["heads"]
    if m.action_decoding == "flat":
        # One UNet on the flattened whole-body action: 21 channels in and out.
        assert list(heads) == ["flat"]
        assert heads["flat"]["down_0"]["res_0"]["conv_0"]["kernel"].shape[1] == layout.ACTION_DIM == 21
        assert heads["flat"]["out"]["kernel"].shape[-1] == 21
    else:
        assert [heads[p]["out"]["kernel"].shape[-1] for p in layout.DECODE_PARTS] == [
            layout.DECODE_PART_DIMS[p] for p in layout.DECODE_PARTS
        ]
    assert ("transformer" in state.params) == (m.obs_fusion == "attention")
    assert ("fusion_mlp" in state.params) == (m.obs_fusion == "concat_mlp")
    if m.obs_modality == "pointcloud":
        assert state.params["pointnet"]["linear_0"]["kernel"].shape[0] == (6 if m.use_color else 3)
    batch = jax.device_put(networks.fake_batch(m, cfg.train.batch_size, jax.random.key(1)))
    before = jax.tree.map(np.asarray, state.params)
    state, metrics = programs.step(state, batch, step_key(state.rng, 0))
    assert np.isfinite(float(metrics["loss"])) and float(metrics["loss"]) > 0
    moved = jax.tree.leaves(jax.tree.map(lambda a, b: bool(np.any(a != np.asarray(b))), before, state.params))
    assert any(moved)
    actions = diffusion.sample(m, state.params, jax.device_put(networks.fake_obs(m, 2)), jax.random.key(2))
    assert actions.shape == (2, m.action_horizon, 21)
    assert np.all(np.isfinite(np.asarray(actions)))


def _record(variant: str, seed: int, success: float) -> dict:
    return {
        "variant": variant,
        "seed": seed,
        "success": success,
        "sub_task_success": {"touched": 1.0, "reached": success + 0.1},
        "params": 1000,
        "train_steps_per_s": 2.0,
        "train_samples_per_s": 128.0,
        "inference_ms": 5.0,
        "eval_env_steps_per_s": 100.0,
        "final_train_loss": 1.0,
    }


def test_aggregate_checks_the_one_sigma_ordering():
    spec = ablation.load_spec(ABLATION_CONFIG)
    runs = {
        "wbvima": {s: _record("wbvima", s, p) for s, p in enumerate([0.60, 0.62, 0.58])},
        "no_ar": {s: _record("no_ar", s, p) for s, p in enumerate([0.30, 0.35, 0.25])},
        "no_attn": {s: _record("no_attn", s, p) for s, p in enumerate([0.40, 0.70, 0.55])},
    }
    agg = ablation.aggregate(spec, runs)
    v = agg["variants"]
    assert v["wbvima"]["success_mean"] == pytest.approx(0.60)
    assert v["wbvima"]["success_std"] == pytest.approx(np.std([0.60, 0.62, 0.58], ddof=1))
    claims = {(c["better"], c["worse"]): c for c in agg["claims"]}
    assert claims[("wbvima", "no_ar")]["one_sigma_apart"] is True
    # Means ordered (0.60 > 0.55) but the no_attn band (std 0.15) overlaps.
    assert claims[("wbvima", "no_attn")]["mean_ordered"] is True
    assert claims[("wbvima", "no_attn")]["one_sigma_apart"] is False
    assert "dp3" not in v  # no finished run: left out, not zero
    table = ablation.markdown_table(agg, {"expert": {"success": 1.0, "sub_task_success": {"touched": 1.0}}})
    assert "60.0 ± 2.0" in table and "expert (reference)" in table
    assert "| 2.00 | 5.0 |" in table  # the runs' own speeds
    speed = {"variants": {"wbvima": {"train_steps_per_s": 3.25, "inference_ms": 7.5}}}
    table = ablation.markdown_table(ablation.aggregate(spec, runs, speed))
    assert "| 2.00 | 5.0 | 3.25 | 7.5 |" in table  # the back-to-back measurement beside them where made


def test_measure_speed_times_every_variant():
    spec = _spec()
    spec = ablation.AblationSpec(
        **{**spec.__dict__, "variants": {k: spec.variants[k] for k in ("no_ar", "dp3")}}
    )
    speed = ablation.measure_speed(spec, steps=2, repeats=2)
    assert set(speed["variants"]) == {"no_ar", "dp3"}
    for name, v in speed["variants"].items():
        cfg = spec.run_config(name, 0, ("x.h5",))
        assert v["params"] == networks.count_params(networks.init(cfg.model, jax.random.key(0)))
        assert v["train_step_ms"] > 0 and v["inference_ms"] > 0
        assert v["train_samples_per_s"] == pytest.approx(cfg.train.batch_size * v["train_steps_per_s"])


def test_finished_runs_are_skipped_and_reported(tmp_path, monkeypatch):
    """A rerun over a directory whose runs all finished trains nothing and rewrites the report."""
    spec = ablation.load_spec(ABLATION_CONFIG)
    rng = np.random.default_rng(0)
    for v in spec.variants:
        for s in spec.seeds:
            d = tmp_path / "runs" / v / f"seed{s}"
            d.mkdir(parents=True)
            (d / ablation.RESULT_NAME).write_text(json.dumps(_record(v, s, float(rng.uniform()))))

    class NoTraining(ablation.Runner):
        def __init__(self, *a, **k):  # no environment needed when nothing runs
            self.out = tmp_path

        def run(self, variant, seed):
            raise AssertionError(f"{variant} seed {seed} was finished and must not run again")

    monkeypatch.setattr(ablation, "Runner", NoTraining)
    report = ablation.run_ablation(spec, tmp_path, data=("x.h5",), references=False)
    assert sorted(report["variants"]) == sorted(spec.variants)
    assert all(len(v["seeds"]) == 5 for v in report["variants"].values())
    assert (tmp_path / "table.md").read_text().count("|") > 20
    assert (tmp_path / "ablation.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["claims"] == report["claims"]


def test_train_steps_per_second_ignores_compile_and_restart_gaps(tmp_path):
    rows = ["step,wall_time,name,value"]
    # 2 s per 10 steps, except a 60 s gap (a resume) between steps 30 and 40; step 10's time includes compiling.
    for step, t in [(10, 100.0), (20, 102.0), (30, 104.0), (40, 164.0), (50, 166.0), (60, 168.0)]:
        rows += [f"{step},{t},train/loss,1.0", f"{step},{t},train/lr,0.1"]
    (tmp_path / "metrics.csv").write_text("\n".join(rows) + "\n")
    assert ablation.train_steps_per_second(tmp_path) == pytest.approx(5.0)
    assert ablation.final_train_loss(tmp_path) == 1.0
