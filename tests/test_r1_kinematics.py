"""The numpy forward kinematics (``brs_jax.r1_kinematics``) against the kinematics data's FK oracles and the
simulator's MuJoCo model, and the link poses the reference's post-processing stores."""

from __future__ import annotations

import numpy as np
import pytest

from brs_jax import layout, r1_kinematics
from brs_jax.r1_kinematics import JOINT_GROUPS, frame_poses, link_poses, mat_to_quat_xyzw


def _oracles():
    orc = r1_kinematics.kinematics()["fk_oracles"]
    yield "zero_pose", {}, {k: v for k, v in orc["zero_pose"].items()}
    for name in ("neutral_pose", "squat_pose"):
        yield name, orc[name]["q"], orc[name]["frames"]


@pytest.mark.parametrize("pose,q,frames", list(_oracles()), ids=lambda x: x if isinstance(x, str) else "")
def test_frames_match_the_fk_oracles(pose, q, frames):
    for frame, want in frames.items():
        pos, rot = frame_poses(frame, {k: np.array([v]) for k, v in q.items()})
        np.testing.assert_allclose(pos[0], want["xyz"], atol=1e-6, err_msg=f"{pose}: {frame}")
        np.testing.assert_allclose(rot[0], want["R"], atol=2e-6, err_msg=f"{pose}: {frame}")


def test_batched_frames_match_the_simulators_mujoco_model(rng):
    import mujoco

    from brs_jax.sim import r1, scene

    model = scene.build_model(scene.Scene(), robot=r1.RobotConfig(), physics=scene.PhysicsConfig(),
                              colliding_links={}, model_name="r1")  # fmt: skip
    d = mujoco.MjData(model)
    lo = np.array(layout.TORSO_LOW + layout.ARM_LOW * 2)
    hi = np.array(layout.TORSO_HIGH + layout.ARM_HIGH * 2)
    qs = rng.uniform(lo, hi, size=(5, 16))
    names = [n for g in ("torso", "left_arm", "right_arm") for n in JOINT_GROUPS[g]]
    frames = [*r1_kinematics.LINK_POSE_FRAMES.values(), *r1_kinematics.CAMERA_FRAMES.values()]
    batch = {n: qs[:, i] for i, n in enumerate(names)}
    for frame in frames:
        pos, rot = frame_poses(frame, batch)
        for t in range(len(qs)):
            for i, n in enumerate(names):
                d.qpos[model.joint(n).qposadr[0]] = qs[t, i]
            mujoco.mj_kinematics(model, d)
            b, s = model.site("base_link").id, model.site(frame).id
            r_base = d.site_xmat[b].reshape(3, 3)
            np.testing.assert_allclose(pos[t], r_base.T @ (d.site_xpos[s] - d.site_xpos[b]), atol=1e-9)
            np.testing.assert_allclose(rot[t], r_base.T @ d.site_xmat[s].reshape(3, 3), atol=1e-9)


def test_quaternions_are_unit_xyzw_and_round_trip(rng):
    import mujoco

    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q)  # MuJoCo's quaternions are (w, x, y, z)
        got = mat_to_quat_xyzw(mat.reshape(3, 3))
        want = np.r_[q[1:], q[0]] * np.sign(q[0])
        np.testing.assert_allclose(got, want, atol=1e-12)


def test_link_poses_are_the_reference_post_processing_layout():
    """post_process.py: {left_eef, right_eef, head} (T, 7) = base-COM position + quaternion (x, y, z, w)."""
    neutral = r1_kinematics.kinematics()["fk_oracles"]["neutral_pose"]["frames"]
    T = 3
    groups = {
        "torso": np.zeros((T, 4)),
        "left_arm": np.tile((*layout.NEUTRAL_LEFT_ARM, 0.0), (T, 1)),
        "right_arm": np.tile(layout.NEUTRAL_RIGHT_ARM, (T, 1)),
    }  # a 7th arm column (as some recordings have) is ignored
    poses = link_poses(groups)
    assert set(poses) == {"left_eef", "right_eef", "head"}
    off = r1_kinematics.base_com_offset()
    for key, frame in r1_kinematics.LINK_POSE_FRAMES.items():
        assert poses[key].shape == (T, 7) and poses[key].dtype == np.float64
        want = np.broadcast_to(np.asarray(neutral[frame]["xyz"]) - off, (T, 3))
        np.testing.assert_allclose(poses[key][:, :3], want, atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(poses[key][:, 3:], axis=1), 1.0)
    # At q = 0 the head point is unrotated: quaternion (0, 0, 0, 1), 0.14087 m lower than in base_link.
    zero = link_poses({g: np.zeros((1, len(n))) for g, n in JOINT_GROUPS.items()})["head"][0]
    np.testing.assert_allclose(zero, [0.03947 + 0.0030503, 3e-6 + 9.6245e-05, 1.574815 - 0.14087, 0, 0, 0, 1],
                               atol=1e-6)  # fmt: skip
    with pytest.raises(ValueError, match=r"left_arm joint positions must be \(T, 6\)"):
        link_poses({**groups, "left_arm": np.zeros((T, 5))})


def test_the_collectors_link_poses_are_the_post_processings(rng):
    """``sim.collect`` reads link poses off the simulator's sites; they equal :func:`link_poses` (the
    reference post-processing's FK) of the same joints, with its quaternion convention."""
    import mujoco

    from brs_jax import sim
    from brs_jax.sim import collect

    env = sim.make("wipe_table")
    d = mujoco.MjData(env.mj_model)
    lo = np.array(layout.TORSO_LOW + layout.ARM_LOW * 2)
    hi = np.array(layout.TORSO_HIGH + layout.ARM_HIGH * 2)
    qs = rng.uniform(lo, hi, size=(3, 16))
    for q in qs:
        d.qpos[env.upper_qadr] = q
        mujoco.mj_kinematics(env.mj_model, d)
        got = collect._link_poses(env, d.site_xpos[None], d.site_xmat[None])
        want = link_poses({"torso": q[None, :4], "left_arm": q[None, 4:10], "right_arm": q[None, 10:]})
        for k in r1_kinematics.LINK_POSE_FRAMES:
            np.testing.assert_allclose(got[k], want[k], atol=1e-6, err_msg=k)  # float32 storage
