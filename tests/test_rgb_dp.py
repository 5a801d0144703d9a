"""RGB-DP: parameter counts (paper-sized and CPU-sized), shapes, what the loss and the condition depend on,
the shared DDIM sampler (determinism, its sampler constants), a falling loss, the policy-head dispatch."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import config, diffusion, layout, networks
from brs_jax.models import act, heads, resnet, rgb_dp
from tests.fixtures.small_image_models import (
    SMALL_ACT,
    SMALL_RGB_DP,
    count_specs,
    rgb_dp_loss,
    rgb_dp_loss_with_noise,
    rgb_dp_sample,
    train_steps,
)

CFG = SMALL_RGB_DP


@pytest.fixture(scope="module")
def params():
    return rgb_dp.init(CFG, jax.random.key(0))


@pytest.fixture(scope="module")
def batch():
    return rgb_dp.fake_batch(CFG, 4, jax.random.key(1))


def test_parameter_counts():
    paper = rgb_dp.RGBDPConfig()
    specs = rgb_dp.param_specs(paper)
    assert count_specs(specs) == 38_314_837
    # per camera ResNet-18 (11,176,512) + the 512-d output layer; three cameras
    assert count_specs(specs["encoders"]) == 3 * (resnet.RESNET18_TRUNK_PARAMS + 512 * 512 + 512)
    assert count_specs(specs["prop_mlp"]) == 21 * 256 + 256 + 2 * (256 * 256 + 256)
    fused = 2 * (256 + 3 * 512)  # T_o = 2 steps of [prop 256, 3 × 512]
    assert count_specs(specs["fusion_mlp"]) == fused * 512 + 512 + 512 * 512 + 512 + 512 * 256 + 256
    # the flat UNet is brs-jax's DP3 head (global condition 256), not a copy
    dp3 = networks.ModelConfig(action_decoding="flat", obs_fusion="concat_mlp", use_color=False)
    assert count_specs(specs["heads"]) == count_specs(networks.param_specs(dp3)["heads"]) == 1_630_613
    assert count_specs(rgb_dp.param_specs(CFG)) == 90_661  # the CPU-sized test model


def test_shapes_and_what_the_loss_reads(params, batch):
    assert (
        batch["obs"]["image/head"].shape == (4, 2, 32, 32, 3)
        and batch["obs"]["image/head"].dtype == jnp.uint8
    )
    cond = jax.jit(rgb_dp.encode, static_argnums=0)(CFG, params, batch["obs"])
    assert cond.shape == (4, CFG.cond_dim)
    b, ta = 4, CFG.action_horizon
    eps = jnp.asarray(np.random.default_rng(0).normal(size=(b, ta, layout.ACTION_DIM)), jnp.float32)
    t = jnp.array([0, 17, 50, 99])
    value, metrics = rgb_dp_loss_with_noise(CFG, params, batch, eps, t)
    assert value.shape == () and np.isfinite(value) and metrics["diffusion_loss"] == value
    # only the newest step's chunk enters (DP3's loss_on_latest_obs_only) ...
    older = {**batch, "actions": batch["actions"].at[:, 0].set(0.3)}
    assert rgb_dp_loss_with_noise(CFG, params, older, eps, t)[0] == value
    newer = {**batch, "actions": batch["actions"].at[:, -1, 0].add(0.5)}
    assert rgb_dp_loss_with_noise(CFG, params, newer, eps, t)[0] != value
    # ... and every camera and the older observation step reach the condition
    for key in ("image/head", "image/left_wrist"):
        for step in (0, 1):
            obs = {**batch["obs"], key: batch["obs"][key].at[:, step].set(0)}
            assert not np.allclose(rgb_dp.encode(CFG, params, obs), cond, atol=1e-6), (key, step)
    with pytest.raises(ValueError, match="image/head: expected uint8"):
        rgb_dp.encode(
            CFG, params, {**batch["obs"], "image/head": batch["obs"]["image/head"].astype(jnp.int32)}
        )
    with pytest.raises(KeyError, match="'image/left_wrist' missing"):
        rgb_dp.encode(CFG, params, {k: v for k, v in batch["obs"].items() if k != "image/left_wrist"})


def test_sampler_is_the_shared_ddim_sampler(params, batch):
    obs = batch["obs"]
    a = rgb_dp_sample(CFG, params, obs, jax.random.key(3))
    assert a.shape == (4, CFG.action_horizon, layout.ACTION_DIM)
    assert float(jnp.max(jnp.abs(a))) <= 1.0  # DDIM's clipped x̂0
    np.testing.assert_array_equal(rgb_dp_sample(CFG, params, obs, jax.random.key(3)), a)
    assert not np.allclose(rgb_dp_sample(CFG, params, obs, jax.random.key(4)), a)
    constants = diffusion.sampler_constants(CFG.diffusion, params)
    assert set(constants.films) == {"flat"}  # one flat UNet head
    # Constants prepared once per checkpoint sample the same chunk as computing them inside the sampler.
    cond = rgb_dp.encode(CFG, params, obs)
    x = jax.random.normal(jax.random.key(3), a.shape, jnp.float32)
    inside = diffusion.denoise(CFG.diffusion, params, cond, {"flat": x})
    np.testing.assert_allclose(
        diffusion.denoise(CFG.diffusion, params, cond, {"flat": x}, constants), inside, atol=1e-6
    )


def test_init_and_loss_are_deterministic(params, batch):
    again = rgb_dp.init(CFG, jax.random.key(0))
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(again)))
    v1 = rgb_dp_loss(CFG, params, batch, jax.random.key(5))[0]
    assert rgb_dp_loss(CFG, params, batch, jax.random.key(5))[0] == v1
    assert rgb_dp_loss(CFG, params, batch, jax.random.key(6))[0] != v1


def test_a_few_adamw_steps_lower_the_loss(params, batch):
    # measured 185.5 → 146.1 (the ε-prediction loss at one fixed noise draw; lr 0 leaves it equal)
    _, before, after = train_steps(CFG, params, batch, steps=60, lr=3e-3)
    assert after < 0.85 * before, (before, after)


def test_configs_round_trip_through_json():
    # what a checkpoint or bundle stores (config.to_dict / from_dict, strict), the nested ResNetConfig included
    for cfg in (rgb_dp.RGBDPConfig(), act.ACTConfig(), CFG, SMALL_ACT):
        back = config.from_dict(type(cfg), json.loads(json.dumps(config.to_dict(cfg))), "model")
        assert back == cfg and hash(back) == hash(cfg)
    with pytest.raises(config.ConfigError, match="widthz"):
        config.from_dict(rgb_dp.RGBDPConfig, {"resnet": {"widthz": [8]}}, "model")


def test_policy_head_dispatch():
    assert heads.policy_head(CFG).family == "rgb_dp" and heads.policy_head(CFG).act is rgb_dp.sample
    assert heads.policy_head(SMALL_ACT).loss is act.loss
    assert heads.policy_head(networks.ModelConfig()).act is diffusion.sample
    for cfg in (CFG, SMALL_ACT, networks.ModelConfig()):
        assert heads.config_class(heads.policy_head(cfg).family) is type(cfg)
    with pytest.raises(ValueError, match="unknown model family 'dp4'"):
        heads.config_class("dp4")
    with pytest.raises(TypeError, match="no policy head for a ResNetConfig config"):
        heads.policy_head(resnet.ResNetConfig())
    with pytest.raises(ValueError, match="unet_n_groups=5 does not divide"):
        dataclasses.replace(CFG, unet_n_groups=5)


@pytest.mark.parametrize("base", [SMALL_RGB_DP, SMALL_ACT], ids=["rgb_dp", "act"])
def test_image_families_do_not_read_excluded_proprio_parts(base):
    # The baselines take the point-cloud recipe's prop_exclude, so every family of the comparison reads the
    # same proprioception; the switch adds no parameters.
    cfg = dataclasses.replace(base, prop_exclude=("odom/base_velocity",))
    head = heads.policy_head(cfg)
    params = head.init(base, jax.random.key(0))
    obs = head.fake_obs(cfg, 2, jax.random.key(1))
    moved = dict(obs, prop=obs["prop"].at[..., layout.PROP_SLICES["odom/base_velocity"]].add(0.5))
    key = jax.random.key(2)
    np.testing.assert_array_equal(head.act(cfg, params, obs, key), head.act(cfg, params, moved, key))
    assert not np.allclose(head.act(base, params, obs, key), head.act(base, params, moved, key))
    with pytest.raises(ValueError, match="prop_exclude"):
        dataclasses.replace(base, prop_exclude=("odom/velocity",))
