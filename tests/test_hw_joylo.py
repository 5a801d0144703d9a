"""JoyLo on the emulated bus: mapping and signs, coupled pairs, calibration across wraps and restarts,
the bilateral law's currents, joint-limit excursions and bus faults."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from brs_jax import layout
from brs_jax.hw import dynamixel as dxl
from brs_jax.hw.joylo import CalibrationError, JoyLoArms, JoyLoCalibration, JoyLoConfig, JoyLoFault
from tests.hw.servo_emulator import (
    ADDR_DRIVE_MODE,
    ADDR_GOAL_CURRENT,
    ADDR_OPERATING_MODE,
    ADDR_PRESENT_POSITION,
    ADDR_TORQUE_ENABLE,
    barrier,
    make_joylo_emulator,
)

LATENCY_MS = 50.0
# The spec's table (hardware_spec.md a), restated here as the oracle.
SIGNS = {"left": (-1, -1, 1, 1, 1, 1), "right": (-1, -1, 1, 1, -1, 1)}
RESET = {"left": (1.56, 2.94, -2.54, 0, 0, 0), "right": (-1.56, 2.94, -2.54, 0, 0, 0)}
MASTER = {"left": (0, 2, 4, 5, 6, 7), "right": (8, 10, 12, 13, 14, 15)}
SLAVE_OF = {1: 0, 3: 2, 9: 8, 11: 10}
TPR = 2048 / math.pi
VEL_UNIT = 0.229 * 2 * math.pi / 60


def joint_index(side: str, j: int) -> int:
    return (0 if side == "left" else 6) + j


def hold_r1_pose(emu, side: str, q) -> None:
    """Hold JoyLo so that it maps to the R1 arm pose ``q`` (joint angle = sign·(q − q_reset))."""
    for j in range(6):
        emu.hold_joint(joint_index(side, j), SIGNS[side][j] * (q[j] - RESET[side][j]))


@pytest.fixture
def rig(tmp_path):
    emu = make_joylo_emulator().start()
    for k in range(12):
        emu.hold_joint(k, 0.0)  # the operator holds JoyLo in the neutral pose
    bus = dxl.DynamixelBus(emu.port_name, latency_ms=LATENCY_MS).open()
    arms = JoyLoArms(bus, JoyLoConfig())
    yield emu, bus, arms
    bus.close()
    emu.stop()


def test_ids_and_coupled_pairs_follow_the_spec():
    cfg = JoyLoConfig()
    assert cfg.ids() == list(range(16))
    assert cfg.masters("left") == list(MASTER["left"]) and cfg.masters("right") == list(MASTER["right"])
    assert cfg.slaves("left") == [1, 3] and cfg.slaves("right") == [9, 11]
    assert cfg.left_signs == SIGNS["left"] and cfg.right_signs == SIGNS["right"]
    assert cfg.left_reset == layout.NEUTRAL_LEFT_ARM == RESET["left"]


def test_connect_configures_modes_and_drive_directions(rig):
    emu, _bus, arms = rig
    arms.connect("bilateral")
    for i in range(16):
        assert emu.read_item(i, ADDR_DRIVE_MODE, 1) == (1 if i in SLAVE_OF else 0)
        assert emu.read_item(i, ADDR_OPERATING_MODE, 1) == 0
        assert emu.read_item(i, ADDR_TORQUE_ENABLE, 1) == 1
        assert emu.read_item(i, ADDR_GOAL_CURRENT, 2) == 0
    arms.connect("passive")
    assert all(emu.read_item(i, ADDR_TORQUE_ENABLE, 1) == 0 for i in range(16))
    assert all(emu.read_item(i, ADDR_OPERATING_MODE, 1) == 3 for i in range(16))


def test_missing_motor_is_named(rig):
    emu, _bus, arms = rig
    emu.power_off(13)
    with pytest.raises(JoyLoFault, match=r"\[13\]"):
        arms.connect("passive")


def test_neutral_pose_maps_to_reset_and_signs_follow_the_spec(rig):
    emu, _bus, arms = rig
    arms.connect("passive")
    arms.calibrate()
    r = arms.read()
    for side in ("left", "right"):
        np.testing.assert_allclose(r.q[side], RESET[side], atol=1e-12)
    # Turn each master shaft +0.2 rad: the R1 joint moves by sign·0.2.
    for side in ("left", "right"):
        for j in range(6):
            emu.hold_joint(joint_index(side, j), 0.2)
    r = arms.read()
    for side in ("left", "right"):
        expect = np.asarray(RESET[side]) + 0.2 * np.asarray(SIGNS[side])
        np.testing.assert_allclose(r.q[side], expect, atol=1.0 / TPR)


def test_slaves_in_reverse_drive_mode_read_like_their_masters(rig):
    emu, _bus, arms = rig
    arms.connect("passive")
    before = {i: emu.read_item(i, ADDR_PRESENT_POSITION, 4) for i in (0, 1, 8, 9)}
    emu.hold_joint(0, 0.3)
    emu.hold_joint(6, -0.3)
    for master, slave in ((0, 1), (8, 9)):
        dm = emu.read_item(master, ADDR_PRESENT_POSITION, 4) - before[master]
        ds = emu.read_item(slave, ADDR_PRESENT_POSITION, 4) - before[slave]
        assert dm == ds != 0


def test_calibration_survives_encoder_wrap_power_cycle_torque_toggle_and_restart(tmp_path):
    # Left joint4's horn re-assembled so that the shaft reads 100 ticks at neutral: its range crosses 0/4096.
    emu = make_joylo_emulator(neutral_shaft={5: 100}).start()
    path = str(tmp_path / "joylo_calibration.json")
    try:
        for k in range(12):
            emu.hold_joint(k, 0.0)
        # A motor that counted a turn in an earlier session: multi-turn Present Position 4096 too high.
        emu.motors[13].turn_offset += 4096
        bus = dxl.DynamixelBus(emu.port_name, latency_ms=LATENCY_MS).open()
        arms = JoyLoArms(bus)
        arms.connect("passive")
        cal = arms.calibrate()
        assert cal.zero_ticks[5] == 100 and cal.zero_ticks[13] == 2048
        cal.save(path)
        q_left = np.array([1.56, 2.94, -2.54, -0.5, 0.3, 0.0])  # joint4 at −0.5 rad: shaft wrapped below 0
        q_right = np.array([-1.2, 2.5, -2.0, 1.0, -0.4, 0.7])
        hold_r1_pose(emu, "left", q_left)
        hold_r1_pose(emu, "right", q_right)

        def check(a: JoyLoArms) -> None:
            r = a.read()
            np.testing.assert_allclose(r.q["left"], q_left, atol=1.5 / TPR)
            np.testing.assert_allclose(r.q["right"], q_right, atol=1.5 / TPR)

        check(arms)
        assert emu.read_item(5, ADDR_PRESENT_POSITION, 4) < 0  # multi-turn reading
        # Power cycle: Present Position comes back within one turn (100 − 326 + 4096).
        emu.power_off(5)
        with pytest.raises(JoyLoFault):
            arms.read()
        emu.power_on(5)
        assert 0 <= emu.read_item(5, ADDR_PRESENT_POSITION, 4) < 4096
        arms.recover()
        check(arms)
        # Torque on in position mode re-wraps every motor into one turn (motor 13 loses its extra turn).
        bus.set_torque(range(16), True)
        bus.set_torque(range(16), False)
        check(arms)
        bus.close()
        # Restart: a new process loads the file.
        bus2 = dxl.DynamixelBus(emu.port_name, latency_ms=LATENCY_MS).open()
        arms2 = JoyLoArms(bus2, calibration=JoyLoCalibration.load(path))
        arms2.connect("passive")
        check(arms2)
        bus2.close()
    finally:
        emu.stop()


def test_tracking_never_jumps_across_a_turn_during_a_long_excursion(rig):
    emu, _bus, arms = rig
    arms.connect("passive")
    arms.calibrate()
    arms.read()
    # Left joint1 swung 5 rad: past its limit and past the unwrap window (centre + half a turn = 4.7 rad).
    for a in np.linspace(0, 5.0, 60):
        emu.hold_joint(0, a)
        r = arms.read()
    assert r.q["left"][0] == pytest.approx(1.56 - 5.0, abs=2 / TPR)
    assert r.excursion("left")[0] and r.command("left")[0] == layout.ARM_LOW[0]


def test_calibration_file_errors_say_how_to_fix(tmp_path):
    with pytest.raises(CalibrationError, match="--calibrate-joylo"):
        JoyLoCalibration.load(str(tmp_path / "none.json"))
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "brs_jax.joylo_calibration", "zero_ticks": {"0": 5000}}')
    with pytest.raises(CalibrationError, match=r"\[0, 4096\)"):
        JoyLoCalibration.load(str(bad))
    with pytest.raises(CalibrationError, match="no zero for motor ids"):
        JoyLoCalibration({0: 1}).zeros([0, 2])


def expected_currents(emu, cal, q_robot, qd_robot, limits):
    """The paper's law in raw motor units from the emulator's registers: I = Kp·(t_goal − t) + Kd·(v_goal − v),
    clipped to each motor's limit; a slave gets its master's current."""
    out = {}
    for side in ("left", "right"):
        for j, m in enumerate(MASTER[side]):
            s = SIGNS[side][j]
            t = emu.read_item(m, ADDR_PRESENT_POSITION, 4)
            v = emu.read_item(m, 128, 4)
            t_goal = cal.zero_ticks[m] + s * (q_robot[side][j] - RESET[side][j]) * TPR
            v_goal = s * qd_robot[side][j] / VEL_UNIT
            out[m] = math.trunc(max(-limits[m], min(limits[m], 0.5 * (t_goal - t) + 0.01 * (v_goal - v))))
    for slave, master in SLAVE_OF.items():
        out[slave] = max(-limits[slave], min(limits[slave], out[master]))
    return out


@pytest.mark.parametrize("cap", [None, 300])
def test_bilateral_currents_follow_the_law_with_gains_and_clipping(rig, cap):
    emu, bus, arms = rig
    arms.cfg = JoyLoConfig(current_limit_ma=cap)
    emu.motors[5].set(38, 2, 500)  # one motor configured (Current Limit, EEPROM) below the default 1750
    limits = {i: min(500 if i == 5 else 1750, cap or 1750) for i in range(16)}
    arms.connect("bilateral")
    arms.calibrate()
    q_l = np.array([1.3, 2.7, -2.3, 0.4, -0.2, 0.1])
    q_r = np.array([-1.4, 3.0, -2.6, -0.3, 0.25, -0.5])
    hold_r1_pose(emu, "left", q_l)
    hold_r1_pose(emu, "right", q_r)
    # The robot: small and large errors (the large ones saturate), with velocities.
    q_robot = {"left": q_l + np.array([0.05, -0.4, 1e-3, 3.0, -0.02, 0.0]),
               "right": q_r + np.array([-0.01, 0.2, -0.08, 0.0, 0.6, -2.0])}  # fmt: skip
    qd_robot = {
        "left": np.array([0.5, 0.0, -1.0, 0.0, 2.0, 0.0]),
        "right": np.array([0.0, -0.7, 0.0, 1.5, 0.0, 0.0]),
    }
    r = arms.read()
    got = arms.apply_bilateral(r, q_robot, qd_robot)
    barrier(emu, bus)
    want = expected_currents(emu, arms.calibration, q_robot, qd_robot, limits)
    for i in range(16):
        assert emu.read_item(i, ADDR_GOAL_CURRENT, 2) == got[i]
        assert abs(got[i] - want[i]) <= 1, (i, got[i], want[i])
    assert abs(got[5]) == limits[5]  # left joint4's 3 rad error (977 mA unclipped) saturates
    assert sorted(abs(got))[0] < 20  # and a nearly aligned joint gets a small current


def test_bilateral_mode_pulls_joylo_toward_the_robot(rig):
    emu, _bus, arms = rig
    arms.connect("bilateral")
    arms.calibrate()
    emu.release_joint(0)  # operator lets go of left joint1 (a coupled pair)
    q_robot = {
        "left": np.array(RESET["left"]) + np.array([-0.3, 0, 0, 0, 0, 0]),
        "right": np.array(RESET["right"]),
    }
    zero = {"left": np.zeros(6), "right": np.zeros(6)}
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        r = arms.read()
        if abs(r.q["left"][0] - q_robot["left"][0]) < 0.08:
            break
        arms.apply_bilateral(r, q_robot, zero)
        time.sleep(0.005)
    assert abs(r.q["left"][0] - q_robot["left"][0]) < 0.08
    assert r.q["left"][0] < RESET["left"][0] - 0.2


def test_joint_limit_excursion_clamps_and_the_loop_lives_on(rig):
    emu, _bus, arms = rig
    arms.connect("bilateral")
    arms.calibrate()
    # Right joint5 pushed 0.3 rad past its upper limit (sign −1: shaft negative).
    q = np.array(RESET["right"], float)
    q[4] = layout.ARM_HIGH[4] + 0.3
    hold_r1_pose(emu, "right", q)
    zero = {"left": np.zeros(6), "right": np.zeros(6)}
    for _ in range(5):
        r = arms.read()
        assert r.excursion("right")[4] and not r.excursion("right")[[0, 1, 2, 3, 5]].any()
        assert r.command("right")[4] == layout.ARM_HIGH[4]
        robot = {"left": r.command("left"), "right": r.command("right")}
        cur = arms.apply_bilateral(r, robot, zero)
    # The robot sits at the limit: the current pushes JoyLo back toward it (negative R1 direction, sign −1 → +).
    assert cur[14] > 0 and not arms.faulted


def _goal_currents(emu):
    return [emu.read_item(i, ADDR_GOAL_CURRENT, 2) for i in range(16) if emu.motors[i].powered]


@pytest.mark.parametrize("fault", ["timeout", "crc", "motor_stops_answering"])
def test_bus_fault_zeroes_currents_in_the_same_cycle(rig, fault):
    emu, bus, arms = rig
    arms.connect("bilateral")
    arms.calibrate()
    hold_r1_pose(emu, "left", np.array(RESET["left"]) + 0.1)
    zero = {"left": np.zeros(6), "right": np.zeros(6)}
    robot = {"left": np.array(RESET["left"]), "right": np.array(RESET["right"])}
    cur = arms.apply_bilateral(arms.read(), robot, zero)
    barrier(emu, bus)
    assert any(_goal_currents(emu))
    {"timeout": lambda: emu.drop_replies(1), "crc": lambda: emu.corrupt_replies(1),
     "motor_stops_answering": lambda: emu.power_off(12)}[fault]()  # fmt: skip
    t0 = time.monotonic()
    with pytest.raises(JoyLoFault, match="zero goal currents sent") as e:
        arms.read()
    barrier(emu, bus)
    # The zero write went out right after the failed read, before the cycle returned.
    zero_writes = [t for t, i, data in emu.writes_to(ADDR_GOAL_CURRENT, since=t0) if data == b"\0\0"]
    assert len(zero_writes) == 16 and all(c == 0 for c in _goal_currents(emu))
    assert e.value.cause.is_timeout if fault != "crc" else e.value.cause.is_corrupt
    assert arms.faulted and cur.any()
    with pytest.raises(JoyLoFault, match="recover"):
        arms.apply_bilateral(arms.read(), robot, zero)
    if fault == "motor_stops_answering":
        emu.power_on(12)
    arms.recover()
    assert not arms.faulted and emu.read_item(12, ADDR_TORQUE_ENABLE, 1) == 1
    arms.apply_bilateral(arms.read(), robot, zero)
