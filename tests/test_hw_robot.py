"""The R1 interface's safety layer (homing, rate limits, joint limits, base ramp, watchdog, link loss) on a
kinematic test robot that follows its commands exactly, ticked by hand with a fake clock."""

from __future__ import annotations

import time

import numpy as np
import pytest

from brs_jax import command, layout
from brs_jax.hw.robot import (
    NEUTRAL,
    Command,
    R1Interface,
    SafetyConfig,
    gripper_stroke,
    rate_limit,
    start_for_deployment,
)
from brs_jax.normalize import NormStats
from tests.hw.kinematic_robot import START, Clock, KinematicRobot


def make(safety: SafetyConfig | None = None, **start) -> tuple[R1Interface, KinematicRobot, Clock]:
    robot, clock = KinematicRobot(START), Clock()
    r1 = R1Interface(robot, safety or SafetyConfig(), clock=clock).start(thread=False, **start)
    return r1, robot, clock


def run(r1: R1Interface, clock: Clock, n: int, control: dict | None = None) -> list[Command]:
    out = []
    for _ in range(n):
        if control is not None:
            r1.control(**control)
        clock.t += r1.dt
        out.append(r1.tick())
    return out


def home(r1: R1Interface, clock: Clock) -> int:
    n = 0
    while not r1.homed:
        run(r1, clock, 1)
        n += 1
        assert n < 10_000
    return n


def test_rate_limit_bounds_speed_and_lands_on_the_goal():
    pos, vel, dt = np.zeros(2), np.zeros(2), 0.01
    goal = np.array([1.0, -0.2])
    traj = []
    for _ in range(300):
        pos, vel = rate_limit(pos, vel, goal, speed=2.0, accel=10.0, dt=dt)
        traj.append(pos.copy())
    traj = np.array(traj)
    steps = np.diff(np.vstack([np.zeros(2), traj]), axis=0)
    assert np.all(np.abs(steps) <= 2.0 * dt + 1e-12)
    accel = np.abs(np.diff(steps, axis=0)) / dt / dt
    # |a| ≤ 10 rad/s² except on the arrival tick (landing exactly on the goal), where it stays ≤ 2×.
    for j in range(2):
        arrival = np.flatnonzero(steps[:, j])[-1] - 1
        assert np.all(np.delete(accel[:, j], arrival) <= 10.0 + 1e-6)
        assert accel[arrival, j] <= 20.0 + 1e-6
    assert np.all(traj[:, 0] <= 1.0) and np.all(traj[:, 1] >= -0.2)  # no overshoot
    np.testing.assert_array_equal(traj[-1], goal)
    # 1 rad at 2 rad/s with 10 rad/s² ramps: 0.5 s + 0.2 s.
    arrival = np.argmax(traj[:, 0] == 1.0) * dt
    assert 0.65 <= arrival <= 0.75


def test_gripper_command_maps_to_stroke():
    cfg = SafetyConfig()
    assert gripper_stroke(1.0, cfg) == 1.0 and gripper_stroke(0.0, cfg) == 90.0
    assert gripper_stroke(0.1, cfg) == pytest.approx(81.1)  # the original's toggle value
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        gripper_stroke(1.2, cfg)


def test_base_deadband_and_clip():
    out = command.base_command(np.array([0.005, -0.9, 0.04]), SafetyConfig().limits)
    np.testing.assert_allclose(out, [0.0, -0.3, 0.0])


def test_one_open_stroke_for_the_simulator_and_the_robot():
    """The reference's GalaxeaR1Gripper opens to 90 mm in every teleop and rollout script."""
    from brs_jax.sim import controllers

    spec = layout.REFERENCE_TASKS["put_items_onto_shelves"]
    stats = NormStats.reference(spec)
    action = np.zeros(21, np.float32)
    action[layout.ACTION_SLICES["left_gripper"]] = -1.0  # open
    action[layout.ACTION_SLICES["right_gripper"]] = 1.0  # close
    sim = controllers.command_from_action(action, stats, spec.gripper_close_stroke)
    host = command.robot_command(stats.unnormalize_actions(action), SafetyConfig.for_task(spec).limits)
    np.testing.assert_array_equal(np.asarray(sim.gripper_stroke), [90.0, 0.5])
    assert float(host["left_gripper"][0]) == 90.0 and float(host["right_gripper"][0]) == 0.5


@pytest.mark.parametrize("task", sorted(layout.REFERENCE_TASKS))
def test_deploy_settings_are_the_reference_rollouts(task):
    """brs-algo main/rollout/<task>: base actions un-normalised with MOBILE_BASE_VEL_ACTION_MIN/MAX and
    clipped to MAX (mobile_base_cmd_limit), GRIPPER_CLOSE_STROKE per task."""
    rollout = {  # (MOBILE_BASE_VEL_ACTION_MAX, GRIPPER_CLOSE_STROKE) of each task's common.py
        "clean_house_after_a_wild_party": ((0.3, 0.3, 0.3), 1.0),
        "clean_the_toilet": ((0.17, 0.15, 0.2), 1.0),
        "lay_clothes_out": ((0.25, 0.25, 0.3), 0.5),
        "put_items_onto_shelves": ((0.1, 0.15, 0.3), 0.5),
        "take_trash_outside": ((0.35, 0.35, 0.3), 0.5),
    }
    spec = layout.REFERENCE_TASKS[task]
    vmax, close = rollout[task]
    limits = SafetyConfig.for_task(spec).limits
    assert limits.base_limit == vmax and limits.gripper_close_stroke == close
    # A served policy's base action (un-normalised with the training range) → the rollout's un-normalisation.
    y = np.array([0.8, -0.5, 0.6], np.float32)  # normalised base action, above the deadband
    train = NormStats.reference(spec).unnormalize_actions(np.r_[y, np.zeros(18, np.float32)])["mobile_base"]
    deploy = NormStats.reference(spec, deploy=True).unnormalize_actions(np.r_[y, np.zeros(18, np.float32)])
    np.testing.assert_allclose(command.base_command(train, limits), deploy["mobile_base"], rtol=1e-6)
    np.testing.assert_allclose(
        command.base_command(np.array([1.0, -1.0, 1.0]), limits), np.multiply(vmax, [1, -1, 1])
    )
    # The start pose, as INITIAL_QPOS.
    assert set(spec.start_pose) == {"torso", "left_arm", "right_arm"}


def test_task_spec_start_pose_does_not_change_equality_or_normalisation():
    import dataclasses

    spec = layout.REFERENCE_TASKS["clean_the_toilet"]
    bare = dataclasses.replace(spec, start_torso=None, start_left_arm=None, start_right_arm=None)
    assert bare == spec and hash(bare) == hash(spec)  # files written before the field still resolve
    assert NormStats.reference(bare).to_dict() == NormStats.reference(spec).to_dict()
    with pytest.raises(ValueError, match="all of"):
        dataclasses.replace(bare, start_torso=(0.0,) * 4)


def test_start_pose_is_homed_to_slowly_with_the_grippers():
    spec = layout.REFERENCE_TASKS["put_items_onto_shelves"]
    r1, robot, clock = make(SafetyConfig.for_task(spec), pose=spec.start_pose, gripper=0.1)
    home(r1, clock)
    seq = np.array([c.joints["left_arm"] for c in robot.sent])
    assert np.max(np.abs(np.diff(seq, axis=0))) <= 0.3 * r1.dt + 1e-12
    for g, q in spec.start_pose.items():
        np.testing.assert_allclose(robot.q[g], q, atol=1e-3)
    # The reference's reset command: closedness 0.1 with the task's close stroke.
    assert robot.sent[-1].gripper_strokes["left"] == pytest.approx(0.5 + 0.9 * (90.0 - 0.5))
    with pytest.raises(ValueError, match="outside the joint limits"):
        make(pose={"torso": [0.0, 0.0, 0.0, 9.0]})


def test_estop_zeroes_the_base_and_holds_the_arms_within_the_call():
    r1, robot, clock = make()
    home(r1, clock)
    wish = NEUTRAL["left_arm"] + 0.8
    moving = {"arm_cmd": {"left": wish}, "base_cmd": [0.3, 0.2, 0.0]}
    before = run(r1, clock, 20, moving)[-1]
    assert before.base[0] > 0 and not np.allclose(before.joints["left_arm"], wish)
    n = len(robot.sent)
    stop = r1.estop()  # sent from this call, not at the next tick
    assert len(robot.sent) == n + 1 and robot.sent[-1] is stop
    np.testing.assert_array_equal(stop.base, 0.0)
    np.testing.assert_array_equal(stop.joints["left_arm"], before.joints["left_arm"])
    # Latched: further commands are ignored, the arms stay, the base stays stopped.
    after = run(r1, clock, 30, moving)
    assert all(np.all(c.base == 0) for c in after)
    assert all(np.array_equal(c.joints["left_arm"], before.joints["left_arm"]) for c in after)
    r1.release_estop()
    assert np.all(run(r1, clock, 1, moving)[0].base == 0)  # the base needs its zero command first
    run(r1, clock, 1, {"base_cmd": [0.0, 0.0, 0.0]})
    assert run(r1, clock, 1, moving)[0].base[0] > 0


def test_homing_moves_slowly_to_neutral_and_ignores_commands():
    r1, robot, clock = make()
    bad = {"arm_cmd": {"left": np.zeros(6)}, "base_cmd": [0.3, 0, 0]}
    cmds = run(r1, clock, 20, bad)
    assert all(np.all(c.base == 0) for c in cmds)
    n = home(r1, clock)
    seq = np.array([c.joints["left_arm"] for c in robot.sent])
    assert np.max(np.abs(np.diff(seq, axis=0))) <= 0.3 * r1.dt + 1e-12  # home_speed
    for g in ("left_arm", "right_arm", "torso"):
        np.testing.assert_allclose(robot.q[g], NEUTRAL[g], atol=1e-3)
    longest = max(np.max(np.abs(NEUTRAL[g] - START[g])) for g in START)
    assert (n + 20) * r1.dt >= longest / 0.3  # it really was slow


def test_tracking_is_rate_limited_and_clipped_to_joint_limits():
    r1, _robot, clock = make()
    home(r1, clock)
    wish = NEUTRAL["left_arm"].copy()
    wish[0] = 3.5  # beyond the 2.8798 limit
    action = r1.control(arm_cmd={"left": wish})
    assert action["left_arm"][0] == layout.ARM_HIGH[0] and r1.clipped_commands == 1
    seq = np.array([c.joints["left_arm"][0] for c in run(r1, clock, 200, {"arm_cmd": {"left": wish}})])
    assert np.max(np.diff(seq)) <= 2.0 * r1.dt + 1e-12
    assert seq[-1] == layout.ARM_HIGH[0] and np.all(seq <= layout.ARM_HIGH[0])


def test_base_ramps_and_watchdog_stops_it_until_rearmed():
    r1, _robot, clock = make()
    home(r1, clock)
    fwd = {"base_cmd": [0.3, 0.0, 0.0]}
    vx = [c.base[0] for c in run(r1, clock, 30, fwd)]
    assert vx[0] == pytest.approx(2.5 * r1.dt) and vx[-1] == pytest.approx(0.3)  # 2.5 m/s² ramp
    # Commands stop: within the watchdog time the base is stopped at once.
    cmds = run(r1, clock, 30)
    stopped = [i for i, c in enumerate(cmds) if c.base[0] == 0.0]
    assert stopped and stopped[0] * r1.dt <= 0.25 + r1.dt and r1.watchdog_trips == 1
    assert cmds[stopped[0] - 1].base[0] == pytest.approx(0.3)  # no ramp down: immediate stop
    # A stick still held does not restart it; a zero command re-arms.
    assert all(c.base[0] == 0 for c in run(r1, clock, 10, fwd))
    run(r1, clock, 1, {"base_cmd": [0.0, 0.0, 0.0]})
    assert run(r1, clock, 1, fwd)[0].base[0] > 0


def test_link_loss_stops_the_base():
    r1, robot, clock = make()
    home(r1, clock)
    run(r1, clock, 30, {"base_cmd": [0.0, 0.3, 0.0]})
    robot.connected = False
    assert run(r1, clock, 1, {"base_cmd": [0.0, 0.3, 0.0]})[0].base[1] == 0.0
    assert r1.link_losses == 1


def test_commands_are_validated():
    r1, _, _ = make()
    with pytest.raises(ValueError, match=r"arm_cmd\['left'\] must have 6"):
        r1.control(arm_cmd={"left": np.zeros(5)})
    with pytest.raises(ValueError, match="torso_cmd has non-finite"):
        r1.control(torso_cmd=[0, 0, np.nan, 0])
    with pytest.raises(ValueError, match="gripper"):
        r1.control(gripper_cmd={"left": -0.1})


def test_recorded_action_is_the_command_not_an_interpolation_step():
    r1, _robot, clock = make()
    home(r1, clock)
    wish = NEUTRAL["right_arm"] + np.array([0.5, -0.5, 0.5, 0.5, 0.5, 0.5])
    action = r1.control(arm_cmd={"right": wish}, gripper_cmd={"left": 1.0}, base_cmd=[0.2, 0, 0])
    np.testing.assert_allclose(action["right_arm"], wish)
    assert action["left_gripper"] == 1.0 and action["right_gripper"] == 90.0
    np.testing.assert_allclose(action["mobile_base"], [0.2, 0, 0])
    assert not np.allclose(run(r1, clock, 1)[0].joints["right_arm"], wish)  # the robot is still on its way


def test_background_ticking_and_close():
    robot = KinematicRobot(START)
    r1 = R1Interface(robot).start()
    try:
        deadline = time.monotonic() + 10
        while len(robot.sent) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(robot.sent) >= 20 and r1.tick_error is None
    finally:
        r1.close()
    assert robot.closed and np.all(robot.sent[-1].base == 0)
    n = len(robot.sent)
    time.sleep(0.05)
    assert len(robot.sent) == n  # no tick after close


def test_deployment_start_waits_for_the_operator_then_homes_to_the_start_pose():
    spec = layout.REFERENCE_TASKS["lay_clothes_out"]
    robot = KinematicRobot(START)
    r1 = R1Interface(robot, SafetyConfig.for_task(spec, home_speed=4.0, torso_speed=2.0))
    prompts: list[tuple[str, int]] = []
    try:
        start_for_deployment(r1, spec, confirm=lambda p: prompts.append((p, len(robot.sent))), timeout_s=30)
    finally:
        r1.close()
    (first, sent_before), (second, sent_after) = prompts
    assert "start pose" in first and sent_before == 0  # nothing moved before the operator confirmed
    assert "start the policy" in second and sent_after > 0 and r1.homed
    for g, q in spec.start_pose.items():
        np.testing.assert_allclose(robot.q[g], q, atol=1e-3)
    assert robot.sent[-1].gripper_strokes["left"] == pytest.approx(0.5 + 0.9 * (90.0 - 0.5))
    # Scripted (--yes): no prompt at all; a task without a start pose homes to neutral, grippers as they are.
    robot = KinematicRobot(START)
    r1 = R1Interface(robot, SafetyConfig(home_speed=4.0, torso_speed=2.0))
    try:
        start_for_deployment(r1, layout.TaskSpec((0, 1), (0, 1), (0, 1)), confirm=None, timeout_s=30)
    finally:
        r1.close()
    assert r1.homed and robot.sent[-1].gripper_strokes["left"] == 90.0  # KinematicRobot's measured stroke
    np.testing.assert_allclose(robot.q["torso"], NEUTRAL["torso"], atol=1e-3)


def test_client_cli_takes_the_deployment_settings_of_a_reference_task():
    from brs_jax import client

    help_text = client.build_parser().format_help()
    assert "--yes" in help_text and "REFERENCE_TASKS" in help_text
    with pytest.raises(SystemExit, match="not a reference task"):  # before any connection is tried
        client.main(["--robot", "real", "--task", "wipe_table", "--yes"])
