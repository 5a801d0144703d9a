"""The raw-observation → action-chunk bridge: agreement with the full-window sampler, the token cache,
episode start, batching independence, reset inside a scan, variable cloud sizes and input validation.

The helpers at the top (a tiny model, bundles, random raw observations) are shared with the server and
client tests.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import diffusion, layout, networks
from brs_jax.checkpoint import Bundle, save_bundle
from brs_jax.networks import ModelConfig
from brs_jax.normalize import NormStats
from brs_jax.pointcloud_ops import preprocess_pointcloud
from brs_jax.policy import Policy, PolicyCore, batch_observations, bucket_for, point_buckets
from brs_jax.protocol import ProtocolError
from tests.fixtures.small_model import TINY, TINY_GOAL

TASK = layout.REFERENCE_TASKS["put_items_onto_shelves"]
GOAL_TASK = dataclasses.replace(TASK, goal_low=(0.5, -0.7, 0.5), goal_high=(1.0, 0.2, 0.6))


def tiny_bundle(cfg: ModelConfig = TINY, task: layout.TaskSpec = TASK, seed: int = 0) -> Bundle:
    params = networks.init(cfg, jax.random.PRNGKey(seed))
    return Bundle(params, cfg, NormStats.reference(task), {"step": 0, "ema": False})


def save_tiny_bundle(path, cfg: ModelConfig = TINY, task: layout.TaskSpec = TASK) -> Bundle:
    bundle = tiny_bundle(cfg, task)
    save_bundle(path, bundle)
    return bundle


def raw_obs(rng: np.random.Generator, points: int = 64, *, goal: bool = False, mask: bool = False) -> dict:
    """One random raw observation (§1): joints inside their limits, strokes 0–100, a cloud partly outside
    the crop box (so cropping matters)."""
    obs = {
        "odom/base_velocity": rng.uniform(-0.4, 0.4, 3).astype(np.float32),
        "qpos/torso": rng.uniform(layout.TORSO_LOW, layout.TORSO_HIGH).astype(np.float32),
        "qpos/left_arm": rng.uniform(layout.ARM_LOW, layout.ARM_HIGH).astype(np.float32),
        "qpos/right_arm": rng.uniform(layout.ARM_LOW, layout.ARM_HIGH).astype(np.float32),
        "qpos/left_gripper": np.float32(rng.uniform(0, 100)),
        "qpos/right_gripper": np.float32(rng.uniform(0, 100)),
    }
    if goal:
        obs["goal"] = rng.uniform(GOAL_TASK.goal_low, GOAL_TASK.goal_high).astype(np.float32)
        return obs
    lo, hi = TASK.pcd_xyz_min, TASK.pcd_xyz_max
    obs["pointcloud/xyz"] = rng.uniform(lo - 0.2, hi + 0.2, (points, 3)).astype(np.float32)
    obs["pointcloud/rgb"] = rng.integers(0, 256, (points, 3), dtype=np.uint8)
    if mask:
        obs["pointcloud/mask"] = rng.random(points) < 0.8
    return obs


def reference_window(bundle: Bundle, window: list[dict]) -> dict:
    """The model input (1, T_o, …) of a list of raw observations, normalised step by step with the shared
    code, for the full-window sampler ``diffusion.sample``."""
    ns, cfg = bundle.norm_stats, bundle.model_config
    props, xyzs, rgbs, goals = [], [], [], []
    for o in window:
        props.append(ns.normalize_prop({k: o[k] for k in layout.PROP_KEYS}))
        if cfg.obs_modality == "goal":
            goals.append(ns.normalize_goal(o["goal"]))
            continue
        xyz_n, rgb_n, _ = preprocess_pointcloud(
            jnp.asarray(o["pointcloud/xyz"]),
            jnp.asarray(o["pointcloud/rgb"]),
            None if "pointcloud/mask" not in o else jnp.asarray(o["pointcloud/mask"]),
            xyz_min=ns.pcd_xyz_min,
            xyz_max=ns.pcd_xyz_max,
            num_points=cfg.num_points,
            pads=cfg.pcd_pads,
        )
        xyzs.append(xyz_n)
        rgbs.append(rgb_n)
    out = {"prop": jnp.stack(props)[None]}
    if goals:
        out["goal"] = jnp.stack(goals)[None]
    else:
        out["xyz"], out["rgb"] = jnp.stack(xyzs)[None], jnp.stack(rgbs)[None]
    return out


def reference_chunk(bundle: Bundle, window: list[dict], key) -> np.ndarray:
    return np.asarray(
        diffusion.sample(bundle.model_config, bundle.params, reference_window(bundle, window), key)[0]
    )


@pytest.fixture(scope="module")
def bundle():
    return tiny_bundle()


# --- agreement with the full-window sampler -----------------------------------------------------------------
def test_token_cache_chunks_equal_the_full_window_sampler(bundle, rng):
    policy = Policy(bundle)
    obs = [raw_obs(rng, 64, mask=(i == 1)) for i in range(4)]
    keys = [jax.random.PRNGKey(10 + i) for i in range(4)]
    for i, (o, k) in enumerate(zip(obs, keys)):
        chunk = policy.step(o, key=k)
        # Episode start with one observation: the earlier step repeats it.
        window = [obs[0], obs[0]] if i == 0 else [obs[i - 1], obs[i]]
        np.testing.assert_allclose(chunk.normalized, reference_chunk(bundle, window, k), atol=2e-5)
        assert policy.steps == i + 1
    parts = bundle.norm_stats.unnormalize_actions(chunk.normalized)
    for name in layout.ACTION_KEYS:
        assert chunk.parts[name].shape == (TINY.action_horizon, layout.ACTION_DIMS[name])
        np.testing.assert_allclose(chunk.parts[name], parts[name], rtol=1e-6, atol=1e-6)
    assert set(np.unique(chunk.parts["left_gripper"])) <= {0.0, 1.0}


def test_observe_then_act_is_the_reference_two_read_start(bundle, rng):
    o0, o1 = raw_obs(rng), raw_obs(rng)
    key = jax.random.PRNGKey(3)
    policy = Policy(bundle)
    policy.observe(o0)
    assert policy.steps == 1
    np.testing.assert_allclose(
        policy.step(o1, key=key).normalized, reference_chunk(bundle, [o0, o1], key), atol=2e-5
    )
    # Same key, different history: a different chunk (the history is really used).
    policy.reset()
    assert policy.steps == 0
    assert not np.allclose(
        policy.step(o1, key=key).normalized, reference_chunk(bundle, [o0, o1], key), atol=1e-3
    )


def test_same_key_same_chunk_and_keys_matter(bundle, rng):
    o = raw_obs(rng)
    a = Policy(bundle).step(o, key=jax.random.PRNGKey(1)).normalized
    b = Policy(bundle).step(o, key=jax.random.PRNGKey(1)).normalized
    c = Policy(bundle).step(o, key=jax.random.PRNGKey(2)).normalized
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    typed = Policy(bundle).step(o, key=jax.random.key(1)).normalized  # typed keys are accepted too
    np.testing.assert_array_equal(a, typed)


def test_goal_modality(rng):
    bundle = tiny_bundle(TINY_GOAL, GOAL_TASK)
    policy = Policy(bundle)
    obs = [raw_obs(rng, goal=True) for _ in range(2)]
    policy.step(obs[0], key=jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(7)
    np.testing.assert_allclose(
        policy.step(obs[1], key=key).normalized, reference_chunk(bundle, obs, key), atol=2e-5
    )
    with pytest.raises(ProtocolError, match="obs/goal"):
        policy.act({k: v for k, v in obs[0].items() if k != "goal"})


# --- clouds of any size ----------------------------------------------------------------------------------------
def test_buckets():
    assert point_buckets(64, 64) == (64,)
    assert point_buckets(64, 256) == (64, 128, 256)
    assert point_buckets(64, 200) == (64, 128, 200)
    assert bucket_for(65, (64, 128)) == 128 and bucket_for(3, (1, 2, 4, 8)) == 4
    with pytest.raises(ValueError):
        bucket_for(129, (64, 128))


@pytest.mark.parametrize("points", [17, 64, 100, 256])
def test_variable_cloud_sizes_match_direct_preprocessing(bundle, rng, points):
    """Small clouds are padded (mask False), large ones go to a bucket and are downsampled by FPS: the result
    equals preprocessing the cloud as it came."""
    policy = Policy(bundle, max_points=256)
    o = raw_obs(rng, points, mask=True)
    key = jax.random.PRNGKey(5)
    np.testing.assert_allclose(
        policy.step(o, key=key).normalized, reference_chunk(bundle, [o, o], key), atol=2e-5
    )


def test_repeated_pads_reach_the_model(bundle, rng):
    """A bundle with pcd_pads="repeat" (the same weights) fills a short cloud's pads with its real points at
    inference, as preprocess_pointcloud does for training: its chunk equals the reference path's and differs
    from the zero-padded bundle's."""
    rep = Bundle(params=bundle.params, model_config=dataclasses.replace(TINY, pcd_pads="repeat"),
                 norm_stats=bundle.norm_stats)  # fmt: skip
    o = raw_obs(rng, 40, mask=True)
    key = jax.random.PRNGKey(5)
    got = Policy(rep, max_points=64).step(o, key=key).normalized
    np.testing.assert_allclose(got, reference_chunk(rep, [o, o], key), atol=2e-5)
    assert not np.allclose(got, Policy(bundle, max_points=64).step(o, key=key).normalized, atol=1e-4)


def test_random_downsampling_is_keyed(bundle, rng):
    core = PolicyCore(TINY, bundle.norm_stats, downsample="random")
    o = batch_observations([raw_obs(rng, 200)], "pointcloud", 256, 1)
    norm = jax.jit(core.normalize)
    k1, k2 = jnp.asarray([[0, 1]], jnp.uint32), jnp.asarray([[0, 2]], jnp.uint32)
    a, b = norm(o, k1), norm(o, k1)
    np.testing.assert_array_equal(a["xyz"], b["xyz"])
    assert not np.array_equal(a["xyz"], norm(o, k2)["xyz"])
    # Every chosen point is a cropped real point of the input, normalised.
    lo, hi = np.asarray(bundle.norm_stats.pcd_xyz_min), np.asarray(bundle.norm_stats.pcd_xyz_max)
    real = o["pointcloud/xyz"][0, :200]
    inside = real[np.all((real >= lo) & (real <= hi), axis=1)]
    chosen = np.asarray(a["xyz"][0])
    chosen = chosen[np.any(chosen != 0, axis=1)]
    expected = 2 * (inside - lo) / (hi - lo) - 1
    assert len(chosen) == min(64, len(inside))
    assert all(np.min(np.abs(expected - c).sum(axis=1)) < 1e-5 for c in chosen)


# --- batches, reset, scan --------------------------------------------------------------------------------------
def test_batch_elements_are_independent_of_each_other(bundle, rng):
    """Each element samples with its own key: its chunk is the same alone or in any batch."""
    policy = Policy(bundle)
    core = policy.core
    obs = [raw_obs(rng) for _ in range(3)]
    keys = np.stack([np.asarray(jax.random.PRNGKey(i)) for i in range(3)])
    act = jax.jit(core.act)
    together, _ = act(bundle.params, core.init_state(3), batch_observations(obs, "pointcloud", 64, 3), keys)
    for i in range(3):
        policy.reset()
        np.testing.assert_allclose(
            together.normalized[i], policy.step(obs[i], key=keys[i]).normalized, atol=2e-5
        )


def test_act_in_a_scan_with_reset_where_done(bundle, rng):
    """The evaluator's use: lax.scan over steps of a batch of environments, clearing an environment's
    history when its episode ends; equals one host Policy per environment with reset()."""
    core = PolicyCore.from_bundle(bundle)
    steps, envs = 3, 2
    obs = [[raw_obs(rng) for _ in range(envs)] for _ in range(steps)]
    keys = np.stack([[np.asarray(jax.random.PRNGKey(10 * t + e)) for e in range(envs)] for t in range(steps)])
    done = np.array([[False, False], [True, False], [False, True]])  # after step t
    raws = jax.tree.map(lambda *x: np.stack(x), *[batch_observations(o, "pointcloud", 64, envs) for o in obs])

    @jax.jit
    def rollout(params, raws, keys, done):
        def body(state, xs):
            raw, k, d = xs
            chunk, state = core.act(params, state, raw, k)
            state = core.reset(state, d)
            return state, (chunk.normalized, state.count)

        return jax.lax.scan(body, core.init_state(envs), (raws, keys, done))[1]

    chunks, counts = rollout(bundle.params, raws, keys, done)
    np.testing.assert_array_equal(counts, [[1, 1], [0, 2], [1, 0]])
    for e in range(envs):
        policy = Policy(bundle)
        for t in range(steps):
            np.testing.assert_allclose(
                chunks[t, e], policy.step(obs[t][e], key=keys[t, e]).normalized, atol=2e-5
            )
            if done[t, e]:
                policy.reset()


def test_reset_clears_only_the_selected_elements(bundle):
    core = PolicyCore.from_bundle(bundle)
    state = core.init_state(3)
    state = state._replace(tokens=state.tokens + 1.0, count=state.count + 5)
    out = core.reset(state, jnp.array([False, True, False]))
    np.testing.assert_array_equal(out.count, [5, 0, 5])
    assert float(out.tokens[1].sum()) == 0.0 and float(out.tokens[0].min()) == 1.0
    assert int(core.reset(state).count.sum()) == 0


# --- validation ------------------------------------------------------------------------------------------------
def _bad(rng, **changes):
    o = raw_obs(rng)
    for k, v in changes.items():
        k = k.replace("__", "/")
        if v is None:
            del o[k]
        else:
            o[k] = v
    return o


@pytest.mark.parametrize(
    ("changes", "field", "text"),
    [
        ({"qpos__torso": np.zeros(5, np.float32)}, "obs/qpos/torso", r"shape \(4,\), got float32 \(5,\)"),
        ({"qpos__left_arm": np.zeros(5, np.float32)}, "obs/qpos/left_arm", "6 ≤ K"),
        (
            {"odom__base_velocity": np.zeros(3, np.int64)},
            "obs/odom/base_velocity",
            "expected float32.*got int64",
        ),
        ({"qpos__right_gripper": np.array([np.nan], np.float32)}, "obs/qpos/right_gripper", "non-finite"),
        ({"pointcloud__xyz": np.full((4, 3), np.inf, np.float32)}, "obs/pointcloud/xyz", "non-finite"),
        ({"pointcloud__rgb": np.zeros((64, 3), np.float32)}, "obs/pointcloud/rgb", "expected uint8"),
        ({"pointcloud__rgb": np.zeros((63, 3), np.uint8)}, "obs/pointcloud/rgb", r"\(64, 3\)"),
        ({"pointcloud__mask": np.ones(64, np.uint8)}, "obs/pointcloud/mask", "expected bool"),
        ({"pointcloud__xyz": np.zeros((257, 3), np.float32)}, "obs/pointcloud/xyz", "M ≤ 256"),
        ({"qpos__torso": None}, "obs/qpos/torso", "missing"),
        ({"camera": np.zeros(3, np.float32)}, "obs/camera", "unknown key"),
    ],
)
def test_bad_observations_name_the_field(bundle, rng, changes, field, text):
    policy = Policy(bundle)
    with pytest.raises(ProtocolError, match=text) as e:
        policy.act(_bad(rng, **changes))
    assert e.value.field == field and e.value.code == "bad_observation"
    assert policy.steps == 0  # nothing was pushed


def test_float64_and_extra_arm_columns_are_accepted(bundle, rng):
    o = raw_obs(rng)
    key = jax.random.PRNGKey(0)
    ref = Policy(bundle).step(o, key=key).normalized
    o64 = {k: (v.astype(np.float64) if v.dtype == np.float32 else v) for k, v in o.items()}
    o64["qpos/left_arm"] = np.concatenate([o64["qpos/left_arm"], [9.0, 9.0]])  # the reference reads [:6]
    o64["qpos/left_gripper"] = float(o["qpos/left_gripper"])
    np.testing.assert_array_equal(Policy(bundle).step(o64, key=key).normalized, ref)


def test_a_spec_with_cameras_requires_and_checks_their_images(rng):
    from brs_jax.observation import ObsSpec, validate_observation

    spec = ObsSpec("pointcloud", max_points=256, cameras=("head",))
    assert layout.rgb_key("head") in spec.required and spec.to_dict()["cameras"] == ["head"]
    assert "cameras" not in ObsSpec("pointcloud").to_dict()  # the wire's spec without images is unchanged
    o = raw_obs(rng)
    with pytest.raises(ProtocolError, match="missing") as e:
        validate_observation(o, spec)
    assert e.value.field == "obs/rgb/head"
    o["rgb/head"] = np.zeros((40, 64, 3), np.float32)
    with pytest.raises(
        ProtocolError, match=r"expected uint8 of shape \(H, W, 3\), got float32 \(40, 64, 3\)"
    ):
        validate_observation(o, spec)
    o["rgb/head"] = np.zeros((40, 64, 3), np.uint8)
    assert validate_observation(o, spec)["rgb/head"].shape == (40, 64, 3)
    with pytest.raises(ProtocolError, match="unknown key"):
        validate_observation(o, ObsSpec("pointcloud", max_points=256))
    with pytest.raises(ValueError, match=r"ObsSpec\.cameras"):
        ObsSpec("pointcloud", cameras=("tail",))


def test_an_image_spec_reads_proprioception_and_images_of_its_size_only(rng):
    from brs_jax.observation import ObsSpec, validate_observation

    spec = ObsSpec("image", max_points=0, cameras=("head",), image_size=(32, 48))
    assert spec.required == (*layout.PROP_KEYS, "rgb/head") and spec.allowed == spec.required
    assert spec.to_dict()["image_size"] == [32, 48]
    assert spec.describe()["rgb/head"]["shape"] == [32, 48, 3]
    o = {k: v for k, v in raw_obs(rng).items() if k in layout.PROP_KEYS}
    o["rgb/head"] = np.zeros((32, 48, 3), np.uint8)
    assert sorted(validate_observation(o, spec)) == sorted(spec.required)
    with pytest.raises(ProtocolError, match="unknown key") as e:
        validate_observation({**o, "pointcloud/xyz": np.zeros((4, 3), np.float32)}, spec)
    assert e.value.field == "obs/pointcloud/xyz"
    with pytest.raises(
        ProtocolError, match=r"expected uint8 of shape \(32, 48, 3\), got uint8 \(48, 32, 3\)"
    ):
        validate_observation({**o, "rgb/head": np.zeros((48, 32, 3), np.uint8)}, spec)
    with pytest.raises(ValueError, match="needs the cameras"):
        ObsSpec("image")
