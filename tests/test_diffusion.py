"""brs_jax.diffusion: the schedule and DDIM step against the reference numbers, the training loss."""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from brs_jax import diffusion, layout, networks
from brs_jax.networks import ModelConfig
from tests.fixtures import small_model as fx
from tests.fixtures.small_model import SMALL, VARIANTS

CFG = ModelConfig()
FIXTURE = Path(__file__).parent / "fixtures" / "torch_reference_small.npz"

# wbvima_spec.md c: ᾱ at the 16 inference timesteps, as measured with diffusers.
SPEC_ALPHAS_AT_TIMESTEPS = {
    90: 0.01954437, 84: 0.05365923, 78: 0.10333938, 72: 0.16685262, 66: 0.24198446, 60: 0.32611522,
    54: 0.4163115, 48: 0.5094285, 42: 0.60221952, 36: 0.69144917, 30: 0.77400619, 24: 0.8470121,
    18: 0.90792155, 12: 0.95461059, 6: 0.98545146, 0: 0.99936873,
}  # fmt: skip


def test_alphas_cumprod_equal_the_reference():
    ac = diffusion.alphas_cumprod(100)
    assert ac.dtype == np.float32 and ac.shape == (100,)
    for t, v in ((0, 0.9993687272), (1, 0.9982525110), (98, 2.428572043e-4), (99, 2.428540711e-7)):
        assert abs(float(ac[t]) - v) <= 1e-9 * max(v, 1e-3)
    # The cosine formula (float64 betas, float32 alphas, float64-accumulated cumprod) gives the copied
    # table bit for bit, so other numbers of training steps get the same treatment.
    assert np.array_equal(diffusion._cosine_alphas_cumprod(100), diffusion.REFERENCE_ALPHAS_CUMPROD)
    assert np.all(np.diff(ac) < 0)


def test_ddim_timesteps_and_their_alphas():
    ts = diffusion.ddim_timesteps(100, 16)
    assert ts.tolist() == [90, 84, 78, 72, 66, 60, 54, 48, 42, 36, 30, 24, 18, 12, 6, 0]
    ac = diffusion.alphas_cumprod(100)
    for t, v in SPEC_ALPHAS_AT_TIMESTEPS.items():
        assert abs(float(ac[t]) - v) < 1e-6, t


def test_ddim_step_reproduces_the_diffusers_checksums():
    with np.load(FIXTURE) as f:  # x then ε = randn(2, 8, 3) from torch.Generator().manual_seed(0)
        x, eps = f["sched/x"], f["sched/eps"]
    assert abs(float(jnp.sum(diffusion.ddim_step(CFG, x, eps, 90))) - 6.22820663) < 2e-6
    assert abs(float(jnp.sum(diffusion.ddim_step(CFG, x, eps, 0))) - 2.01846766) < 2e-6


def test_every_ddim_step_matches_the_formula_in_float64():
    rng = np.random.default_rng(0)
    x, eps = (
        rng.standard_normal((2, 3, 8, 5)).astype(np.float32),
        rng.standard_normal((2, 3, 8, 5)).astype(np.float32),
    )
    ac = diffusion.alphas_cumprod(100).astype(np.float64)
    for t in diffusion.ddim_timesteps(100, 16):
        a, a_prev = ac[t], (ac[t - 6] if t >= 6 else 1.0)
        x0 = np.clip((x - np.sqrt(1 - a) * eps) / np.sqrt(a), -1, 1)
        want = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps
        np.testing.assert_allclose(
            np.asarray(diffusion.ddim_step(CFG, x, eps, int(t))), want, rtol=0, atol=1e-6
        )
    # The last step returns the clipped x̂0 exactly (set_alpha_to_one).
    a0 = np.float32(diffusion.alphas_cumprod(100)[0])
    x0 = np.clip((x - np.float32(1 - a0) ** 0.5 * eps) / a0**0.5, -1, 1)
    np.testing.assert_array_equal(np.asarray(diffusion.ddim_step(CFG, x, eps, 0)), x0)


def test_add_noise():
    rng = np.random.default_rng(1)
    x0, eps = (
        rng.standard_normal((4, 2, 8, 3)).astype(np.float32),
        rng.standard_normal((4, 2, 8, 3)).astype(np.float32),
    )
    t = np.array([[0, 99], [50, 7], [90, 1], [33, 66]])
    ac = diffusion.alphas_cumprod(100)[t][..., None, None].astype(np.float64)
    want = np.sqrt(ac) * x0 + np.sqrt(1 - ac) * eps
    np.testing.assert_allclose(np.asarray(diffusion.add_noise(CFG, x0, eps, t)), want, rtol=0, atol=1e-6)


def _fixed_noise(cfg: ModelConfig, b: int, seed: int) -> tuple[dict, dict]:
    rng = np.random.default_rng(seed)
    tc, ta = cfg.decoded_steps, cfg.action_horizon
    noise = {n: jnp.asarray(rng.standard_normal((b, tc, ta, d)), jnp.float32) for n, d in cfg.head_parts}
    ts = {n: jnp.asarray(rng.integers(0, 100, (b, tc)), jnp.int32) for n, _ in cfg.head_parts}
    return noise, ts


def test_loss_masks_padding_but_teacher_forces_through_it():
    cfg = SMALL
    params = fx.init(cfg, jax.random.PRNGKey(0))
    batch = networks.fake_batch(cfg, 2, jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)  # the same key draws the same ε and t for every variation of the batch
    f = lambda b: fx.loss(cfg, params, b, key, train=False)  # noqa: E731
    value, metrics = f(batch)
    np.testing.assert_allclose(
        float(value), sum(float(metrics[f"mse_{n}"]) for n, _ in cfg.head_parts), rtol=1e-6
    )
    pad = ~np.asarray(batch["pad_mask"])
    assert pad.any()
    # The mask only weighs entries: T_a · Σ(err · mask) / Σ mask, so disjoint masks add up.
    m = np.asarray(batch["pad_mask"])
    m1 = m & (np.arange(8) < 4)
    m2 = m & ~m1
    parts = [float(f(dict(batch, pad_mask=jnp.asarray(mk)))[0]) * mk.sum() for mk in (m1, m2)]
    np.testing.assert_allclose(sum(parts), float(value) * m.sum(), rtol=1e-5)
    assert float(f(dict(batch, pad_mask=jnp.zeros_like(batch["pad_mask"])))[0]) == 0.0
    # Padded base actions (value 1.0) still condition the torso head: teacher forcing uses the raw ground
    # truth, pads included, as the reference. (The torso's own inputs do not contain base actions.)
    acts = np.asarray(batch["actions"]).copy()
    acts[..., layout.DECODE_PART_SLICES["mobile_base"]][pad] = -0.5
    changed = f(dict(batch, actions=jnp.asarray(acts)))[1]
    assert abs(float(changed["mse_torso"]) - float(metrics["mse_torso"])) > 1e-4


def test_loss_weights_scale_each_action_keys_share():
    """loss_weights multiply the named action dims' squared errors, for the AR heads and the flat head."""
    params = fx.init(SMALL, jax.random.PRNGKey(0))
    batch = networks.fake_batch(SMALL, 2, jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    _, ref = fx.loss(SMALL, params, batch, key, train=False)
    weighted = dataclasses.replace(SMALL, loss_weights=(("mobile_base", 3.0), ("left_arm", 0.0)))
    _, got = fx.loss(weighted, params, batch, key, train=False)
    np.testing.assert_allclose(float(got["mse_mobile_base"]), 3 * float(ref["mse_mobile_base"]), rtol=1e-5)
    assert float(got["mse_torso"]) == float(ref["mse_torso"])
    assert 0 < float(got["mse_arms"]) < float(ref["mse_arms"])  # the left arm's share is gone
    flat = VARIANTS["flat"]
    fparams = fx.init(flat, jax.random.PRNGKey(0))
    twice = dataclasses.replace(flat, loss_weights=tuple((k, 2.0) for k in layout.ACTION_KEYS))
    np.testing.assert_allclose(
        float(fx.loss(twice, fparams, batch, key, train=False)[0]),
        2 * float(fx.loss(flat, fparams, batch, key, train=False)[0]),
        rtol=1e-5,
    )
    with pytest.raises(ValueError, match=r"ModelConfig.loss_weights entry \('base', 2.0\)"):
        dataclasses.replace(SMALL, loss_weights=(("base", 2.0),))


def test_concat_mlp_loss_uses_only_the_newest_step():
    cfg = VARIANTS["concat_mlp"]
    params = fx.init(cfg, jax.random.PRNGKey(0))
    batch = networks.fake_batch(cfg, 2, jax.random.PRNGKey(1))
    assert cfg.decoded_steps == 1
    f = lambda b: float(fx.loss(cfg, params, b, jax.random.PRNGKey(2))[0])  # noqa: E731  (same ε and t)
    assert f(dict(batch, actions=batch["actions"].at[:, 0].set(0.3))) == f(batch)
    assert f(dict(batch, actions=batch["actions"].at[:, 1].set(0.3))) != f(batch)


def test_dropout_only_in_training_mode():
    cfg = SMALL
    params = fx.init(cfg, jax.random.PRNGKey(0))
    batch = networks.fake_batch(cfg, 2, jax.random.PRNGKey(1))
    k = jax.random.PRNGKey(3)
    f = lambda k, train: float(fx.loss(cfg, params, batch, k, train=train)[0])  # noqa: E731
    assert f(k, False) == f(k, False)
    assert f(k, True) != f(k, False)  # same noise and timesteps, dropout on


def test_loss_falls_tenfold_on_a_tiny_fixed_batch():
    # 64-wide one-level UNets learn fast enough; measured 19–21× after 700 steps on two seeds.
    cfg = dataclasses.replace(SMALL, unet_down_dims=(64,), unet_n_groups=8, diffusion_step_embed_dim=32)
    batch = networks.fake_batch(cfg, 2, jax.random.PRNGKey(0))
    params = fx.init(cfg, jax.random.PRNGKey(1))
    steps = 700
    opt = optax.adam(optax.cosine_decay_schedule(5e-3, steps, alpha=0.02))

    @functools.partial(fx.fast_jit, level=1)  # compiles and runs for ~30 s in all: O1 is the cheapest sum
    def train(params: dict) -> jax.Array:
        def step(carry: tuple, key: jax.Array) -> tuple:
            p, s = carry
            (value, _), g = jax.value_and_grad(lambda p: diffusion.loss(cfg, p, batch, key), has_aux=True)(p)
            updates, s = opt.update(g, s, p)
            return (optax.apply_updates(p, updates), s), value

        _, losses = jax.lax.scan(
            step, (params, opt.init(params)), jax.random.split(jax.random.PRNGKey(2), steps)
        )
        return losses

    losses = np.asarray(train(params))
    first, last = losses[:20].mean(), losses[-20:].mean()
    assert np.all(np.isfinite(losses))
    assert first > 100  # ≈ 8 · 21 at init (spec b.8)
    assert first / last > 10, (first, last)
