"""The generated R1 MJCF against the URDF data, the frames, and the 100 Hz controllers (no MJX physics here)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from brs_jax import layout
from brs_jax.normalize import NormStats
from brs_jax.sim import controllers, r1, scene


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return scene.build_model(
        scene.Scene(),
        robot=r1.RobotConfig(),
        physics=scene.PhysicsConfig(),
        colliding_links={},
        model_name="r1",
    )


def _oracle_poses() -> list[tuple[str, dict, dict]]:
    orc = r1.kinematics()["fk_oracles"]
    out = [("zero_pose", {}, {k: v for k, v in orc["zero_pose"].items()})]
    out += [(name, orc[name]["q"], orc[name]["frames"]) for name in ("neutral_pose", "squat_pose")]
    return out


@pytest.mark.parametrize("pose,q,frames", _oracle_poses(), ids=lambda x: x if isinstance(x, str) else "")
def test_forward_kinematics_matches_the_json_oracles(model, pose, q, frames):
    d = mujoco.MjData(model)
    for joint, value in q.items():
        d.qpos[model.joint(joint).qposadr[0]] = value
    mujoco.mj_kinematics(model, d)
    base = model.site("base_link").id
    r_base, p_base = d.site_xmat[base].reshape(3, 3), d.site_xpos[base]
    assert len(frames) >= 9
    for frame, want in frames.items():
        s = model.site(frame).id
        pos = r_base.T @ (d.site_xpos[s] - p_base)  # oracles are in the base_link frame
        rot = r_base.T @ d.site_xmat[s].reshape(3, 3)
        np.testing.assert_allclose(pos, want["xyz"], atol=1e-6, err_msg=f"{pose}: {frame} position")
        # The oracle rotations are printed with 7 decimals.
        np.testing.assert_allclose(rot, want["R"], atol=2e-6, err_msg=f"{pose}: {frame} rotation")


def test_mjcf_keeps_the_urdf_joints_limits_and_masses(model):
    kin = r1.kinematics()
    for j in kin["joints"]:
        if j["type"] not in ("revolute", "prismatic") or j["name"] in r1.SWERVE_JOINTS:
            continue
        jid = model.joint(j["name"]).id
        np.testing.assert_allclose(model.jnt_range[jid], (j["limit"]["lower"], j["limit"]["upper"]))
        np.testing.assert_allclose(model.jnt_axis[jid], j["axis"], atol=1e-12)
    for n in r1.SWERVE_JOINTS:
        with pytest.raises(KeyError):
            model.joint(n)
    total = sum(ln["mass"] or 0.0 for ln in kin["links"])
    assert model.body_subtreemass[model.body("base_link").id] == pytest.approx(total, rel=1e-9)
    assert model.body_mass[model.body("torso_link1").id] == pytest.approx(
        10.0
    )  # own inertial, not from geoms
    # Planar base + torso 4 + arms 12 + fingers 4, and one servo per DoF in ACTUATOR_ORDER.
    assert model.nv == 23 and model.nu == 23
    assert [model.actuator(i).name for i in range(model.nu)] == list(r1.ACTUATOR_ORDER)
    np.testing.assert_allclose(model.actuator_gainprm[3 + 4 : 3 + 10, 0], layout.ARM_KP)
    np.testing.assert_allclose(-model.actuator_biasprm[3 + 4 : 3 + 10, 2], layout.ARM_KD)


def test_base_com_frame_is_the_recorded_data_frame(model):
    """hardware_spec d: at q = 0 the head camera is at z 1.6096 in base_link and 1.4687 in the base-COM frame."""
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    base = model.site("base_link").id
    head = model.site(r1.HEAD_CAMERA).id
    p_link = d.site_xmat[base].reshape(3, 3).T @ (d.site_xpos[head] - d.site_xpos[base])
    p_com = r1.to_base_com(p_link)
    assert p_link[2] == pytest.approx(1.6096, abs=1e-4)
    assert p_com[2] == pytest.approx(1.4687, abs=1e-4)
    assert p_com[0] - p_link[0] == pytest.approx(0.0030503)
    # The floor is 0.04165 m below base_link, so at z = -0.18252 in the base-COM frame.
    assert r1.ground_z() - r1.base_com_offset()[2] == pytest.approx(-0.18252, abs=1e-5)


def test_controllers_respect_velocity_acceleration_and_joint_limits():
    stats = NormStats.reference(layout.REFERENCE_TASKS["put_items_onto_shelves"])
    action = jnp.concatenate([jnp.array([1.0, -1.0, 1.0]), jnp.full(18, 3.0)])  # far beyond every range
    cmd = controllers.command_from_action(action, stats, close_stroke=0.5)
    np.testing.assert_allclose(cmd.base_velocity, [0.3, -0.3, 0.4], atol=1e-6)  # R1Interface clip
    state = controllers.init_controller(jnp.zeros(3), jnp.zeros(16), jnp.zeros(4))
    rc = r1.RobotConfig()
    kp, kv = jnp.array(rc.base_kp), jnp.array(rc.base_kv)
    step = controllers.upper_step(rc.max_joint_velocity)
    tick = jax.jit(controllers.tick)
    vels, uppers = [], []
    for _ in range(150):  # the tracker moves 2.5-3 rad/s at most: 1.5 s to reach any target
        state, ctrl = tick(state, cmd, kp, kv, step)
        vels.append(np.asarray(state.base_velocity))
        uppers.append(np.asarray(state.upper))
    vels, uppers = np.array(vels), np.array(uppers)
    dv = np.abs(np.diff(vels, axis=0, prepend=0.0))
    assert np.all(dv <= np.array(layout.BASE_ACC_LIMIT) * controllers.TICK + 1e-6)
    np.testing.assert_allclose(vels[-1], [0.3, -0.3, 0.4], atol=1e-6)  # reached after the ramp
    assert np.all(np.abs(np.diff(uppers, axis=0)) <= step + 1e-6)
    np.testing.assert_allclose(step, [0.025] * 4 + [0.03] * 12, atol=1e-7)
    assert np.all(uppers[-1] <= controllers.UPPER_HIGH + 1e-6)
    np.testing.assert_allclose(uppers[-1], controllers.UPPER_HIGH, atol=1e-6)  # clipped to the joint range
    np.testing.assert_allclose(ctrl[-4:], 0.5 / 2000.0, atol=1e-7)  # both grippers closing to 0.5 mm


def test_zero_deadband_commands():
    stats = NormStats.reference(layout.REFERENCE_TASKS["put_items_onto_shelves"])
    tiny = jnp.zeros(21).at[0].set(0.02).at[2].set(0.1)  # 0.006 m/s and 0.04 rad/s: below the deadband
    cmd = controllers.command_from_action(tiny, stats, close_stroke=0.5)
    np.testing.assert_allclose(cmd.base_velocity, 0.0)
