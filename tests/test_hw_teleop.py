"""Teleoperation end to end: scripted JoyLo (the emulated servo bus) and Joy-Cons (raw HID reports) drive the
simulated R1 and record an episode, which converts, verifies and trains; and each JoyLo bus fault ends in
the safe state (zero goal currents, base stopped) in the iteration it happens."""

from __future__ import annotations

import os
import struct
import time

import numpy as np
import pytest

from brs_jax import layout
from brs_jax.hw import dynamixel as dxl
from brs_jax.hw.fallback_input import JS_AXIS, JS_BUTTON, JS_EVENT, GamepadDevice, KeyboardDevice
from brs_jax.hw.joycon import AxisCalibration, JoyConDevice, StickCalibration
from brs_jax.hw.joylo import JoyLoArms
from brs_jax.hw.recorder import Recorder
from brs_jax.hw.robot import NEUTRAL, R1Interface, SafetyConfig
from brs_jax.hw.teleop import ENGAGING, FAULT, TRACKING, JoyLoJoyCons, Teleop, build_parser
from tests.hw.hid_reports import FakeJoyConHID, report_0x30
from tests.hw.kinematic_robot import START, KinematicRobot
from tests.hw.servo_emulator import ADDR_GOAL_CURRENT, barrier, make_joylo_emulator

AXIS = AxisCalibration((1950, 2050), (600, 3500))
STICKS = StickCalibration({s: {"horizontal": AXIS, "vertical": AXIS} for s in ("left", "right")})
SIGNS = {"left": (-1, -1, 1, 1, 1, 1), "right": (-1, -1, 1, 1, -1, 1)}
RGBD = (64, 36)  # the simulated ZED images recorded with save_rgbd (small: the session is real time)


class Operator:
    """Scripted hands: JoyLo joint angles on the emulator, Joy-Con reports into the fake HID devices."""

    def __init__(self, emu, hids) -> None:
        self.emu, self.hids, self.t = emu, hids, 0

    def joylo(self, side: str, dq) -> None:
        for j in range(6):
            self.emu.hold_joint((0 if side == "left" else 6) + j, SIGNS[side][j] * dq[j])

    def joycons(
        self, left_buttons=(), right_buttons=(), left_stick=(2000, 2000), right_stick=(2000, 2000)
    ) -> None:
        self.t += 1
        self.hids["left"].push(report_0x30(timer=self.t, buttons=left_buttons, left_stick=left_stick))
        self.hids["right"].push(report_0x30(timer=self.t, buttons=right_buttons, right_stick=right_stick))


def make_station(emu, mode: str = "bilateral"):
    # The emulator shares the GIL with the simulated robot's tick thread: a generous latency (≈ 100 ms
    # timeouts) keeps a loaded machine from faking a lost reply; the fault tests inject real ones.
    bus = dxl.DynamixelBus(emu.port_name, latency_ms=50.0).open()
    joylo = JoyLoArms(bus)
    joylo.connect(mode)
    joylo.calibrate()
    hids = {s: FakeJoyConHID() for s in ("left", "right")}
    devices = {s: JoyConDevice(s, hids[s]).open() for s in ("left", "right")}
    return JoyLoJoyCons(joylo, devices, STICKS, stale_s=5.0), hids, bus


def wait_for_reports(station: JoyLoJoyCons, timer: int) -> None:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if all((x := d.latest()) is not None and x[1].timer == timer for d in station.joycons.values()):
            return
        time.sleep(0.002)
    raise AssertionError("Joy-Con reports did not arrive")


@pytest.fixture(scope="module")
def teleop_session(tmp_path_factory):
    """One scripted session in the simulated R1; yields what a test checks afterwards."""
    from brs_jax.data import keys
    from brs_jax.data.taskspec import task_spec_to_json
    from brs_jax.hw.sim_backend import SimR1Backend

    tmp_path = tmp_path_factory.mktemp("teleop")

    emu = make_joylo_emulator().start()
    for k in range(12):
        emu.hold_joint(k, 0.0)
    robot = station = None
    try:
        # JoyLo first: connecting pings every motor, which must not compete with the simulated robot's
        # camera thread (a ping lost on a loaded machine fails the whole session); everything started is
        # closed below whatever fails, so no render thread outlives the test.
        station, hids, _bus = make_station(emu)
        backend = SimR1Backend("wipe_table", seed=1, rgbd=RGBD)
        robot = R1Interface(backend, SafetyConfig(home_speed=4.0, torso_speed=2.0)).start()
        op = Operator(emu, hids)
        rec = Recorder(
            str(tmp_path / "rec"),
            extra_attrs={keys.ATTR_TASK_SPEC: task_spec_to_json(backend.task_spec)},
            save_rgbd=True,
        )
        teleop = Teleop(robot, station, rec)
        assert robot.wait_homed(60)
        teleop.begin()
        op.joycons()
        wait_for_reports(station, op.t)
        teleop.run(duration=0.1)
        assert teleop.mode == TRACKING  # JoyLo at neutral = the homed robot: engaged at once
        op.joycons(right_buttons=["a"])  # start recording
        wait_for_reports(station, op.t)
        teleop.run(duration=0.05)
        assert rec.status == "recording"
        # 2.5 s of scripted motion: the right arm swings, the waist turns, the (open) left gripper closes.
        t0, n0 = time.monotonic(), teleop.iterations
        while (s := time.monotonic() - t0) < 2.5:
            op.joylo("right", [0.4 * np.sin(2 * s), 0.3 * np.sin(s), 0.3 * np.sin(s), 0.2, 0.0, 0.5 * s])
            op.joycons(right_stick=(3000, 2000), left_buttons=["zl"] if 1.0 < s < 1.2 else ())
            teleop.run(duration=0.02)
        hz = (teleop.iterations - n0) / (time.monotonic() - t0)
        op.joycons(right_buttons=["a"])  # stop
        wait_for_reports(station, op.t)
        teleop.run(duration=0.05)
        op.joycons(right_buttons=["y"])  # save
        wait_for_reports(station, op.t)
        teleop.run(duration=0.05)
        rec.wait(60)
    finally:
        if robot is not None:
            robot.close()
        if station is not None:
            station.close()
        emu.stop()
    from brs_jax.data.convert import convert_recordings

    out = str(tmp_path / "train.hdf5")
    n = convert_recordings(rec.saved, out, task_spec=backend.task_spec, progress=False) if rec.saved else 0
    return {"rec": rec, "hz": hz, "dir": tmp_path, "training_file": out, "converted": n}


def test_scripted_teleop_in_the_simulated_r1_records_an_episode_that_verifies(teleop_session):
    import h5py

    from brs_jax.data import cli as data_cli
    from brs_jax.data import keys, read_attrs, verify_files

    rec, hz, tmp_path = teleop_session["rec"], teleop_session["hz"], teleop_session["dir"]
    assert rec.errors == [] and len(rec.saved) == 1, (rec.errors, rec.message)
    path = rec.saved[0]
    assert os.path.basename(path).startswith("collected_data-") and not any(
        f.endswith(".tmp") for f in os.listdir(tmp_path / "rec")
    )
    attrs = read_attrs(path)
    assert 18 <= attrs["horizon"] <= 26  # 10 Hz over ~2.5 s (a loaded machine may lose a few)
    assert attrs["recording_freq"] == pytest.approx(10.0, rel=0.3)
    assert hz > 20.0  # the loop ran (liveness only, loaded machines are slow; bench_hw.py measures the rate)
    with h5py.File(path) as f:
        right = f[keys.ACTION["right_arm"]][()]
        torso = f[keys.ACTION["torso"]][()]
        grip = f[keys.ACTION["left_gripper"]][()]
        held = f[keys.ACTION["right_gripper"]][()]
        grip_measured = f[keys.gripper_state("left_gripper")][()]
        measured = f[keys.joint_state("right_arm")][()]
        assert f[keys.joint_state("left_arm")].shape == (attrs["horizon"], 6)
        assert f[keys.GOAL].shape == (attrs["horizon"], 3)
        # What the reference's post_process.py adds, and the cameras of save_rgbd (merge_data_files.py).
        assert f[keys.ODOM_BASE_VELOCITY].shape == (attrs["horizon"], 3)
        assert all(f[keys.link_pose(k)].shape == (attrs["horizon"], 7) for k in keys.LINK_POSE_NAMES)
        for cam in keys.CAMERAS:
            rgb, depth = f[keys.rgb_image(cam)], f[keys.depth_image(cam)][()]
            assert rgb.shape == (attrs["horizon"], RGBD[1], RGBD[0], 3) and rgb.dtype == np.uint8
            assert depth.shape == rgb.shape[:3] and depth.dtype == np.float32
            assert np.isfinite(depth).any() and np.nanmin(depth) > 0  # things in range; NaN elsewhere
        assert len(np.unique(f[keys.rgb_image("head")][-1].reshape(-1, 3), axis=0)) > 10  # a picture
    # The action is the operator's command: JoyLo's wrist roll ramp (0.5 rad/s on joint 6, sign +1).
    t = np.arange(len(right)) / attrs["recording_freq"]
    slope = np.polyfit(t, right[:, 5] - NEUTRAL["right_arm"][5], 1)[0]
    assert slope == pytest.approx(0.5, rel=0.25)
    assert np.abs(measured[-1, 5] - right[-1, 5]) < 0.3  # and the simulated arm followed it
    assert torso[-1, 3] < torso[0, 3] - 0.5  # the right stick turned the waist (sign reversed)
    assert grip[0] == 90.0 and grip[-1] == 1.0  # ZL closed the open left gripper (stroke commands, mm)
    assert grip_measured[0] > 85 and grip_measured[-1] < 10  # and the fingers closed
    assert np.all(held == 1.0)  # the right hand kept the sponge
    # Post-process to the training layout, verify, and train a few steps.
    # Post-processed to the training layout (in the fixture: brs_jax.data.convert), both verify.
    out = teleop_session["training_file"]
    assert teleop_session["converted"] == 1
    assert [str(p) for p in verify_files([path, out])] == []  # the recording and the training file
    assert data_cli.main(["verify", out]) == 0  # python -m brs_jax.data verify


def test_the_recorded_episode_trains(teleop_session, tmp_path):
    """A few steps of the training code on the converted recording (the goal-observation model)."""
    import dataclasses

    from brs_jax.data import DataConfig
    from brs_jax.experiment import ExperimentConfig, TrainConfig
    from brs_jax.metrics import CSV_NAME, read_csv
    from brs_jax.train import train
    from tests.fixtures.small_model import SMALL

    path = teleop_session["training_file"]
    assert teleop_session["converted"] == 1
    workdir = tmp_path / "run"
    model = dataclasses.replace(SMALL, obs_modality="goal")
    data = DataConfig(paths=(path,), val_fraction=0.0, progress=False)
    tc = TrainConfig(
        num_steps=2, batch_size=2, log_every=1, val_every=0, checkpoint_every=2, async_checkpoint=False
    )
    result = train(ExperimentConfig(model=model, data=data, train=tc), workdir)
    assert result.step == 2
    losses = [float(r["value"]) for r in read_csv(result.workdir / CSV_NAME) if r["name"] == "train/loss"]
    assert len(losses) == 2 and np.all(np.isfinite(losses))


# --- faults in the loop -------------------------------------------------------------------------------
class BlockedArms(KinematicRobot):
    """A robot whose arms are held by contact: commands are recorded, the joints stay where they are, so
    JoyLo feels a steady bilateral pull."""

    def send(self, command) -> None:
        self.sent.append(command)


@pytest.fixture
def loop_rig():
    emu = make_joylo_emulator().start()
    for k in range(12):
        emu.hold_joint(k, 0.0)
    station, hids, bus = make_station(emu)
    robot = BlockedArms({**START, "left_arm": NEUTRAL["left_arm"], "right_arm": NEUTRAL["right_arm"],
                         "torso": NEUTRAL["torso"]})  # fmt: skip
    r1 = R1Interface(robot).start(thread=False)
    r1.tick()
    teleop = Teleop(r1, station, Recorder("/nonexistent-never-written"))
    teleop.begin()
    op = Operator(emu, hids)
    yield emu, bus, station, robot, r1, teleop, op
    station.close()
    emu.stop()


@pytest.mark.parametrize("fault", ["timeout", "crc", "motor_stops_answering"])
def test_a_bus_fault_stops_base_and_currents_in_the_same_iteration(loop_rig, fault):
    emu, bus, station, robot, r1, teleop, op = loop_rig
    op.joylo("left", [0.1] * 6)  # a little off the robot: non-zero bilateral currents
    op.joycons(left_stick=(2000, 3500), right_buttons=["a"])  # full forward, recording on
    wait_for_reports(station, op.t)
    for _ in range(40):
        teleop.step()
        r1.tick()
    assert teleop.mode == TRACKING and robot.sent[-1].base[0] == pytest.approx(0.3)
    barrier(emu, bus)
    assert any(emu.read_item(i, ADDR_GOAL_CURRENT, 2) for i in range(16))
    {"timeout": lambda: emu.drop_replies(1), "crc": lambda: emu.corrupt_replies(1),
     "motor_stops_answering": lambda: emu.power_off(5)}[fault]()  # fmt: skip
    teleop.step()  # the iteration that meets the fault
    assert teleop.mode == FAULT and "zero goal currents sent" in teleop.fault
    assert r1.tick().base.tolist() == [0.0, 0.0, 0.0]  # the very next robot command
    barrier(emu, bus)
    assert all(emu.read_item(i, ADDR_GOAL_CURRENT, 2) == 0 for i in range(16) if emu.motors[i].powered)
    assert teleop.recorder.status == "paused"
    for _ in range(5):  # the stick is still pushed; the base stays stopped while in fault
        teleop.step()
        assert r1.tick().base.tolist() == [0.0, 0.0, 0.0]
    if fault == "motor_stops_answering":
        emu.power_on(5)
    teleop._last_recover = -np.inf  # the next iteration retries the bus (every recover_every_s)
    teleop.step()
    assert teleop.mode == ENGAGING and teleop.faults == 1
    for _ in range(3):
        teleop.step()
    assert teleop.mode == TRACKING and r1.tick().base[0] == 0.0  # stick still held: the base is not re-armed
    op.joycons()  # released …
    wait_for_reports(station, op.t)
    teleop.step()
    op.joycons(left_stick=(2000, 3500))  # … and pushed again: it moves
    wait_for_reports(station, op.t)
    teleop.step()
    assert r1.tick().base[0] > 0.0


def test_stale_joycons_stop_the_base(loop_rig):
    _emu, _bus, station, _robot, r1, teleop, op = loop_rig
    station.stale_s = 0.05
    op.joycons(left_stick=(2000, 3500))
    wait_for_reports(station, op.t)
    teleop.step()
    r1.tick()
    time.sleep(0.1)  # the Bluetooth link goes silent
    for _ in range(3):
        teleop.step()
    assert r1.tick().base.tolist() == [0.0, 0.0, 0.0]


def test_engaging_waits_until_joylo_matches_the_robot(loop_rig):
    _emu, _bus, station, _robot, _r1, teleop, op = loop_rig
    op.joylo("right", [0.0, 0.0, 0.0, 0.6, 0.0, 0.0])  # 0.6 rad off on joint 4
    op.joycons()
    wait_for_reports(station, op.t)
    teleop.mode = ENGAGING
    teleop.step()
    assert teleop.mode == ENGAGING
    op.joylo("right", [0.0, 0.0, 0.0, 0.1, 0.0, 0.0])
    teleop.step()
    assert teleop.mode == TRACKING


def test_keyboard_fallback_keys_become_joycon_inputs():
    r, w = os.pipe()
    clock = [0.0]
    with open(r, closefd=True) as stream:
        kb = KeyboardDevice(stream, clock=lambda: clock[0])
        kb.reset({"left": NEUTRAL["left_arm"], "right": NEUTRAL["right_arm"]})
        os.write(w, b"w]4==z ")
        inp = kb.poll()
        assert inp.left.stick == (0.0, 1.0) and "zl" in inp.left.buttons and "a" in inp.right.buttons
        assert inp.arms["right"][3] == pytest.approx(NEUTRAL["right_arm"][3] + 0.1)
        clock[0] = 0.2
        held = kb.poll()
        assert held.left.stick == (0.0, 1.0) and "zl" not in held.left.buttons  # held; pressed only once
        clock[0] = 1.0
        assert kb.poll().left.stick == (0.0, 0.0)  # released
        os.write(w, b"q\x1b")
        inp = kb.poll()
        assert inp.left.stick == (-1.0, 0.0) and "left_stick" in inp.left.buttons and inp.quit
    os.close(w)


def test_gamepad_fallback_reads_linux_joystick_events():
    r, w = os.pipe()
    pad = GamepadDevice(fd=r)
    ev = lambda kind, num, val: JS_EVENT.pack(0, val, kind, num)  # noqa: E731
    os.write(w, ev(JS_AXIS, 1, -32767) + ev(JS_AXIS, 3, 32767) + ev(JS_BUTTON, 0, 1) + ev(JS_AXIS, 7, 32767))
    inp = pad.poll()
    assert inp.left.stick == pytest.approx((0.0, 1.0)) and inp.right.stick == pytest.approx((1.0, 0.0))
    assert "a" in inp.right.buttons and "down" in inp.left.buttons and inp.arms is None
    os.close(w)
    pad.close()
    assert struct.calcsize("<IhBB") == 8


def test_help_explains_every_flag():
    text = build_parser().format_help()
    for action in build_parser()._actions:
        if action.option_strings and action.dest != "help":
            assert action.help and len(action.help) > 10, action.dest
    assert "--robot" in text and "{sim,real}" in text
    assert layout.CONTROL_HZ == 100
