"""The teleop loop when the robot's link is poor or the operator needs to stop: joint states without
velocities, no odometry, the software e-stop, and JoyLo's bilateral current loop on its own thread."""

from __future__ import annotations

import dataclasses
import itertools
import logging
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from brs_jax.data import verify_files
from brs_jax.hw import dynamixel as dxl
from brs_jax.hw.joycon import JoyConDevice
from brs_jax.hw.joylo import BilateralLoop, JoyLoArms, JoyLoFault
from brs_jax.hw.recorder import Recorder
from brs_jax.hw.robot import NEUTRAL, JointGroupState, R1Interface, RobotState
from brs_jax.hw.teleop import ENGAGING, ESTOP, FAULT, TRACKING, ArmVelocity, JoyLoJoyCons, Teleop
from tests.hw.hid_reports import FakeJoyConHID
from tests.hw.kinematic_robot import KinematicRobot
from tests.hw.servo_emulator import ADDR_GOAL_CURRENT, barrier, make_joylo_emulator
from tests.test_hw_teleop import STICKS, Operator, make_station, wait_for_reports

ROOT = Path(__file__).resolve().parents[1]
AT_NEUTRAL = {"left_arm": NEUTRAL["left_arm"], "right_arm": NEUTRAL["right_arm"], "torso": NEUTRAL["torso"]}


class NoVelocities(KinematicRobot):
    """HDAS feedback whose JointState carries positions only (``velocity: []``), stamped at 100 Hz; the
    arms are held (by contact), so JoyLo feels a steady pull."""

    def __init__(self, start) -> None:
        super().__init__(start)
        self.stamp = 1000.0

    def send(self, command) -> None:
        self.sent.append(command)
        self.stamp += 0.01

    def state(self) -> RobotState:
        s = super().state()
        joints = {g: JointGroupState(j.position, np.zeros(0), np.zeros(0), 1, self.stamp)
                  for g, j in s.joints.items()}  # fmt: skip
        return dataclasses.replace(s, joints=joints)


class NoOdometry(KinematicRobot):
    """No /camera/odom/sample; a small fused cloud, so that the recording is a complete episode."""

    def state(self) -> RobotState:
        cloud = {"xyz": np.full((16, 3), 0.5, np.float32), "rgb": np.zeros((16, 3), np.uint8), "stamp": 1.0}
        return dataclasses.replace(super().state(), odom=None, pointcloud=cloud)


@pytest.fixture
def station_rig():
    emu = make_joylo_emulator().start()
    for k in range(12):
        emu.hold_joint(k, 0.0)
    station, hids, bus = make_station(emu)
    yield emu, bus, station, hids
    station.close()
    emu.stop()


def _teleop(robot, station, recorder=None) -> tuple[R1Interface, Teleop]:
    r1 = R1Interface(robot).start(thread=False)
    r1.tick()
    teleop = Teleop(r1, station, recorder)
    teleop.begin()
    return r1, teleop


def test_arm_velocity_is_differentiated_from_stamped_positions_when_missing():
    est = ArmVelocity(clock=lambda: 0.0)
    q0 = {"left": np.zeros(6), "right": np.ones(6)}
    joints = lambda t, v: {f"{s}_arm": JointGroupState(q0[s], v, v, 0, t) for s in ("left", "right")}  # noqa: E731
    state = lambda t, v=None: RobotState(joints(t, np.zeros(0) if v is None else v), {}, None, np.zeros(3))  # noqa: E731
    np.testing.assert_array_equal(est(state(10.0), q0)["left"], 0.0)  # one position: no velocity yet
    q1 = {"left": np.full(6, 0.02), "right": np.ones(6)}
    out = est(state(10.01), q1)
    np.testing.assert_allclose(out["left"], 2.0)
    np.testing.assert_allclose(out["right"], 0.0)
    np.testing.assert_allclose(est(state(10.01), q1)["left"], 2.0)  # same message again: held
    assert est.differentiated == {"left", "right"}
    reported = np.arange(6.0)
    assert np.array_equal(ArmVelocity()(state(1.0, reported), q0)["left"], reported)  # as reported


def test_bilateral_teleop_without_joint_velocities_warns_once_and_keeps_damping(station_rig, caplog):
    emu, bus, station, hids = station_rig
    robot = NoVelocities(AT_NEUTRAL)
    r1, teleop = _teleop(robot, station)
    op = Operator(emu, hids)
    op.joylo("left", [0.1] * 6)  # off the robot: non-zero currents
    op.joycons()
    wait_for_reports(station, op.t)
    fed = []  # (stamp, q, q̇) of the left arm as the damping term got them
    feedback = station.feedback

    def spy(inp, q, qd):
        fed.append((robot.state().joints["left_arm"].stamp, q["left"].copy(), qd["left"].copy()))
        feedback(inp, q, qd)

    station.feedback = spy
    with caplog.at_level(logging.WARNING, logger="brs_jax.hw.teleop"):
        for i in range(30):
            teleop.step()  # raised a ValueError on the empty velocity before
            r1.tick()
            if i == 15:  # the held arm is pushed 0.05 rad
                robot.q["left_arm"] = robot.q["left_arm"] + 0.05
    # q̇ = Δq / Δstamp between successive states, held while the stamp does not change.
    for (t0, q0, _), (t1, q1, v1) in itertools.pairwise(fed):
        if t1 > t0:
            np.testing.assert_allclose(v1, (q1 - q0) / (t1 - t0), rtol=1e-9)
    assert max(np.abs(v).max() for _, _, v in fed) >= 0.05 / 0.1  # the push was felt as a velocity
    assert teleop.mode == TRACKING
    said = [m for m in teleop.warnings if "no velocities" in m]
    assert len(said) == 1 and len([r for r in caplog.records if "no velocities" in r.message]) == 1
    barrier(emu, bus)
    assert any(emu.read_item(i, ADDR_GOAL_CURRENT, 2) for i in range(16))


def test_teleop_without_odometry_warns_and_records_zero_base_velocity(tmp_path):
    from brs_jax.data import keys, read_episode
    from brs_jax.data.h5io import list_episodes

    hids = {s: FakeJoyConHID() for s in ("left", "right")}
    station = JoyLoJoyCons(None, {s: JoyConDevice(s, hids[s]).open() for s in hids}, STICKS, stale_s=5.0)
    rec = Recorder(str(tmp_path))
    r1, teleop = _teleop(NoOdometry(AT_NEUTRAL), station, rec)
    assert any("no odometry" in m for m in teleop.warnings)
    op = Operator(None, hids)
    op.joycons(right_buttons=["a"])
    wait_for_reports(station, op.t)
    clock = [0.0]
    teleop._clock = lambda: clock[0]
    for _ in range(25):  # 0.25 s of samples at 10 Hz deadlines
        teleop.step()
        r1.tick()
        clock[0] += 0.01
    for buttons in ([], ["a"], [], ["y"]):  # release A, press it (stop), then Y (save)
        op.joycons(right_buttons=buttons)
        wait_for_reports(station, op.t)
        teleop.step()
    rec.wait(30)
    station.close()
    assert rec.errors == [] and len(rec.saved) == 1
    ep = read_episode(list_episodes(rec.saved[0])[0])
    assert len(ep[keys.ODOM_BASE_VELOCITY]) >= 2
    np.testing.assert_array_equal(ep[keys.ODOM_BASE_VELOCITY], 0.0)
    np.testing.assert_array_equal(ep[keys.ODOM_LINEAR_VELOCITY], 0.0)
    assert [str(p) for p in verify_files(rec.saved)] == []
    assert sum("no odometry" in m for m in teleop.warnings) == 1


def test_estop_button_zeroes_the_base_and_holds_the_arms_in_the_iteration_it_is_seen(station_rig):
    emu, _bus, station, hids = station_rig
    robot = KinematicRobot(AT_NEUTRAL)
    r1, teleop = _teleop(robot, station, Recorder("/nonexistent-never-written"))
    op = Operator(emu, hids)
    op.joycons(left_stick=(2000, 3500), right_buttons=["a"])  # full forward, recording
    wait_for_reports(station, op.t)
    for _ in range(40):
        op.joylo("right", [0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
        teleop.step()
        r1.tick()
    assert teleop.mode == TRACKING and robot.sent[-1].base[0] == pytest.approx(0.3)
    held = robot.sent[-1].joints["right_arm"].copy()
    op.joycons(left_stick=(2000, 3500), right_buttons=["home"])
    wait_for_reports(station, op.t)
    n = len(robot.sent)
    t0 = time.monotonic()
    teleop.step()  # the iteration that sees HOME sends the stop itself, before the next 100 Hz tick
    dt = time.monotonic() - t0
    assert teleop.mode == ESTOP and len(robot.sent) == n + 1
    np.testing.assert_array_equal(robot.sent[-1].base, 0.0)
    np.testing.assert_array_equal(robot.sent[-1].joints["right_arm"], held)
    assert teleop.recorder.status == "paused"
    print(f"e-stop sent {1e3 * dt:.2f} ms after the iteration began")
    for _ in range(20):  # stick still pushed, JoyLo moving on: nothing moves
        op.joylo("right", [0.6, 0.2, 0.0, 0.0, 0.0, 0.0])
        teleop.step()
        cmd = r1.tick()
        assert np.all(cmd.base == 0) and np.array_equal(cmd.joints["right_arm"], held)
    op.joycons(right_buttons=["plus"])  # release
    wait_for_reports(station, op.t)
    teleop.step()
    assert teleop.mode == ENGAGING and not r1.estopped


def test_keyboard_backspace_is_the_estop():
    import os

    from brs_jax.hw.fallback_input import KeyboardDevice
    from brs_jax.hw.joycon_mapping import WholeBodyMapping

    r, w = os.pipe()
    with open(r, closefd=True) as stream:
        kb = KeyboardDevice(stream, clock=lambda: 0.0)
        mapping = WholeBodyMapping()
        os.write(w, b"\x7f")
        inp = kb.poll()
        assert mapping.step(inp.left, inp.right, 0.01).estop
        os.write(w, b"u")
        inp = kb.poll()
        cmd = mapping.step(inp.left, inp.right, 0.01)
        assert cmd.release and not cmd.estop
    os.close(w)


# --- the bilateral current loop on its own thread ------------------------------------------------------
@pytest.fixture
def emulator_process():
    """The emulated JoyLo in its own process (as the real bus: it does not share this process's GIL)."""
    proc = subprocess.Popen([sys.executable, "-m", "tests.hw.servo_emulator"], cwd=ROOT,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    port = proc.stdout.readline().strip()
    yield port
    proc.stdin.close()
    proc.wait(10)


def test_bilateral_loop_runs_on_its_own_thread_faster_than_the_teleop_loop(emulator_process):
    """The current loop is decoupled from the 100 Hz teleop tick: well above it. Its rate on a quiet machine
    (goal >= 400 Hz) is ``benchmarks/bench_hw.py``'s ``bilateral_hz``; a shared 2-core CI box runs the Python
    servo emulator too slowly to hold a 400 Hz bound (152-292 Hz measured at load 3-4), so the test asserts
    twice the teleop rate, which a loop run once per teleop tick cannot reach."""
    bus = dxl.DynamixelBus(emulator_process, latency_ms=50.0).open()  # a loaded box must not fake timeouts
    joylo = JoyLoArms(bus)
    joylo.connect("bilateral")
    joylo.calibrate()
    loop = BilateralLoop(joylo, hz=500.0)
    devices = {s: FakeJoyConHID() for s in ("left", "right")}
    station = JoyLoJoyCons(joylo, {s: JoyConDevice(s, devices[s]).open() for s in devices}, STICKS,
                           loop=loop, stale_s=5.0)  # fmt: skip
    robot = KinematicRobot(AT_NEUTRAL)
    r1 = R1Interface(robot).start()  # the robot's own 100 Hz tick thread
    teleop = Teleop(r1, station)
    try:
        assert r1.wait_homed(30)
        teleop.begin()
        teleop.run(duration=0.3)  # warm up
        n0, t0 = loop.iterations, time.monotonic()
        teleop.run(duration=1.0)  # the 100 Hz teleop loop in this thread, the current loop beside it
        hz = (loop.iterations - n0) / (time.monotonic() - t0)
        status = teleop.status_line()
    finally:
        r1.close()
        station.close()
    print(f"bilateral loop {hz:.0f} Hz, teleop loop {teleop.loop.achieved_hz():.0f} Hz")
    assert teleop.faults == 0 and teleop.mode == TRACKING and "joylo" in status  # the operator sees it
    assert hz >= 2 * teleop.cfg.hz


def test_a_fault_on_the_bilateral_thread_stops_the_base_at_the_next_iteration(station_rig):
    emu, bus, station, hids = station_rig
    station.loop = BilateralLoop(station.joylo, hz=500.0).start()
    robot = KinematicRobot(AT_NEUTRAL)
    r1, teleop = _teleop(robot, station)
    op = Operator(emu, hids)
    op.joylo("left", [0.1] * 6)
    op.joycons(left_stick=(2000, 3500))
    wait_for_reports(station, op.t)
    for _ in range(20):
        teleop.step()
        r1.tick()
        time.sleep(0.005)
    assert teleop.mode == TRACKING and robot.sent[-1].base[0] > 0
    emu.drop_replies(1)
    deadline = time.monotonic() + 5
    while station.loop._thread.error is None and time.monotonic() < deadline:
        time.sleep(0.001)
    assert isinstance(station.loop._thread.error, JoyLoFault)  # currents zeroed on that thread
    teleop.step()
    assert teleop.mode == FAULT and r1.tick().base.tolist() == [0.0, 0.0, 0.0]
    barrier(emu, bus)
    assert all(emu.read_item(i, ADDR_GOAL_CURRENT, 2) == 0 for i in range(16))
    teleop._last_recover = -np.inf
    teleop.step()  # recovery restarts the thread
    assert teleop.mode == ENGAGING and station.loop.latest() is not None
