"""RGB-DP and ACT bundles through the bundle format, the policy bridge, the server and the evaluator: the
family travels with the bundle (old bundles stay WB-VIMA), ``Policy.act`` equals the family's ``act`` on the
normalised window, ACT's temporal ensemble returns one action, the server answers clients of both with one
compile per program, and the batched evaluator runs both on ``lift_box`` with camera images (one compile
each, the vision check in the same program).

Tiny configs: the fixtures' one-block-per-stage ResNets on 32 × 48 head-camera images (the head camera's ray
grid set to 48 × 32 in the simulator).
"""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from brs_jax import config as config_lib
from brs_jax import evaluate, layout, sim
from brs_jax.checkpoint import (
    Bundle,
    CheckpointError,
    CheckpointStore,
    export_bundle,
    load_bundle,
    model_config_from_dict,
    save_bundle,
)
from brs_jax.client import PolicyClient
from brs_jax.models import act, heads
from brs_jax.networks import ModelConfig
from brs_jax.normalize import normalize_image
from brs_jax.policy import ImageCore, Policy, PolicyCore
from brs_jax.protocol import ProtocolError
from tests.fixtures import make_old_bundle
from tests.fixtures.small_image_models import SMALL_ACT, SMALL_RGB_DP
from tests.fixtures.small_model import TINY
from tests.test_policy import raw_obs

IMAGE = (32, 48)  # (H, W) of the head camera's image: pointcloud.head_rays=(48, 32)
CAMS = ("head",)
RGB_DP = dataclasses.replace(SMALL_RGB_DP, cameras=CAMS, image_size=IMAGE)
ACT = dataclasses.replace(SMALL_ACT, cameras=CAMS, image_size=IMAGE)
CONFIGS = {"rgb_dp": RGB_DP, "act": ACT}
# A small lift_box: 4 steps, the head camera's grid at the models' image size, small wrist grids and cloud.
ENV_OVERRIDES = (
    "episode_steps=4",
    "pointcloud.head_rays=(48, 32)",
    "pointcloud.wrist_rays=(8, 6)",
    "pointcloud.num_points=64",
)
FAST = {"xla_backend_optimization_level": 0}
BATCH = 2


@pytest.fixture(scope="module")
def env_config():
    return config_lib.apply_overrides(sim.default_config("lift_box"), ENV_OVERRIDES)


@pytest.fixture(scope="module")
def norm_stats(env_config):
    return sim.make("lift_box", env_config).norm_stats


@pytest.fixture(scope="module")
def bundles(norm_stats):
    out = {}
    for family, cfg in CONFIGS.items():
        params = heads.policy_head(cfg).init(cfg, jax.random.key(0))
        out[family] = Bundle(params, cfg, norm_stats, {"step": 0, "ema": False})
    return out


def image_obs(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One raw observation of an image model: ``test_policy.raw_obs``'s proprioception and a head image."""
    obs = {k: v for k, v in raw_obs(rng).items() if k in layout.PROP_KEYS}
    return obs | {layout.rgb_key("head"): rng.integers(0, 256, (*IMAGE, 3), dtype=np.uint8)}


def family_chunk(bundle: Bundle, window: list[dict], key: jax.Array) -> np.ndarray:
    """The family's own ``act`` on the window of raw observations, normalised step by step with the shared
    code: what the policy must give."""
    ns, cfg = bundle.norm_stats, bundle.model_config
    obs = {"prop": np.stack([ns.normalize_prop({k: o[k] for k in layout.PROP_KEYS}) for o in window])[None]}
    for c in cfg.cameras:
        obs[layout.image_key(c)] = np.stack([normalize_image(o[layout.rgb_key(c)]) for o in window])[None]
    return np.asarray(heads.policy_head(cfg).act(cfg, bundle.params, obs, key)[0])


def _equal_trees(a, b) -> bool:
    same = jax.tree.map(lambda x, y: bool(np.array_equal(np.asarray(x), np.asarray(y))), a, b)
    return jax.tree.structure(a) == jax.tree.structure(b) and all(jax.tree.leaves(same))


# --- bundles --------------------------------------------------------------------------------------------------
def test_an_old_bundle_without_a_family_loads_as_wbvima_and_answers_as_before(tmp_path):
    meta_file = next((make_old_bundle.BUNDLE / "meta").iterdir())
    assert "family" not in json.loads(meta_file.read_text())  # written before bundles named their family
    bundle = load_bundle(make_old_bundle.BUNDLE)
    assert bundle.family == "wbvima" and bundle.model_config == make_old_bundle.MINI_GOAL
    assert isinstance(PolicyCore.from_bundle(bundle), PolicyCore)
    recorded = np.load(make_old_bundle.CHUNK)
    o0, o1 = ({k[3:]: recorded[k] for k in recorded.files if k.startswith(p)} for p in ("o0/", "o1/"))
    policy = Policy(bundle)
    policy.observe(o0)
    chunk = policy.step(o1, key=jax.random.PRNGKey(make_old_bundle.KEY))
    # The same programs as at 7a3420f (equal bit for bit on the CPU that wrote it; float32 rounding may
    # differ between CPU kinds).
    np.testing.assert_allclose(chunk.normalized, recorded["normalized"], rtol=0, atol=1e-6)
    save_bundle(tmp_path / "again", bundle)
    assert load_bundle(tmp_path / "again").meta["family"] == "wbvima"


@pytest.mark.parametrize("family", sorted(CONFIGS))
def test_bundles_of_every_family_round_trip(tmp_path, bundles, family):
    bundle = bundles[family]
    save_bundle(tmp_path / "b", bundle)
    got = load_bundle(tmp_path / "b")
    assert got.family == family and got.meta["family"] == family
    assert type(got.model_config) is type(CONFIGS[family]) and got.model_config == CONFIGS[family]
    assert _equal_trees(got.params, bundle.params)
    assert isinstance(PolicyCore.from_bundle(got), ImageCore)
    # A family this brs_jax does not know is named, not misread as another config.
    meta_file = next((tmp_path / "b" / "meta").iterdir())
    meta_file.write_text(json.dumps(json.loads(meta_file.read_text()) | {"family": "dp4"}))
    with pytest.raises(CheckpointError, match=r"meta\.family.*unknown model family 'dp4'"):
        load_bundle(tmp_path / "b")


def test_export_restores_each_family_from_a_training_checkpoint(tmp_path, norm_stats):
    """A training checkpoint's experiment config has no family: the model section's fields decide."""
    for family, cfg in {"wbvima": TINY, **CONFIGS}.items():
        store = CheckpointStore(tmp_path / family, keep=1, keep_best=0, async_save=False)
        params = {"w": np.arange(3, dtype=np.float32)}
        store.save(1, {"params": params}, {"config": {"model": config_lib.to_dict(cfg)},
                                           "norm_stats": norm_stats.to_dict()})  # fmt: skip
        store.close()
        bundle = export_bundle(tmp_path / family, tmp_path / f"{family}.bundle")
        loaded = load_bundle(tmp_path / f"{family}.bundle")
        assert bundle.family == loaded.family == family and loaded.model_config == cfg
    assert isinstance(model_config_from_dict({}), ModelConfig)  # no field set: WB-VIMA, as old runs
    with pytest.raises(CheckpointError, match=r"config of no model family.*RGBDPConfig.*ACTConfig"):
        model_config_from_dict({"embed_dim": 8, "chunk_size": 4})


# --- the policy --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("family", sorted(CONFIGS))
def test_policy_chunks_equal_the_family_act_on_the_window(bundles, rng, family):
    bundle, cfg = bundles[family], CONFIGS[family]
    policy = Policy(bundle)
    assert policy.spec.modality == "image" and policy.spec.image_size == IMAGE
    assert policy.point_buckets == (0,)
    o0, o1, o2 = image_obs(rng), image_obs(rng), image_obs(rng)
    keys = [jax.random.PRNGKey(i) for i in range(3)]
    first = policy.step(o0, key=keys[0])  # episode start: the earlier steps repeat the first observation
    for name in layout.ACTION_KEYS:
        assert first.parts[name].shape == (cfg.action_horizon, layout.ACTION_DIMS[name])
    np.testing.assert_allclose(
        first.normalized, family_chunk(bundle, [o0] * cfg.obs_window, keys[0]), atol=2e-5
    )
    policy.observe(o1)
    assert policy.steps == 2
    window = [o1, o2][-cfg.obs_window :]
    np.testing.assert_allclose(policy.step(o2, key=keys[2]).normalized,
                               family_chunk(bundle, window, keys[2]), atol=2e-5)  # fmt: skip
    np.testing.assert_allclose(
        policy.engine.bundle.norm_stats.unnormalize_actions(first.normalized)["torso"],
        first.parts["torso"],
        rtol=1e-6,
        atol=1e-6,
    )
    bad = dict(o0)
    bad[layout.rgb_key("head")] = np.zeros((IMAGE[0], IMAGE[1] + 1, 3), np.uint8)
    with pytest.raises(ProtocolError, match=r"expected uint8 of shape \(32, 48, 3\)") as e:
        policy.act(bad)
    assert e.value.field == "obs/rgb/head" and policy.steps == 3  # nothing was pushed


def test_act_temporal_ensemble_returns_one_action_the_ensemble_of_the_chunks(bundles, rng):
    bundle = bundles["act"]
    plain, ensembled = Policy(bundle), Policy(bundle, temporal_ensemble=True)
    assert ensembled.core.action_horizon == 1 and plain.core.action_horizon == ACT.chunk_size
    buffer = act.ensemble_init(ACT, 1)
    for t in range(3):
        o = image_obs(rng)
        chunk = plain.step(o).normalized
        expected, buffer = act.ensemble_step(ACT, buffer, chunk[None])
        got = ensembled.step(o)
        assert got.normalized.shape == (1, layout.ACTION_DIM) and got.parts["left_arm"].shape == (1, 6)
        np.testing.assert_allclose(got.normalized[0], expected[0], atol=2e-5)
        if t == 0:
            np.testing.assert_allclose(got.normalized[0], chunk[0], atol=2e-5)  # one chunk: its first action
    assert not np.allclose(expected[0], chunk[0], atol=1e-4)  # three chunks were averaged
    ensembled.reset()
    o = image_obs(rng)
    np.testing.assert_allclose(ensembled.step(o).normalized[0], plain.step(o).normalized[0], atol=2e-5)
    with pytest.raises(ValueError, match="temporal ensembling is ACT's"):
        Policy(bundles["rgb_dp"], temporal_ensemble=True)


# --- the server --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("family", "ensemble"), [("rgb_dp", False), ("act", True)])
def test_the_server_answers_a_client_with_one_compile_per_program(tmp_path, bundles, rng, family, ensemble):
    from tests.test_serve import serving

    bundle = bundles[family]
    args = ("--batch-buckets", "1", *(("--temporal-ensemble",) if ensemble else ()))
    local = Policy(bundle, temporal_ensemble=ensemble)
    obs = [image_obs(rng) for _ in range(3)]
    with serving(tmp_path, bundle, *args) as server, PolicyClient(server.url) as client:
        client.observe(obs[0])
        local.observe(obs[0])
        for i, o in enumerate(obs[1:]):
            key = np.asarray(jax.random.PRNGKey(i))
            reply, mine = client.infer(o, key=key), local.step(o, key=key)
            np.testing.assert_array_equal(reply.normalized, mine.normalized)  # the same programs
            assert reply.step == i + 2
            for k in layout.ACTION_KEYS:
                np.testing.assert_array_equal(reply.actions[k], mine.parts[k])
        meta = server.health()
    horizon = 1 if ensemble else CONFIGS[family].action_horizon
    assert meta["family"] == family and meta["action_horizon"] == horizon
    assert meta["actions"]["left_arm"] == [horizon, 6]
    assert meta["observation"]["modality"] == "image" and meta["observation"]["image_size"] == list(IMAGE)
    assert sorted(meta["compile_s"]) == ["act[B=1]", "normalize[B=1,M=0]", "observe[B=1]"]
    assert meta["stats"]["compiles_after_ready"] == 0, meta["stats"]
    assert "Traceback" not in server.stderr.read_text()


# --- the evaluator ------------------------------------------------------------------------------------------------
def test_the_environment_must_render_the_models_cameras_at_its_size(env_config, bundles):
    bundle = bundles["rgb_dp"]
    assert env_config.pointcloud.rgb_cameras == ()
    with pytest.raises(ValueError, match=r"pointcloud\.rgb_cameras='\('head',\)'"):
        evaluate.Evaluator.for_bundle(sim.make("lift_box", env_config), bundle, BATCH, baselines=())
    with_cams = evaluate.with_bundle_cameras(env_config, bundle)
    assert with_cams.pointcloud.rgb_cameras == CAMS
    assert evaluate.with_bundle_cameras(env_config, None) is env_config  # WB-VIMA reads no images
    wrong = dataclasses.replace(
        with_cams, pointcloud=dataclasses.replace(with_cams.pointcloud, head_rays=(40, 32))
    )
    with pytest.raises(ValueError, match=r"\(32, 40\) \(H, W\).*pointcloud\.head_rays='\(48, 32\)'"):
        evaluate.Evaluator.for_bundle(sim.make("lift_box", wrong), bundle, BATCH, baselines=())


@pytest.mark.slow  # the lift_box rollout program itself: ~90 s to lower and compile at load 6, a no-op's alike
@pytest.mark.parametrize("family", sorted(CONFIGS))
def test_the_evaluator_runs_the_family_on_lift_box_with_images(env_config, bundles, family):
    bundle = bundles[family]
    env = sim.make("lift_box", evaluate.with_bundle_cameras(env_config, bundle))
    ev = evaluate.Evaluator.for_bundle(env, bundle, BATCH, baselines=(), compiler_options=FAST)
    runs = {
        view: ev.run(evaluate.POLICY, bundle.params, BATCH, seed=3, view=view, videos=BATCH)
        for view in evaluate.VIEWS
    }
    assert ev.compiles == 1  # the policy and every view: one program
    normal = runs[evaluate.NORMAL]
    assert normal.episodes["length"].tolist() == [4, 4]
    actions = np.stack([f["action"] for f in normal.frames])
    assert actions.shape == (BATCH, 4, layout.ACTION_DIM) and np.isfinite(actions).all()
    for view in (evaluate.SHUFFLED, evaluate.ZEROED):  # the images reach the policy
        other = np.stack([f["action"] for f in runs[view].frames])
        np.testing.assert_array_equal(runs[view].frames[0]["qpos"][0], normal.frames[0]["qpos"][0])
        assert not np.allclose(other, actions), view
