"""``put_box_on_shelf``: compiles, resets and steps at batch 1 and 4, the point cloud is in the recorded
frame and layout, velocity and joint limits hold under random actions, a resting box stays at rest, the
expert succeeds with a grasp that holds, and the collected file passes the data reader's checks.

The compiled programs (reset/step at batch 1 and 4, the batched expert) are built once per module.
"""

from __future__ import annotations

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brs_jax import data, layout
from brs_jax.sim import collect, r1, render

TASK = "put_box_on_shelf"  # the env, single and runner fixtures of conftest.py
BATCH = 4
N = 4096


@pytest.fixture(scope="module")
def expert_episode(runner):
    ro, states = runner.run(np.arange(BATCH), keep_states=True)
    return ro, states


def _check_obs(env, obs, lead=()):
    assert set(obs) == set(layout.PROP_KEYS) | {
        layout.POINTCLOUD_XYZ,
        layout.POINTCLOUD_RGB,
        layout.POINTCLOUD_MASK,
    }
    assert (
        obs[layout.POINTCLOUD_XYZ].shape == (*lead, N, 3) and obs[layout.POINTCLOUD_XYZ].dtype == jnp.float32
    )
    assert obs[layout.POINTCLOUD_RGB].shape == (*lead, N, 3) and obs[layout.POINTCLOUD_RGB].dtype == jnp.uint8
    assert obs[layout.POINTCLOUD_MASK].shape == (*lead, N) and obs[layout.POINTCLOUD_MASK].dtype == jnp.bool_
    for k in layout.PROP_KEYS:
        assert np.all(np.isfinite(np.asarray(obs[k]))), k
    xyz = np.asarray(obs[layout.POINTCLOUD_XYZ])
    mask = np.asarray(obs[layout.POINTCLOUD_MASK])
    assert mask.sum(-1).min() > 500  # the cameras see the scene
    inside = (xyz >= env.task_spec.pcd_xyz_min - 1e-6) & (xyz <= env.task_spec.pcd_xyz_max + 1e-6)
    assert np.all(inside.all(-1)[mask])  # cropped to the task's box
    assert np.all(xyz[~mask] == 0)  # pads are zero, as in the recordings


def test_reset_and_step_batch_1_point_cloud_in_base_com_frame(env, single, tmp_path):
    reset, step = single
    state = reset(jax.random.key(0))
    _check_obs(env, state.obs)
    xyz = np.asarray(state.obs[layout.POINTCLOUD_XYZ])[np.asarray(state.obs[layout.POINTCLOUD_MASK])]
    rgb = np.asarray(state.obs[layout.POINTCLOUD_RGB])[np.asarray(state.obs[layout.POINTCLOUD_MASK])]
    floor_rgb = np.round(
        env.mj_model.mat_rgba[env.mj_model.geom_matid[env.mj_model.geom("floor").id], :3] * 255
    )
    floor = np.all(rgb == floor_rgb, axis=-1)
    assert floor.sum() > 100
    # The floor is 0.1825 m below the base-COM origin, as in the recorded data (hardware_spec d).
    np.testing.assert_allclose(xyz[floor, 2], r1.ground_z() - r1.base_com_offset()[2], atol=2e-3)
    box = np.all(rgb == np.round(env.mj_model.geom_rgba[env.box_geom, :3] * 255), axis=-1)
    assert box.sum() > 10  # the box ahead is seen
    state = step(state, jnp.zeros(layout.ACTION_DIM))
    _check_obs(env, state.obs)
    png = render.pointcloud_png(state.obs, tmp_path / "cloud.png")
    assert png.stat().st_size > 10_000
    assert np.all(np.isfinite(np.asarray(state.data.qpos)))


def _hold(env, state, base=None):
    o = state.obs
    return env.norm_stats.normalize_actions({
        "mobile_base": jnp.zeros((BATCH, 3)) if base is None else base, "torso": o["qpos/torso"],
        "left_arm": o["qpos/left_arm"], "left_gripper": o["qpos/left_gripper"], "right_arm": o["qpos/right_arm"],
        "right_gripper": o["qpos/right_gripper"],
    })  # fmt: skip


def test_batch_4_random_actions_respect_velocity_and_joint_limits(env, runner):
    state = runner.reset(jax.random.split(jax.random.key(3), BATCH))
    _check_obs(env, state.obs, (BATCH,))
    # Random base commands beyond the range (arms holding): velocity and acceleration limits.
    prev_v = np.zeros((BATCH, 3))
    for i in range(6):
        base = jax.random.uniform(jax.random.key(50 + i), (BATCH, 3), minval=-1.0, maxval=1.0)
        state = runner.step(state, _hold(env, state, base))
        v = np.asarray(state.obs["odom/base_velocity"])
        assert np.all(np.abs(v) <= np.array(layout.BASE_CMD_LIMIT) + 0.02)
        # One policy step is 0.1 s: the velocity changes at most by the acceleration limits (+ servo lag).
        assert np.all(np.abs(v - prev_v) <= np.array(layout.BASE_ACC_LIMIT) * 0.1 + 0.02)
        prev_v = v
    assert np.any(np.abs(prev_v) > 0.05)  # the random commands did move the base
    # Fully random actions, targets far beyond the joint ranges: joint limits hold, nothing explodes.
    low, high = env.upper_low, env.upper_high
    for i in range(6):
        action = jax.random.uniform(
            jax.random.key(100 + i), (BATCH, layout.ACTION_DIM), minval=-2.0, maxval=2.0
        )
        state = runner.step(state, action)
        q = np.asarray(state.data.qpos[:, env.upper_qadr])
        assert np.all(q >= low - 0.01) and np.all(q <= high + 0.01)
        assert np.all(
            np.abs(np.asarray(state.obs["odom/base_velocity"])) <= np.array(layout.BASE_CMD_LIMIT) + 0.1
        )
        assert np.all(np.isfinite(np.asarray(state.data.qvel)))
    _check_obs(env, state.obs, (BATCH,))


def test_resting_box_stays_at_rest(env, runner):
    """Holding still for 1 s: the box on the floor and the robot do not creep."""
    state = runner.reset(jax.random.split(jax.random.key(5), BATCH))
    hold = _hold(env, state)
    box0 = np.asarray(state.data.qpos[:, env.box_qadr : env.box_qadr + 7])
    robot0 = np.asarray(state.data.qpos[:, env.upper_qadr])
    for _ in range(10):
        state = runner.step(state, hold)
    box = np.asarray(state.data.qpos[:, env.box_qadr : env.box_qadr + 7])
    np.testing.assert_allclose(box[:, :3], box0[:, :3], atol=2e-3)
    np.testing.assert_allclose(np.abs(box[:, 3:]), np.abs(box0[:, 3:]), atol=2e-3)
    np.testing.assert_allclose(np.asarray(state.data.qpos[:, env.upper_qadr]), robot0, atol=2e-3)
    assert np.all(
        np.linalg.norm(np.asarray(state.data.qvel[:, env.box_dadr : env.box_dadr + 6]), axis=-1) < 0.01
    )


def test_expert_succeeds_and_its_grasp_holds(env, expert_episode):
    ro, states = expert_episode
    n = ro.lengths()
    idx = np.arange(BATCH)
    success = ro.metrics["success"][n - 1, idx]
    assert success.sum() >= BATCH - 1, f"expert succeeded in {success.sum()}/{BATCH}"
    for k in env.sub_tasks:
        assert np.all(ro.metrics[k][n - 1, idx][success > 0] == 1), k
    assert np.all(ro.metrics["collisions"][n - 1, idx][success > 0] == 0)
    # While grasped and off the floor, the box keeps its pose relative to the left hand (weld holds).
    for b in np.nonzero(success)[0]:
        rel = []
        for t in range(n[b]):
            s = states[t]
            if (
                bool(s.info["task"]["grasped"][b])
                and s.data.xpos[b, env.box_body, 2] > s.info["task"]["box_half"][b, 2] + 0.1
            ):
                hand = s.data.xpos[b, env.hand_bodies[0]]
                r_hand = s.data.xmat[b, env.hand_bodies[0]].reshape(3, 3)
                rel.append(r_hand.T @ (s.data.xpos[b, env.box_body] - hand))
        rel = np.array(rel)
        assert len(rel) > 20
        assert np.abs(rel - rel[0]).max() < 0.01, f"box slipped {np.abs(rel - rel[0]).max():.4f} m in env {b}"


def test_collected_file_passes_verify(env, expert_episode, tmp_path):
    ro, _ = expert_episode
    episodes, attrs, successes = collect.select_episodes(ro, limit=1)
    path = tmp_path / "box.h5"
    collect.write_demos(env, path, episodes, attrs, successes / BATCH)
    problems = data.verify_files([str(path)], deep=True, min_length=layout.OBS_WINDOW)
    assert [p for p in problems if p.severity == "error"] == []
    assert data.resolve_task_spec([str(path)]) == env.task_spec
    with h5py.File(path, "r") as f:
        g = f["demo_0"]
        n = g["obs/point_cloud/fused/xyz"].shape[0]
        assert g["obs/point_cloud/fused/xyz"].shape == (n, N, 3)
        assert (
            g["obs/point_cloud/fused/rgb"].dtype == np.uint8
            and g["obs/point_cloud/fused/padding_mask"].dtype == bool
        )
        assert "obs/goal" not in g
        strokes = g["action/left_gripper"][()]
        assert strokes.max() == layout.GRIPPER_OPEN_STROKE and strokes.min() < 1.0  # opened and closed (mm)
        assert np.abs(g["action/mobile_base"][()]).max() > 0.1  # it drove
