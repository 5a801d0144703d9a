"""brs_jax.convert: the reference state_dict layout, exact round trips, loud errors, and numerical parity
with the PyTorch reference through ``tests/fixtures/torch_reference_small.npz`` (made by
``tests/fixtures/make_torch_reference.py`` with real torch modules)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import convert, diffusion, networks
from brs_jax.networks import ModelConfig
from tests.fixtures import small_model as fx

FIXTURES = Path(__file__).parent / "fixtures"


def reference_keys() -> list[tuple[str, tuple[int, ...]]]:
    out = []
    for line in (FIXTURES / "reference_state_dict_keys.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            key, shape = line.split()
            out.append((key, tuple(int(s) for s in shape.split(",") if s)))
    return out


@pytest.fixture(scope="module")
def default_params():
    return fx.init(ModelConfig(), jax.random.PRNGKey(3))


@pytest.fixture(scope="module")
def torch_ref():
    with np.load(FIXTURES / "torch_reference_small.npz") as f:
        data = {k: f[k] for k in f.files}
    cfg = ModelConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(str(data["cfg_json"])).items()}
    )
    sd = {k[3:]: v for k, v in data.items() if k.startswith("sd/")}
    return cfg, convert.from_torch_state_dict(cfg, sd), data


# --- layout --------------------------------------------------------------------------------------------


def test_export_has_every_reference_key_and_shape_in_order(default_params):
    sd = convert.to_torch_state_dict(ModelConfig(), default_params)
    assert [(k, tuple(v.shape)) for k, v in sd.items()] == reference_keys()
    assert sd["transformer.lm.position_ids"].dtype == np.int64
    assert sum(v.size for k, v in sd.items() if k != "transformer.lm.position_ids") == 7_501_333
    assert list(convert.expected_torch_shapes(ModelConfig()).items()) == reference_keys()


def test_round_trip_is_exact_both_ways(default_params):
    cfg = ModelConfig()
    sd = convert.to_torch_state_dict(cfg, default_params)
    back = convert.from_torch_state_dict(cfg, sd)
    assert jax.tree.structure(back) == jax.tree.structure(default_params)
    for a, b in zip(jax.tree.leaves(default_params), jax.tree.leaves(back)):
        assert np.array_equal(np.asarray(a), b)
    # And a state dict with random values under every reference key, Lightning-prefixed, survives too.
    rng = np.random.default_rng(0)
    raw = {k: rng.standard_normal(s).astype(np.float32) for k, s in reference_keys()}
    raw["transformer.lm.position_ids"] = np.arange(512)
    again = convert.to_torch_state_dict(
        cfg, convert.from_torch_state_dict(cfg, {f"policy.{k}": v for k, v in raw.items()})
    )
    assert list(again) == list(raw)
    for k, v in raw.items():
        assert np.array_equal(again[k], v), k


def test_missing_unexpected_and_misshaped_keys_are_named_with_both_shapes(default_params):
    cfg = ModelConfig()
    sd = convert.to_torch_state_dict(cfg, default_params)
    bad = dict(sd)
    del bad["transformer.lm.h.1.mlp.gated_layer.weight"]
    bad["action_decoder.models.arms.final_conv.1.weight"] = np.zeros((14, 64, 3), np.float32)
    bad["action_decoder.models.arms.extra.weight"] = np.zeros((2, 3), np.float32)
    with pytest.raises(convert.ConvertError) as err:
        convert.from_torch_state_dict(cfg, bad)
    msg = str(err.value)
    assert "missing key 'transformer.lm.h.1.mlp.gated_layer.weight' (expected shape (1024, 256))" in msg
    assert (
        "key 'action_decoder.models.arms.final_conv.1.weight': expected shape (14, 64, 1), got (14, 64, 3)"
        in msg
    )
    assert "unexpected key 'action_decoder.models.arms.extra.weight' (shape (2, 3))" in msg
    with pytest.raises(convert.ConvertError, match="lack heads/arms/out/kernel"):
        p = jax.tree.map(lambda x: x, default_params)
        del p["heads"]["arms"]["out"]["kernel"]
        convert.to_torch_state_dict(cfg, p)


def test_buffers_are_checked_not_ignored(default_params):
    cfg = ModelConfig()
    sd = convert.to_torch_state_dict(cfg, default_params)
    tril = np.tril(np.ones((512, 512), np.float32)).reshape(1, 1, 512, 512)
    older = dict(sd, **{f"transformer.lm.h.{i}.attn.bias": tril for i in range(2)})
    del older["transformer.lm.position_ids"]  # optional on import
    back = convert.from_torch_state_dict(cfg, older)
    assert np.array_equal(
        back["transformer"]["pos_embed"], np.asarray(default_params["transformer"]["pos_embed"])
    )
    with pytest.raises(convert.ConvertError, match=r"attn\.bias.*not the causal"):
        convert.from_torch_state_dict(cfg, dict(sd, **{"transformer.lm.h.0.attn.bias": np.ones_like(tril)}))
    with pytest.raises(convert.ConvertError, match=r"position_ids.*arange"):
        convert.from_torch_state_dict(cfg, dict(sd, **{"transformer.lm.position_ids": np.arange(512)[::-1]}))


def test_non_reference_variants_are_refused_clearly():
    cfg = ModelConfig(action_decoding="flat")
    with pytest.raises(convert.ConvertError, match="only the reference WB-VIMA architecture"):
        convert.expected_torch_shapes(cfg)


def test_infer_model_config(default_params, torch_ref):
    sd = convert.to_torch_state_dict(ModelConfig(), default_params)
    assert convert.infer_model_config(sd) == ModelConfig()
    cfg, _, data = torch_ref
    sd_small = {k[3:]: v for k, v in data.items() if k.startswith("sd/")}
    hidden = {"n_head": cfg.n_head, "unet_n_groups": cfg.unet_n_groups, "num_points": cfg.num_points}
    assert convert.infer_model_config(sd_small, **hidden) == cfg


def test_files_npz_and_torch(tmp_path, default_params):
    cfg = ModelConfig()
    sd = {f"policy.{k}": v for k, v in convert.to_torch_state_dict(cfg, default_params).items()}
    path = tmp_path / "ref.npz"
    convert.save_state_dict(path, sd)
    loaded = convert.load_state_dict(path)
    assert list(loaded) == list(sd) and all(np.array_equal(loaded[k], sd[k]) for k in sd)
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write leaves no temp file
    with pytest.raises(convert.ConvertError, match="unknown state-dict format"):
        convert.load_state_dict(tmp_path / "x.txt") if (tmp_path / "x.txt").write_text(
            ""
        ) is not None else None
    ckpt = tmp_path / "epoch=1.ckpt"
    ckpt.write_bytes(b"not a checkpoint")
    if importlib.util.find_spec("torch") is None:
        with pytest.raises(convert.ConvertError, match=r"needs torch \(pip install 'brs-jax\[torch\]'\)"):
            convert.load_state_dict(ckpt)
    else:
        import torch

        torch.save({"state_dict": {k: torch.from_numpy(np.array(v)) for k, v in sd.items()}}, ckpt)
        loaded = convert.load_state_dict(ckpt)
        assert all(np.array_equal(loaded[k], sd[k]) for k in sd)


def test_cli_inspect_and_to_npz(tmp_path, capsys, default_params):
    src = tmp_path / "in.npz"
    convert.save_state_dict(
        src, {f"policy.{k}": v for k, v in convert.to_torch_state_dict(ModelConfig(), default_params).items()}
    )
    assert convert._main(["inspect", str(src)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_params"] == 7_501_333 and report["model_config"]["unet_kernel_size"] == 5
    out = tmp_path / "out.npz"
    assert convert._main(["to-npz", str(src), str(out)]) == 0
    assert (
        "policy.obs_tokenizer._extractors.pointcloud.pointnet._mlp.0.weight"
        not in convert.load_state_dict(out)
    )
    assert convert._main(["inspect", str(tmp_path / "missing.npz")]) == 1
    assert "no such file" in capsys.readouterr().err


# --- numerical parity with the torch reference ----------------------------------------------------------


def close(a, b, tol=2e-5):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, (a.shape, b.shape)
    scale = max(1.0, float(np.max(np.abs(b))))
    np.testing.assert_allclose(a, b, rtol=0, atol=tol * scale)


def test_encoders_and_gpt_match_torch(torch_ref):
    cfg, params, d = torch_ref
    obs = {"xyz": d["in/xyz"], "rgb": d["in/rgb"], "prop": d["in/prop"]}
    tokens = networks.tokenize(cfg, params, obs)  # (B, T, 2, E)
    close(tokens[:, :, 1], d["out/pointnet"])
    close(tokens[:, :, 0], d["out/prop_mlp"])
    close(tokens.reshape(tokens.shape[0], -1, cfg.embed_dim), d["out/tokens"])
    pos, allowed = networks.readout_layout(cfg, cfg.obs_window)
    assert pos.tolist() == [0, 0, 1, 2, 2, 3]
    out, probs = networks.gpt_apply(
        cfg, params["transformer"], jnp.asarray(d["out/gpt_in"]), pos, allowed, return_attention=True
    )
    close(out, d["out/gpt_out"])
    for i, p in enumerate(probs):
        close(p, d[f"out/attn_{i}"], 1e-5)
        assert np.array_equal(np.asarray(p) > 0, np.broadcast_to(allowed, p.shape))  # the spec's pattern
    close(networks.encode(cfg, params, obs), d["out/readouts"])


def test_unets_match_torch_at_int_and_float_timesteps(torch_ref):
    cfg, params, d = torch_ref

    @fx.fast_jit
    def all_eps(params: dict) -> dict:
        return {
            (name, tag): networks.unet_apply(
                cfg,
                params["heads"][name],
                d[f"unet/{name}/x"],
                d[f"unet/{name}/t_{tag}"],
                d[f"unet/{name}/cond"],
            )
            for name, _ in cfg.head_parts
            for tag in ("int", "float")
        }

    for (name, tag), eps in all_eps(params).items():
        close(eps, d[f"unet/{name}/eps_{tag}"])


def test_full_sampler_and_loss_match_torch(torch_ref):
    cfg, params, d = torch_ref
    readouts = jnp.asarray(d["out/readouts"]).reshape(-1, cfg.embed_dim)
    noise = {name: d[f"sample/noise/{name}"] for name, _ in cfg.head_parts}
    ours = np.asarray(fx.denoise(cfg, params, readouts, noise))
    # 48 chained float32 denoising steps amplify rounding (clip at |x̂0| ≈ 1, x̂0 = (x − …)/√ᾱ with √ᾱ_90 = 0.14),
    # so both float32 implementations are held to the float64 torch run: ours may be no worse than torch's own.
    truth, torch32 = d["sample/actions_f64"], d["sample/actions"]
    for sl in (slice(0, 3), slice(3, 7), slice(7, 21)):
        torch_err = np.max(np.abs(torch32[..., sl] - truth[..., sl]))
        assert torch_err < 1e-3
        assert np.max(np.abs(ours[..., sl] - truth[..., sl])) <= 3 * max(torch_err, 1e-6)
    batch = {
        "obs": {"xyz": d["in/xyz"], "rgb": d["in/rgb"], "prop": d["in/prop"]},
        "actions": d["loss/actions"],
        "pad_mask": d["loss/pad_mask"],
    }
    noise = {name: d[f"loss/noise/{name}"] for name, _ in cfg.head_parts}
    ts = {name: d[f"loss/t/{name}"] for name, _ in cfg.head_parts}
    value, _ = fx.loss_with_noise(cfg, params, batch, noise, ts)
    np.testing.assert_allclose(float(value), float(d["loss/value"]), rtol=2e-6)


def test_schedule_matches_torch_bit_for_bit(torch_ref):
    _, _, d = torch_ref
    assert np.array_equal(diffusion.alphas_cumprod(100), d["sched/alphas_cumprod"])
    assert np.array_equal(diffusion.ddim_timesteps(100, 16), d["sched/timesteps"])
    cfg = ModelConfig()
    for t in (90, 0):
        close(diffusion.ddim_step(cfg, d["sched/x"], d["sched/eps"], t), d[f"sched/step_{t}"], 1e-6)


def test_unreadable_npz_files_are_convert_errors_with_exit_code_1_and_no_traceback(tmp_path, capsys):
    import pickle
    import subprocess
    import sys

    bad = {
        "random": tmp_path / "random.npz",
        "pickle": tmp_path / "pickle.npz",
        "object": tmp_path / "object.npz",
        "strings": tmp_path / "strings.npz",
    }
    bad["random"].write_bytes(np.random.default_rng(0).bytes(512))
    bad["pickle"].write_bytes(pickle.dumps({"policy.w": np.zeros(3, np.float32)}))
    np.savez(bad["object"], w=np.array([{"x": 1}, None], dtype=object))
    np.savez(bad["strings"], w=np.array(["a", "b"]))
    expected = {"random": "not an .npz archive", "pickle": "never done here", "object": "'w' cannot be loaded "
                "without unpickling", "strings": "'w' holds <U1 values"}  # fmt: skip
    for name, path in bad.items():
        with pytest.raises(convert.ConvertError, match=str(path)):
            convert.load_state_dict(path)
        assert convert._main(["inspect", str(path)]) == 1
        err = capsys.readouterr().err
        assert err.startswith(f"error: {path}: ") and expected[name] in err, err
    r = subprocess.run([sys.executable, "-m", "brs_jax.convert", "inspect", str(bad["pickle"])],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 1 and "Traceback" not in r.stderr and "never done here" in r.stderr, r.stderr
