"""brs_jax.networks / the PointNet encoder: reference parameter count, weight-decay groups, causality of the
transformer and of the whole-body head, the custom PointNet backward, variants and configs."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import config as config_lib
from brs_jax import layers, layout, networks
from brs_jax.networks import ModelConfig
from brs_jax.pointnet import pointnet_apply
from tests.fixtures import small_model as fx
from tests.fixtures.small_model import SMALL, VARIANTS

DEFAULT = ModelConfig()


@pytest.fixture(scope="module")
def default_params():
    return fx.init(DEFAULT, jax.random.PRNGKey(0))


def test_default_parameter_count_equals_reference(default_params):
    assert networks.count_params(default_params) == 7_501_333
    per_module = {k: networks.count_params(v) for k, v in default_params.items()}
    heads = {k: networks.count_params(v) for k, v in default_params["heads"].items()}
    assert per_module["prop_mlp"] == 137_216
    assert per_module["pointnet"] == 133_376
    assert per_module["transformer"] == 2_234_880
    assert networks.count_params(default_params["transformer"]["pos_embed"]) == 131_072
    assert heads == {"mobile_base": 1_622_531, "torso": 1_659_844, "arms": 1_713_486}


def test_weight_decay_mask_is_the_ten_gpt_matrices(default_params):
    mask = networks.weight_decay_mask(default_params)
    assert jax.tree.structure(mask) == jax.tree.structure(default_params)
    flat = jax.tree_util.tree_flatten_with_path(mask)[0]
    decayed = sorted("/".join(k.key for k in path) for path, m in flat if m)
    assert decayed == sorted(
        f"transformer/block_{i}/{n}/kernel"
        for i in range(2)
        for n in ("attn_qkv", "attn_out", "mlp_fc", "mlp_out", "mlp_gate")
    )
    sizes = [x.size for x, m in zip(jax.tree.leaves(default_params), jax.tree.leaves(mask)) if m]
    assert sum(sizes) == 2_097_152


def test_reference_inits(default_params):
    pn = default_params["pointnet"]["linear_1"]["kernel"]
    np.testing.assert_allclose(
        np.linalg.svd(np.asarray(pn), compute_uv=False), 1.0, atol=1e-5
    )  # orthogonal, gain 1
    prop = np.asarray(default_params["prop_mlp"]["linear_1"]["kernel"])
    np.testing.assert_allclose(
        np.linalg.svd(prop, compute_uv=False), np.sqrt(2.0), atol=1e-5
    )  # gain √2 (ReLU)
    assert not np.any(np.asarray(default_params["pointnet"]["linear_0"]["bias"]))
    qkv = np.asarray(default_params["transformer"]["block_0"]["attn_qkv"]["kernel"])
    assert abs(qkv.std() - 0.02) < 1e-3
    film = np.asarray(
        default_params["heads"]["arms"]["mid"]["res_0"]["film"]["kernel"]
    )  # torch default U(±1/√440)
    assert (
        film.shape == (440, 256)
        and np.abs(film).max() <= 1 / np.sqrt(440)
        and np.abs(film).max() > 0.9 / np.sqrt(440)
    )


def test_transformer_is_causal_and_readouts_are_passive(default_params):
    cfg, p = DEFAULT, default_params["transformer"]
    pos, allowed = networks.readout_layout(cfg, 2)
    assert pos.tolist() == [0, 0, 1, 2, 2, 3]
    expected = np.array(  # spec b.5: row = query, 1 = may attend
        [[1, 0, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0],
         [1, 1, 0, 1, 0, 0], [1, 1, 0, 1, 1, 0], [1, 1, 0, 1, 1, 0]], bool,
    )  # fmt: skip
    assert np.array_equal(allowed, expected)
    gpt = fx.fast_jit(lambda p, x: networks.gpt_apply(cfg, p, x, pos, allowed))
    x = jnp.asarray(np.random.default_rng(1).standard_normal((2, 6, 256)), jnp.float32)
    base = gpt(p, x)
    later = gpt(p, x.at[:, 3:5].add(1.0))  # change step 1's observation tokens
    np.testing.assert_array_equal(base[:, :3], later[:, :3])  # step 0 outputs untouched
    assert float(jnp.abs(base[:, 3:] - later[:, 3:]).min()) > 0
    readout_in = gpt(p, x.at[:, 2].add(5.0).at[:, 5].add(-3.0))  # readout inputs influence nothing else
    np.testing.assert_array_equal(base[:, [0, 1, 3, 4]], readout_in[:, [0, 1, 3, 4]])
    # The sampler's path runs the last layer for the newest readout only: the same row.
    last = fx.fast_jit(lambda p, x: networks.gpt_apply(cfg, p, x, pos, allowed, out_rows=1))(p, x)
    assert last.shape == (2, 1, 256)
    np.testing.assert_allclose(last[:, 0], base[:, -1], rtol=1e-6, atol=1e-6)


def test_encoded_readout_of_an_earlier_step_ignores_later_observations(default_params):
    cfg = dataclasses.replace(DEFAULT, num_points=256)  # same architecture, a smaller cloud
    obs = networks.fake_obs(cfg, 1, jax.random.PRNGKey(2))
    base = fx.encode(cfg, default_params, obs)
    changed = dict(obs, xyz=obs["xyz"].at[:, 1].multiply(-0.5), prop=obs["prop"].at[:, 1].add(0.3))
    after = fx.encode(cfg, default_params, changed)
    np.testing.assert_array_equal(base[:, 0], after[:, 0])
    assert float(jnp.abs(base[:, 1] - after[:, 1]).max()) > 1e-3


def test_whole_body_head_dependencies(default_params):
    """base ⟂ torso/arms; torso ⟂ arms; torso depends on base; arms on base and torso (both paths)."""
    cfg = dataclasses.replace(DEFAULT, num_points=128)
    batch = networks.fake_batch(cfg, 1, jax.random.PRNGKey(3))
    noise = {
        n: jnp.asarray(np.random.default_rng(i).standard_normal((1, 2, 8, d)), jnp.float32)
        for i, (n, d) in enumerate(cfg.head_parts)
    }
    ts = {n: jnp.array([[45, 80]]) for n, _ in cfg.head_parts}
    base = fx.loss_with_noise(cfg, default_params, batch, noise, ts)[1]

    def with_gt(part: str) -> dict:
        sl = layout.DECODE_PART_SLICES[part]
        changed = dict(batch, actions=batch["actions"].at[..., sl].multiply(-0.7))
        return fx.loss_with_noise(cfg, default_params, changed, noise, ts)[1]

    def changed(a: dict, part: str) -> bool:
        return float(jnp.abs(a[f"mse_{part}"] - base[f"mse_{part}"])) > 1e-4

    after_arms, after_torso, after_base = with_gt("arms"), with_gt("torso"), with_gt("mobile_base")
    assert [changed(after_arms, p) for p in ("mobile_base", "torso")] == [False, False]
    assert [changed(after_torso, p) for p in ("mobile_base", "arms")] == [False, True]  # arms see torso
    assert [changed(after_base, p) for p in ("torso", "arms")] == [True, True]  # both see the base
    # Sampling: perturbing a part's initial noise changes that part and the downstream ones only.
    cond = jnp.asarray(np.random.default_rng(4).standard_normal((1, 256)), jnp.float32)
    nz = {
        n: jnp.asarray(np.random.default_rng(10 + i).standard_normal((1, 8, d)), jnp.float32)
        for i, (n, d) in enumerate(cfg.head_parts)
    }
    ref = fx.denoise(cfg, default_params, cond, nz)
    for part, first_changed in (("mobile_base", 0), ("torso", 3), ("arms", 7)):
        out = fx.denoise(cfg, default_params, cond, dict(nz, **{part: nz[part] + 0.5}))
        diff = np.asarray(jnp.abs(out - ref).max(axis=(0, 1)))
        assert not diff[:first_changed].any(), part
        for p in layout.DECODE_PARTS[layout.DECODE_PARTS.index(part) :]:
            assert diff[layout.DECODE_PART_SLICES[p]].max() > 1e-4, (part, p)


def test_pointnet_sparse_backward_equals_autodiff_with_padding():
    rng = np.random.default_rng(0)
    params = fx.fast_jit(lambda k: layers.mlp_init(k, [6, 64, 64, 64], gain=1.0))(jax.random.PRNGKey(0))
    for layer in params.values():  # trained-like biases, so pad points can win channels
        layer["bias"] = jnp.asarray(0.3 * rng.standard_normal(layer["bias"].shape), jnp.float32)
    pts = jnp.asarray(rng.uniform(-1.0, 1.0, (2, 2, 96, 6)), jnp.float32)
    pts = pts.at[0, 0, 80:].set(0.0).at[1, 1, 2:].set(0.0)  # cloud (1, 1) is mostly zero pads: ties
    w = jnp.asarray(rng.standard_normal((2, 2, 64)), jnp.float32)

    def grads(sparse: bool) -> dict:
        f = lambda p: jnp.sum(w * pointnet_apply(p, pts, sparse_backward=sparse))  # noqa: E731
        return fx.fast_jit(jax.value_and_grad(f))(params)

    (v_auto, g_auto), (v_sparse, g_sparse) = grads(False), grads(True)
    assert float(v_auto) == float(v_sparse)
    for a, b in zip(jax.tree.leaves(g_auto), jax.tree.leaves(g_sparse)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-5 * float(jnp.abs(a).max()))
    # The case really has ties: some channels of the padded cloud peak at the (identical) pad points.
    h = pointnet_apply(params, pts[1, 1, :2], sparse_backward=False)
    pad_value = pointnet_apply(params, jnp.zeros((1, 6)), sparse_backward=False)
    assert int(jnp.sum(pad_value > h)) > 0


def test_encoder_gradients_equal_for_both_pointnet_backwards():
    """Through the real encoder: chunked lax.map over clouds, vmap, the custom VJP, the GPT."""
    params = fx.init(SMALL, jax.random.PRNGKey(6))
    obs = networks.fake_obs(SMALL, 3, jax.random.PRNGKey(5))
    w = jnp.asarray(np.random.default_rng(8).standard_normal((3, 2, SMALL.embed_dim)), jnp.float32)

    def grad(mode: str) -> dict:
        cfg = dataclasses.replace(SMALL, pointnet_backward=mode)
        f = lambda p: jnp.sum(w * networks.encode(cfg, p, obs))  # noqa: E731
        return fx.fast_jit(jax.grad(f))(params)

    ga, gs = grad("autodiff"), grad("argmax")
    assert float(jnp.abs(ga["pointnet"]["linear_0"]["kernel"]).max()) > 0
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gs)):
        np.testing.assert_allclose(
            np.asarray(b), np.asarray(a), rtol=0, atol=1e-5 * (1 + float(jnp.abs(a).max()))
        )


# no_color alone differs from wbvima only in the PointNet's input width; dp3 covers it (and see
# test_color_is_ignored_without_use_color), which saves a compile of the whole model.
@pytest.mark.parametrize("name", ["wbvima", "flat", "concat_mlp", "goal", "dp3"])
def test_every_variant_builds_computes_a_loss_and_samples(name):
    cfg = VARIANTS[name]
    params = fx.init(cfg, jax.random.PRNGKey(0))
    batch = networks.fake_batch(cfg, 2, jax.random.PRNGKey(1))
    value, metrics = fx.loss(cfg, params, batch, jax.random.PRNGKey(2))
    assert np.isfinite(float(value)) and float(value) > 0
    assert float(metrics["diffusion_loss"]) == float(value)
    actions = fx.sample(cfg, params, batch["obs"], jax.random.PRNGKey(3))
    assert actions.shape == (2, cfg.action_horizon, layout.ACTION_DIM)
    assert float(jnp.abs(actions).max()) <= 1.0
    heads = set(params["heads"])
    assert heads == ({"flat"} if cfg.action_decoding == "flat" else set(layout.DECODE_PARTS))
    assert ("transformer" in params) == (cfg.obs_fusion == "attention")
    assert ("fusion_mlp" in params) == (cfg.obs_fusion == "concat_mlp")
    assert ("pointnet" in params) == (cfg.obs_modality == "pointcloud")
    if "pointnet" in params:
        assert params["pointnet"]["linear_0"]["kernel"].shape[0] == (6 if cfg.use_color else 3)
    if cfg.action_decoding == "flat":  # one UNet on all 21 dims, conditioned on the readout only
        assert params["heads"]["flat"]["out"]["kernel"].shape[-1] == 21
        film = params["heads"]["flat"]["mid"]["res_0"]["film"]["kernel"]
        assert film.shape[0] == cfg.diffusion_step_embed_dim + cfg.embed_dim


def test_color_is_ignored_without_use_color():
    cfg = VARIANTS["dp3"]  # use_color=False (its programs are shared with the variant test)
    params = fx.init(cfg, jax.random.PRNGKey(0))
    obs = networks.fake_obs(cfg, 2)
    a = fx.tokenize(cfg, params, obs)  # tokenize accepts any leading shape
    b = fx.tokenize(cfg, params, dict(obs, rgb=1.0 - obs["rgb"]))
    np.testing.assert_array_equal(a, b)
    assert params["pointnet"]["linear_0"]["kernel"].shape[0] == 3


def test_excluded_proprio_parts_are_not_read():
    cfg = dataclasses.replace(SMALL, prop_exclude=("odom/base_velocity",))
    params = fx.init(SMALL, jax.random.PRNGKey(0))  # the same parameters: the switch adds none
    obs = networks.fake_obs(cfg, 2)
    sl = layout.PROP_SLICES["odom/base_velocity"]
    moved = dict(obs, prop=obs["prop"].at[..., sl].add(0.5))
    np.testing.assert_array_equal(networks.tokenize(cfg, params, obs), networks.tokenize(cfg, params, moved))
    # The reference model reads it, and the switch leaves the other parts alone.
    assert not np.allclose(networks.tokenize(SMALL, params, obs), networks.tokenize(SMALL, params, moved))
    torso = dict(obs, prop=obs["prop"].at[..., layout.PROP_SLICES["qpos/torso"]].add(0.5))
    assert not np.allclose(networks.tokenize(cfg, params, obs), networks.tokenize(cfg, params, torso))
    with pytest.raises(ValueError, match="prop_exclude"):
        ModelConfig(prop_exclude=("odom/velocity",))


def test_bfloat16_pointnet_is_close_to_float32():
    cfg = dataclasses.replace(SMALL, pointnet_dtype="bfloat16")
    params = fx.init(SMALL, jax.random.PRNGKey(0))  # same parameters: the dtype is not a parameter
    obs = networks.fake_obs(SMALL, 2)
    ref = np.asarray(fx.tokenize(SMALL, params, obs))
    low = np.asarray(fx.tokenize(cfg, params, obs))
    assert low.dtype == np.float32
    err = np.abs(low[..., 1, :] - ref[..., 1, :]).max() / np.abs(ref[..., 1, :]).max()
    assert 0 < err < 2e-2  # bfloat16 really in use, and close
    np.testing.assert_array_equal(low[..., 0, :], ref[..., 0, :])  # the proprio MLP stays float32


def test_fake_batch_layout_and_determinism():
    b1 = networks.fake_batch(SMALL, 3, jax.random.PRNGKey(0))
    b2 = networks.fake_batch(SMALL, 3, jax.random.PRNGKey(0))
    assert jax.tree.all(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), b1, b2))
    assert b1["obs"]["xyz"].shape == (3, 2, 64, 3) and b1["obs"]["rgb"].shape == (3, 2, 64, 3)
    assert b1["obs"]["prop"].shape == (3, 2, 21)
    assert b1["actions"].shape == (3, 2, 8, 21) and b1["pad_mask"].shape == (3, 2, 8)
    mask = np.asarray(b1["pad_mask"])
    assert mask[:2].all() and not mask[-1].all() and mask[-1, 0].sum() > mask[-1, 1].sum()
    assert np.all(np.asarray(b1["actions"])[~mask] == 1.0)  # the reference's end-of-episode padding
    grip = np.asarray(b1["actions"])[..., layout.ACTION_SLICES["left_gripper"]][mask]
    assert set(np.unique(grip)) <= {-1.0, 1.0}
    assert np.all(np.asarray(b1["obs"]["xyz"])[:, :, -8:] == 0.0)  # zero-padded tail of every cloud
    assert networks.fake_obs(VARIANTS["goal"], 2)["goal"].shape == (2, 2, 3)


def test_config_validation_overrides_and_hashability():
    with pytest.raises(ValueError, match="unet_n_groups=5 does not divide"):
        ModelConfig(unet_n_groups=5)
    with pytest.raises(ValueError, match="action_decoding='chain'"):
        ModelConfig(action_decoding="chain")
    with pytest.raises(ValueError, match="9 observation steps need 18 positions"):
        networks.condition(SMALL, {}, jnp.zeros((1, 9, 2, SMALL.embed_dim)))
    cfg = config_lib.apply_overrides(ModelConfig(), ["unet_down_dims=(32,64)", "obs_fusion=concat_mlp"])
    assert cfg.unet_down_dims == (32, 64) and cfg.obs_fusion == "concat_mlp"
    assert config_lib.from_dict(ModelConfig, config_lib.to_dict(cfg)) == cfg
    assert hash(cfg) == hash(dataclasses.replace(cfg))


def load_wbvima_config_module():
    path = Path(__file__).parents[1] / "configs" / "wbvima.py"
    spec = importlib.util.spec_from_file_location("configs_wbvima", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_released_and_paper_configs():
    mod = load_wbvima_config_module()
    released = mod.model_config()
    assert released == ModelConfig()
    assert (released.unet_kernel_size, released.unet_n_groups, released.diffusion_step_embed_dim) == (
        5,
        8,
        128,
    )
    assert released.prop_hidden_depth == 2
    paper = mod.paper_model_config()
    diff = {line.split(":")[0] for line in config_lib.diff(released, paper)}
    assert diff == set(mod.PAPER_VALUES) - set(mod.PAPER_UNBUILDABLE)
    for k in diff:
        assert getattr(paper, k) == mod.PAPER_VALUES[k]
    for k in mod.PAPER_UNBUILDABLE:  # really unbuildable
        with pytest.raises(ValueError):
            dataclasses.replace(released, **{k: mod.PAPER_VALUES[k]})
    # The paper config builds and runs (even kernel 2 keeps the length with "same" padding).
    small_paper = dataclasses.replace(SMALL, **{k: getattr(paper, k) for k in diff})
    params = fx.init(small_paper, jax.random.PRNGKey(0))
    assert params["heads"]["torso"]["mid"]["res_0"]["conv_0"]["kernel"].shape[0] == 2
    assert len(params["prop_mlp"]) == 4
    x = jnp.ones((3, 8, 4))
    unet = fx.fast_jit(lambda p, x, t, c: networks.unet_apply(small_paper, p, x, t, c))
    eps = unet(params["heads"]["torso"], x, jnp.array([1, 2, 3]), jnp.ones((3, 32 + 24)))
    assert eps.shape == x.shape
