"""``wipe_table``: compiles, resets and steps at batch 1 and 4, locked joints stay locked, the expert
succeeds and a hold policy fails, and the collected file passes the data reader's checks.

The compiled programs (reset/step at batch 1 and 4, the batched expert) are built once per module.
"""

from __future__ import annotations

import h5py
import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import data, layout
from brs_jax.normalize import NormStats
from brs_jax.sim import collect, render

TASK = "wipe_table"  # the env, single and runner fixtures of conftest.py
BATCH = 4


@pytest.fixture(scope="module")
def expert_rollout(runner):
    return runner.run(np.arange(BATCH))[0]


def _random_actions(key, batch, scale=1.5):
    return jax.random.uniform(key, (batch, layout.ACTION_DIM), minval=-scale, maxval=scale)


def _check_obs(obs, env, lead=()):
    assert set(obs) == set(layout.PROP_KEYS) | {layout.GOAL}
    for k, width in layout.PROP_DIMS.items():
        want = (*lead, width) if width > 1 else lead
        assert obs[k].shape == want and obs[k].dtype == jnp.float32, k
    assert obs[layout.GOAL].shape == (*lead, 3)
    for v in obs.values():
        assert np.all(np.isfinite(np.asarray(v)))
    goal = np.asarray(obs[layout.GOAL])
    assert np.all(goal >= np.array(env.task_spec.goal_low)) and np.all(
        goal <= np.array(env.task_spec.goal_high)
    )


def test_task_contract(env):
    assert env.task_spec.goal_low is not None
    assert env.norm_stats.differences(NormStats.reference(env.task_spec)) == []
    assert env.norm_stats.goal is not None


def test_reset_and_step_batch_1(env, single):
    reset, step = single
    state = reset(jax.random.key(0))
    _check_obs(state.obs, env)
    for i in range(2):
        state = step(state, _random_actions(jax.random.key(i), 1)[0])
    _check_obs(state.obs, env)
    assert int(state.info["step"]) == 2
    assert all(np.all(np.isfinite(np.asarray(x))) for x in (state.data.qpos, state.data.qvel, state.reward))


def test_reset_and_step_batch_4_keep_locked_joints_locked(env, runner):
    """Random actions far beyond the joint ranges: base and torso joints 1-2 stay locked (the arms and the hip
    slamming between their limits at full speed deflect the soft joint locks by a few mrad at most)."""
    state = runner.reset(jax.random.split(jax.random.key(1), BATCH))
    _check_obs(state.obs, env, (BATCH,))
    q0 = np.asarray(state.data.qpos)
    for i in range(8):
        state = runner.step(state, _random_actions(jax.random.key(10 + i), BATCH))
        q = np.asarray(state.data.qpos)
        np.testing.assert_allclose(q[:, env.base_qadr], q0[:, env.base_qadr], atol=3e-3)
        np.testing.assert_allclose(
            q[:, env.upper_qadr[:2]], np.tile(env.config.locked_torso, (BATCH, 1)), atol=5e-3
        )
        np.testing.assert_allclose(np.asarray(state.obs["odom/base_velocity"]), 0.0, atol=0.05)
    _check_obs(state.obs, env, (BATCH,))
    moved = np.abs(q[:, env.upper_qadr[2:]] - q0[:, env.upper_qadr[2:]]).max()
    assert moved > 0.05  # the unlocked joints did follow the random targets
    assert np.all(np.asarray(state.metrics["success"]) == 0)


def test_expert_succeeds_with_contact_kept(env, expert_rollout):
    ro = expert_rollout
    n = ro.lengths()
    success = ro.metrics["success"][n - 1, np.arange(BATCH)]
    assert success.sum() >= BATCH - 1, f"expert succeeded in {success.sum()}/{BATCH}"
    assert np.all(n < env.episode_steps)  # done at success, before the horizon
    for k in ("collisions", "excessive_force", "joint_limit_hits"):
        assert np.all(ro.metrics[k][n - 1, np.arange(BATCH)] == 0), k


def test_hold_policy_fails(env, runner):
    """Holding the start pose never touches the table, so the success test is not trivially met."""
    state = runner.reset(jax.random.split(jax.random.key(7), BATCH))
    o = state.obs
    hold = env.norm_stats.normalize_actions({
        "mobile_base": jnp.zeros((BATCH, 3)), "torso": o["qpos/torso"], "left_arm": o["qpos/left_arm"],
        "left_gripper": o["qpos/left_gripper"], "right_arm": o["qpos/right_arm"], "right_gripper": o["qpos/right_gripper"],
    })  # fmt: skip
    for _ in range(env.episode_steps):
        state = runner.step(state, hold)
    assert np.all(np.asarray(state.done))
    assert np.all(np.asarray(state.metrics["success"]) == 0)
    assert np.all(np.asarray(state.metrics["touched"]) == 0)


def test_collected_file_passes_verify_and_carries_the_task_spec(env, expert_rollout, tmp_path):
    episodes, attrs, successes = collect.select_episodes(expert_rollout)
    assert len(episodes) == successes >= 1
    path = tmp_path / "wipe.h5"
    collect.write_demos(env, path, episodes, attrs, successes / BATCH)
    problems = data.verify_files([str(path)], deep=True, min_length=layout.OBS_WINDOW)
    assert [p for p in problems if p.severity == "error"] == []
    spec = data.resolve_task_spec([str(path)])
    assert spec == env.task_spec
    assert NormStats.reference(spec).differences(env.norm_stats) == []
    with h5py.File(path, "r") as f:
        g = f["demo_0"]
        assert "obs/goal" in g and "obs/point_cloud/fused/xyz" not in g
        n = g["obs/goal"].shape[0]
        assert g["action/torso"].shape == (n, 4) and g["action/right_gripper"].shape == (n,)
        np.testing.assert_allclose(
            g["action/torso"][:, :2], np.tile(env.config.locked_torso, (n, 1)), atol=1e-6
        )
        np.testing.assert_allclose(g["action/mobile_base"][()], 0.0)
        assert f.attrs["brs_jax_sim_task"] == "wipe_table"


def test_renders_videos_offscreen(env, single, tmp_path):
    reset, step = single
    states = [reset(jax.random.key(2))]
    states.append(step(states[0], jnp.zeros(layout.ACTION_DIM)))
    renderer = render.EpisodeRenderer(env, width=96, height=64)
    frames = [renderer.frame(s) for s in states]
    renderer.close()
    assert frames[0].shape == (64, 96, 3) and frames[0].dtype == np.uint8
    assert frames[0].std() > 5  # a picture, not a blank buffer
    for suffix in ("gif", "mp4"):
        path = render.write_video(frames, tmp_path / f"episode.{suffix}")
        back = imageio.mimread(path)
        assert len(back) == 2 and back[0].shape[:2] == (64, 96)
