"""The closed-loop evaluator: Wilson intervals, the chunk schedule (execution start index, action repeat) by
hand and inside the loop, determinism and identical episodes across controllers, the no-op's definition,
the report files, and the training callback inside a short training run.

One rollout program (batch 2, 12 steps, a tiny goal policy, the no-op and three schedule probes) is compiled
once per module, at XLA's backend optimisation level 0 (compiles about twice as fast; these rollouts are
short), and shared by every test including the training hook's.
"""

from __future__ import annotations

import dataclasses
import json
import math

import h5py
import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import config as config_lib
from brs_jax import eval_stats, evaluate, layout, networks, sim
from brs_jax.checkpoint import Bundle
from brs_jax.data import DataConfig
from brs_jax.data.synthetic import write_synthetic_training_file
from brs_jax.experiment import EvalConfig, ExperimentConfig, TrainConfig
from brs_jax.metrics import read_csv
from brs_jax.policy import ActionChunk, PolicyCore
from brs_jax.train import load_hooks, train
from tests.fixtures.small_model import TINY_GOAL

BATCH, STEPS = 2, 12
FAST = {"xla_backend_optimization_level": 0}
# (action_execute_start_idx, action_repeat) of the schedule probes.
PROBES = ((0, 1), (1, 1), (3, 2))


@dataclasses.dataclass(frozen=True, eq=False)
class CountingCore:
    """A stand-in with PolicyCore's interface whose k-th chunk (k = 0, 1, …) is ``10·k + i`` at index i in
    action dim 0, and the number of observations pushed without sampling so far in dim 1 (both base
    velocities, which wipe_table locks, so the probe does not disturb the robot)."""

    action_horizon: int = layout.ACTION_HORIZON

    def init_state(self, batch: int) -> tuple[jax.Array, jax.Array]:
        return jnp.zeros((batch,), jnp.int32), jnp.zeros((batch,), jnp.int32)

    def act(self, params, state, raw, keys):
        samples, observed = state
        b = samples.shape[0]
        chunk = jnp.zeros((b, self.action_horizon, layout.ACTION_DIM), jnp.float32)
        chunk = chunk.at[..., 0].set(10 * samples[:, None] + jnp.arange(self.action_horizon)[None])
        chunk = chunk.at[..., 1].set(jnp.broadcast_to(observed[:, None], (b, self.action_horizon)))
        return ActionChunk(chunk, {}), (samples + 1, observed)

    def observe(self, params, state, raw, keys):
        samples, observed = state
        return samples, observed + 1


def probe_name(start: int, repeat: int) -> str:
    return f"probe_{start}_{repeat}"


@pytest.fixture(scope="module")
def env():
    return sim.make("wipe_table")


@pytest.fixture(scope="module")
def bundle(env):
    params = networks.init(TINY_GOAL, jax.random.key(0))
    return Bundle(params, TINY_GOAL, env.norm_stats, {"step": 0})


@pytest.fixture(scope="module")
def evaluator(env, bundle):
    controllers = {
        evaluate.POLICY: evaluate.PolicyController.build(PolicyCore.from_bundle(bundle)),
        evaluate.NOOP: evaluate.NoopController(env.norm_stats),
    }
    for s, r in PROBES:
        schedule = evaluate.ChunkSchedule(layout.ACTION_HORIZON, layout.OBS_WINDOW, s, r)
        controllers[probe_name(s, r)] = evaluate.PolicyController(CountingCore(), schedule)
    ev = evaluate.Evaluator(env, controllers, BATCH, max_steps=STEPS, compiler_options=FAST)
    ev.compile(bundle.params)
    return ev


@pytest.fixture(scope="module")
def policy_runs(evaluator, bundle):
    """The policy twice and the no-op once on episodes 7…9 (two batches, the second padded)."""
    run = lambda name: evaluator.run(name, bundle.params, 3, seed=7, videos=3)  # noqa: E731
    return run(evaluate.POLICY), run(evaluate.POLICY), run(evaluate.NOOP)


# --- statistics ----------------------------------------------------------------------------------------
def test_wilson_interval_matches_published_values():
    # Wilson 95 % intervals as tabulated by Newcombe (1998), Table I (z = 1.96).
    for (k, n), (lo, hi) in {
        (81, 263): (0.2553, 0.3662),
        (15, 148): (0.0624, 0.1605),
        (0, 20): (0.0, 0.1611),
        (1, 29): (0.0061, 0.1718),
    }.items():
        got = eval_stats.wilson_interval(k, n)
        assert got == pytest.approx((lo, hi), abs=1e-4), (k, n)
    assert eval_stats.wilson_interval(10, 10)[1] == 1.0
    with pytest.raises(ValueError, match="n > 0"):
        eval_stats.wilson_interval(0, 0)


def test_summarize_counts_episodes():
    episodes = {
        "success": np.array([1, 0, 1, 1.0]),
        "touched": np.array([1, 1, 1, 1.0]),
        "collisions": np.array([0, 3, 0, 1.0]),
        "length": np.array([20, 50, 30, 25]),
    }
    rep = eval_stats.summarize(episodes, ("touched",), ("collisions",))
    assert rep["entire_task_success"] == 0.75 and rep["entire_task"]["count"] == 3
    assert rep["sub_task_success"] == {"touched": 1.0}
    assert rep["safety"]["collisions"]["mean_steps"] == 1.0
    assert rep["safety"]["collisions"]["episodes_with_any"]["rate"] == 0.5
    assert rep["episode_length"] == {"mean": 31.25, "median": 27.5, "min": 20, "max": 50}


# --- the schedule --------------------------------------------------------------------------------------
def test_chunk_schedule_by_hand():
    """Executed chunk indices, re-plans and history pushes for T_a = 8, T_o = 2."""
    sch = lambda s, r: evaluate.ChunkSchedule(8, 2, s, r)  # noqa: E731
    index = lambda c, n: [c.index(t) for t in range(n)]  # noqa: E731
    # Synchronous loop: all 8 actions, one per step, re-plan every 8 steps.
    assert index(sch(0, 1), 18) == [0, 1, 2, 3, 4, 5, 6, 7] * 2 + [0, 1]
    # Start index 1 (the reference's asynchronous default): 7 actions per chunk.
    assert index(sch(1, 1), 16) == [1, 2, 3, 4, 5, 6, 7] * 2 + [1, 2]
    # Start index 3, each action held for 2 steps: a chunk lasts 10 steps.
    assert index(sch(3, 2), 12) == [3, 3, 4, 4, 5, 5, 6, 6, 7, 7, 3, 3]
    assert [t for t in range(30) if sch(3, 2).replans(t)] == [0, 10, 20]
    # The step before each re-plan enters the T_o = 2 history; nothing else is encoded.
    assert [t for t in range(30) if sch(3, 2).observes(t)] == [9, 19, 29]
    assert [t for t in range(20) if evaluate.ChunkSchedule(8, 3, 0, 1).observes(t)] == [6, 7, 14, 15]
    with pytest.raises(ValueError, match="action_execute_start_idx"):
        evaluate.ChunkSchedule(8, 2, 8, 1)
    # execute_steps: only the first k actions of each chunk, then re-plan (k = 4: twice as often).
    half = evaluate.ChunkSchedule(8, 2, 0, 1, execute_steps=4)
    assert index(half, 10) == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]
    assert [t for t in range(12) if half.replans(t)] == [0, 4, 8]
    assert [t for t in range(12) if half.observes(t)] == [3, 7, 11]
    assert index(evaluate.ChunkSchedule(8, 2, 1, 2, execute_steps=3), 8) == [1, 1, 2, 2, 3, 3, 1, 1]
    assert evaluate.ChunkSchedule(8, 2, 1, 1, execute_steps=7).period == sch(1, 1).period == 7
    with pytest.raises(ValueError, match="execute_steps"):
        evaluate.ChunkSchedule(8, 2, 1, 1, execute_steps=8)


@pytest.mark.parametrize(("start", "repeat"), PROBES)
def test_loop_executes_the_schedule(evaluator, start, repeat):
    """Inside the jitted loop: the action executed at each step is chunk[start + phase // repeat] of the latest
    sample, samples happen every (T_a − start)·repeat steps, the step before each enters the history, and
    each step advances the simulation by one 10 Hz period of ACTION_REPEAT 100 Hz ticks."""
    ro = evaluator.run(probe_name(start, repeat), None, BATCH, videos=BATCH)
    period = (layout.ACTION_HORIZON - start) * repeat
    t = np.arange(STEPS)
    want_index = 10 * (t // period) + start + (t % period) // repeat
    want_observed = t // period  # one history push before every re-plan after the first
    for fr in ro.frames:
        np.testing.assert_array_equal(fr["action"][:, 0], want_index)
        np.testing.assert_array_equal(fr["action"][:, 1], want_observed)
        np.testing.assert_allclose(fr["time"], (t + 1) * layout.ACTION_REPEAT / layout.CONTROL_HZ, rtol=1e-5)


# --- determinism and identical episodes ------------------------------------------------------------------
def test_policy_rollouts_are_deterministic(policy_runs):
    first, second, _ = policy_runs
    assert first.episodes.keys() == second.episodes.keys()
    for k in first.episodes:
        np.testing.assert_array_equal(first.episodes[k], second.episodes[k], err_msg=k)
    for a, b in zip(first.frames, second.frames):
        np.testing.assert_array_equal(a["action"], b["action"])
        np.testing.assert_array_equal(a["qpos"], b["qpos"])
    np.testing.assert_array_equal(first.seeds, [7, 8, 9])
    assert len(first.frames) == 3 and all(f["length"] == STEPS for f in first.frames)
    assert np.all(first.episodes["length"] == STEPS)


def test_same_seeds_give_the_same_episodes_to_every_controller(policy_runs, evaluator, bundle):
    policy, _, noop = policy_runs
    for p, n in zip(policy.frames, noop.frames):
        np.testing.assert_array_equal(p["qpos"][0], n["qpos"][0])  # the reset states
        np.testing.assert_array_equal(p["mocap_pos"][0], n["mocap_pos"][0])  # the goals
    assert not np.array_equal(policy.frames[0]["qpos"][-1], noop.frames[0]["qpos"][-1])
    # Episode 8 alone (first in its batch) equals episode 8 of the run above (second in its batch).
    alone = evaluator.run(evaluate.POLICY, bundle.params, 1, seed=8, videos=1)
    np.testing.assert_allclose(alone.frames[0]["action"], policy.frames[1]["action"], atol=1e-5)
    np.testing.assert_allclose(alone.frames[0]["qpos"], policy.frames[1]["qpos"], atol=1e-4)


def test_noop_holds_the_measured_pose_with_zero_base_velocity(env):
    state = jax.jit(env.reset)(jax.random.key(3))
    action = np.asarray(evaluate.noop_action(env.norm_stats, state.obs))
    prop = np.asarray(env.norm_stats.normalize_prop(state.obs))  # joint targets = measured joints
    base = layout.ACTION_SLICES["mobile_base"]
    np.testing.assert_array_equal(action[base], 0.0)  # zero velocity (symmetric range)
    np.testing.assert_allclose(action[base.stop :], prop[base.stop :], atol=1e-6)
    command = env.norm_stats.unnormalize_actions(action)
    np.testing.assert_allclose(command["torso"], state.obs["qpos/torso"], atol=1e-5)
    assert float(command["right_gripper"][0]) == 1.0  # the sponge stays gripped


# --- the vision check ----------------------------------------------------------------------------------------
def _cloud_obs(b: int, n: int = 16) -> dict:
    rng = np.random.default_rng(0)
    return {
        layout.POINTCLOUD_XYZ: jnp.asarray(rng.uniform(-0.5, 1.5, (b, n, 3)), jnp.float32),
        layout.POINTCLOUD_RGB: jnp.asarray(rng.integers(0, 256, (b, n, 3)), jnp.uint8),
        layout.POINTCLOUD_MASK: jnp.asarray(rng.uniform(size=(b, n)) < 0.8),
        "qpos/torso": jnp.asarray(rng.normal(size=(b, 4)), jnp.float32),
    }


def test_shuffled_view_gives_every_environment_another_ones_cloud():
    b = 5
    obs = _cloud_obs(b)
    shuffle = jax.jit(lambda o, k: evaluate.view_obs(o, jnp.int32(evaluate.VIEWS.index("shuffled")), k))
    shifts = set()
    for t in range(12):
        seen = shuffle(obs, jax.random.fold_in(jax.random.key(0), t))
        np.testing.assert_array_equal(seen["qpos/torso"], obs["qpos/torso"])  # proprioception untouched
        src = []
        for i in range(b):
            # The cloud of environment i is exactly one other environment's, xyz, rgb and mask together.
            (j,) = [
                j
                for j in range(b)
                if np.array_equal(seen[layout.POINTCLOUD_XYZ][i], obs[layout.POINTCLOUD_XYZ][j])
            ]
            assert j != i
            np.testing.assert_array_equal(seen[layout.POINTCLOUD_RGB][i], obs[layout.POINTCLOUD_RGB][j])
            np.testing.assert_array_equal(seen[layout.POINTCLOUD_MASK][i], obs[layout.POINTCLOUD_MASK][j])
            src.append(j)
        assert sorted(src) == list(range(b))  # a permutation: every cloud is shown once
        shifts.add((src[0] - 0) % b)
    assert len(shifts) > 1  # drawn anew at every step


def test_zeroed_view_is_all_padding_after_the_shared_preprocessing():
    from brs_jax import pointcloud_ops

    obs = _cloud_obs(3)
    seen = evaluate.view_obs(obs, jnp.int32(evaluate.VIEWS.index("zeroed")), jax.random.key(0))
    xyz, rgb, valid = pointcloud_ops.preprocess_pointcloud(
        seen[layout.POINTCLOUD_XYZ], seen[layout.POINTCLOUD_RGB], seen[layout.POINTCLOUD_MASK],
        xyz_min=jnp.array([0.0, -1.0, -0.3]), xyz_max=jnp.array([2.0, 1.0, 1.5]), num_points=8,
    )  # fmt: skip
    assert not np.any(valid)
    np.testing.assert_array_equal(xyz, 0.0)
    np.testing.assert_array_equal(rgb, 0.0)
    # The normal view is the identity; a goal is zeroed and shuffled like a cloud.
    same = evaluate.view_obs(obs, jnp.int32(0), jax.random.key(0))
    for k in obs:
        np.testing.assert_array_equal(same[k], obs[k])
    goal = {"goal": jnp.arange(6.0).reshape(2, 3), "qpos/torso": jnp.zeros((2, 4))}
    np.testing.assert_array_equal(evaluate.view_obs(goal, jnp.int32(2), jax.random.key(0))["goal"], 0.0)
    np.testing.assert_array_equal(
        evaluate.view_obs(goal, jnp.int32(1), jax.random.key(0))["goal"], goal["goal"][::-1]
    )


def test_camera_images_are_shuffled_with_the_cloud_and_zeroed_black():
    obs = _cloud_obs(2) | {
        layout.rgb_key("head"): jnp.asarray(
            np.random.default_rng(1).integers(0, 256, (2, 4, 6, 3)), jnp.uint8
        )
    }
    assert evaluate.scene_keys(obs)[-1] == layout.rgb_key("head")
    shuffled = evaluate.view_obs(obs, jnp.int32(evaluate.VIEWS.index("shuffled")), jax.random.key(0))
    for k in (layout.POINTCLOUD_XYZ, layout.rgb_key("head")):  # b = 2: the other environment's, together
        np.testing.assert_array_equal(shuffled[k], obs[k][::-1])
    zeroed = evaluate.view_obs(obs, jnp.int32(evaluate.VIEWS.index("zeroed")), jax.random.key(0))
    np.testing.assert_array_equal(zeroed[layout.rgb_key("head")], 0)
    np.testing.assert_array_equal(zeroed["qpos/torso"], obs["qpos/torso"])


def test_vision_check_runs_in_the_same_program(evaluator, bundle, env, policy_runs):
    compiles = evaluator.compiles
    results = evaluate.evaluate(
        env, bundle, episodes=BATCH, seed=7, controllers=(evaluate.POLICY, evaluate.NOOP),
        evaluator=evaluator, vision_check=True,
    )  # fmt: skip
    assert list(results) == ["policy", "policy-shuffled", "policy-zeroed", "noop"]
    assert evaluator.compiles == compiles  # the view is an argument of the compiled program
    normal = evaluator.run(evaluate.POLICY, bundle.params, BATCH, seed=7, videos=BATCH)
    np.testing.assert_array_equal(normal.frames[0]["action"], policy_runs[0].frames[0]["action"])
    for view in ("shuffled", "zeroed"):
        other = evaluator.run(evaluate.POLICY, bundle.params, BATCH, seed=7, view=view, videos=BATCH)
        assert other.controller == f"policy-{view}"
        np.testing.assert_array_equal(other.frames[0]["qpos"][0], normal.frames[0]["qpos"][0])  # same episode
        assert not np.allclose(other.frames[0]["action"], normal.frames[0]["action"])  # it saw something else
    reports = {name: ro.summary() for name, ro in results.items()}
    vc = evaluate.vision_check_summary(reports)
    assert set(vc["success"]) == {"normal", "shuffled", "zeroed"}
    with pytest.raises(ValueError, match="batch of >= 2"):
        evaluate.Evaluator(env, {"noop": evaluate.NoopController(env.norm_stats)}, 1).run(
            "noop", view="shuffled"
        )


# --- outputs ------------------------------------------------------------------------------------------------
def test_summary_json_plot_and_videos(tmp_path, env, policy_runs):
    policy, _, noop = (dataclasses.replace(r, frames=r.frames[:1]) for r in policy_runs)  # a video each
    reports = evaluate.write_outputs(env, {"policy": policy, "noop": noop}, tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary == json.loads(json.dumps(reports))
    assert set(summary) == {"policy", "noop"}
    for rep in summary.values():
        assert 0.0 <= rep["entire_task_success"] <= 1.0
        assert set(rep["sub_task_success"]) == set(env.sub_tasks)
        assert all(0.0 <= v <= 1.0 for v in rep["sub_task_success"].values())
        lo, hi = rep["entire_task"]["ci95"]
        assert 0.0 <= lo <= rep["entire_task_success"] <= hi <= 1.0
        assert set(rep["safety"]) == {"collisions", "joint_limit_hits", "excessive_force"}
        assert rep["episodes"] == 3 and rep["seeds"] == [7, 9] and rep["task"] == "wipe_table"
        assert rep["episode_length"]["max"] == STEPS
        (video,) = rep["videos"]
        frames = imageio.mimread(tmp_path / video)
        assert len(frames) == STEPS + 1 and frames[0].shape == (240, 320, 3)
    assert (tmp_path / "success.png").stat().st_size > 1000
    table = eval_stats.format_table(reports)
    assert "entire task" in table and "touched" in table and "policy" in table


# --- the training callback ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def wipe_data(tmp_path_factory, env):
    """A small synthetic training file with wipe_table's task spec and the collector's sim attributes."""
    path = tmp_path_factory.mktemp("data") / "wipe.h5"
    write_synthetic_training_file(
        path, num_demos=4, lengths=[16] * 4, goal_dim=3, pointcloud=False, task_spec=env.task_spec
    )
    with h5py.File(path, "a") as f:
        f.attrs["brs_jax_sim_task"] = "wipe_table"
        f.attrs["brs_jax_sim_config"] = config_lib.to_json(env.config)
    return path


def _experiment(data_path, hooks=()) -> ExperimentConfig:
    return ExperimentConfig(
        model=TINY_GOAL,
        data=DataConfig(paths=(str(data_path),), val_fraction=0.25, progress=False),
        train=TrainConfig(num_steps=4, batch_size=4, log_every=1, val_every=0, checkpoint_every=4),
        eval=EvalConfig(every=2, hooks=hooks),
    )


def test_hook_runs_inside_a_short_training_run(tmp_path, wipe_data, evaluator):
    cfg = _experiment(wipe_data)
    hook = evaluate.make_training_hook(episodes=BATCH, evaluator=evaluator)(cfg, tmp_path)
    compiles = evaluator.compiles
    train(cfg, tmp_path, hooks=[hook])
    rows = [r for r in read_csv(tmp_path / "metrics.csv") if r["name"].startswith("eval/")]
    logged = {(int(r["step"]), r["name"]): float(r["value"]) for r in rows}
    names = {"eval/success", "eval/touched", "eval/reached", "eval/episode_length", "eval/collisions"}
    for step in (2, 4):
        assert names <= {n for s, n in logged if s == step}
        assert all(0.0 <= logged[step, n] <= 1.0 for n in ("eval/success", "eval/touched", "eval/reached"))
        assert logged[step, "eval/episode_length"] == STEPS
    assert evaluator.compiles == compiles  # the callback reused the compiled program


def test_hook_from_the_config_string_finds_the_task_of_the_data(tmp_path, wipe_data, env):
    cfg = _experiment(wipe_data, hooks=("brs_jax.evaluate:training_hook",))
    (hook,) = load_hooks(cfg, tmp_path)
    assert callable(hook)
    made = evaluate.make_env_for_data(cfg.data.paths)
    assert made.name == "wipe_table" and made.config == env.config
    assert math.isclose(made.task_spec.goal_low[0], env.task_spec.goal_low[0])
    with pytest.raises(ValueError, match="brs_jax_sim_task"):
        plain = tmp_path / "plain.h5"
        write_synthetic_training_file(plain, num_demos=1, lengths=[8], goal_dim=3, pointcloud=False)
        evaluate.make_env_for_data([str(plain)])


def test_learning_curve_evaluates_every_kept_checkpoint_and_resumes(tmp_path, wipe_data, evaluator):
    from brs_jax import learning_curve

    cfg = _experiment(wipe_data)
    cfg = dataclasses.replace(
        cfg,
        train=dataclasses.replace(cfg.train, val_every=2, checkpoint_every=2, keep=5),
        eval=EvalConfig(),
    )
    workdir = tmp_path / "run"
    train(cfg, workdir)
    compiles = evaluator.compiles
    out = tmp_path / "curve"
    result = learning_curve.learning_curve(
        workdir, out, episodes=BATCH, batch_size=BATCH, evaluator=evaluator
    )
    assert sorted(int(s) for s in result["success"]) == [2, 4]
    assert [s for s, _ in result["val"]["val/l1"]] == [2, 4]
    for rep in result["success"].values():
        assert rep["episodes"] == BATCH and 0.0 <= rep["entire_task"]["rate"] <= 1.0
    assert json.loads((out / "curve.json").read_text())["success"].keys() == result["success"].keys()
    assert imageio.imread(out / "curve.png").ndim == 3
    assert evaluator.compiles == compiles  # every checkpoint ran in the one compiled program
    # A rerun evaluates nothing again: the reports it returns are the stored ones.
    (out / "bundles").rename(tmp_path / "moved")
    again = learning_curve.learning_curve(workdir, out, episodes=BATCH, batch_size=BATCH, evaluator=evaluator)
    assert again["success"] == result["success"] and not (out / "bundles").exists()
    with pytest.raises(learning_curve.checkpoint.CheckpointError, match=r"\[3\]"):
        learning_curve.learning_curve(workdir, out, steps=[3], evaluator=evaluator)
