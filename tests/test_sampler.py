"""The jitted sampler: one compile per shape, determinism under a key, the action layout, lax.scan over the
DDIM steps, and the token-cache entry points the policy/server use."""

from __future__ import annotations

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import diffusion, layout, networks
from brs_jax.normalize import NormStats
from tests.fixtures import small_model as fx
from tests.fixtures.small_model import SMALL, VARIANTS

CFG = SMALL
# Different compiled programs (cache path vs full window) round differently, and 3 × 16 chained denoising
# steps amplify float32 rounding (see test_convert's sampler parity), so cross-program checks allow 5e-5.
CHAIN_TOL = 5e-5


@pytest.fixture(scope="module")
def model():
    params = fx.init(CFG, jax.random.PRNGKey(0))
    obs = networks.fake_obs(CFG, 2, jax.random.PRNGKey(1))
    return params, obs


def step(obs: dict, t: int) -> dict:
    return {k: v[:, t] for k, v in obs.items()}


def test_compiles_once_per_shape_and_is_deterministic(model):
    # fx.sample is jax.jit of the very function behind diffusion.sample (static config), compiled faster.
    assert isinstance(diffusion.sample, jax.stages.Wrapped)
    assert fx.sample.__wrapped__ is diffusion.sample.__wrapped__
    params, obs = model
    k1, k2 = jax.random.PRNGKey(10), jax.random.PRNGKey(11)
    a = fx.sample(CFG, params, obs, k1)
    size = fx.sample._cache_size()
    again = fx.sample(CFG, params, obs, k1)
    other_key = fx.sample(CFG, params, obs, k2)
    scaled = jax.tree.map(lambda x: x * 1.01, params), jax.tree.map(lambda x: x * 0.9, obs)
    other_values = fx.sample(CFG, *scaled, k1)
    assert fx.sample._cache_size() == size  # new keys, params and observations: no recompile
    np.testing.assert_array_equal(a, again)
    assert float(jnp.abs(a - other_key).max()) > 1e-3
    assert float(jnp.abs(a - other_values).max()) > 1e-6
    fx.sample(CFG, params, networks.fake_obs(CFG, 3), k1)  # a new batch size compiles once more
    assert fx.sample._cache_size() == size + 1


def test_output_layout_and_split(model):
    params, obs = model
    a = fx.sample(CFG, params, obs, jax.random.PRNGKey(3))
    assert a.shape == (2, CFG.action_horizon, layout.ACTION_DIM) and a.dtype == jnp.float32
    assert float(jnp.abs(a).max()) <= 1.0  # the last DDIM step returns the clipped x̂0
    widths = {k: a[..., sl].shape[-1] for k, sl in layout.ACTION_SLICES.items()}
    assert widths == {
        "mobile_base": 3,
        "torso": 4,
        "left_arm": 6,
        "left_gripper": 1,
        "right_arm": 6,
        "right_gripper": 1,
    }
    raw = NormStats.reference(layout.REFERENCE_TASKS["put_items_onto_shelves"]).unnormalize_actions(
        np.asarray(a)
    )
    assert list(raw) == list(layout.ACTION_KEYS)
    assert raw["mobile_base"].shape == (2, 8, 3) and raw["right_arm"].shape == (2, 8, 6)
    assert set(np.unique(raw["left_gripper"])) <= {0.0, 1.0}


def test_denoising_steps_run_inside_lax_scan(model):
    params, obs = model
    jaxpr = jax.make_jaxpr(lambda p, o, k: diffusion.sample(CFG, p, o, k))(params, obs, jax.random.PRNGKey(0))

    def eqns(jp: jax.extend.core.Jaxpr):
        for e in jp.eqns:
            yield e
            for v in e.params.values():
                for sub in v if isinstance(v, tuple | list) else (v,):
                    if isinstance(sub, jax.extend.core.ClosedJaxpr):
                        yield from eqns(sub.jaxpr)
                    elif isinstance(sub, jax.extend.core.Jaxpr):
                        yield from eqns(sub)

    scans = [e for e in eqns(jaxpr.jaxpr) if e.primitive.name == "scan" and e.params["length"] == 16]
    assert len(scans) == len(CFG.head_parts)  # one 16-step scan per part, no unrolled Python loop


def cached_window(cfg, params, obs: dict, steps: range) -> jax.Array:
    """A (B, T_o, F, E) window of tokens encoded one step at a time, as ``brs_jax.policy``'s cache keeps them."""
    return jnp.stack([fx.tokenize(cfg, params, step(obs, t)) for t in steps], axis=1)


def test_token_cache_path_equals_full_window(model):
    params, obs = model
    key = jax.random.PRNGKey(4)
    full = fx.sample(CFG, params, obs, key)
    tokens = cached_window(CFG, params, obs, range(CFG.obs_window))
    assert tokens.shape == (2, CFG.obs_window, CFG.tokens_per_step, CFG.embed_dim)
    np.testing.assert_allclose(tokens, networks.tokenize(CFG, params, obs), atol=1e-6)
    np.testing.assert_allclose(fx.sample_from_tokens(CFG, params, tokens, key), full, rtol=0, atol=CHAIN_TOL)
    # Constants prepared once per checkpoint (what PolicyCore.prepare passes) sample the same chunk.
    constants = diffusion.sampler_constants(CFG, params)
    np.testing.assert_allclose(
        fx.sample_from_tokens(CFG, params, tokens, key, constants), full, rtol=0, atol=CHAIN_TOL
    )
    every = fx.sample_all_steps(CFG, params, obs, key)
    assert every.shape == (2, CFG.obs_window, CFG.action_horizon, 21)
    np.testing.assert_allclose(every[:, -1], full, rtol=0, atol=CHAIN_TOL)


def test_rolling_history_over_an_episode(model):
    params, _ = model
    frames = networks.fake_obs(CFG, 2, jax.random.PRNGKey(7))  # two steps …
    more = networks.fake_obs(CFG, 2, jax.random.PRNGKey(8))
    episode = {k: jnp.concatenate([frames[k], more[k][:, :1]], axis=1) for k in frames}  # … three frames
    for t in (1, 2):
        key = jax.random.PRNGKey(100 + t)
        actions = fx.sample_from_tokens(
            CFG, params, cached_window(CFG, params, episode, range(t - 1, t + 1)), key
        )
        window = {k: v[:, t - 1 : t + 1] for k, v in episode.items()}
        np.testing.assert_allclose(actions, fx.sample(CFG, params, window, key), rtol=0, atol=CHAIN_TOL)


def test_validation_l1(model):
    params, _ = model
    batch = networks.fake_batch(CFG, 2, jax.random.PRNGKey(5))
    key = jax.random.PRNGKey(6)
    both = fx.fast_jit(
        lambda p, b, k: (diffusion.l1_metrics(CFG, p, b, k), diffusion.sample_all_steps(CFG, p, b["obs"], k))
    )
    metrics, pred = both(params, batch, key)
    assert set(metrics) == {"l1"} | {f"l1_{k}" for k in layout.ACTION_KEYS}
    np.testing.assert_allclose(
        float(metrics["l1"]), sum(float(metrics[f"l1_{k}"]) for k in layout.ACTION_KEYS), rtol=1e-6
    )
    mask = np.asarray(batch["pad_mask"])
    for k in ("torso", "right_gripper"):
        err = np.abs(np.asarray(pred) - np.asarray(batch["actions"]))[..., layout.ACTION_SLICES[k]].sum(-1)
        np.testing.assert_allclose(float(metrics[f"l1_{k}"]), 8 * (err * mask).sum() / mask.sum(), rtol=1e-5)


def test_concat_mlp_decodes_the_newest_step_with_the_same_cache_api():
    cfg = VARIANTS["concat_mlp"]
    params = fx.init(cfg, jax.random.PRNGKey(0))
    obs = networks.fake_obs(cfg, 2, jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    assert fx.sample_all_steps(cfg, params, obs, key).shape == (2, 1, 8, 21)
    cached = fx.sample_from_tokens(cfg, params, cached_window(cfg, params, obs, range(2)), key)
    np.testing.assert_allclose(cached, fx.sample(cfg, params, obs, key), rtol=0, atol=CHAIN_TOL)


def test_precomputed_sampler_constants_give_the_same_actions(model):
    params, obs = model
    key = jax.random.PRNGKey(12)
    constants = diffusion.sampler_constants(CFG, params)
    assert set(constants.films) == {name for name, _ in CFG.head_parts}
    tokens = cached_window(CFG, params, obs, range(CFG.obs_window))
    plain = fx.sample_from_tokens(CFG, params, tokens, key)
    fast = fx.sample_from_tokens(CFG, params, tokens, key, constants)
    np.testing.assert_allclose(fast, plain, rtol=0, atol=CHAIN_TOL)
    # The samplers really read the constants: other timestep FiLMs give other actions.
    shifted = jax.tree.map(lambda x: x + 0.5, constants)
    other = fx.sample_from_tokens(CFG, params, tokens, key, shifted)
    assert float(jnp.abs(other - plain).max()) > 1e-3
