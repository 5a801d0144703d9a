"""Joy-Cons from raw HID report bytes: buttons, 12-bit sticks, calibration, the dead-zone, the whole-body
mapping, and the device reader over the hidapi device API."""

from __future__ import annotations

import json
import sys
import time
import types

import numpy as np
import pytest

from brs_jax import layout
from brs_jax.hw.joycon import (
    AxisCalibration,
    JoyConDevice,
    JoyConError,
    StickCalibration,
    StickFilter,
    calibrate_axis,
    parse_report,
)
from brs_jax.hw.joycon_mapping import JoyConInput, MappingConfig, WholeBodyMapping, torso_pose
from brs_jax.sim import r1
from tests.hw.hid_reports import BUTTON_BITS, FakeJoyConHID, report_0x30


def test_parse_buttons_one_by_one():
    for name in BUTTON_BITS:
        r = parse_report(report_0x30(buttons=[name]))
        assert r.buttons == {name}
    assert parse_report(report_0x30()).buttons == frozenset()
    combo = {"a", "zr", "up", "left_stick"}
    assert parse_report(report_0x30(buttons=combo)).buttons == combo


def test_parse_12_bit_sticks_and_header():
    raw = report_0x30(left_stick=(0x123, 0xABC), right_stick=(4095, 0), timer=77, battery=6, charging=True)
    assert raw[6:9] == bytes([0x23, 0xC1, 0xAB])  # the packing, byte by byte
    r = parse_report(raw)
    assert r.sticks == {"left": (0x123, 0xABC), "right": (4095, 0)}
    assert (r.timer, r.battery_level, r.charging) == (77, 3, True)


def test_parse_rejects_other_reports():
    with pytest.raises(JoyConError, match="0x30"):
        parse_report(bytes([0x21]) + bytes(48))
    with pytest.raises(JoyConError, match="3 bytes"):
        parse_report(b"\x30\x00\x00")


CAL = AxisCalibration(center_range=(1950, 2050), limits=(600, 3500))


def test_dead_zone_rescales_without_a_jump():
    c, hi = CAL.center, CAL.limits[1]
    assert CAL.normalize(c) == 0.0 and CAL.normalize(2050) == 0.0
    assert CAL.normalize(hi) == pytest.approx(1.0) and CAL.normalize(600) == pytest.approx(-1.0)
    assert CAL.normalize(5000) == 1.0  # beyond the calibrated travel: saturates
    # The dead-zone edge: the resting range plus 10 % of the half-travel.
    edge = c + (2050 - c) + 0.1 * (hi - c)
    just_out = CAL.normalize(edge + 1)
    assert 0 < just_out < 2e-3  # continuous: no jump to ~0.2 as in the original
    xs = np.linspace(600, 3500, 2901)
    ys = np.array([CAL.normalize(x) for x in xs])
    assert np.all(np.diff(ys) >= 0)  # monotone
    assert np.max(np.abs(np.diff(ys))) < 2e-3  # and without steps anywhere


def test_axis_calibration_from_samples_and_its_checks():
    cal = calibrate_axis(idle=[2001, 1990, 2010], sweep=[300, 3800, 2000])
    assert cal.center_range == (1990, 2010) and cal.limits == (300, 3800)
    with pytest.raises(JoyConError, match="recalibrate"):
        AxisCalibration((2000, 2100), (2050, 3000))
    with pytest.raises(JoyConError, match="circling"):
        calibrate_axis([], [1, 2])


def _stick_cal() -> StickCalibration:
    return StickCalibration({side: {"horizontal": CAL, "vertical": CAL} for side in ("left", "right")})


@pytest.mark.parametrize("name", ["joycon_calibration.json", "joycon_calibration.yaml"])
def test_stick_calibration_file_round_trip(tmp_path, name):
    path = str(tmp_path / name)
    cal = _stick_cal()
    cal.save(path)
    back = StickCalibration.load(path)
    assert back == cal
    if name.endswith(".json"):
        with open(path) as f:
            doc = json.load(f)
        assert doc["joystick"]["left"]["vertical"] == {"center_range": [1950, 2050], "limits": [600, 3500]}


def test_stick_calibration_errors(tmp_path):
    with pytest.raises(JoyConError, match="--calibrate-joycons"):
        StickCalibration.load(str(tmp_path / "missing.json"))
    bad = tmp_path / "bad.json"
    bad.write_text('{"joystick": {"left": {}}}')
    with pytest.raises(JoyConError, match="horizontal"):
        StickCalibration.load(str(bad))


def test_stick_filter_is_the_original_ema():
    f = StickFilter()
    assert f("left", (1000, 2000)) == (1000, 2000)
    assert f("left", (2000, 2000)) == pytest.approx((1900, 2000))


def inputs(left_report: bytes, right_report: bytes, cal: StickCalibration) -> tuple[JoyConInput, JoyConInput]:
    """What the teleop process does with each pair of reports (no smoothing, to check values exactly)."""
    lr, rr = parse_report(left_report), parse_report(right_report)
    return (JoyConInput(cal.normalize("left", lr.sticks["left"]), lr.buttons),
            JoyConInput(cal.normalize("right", rr.sticks["right"]), rr.buttons))  # fmt: skip


def test_left_stick_drives_the_base():
    cal, m = _stick_cal(), WholeBodyMapping()
    m.reset(np.zeros(4))
    full_up = report_0x30(left_stick=(2000, 3500))
    cmd = m.step(*inputs(full_up, report_0x30(), cal), dt=0.01)
    np.testing.assert_allclose(cmd.base, [0.3, 0.0, 0.0])
    full_right = report_0x30(left_stick=(3500, 2000))
    np.testing.assert_allclose(m.step(*inputs(full_right, report_0x30(), cal), 0.01).base, [0.0, -0.3, 0.0])
    clicked = report_0x30(left_stick=(3500, 3500), buttons=["left_stick"])
    np.testing.assert_allclose(m.step(*inputs(clicked, report_0x30(), cal), 0.01).base, [0.0, 0.0, -0.4])
    half_left = report_0x30(left_stick=(1230, 2000))  # 55 % of the travel to the left
    vy = m.step(*inputs(half_left, report_0x30(), cal), 0.01).base[1]
    dz = 50 / 1400 + 0.1  # resting half-range / half-travel + margin
    assert vy == pytest.approx(0.3 * (0.55 - dz) / (1 - dz))


def test_right_stick_moves_waist_and_lean_at_rates():
    cal, m = _stick_cal(), WholeBodyMapping(MappingConfig(waist_rate=0.6, lean_rate=0.5))
    m.reset(np.zeros(4))
    right_up_right = report_0x30(right_stick=(3500, 3500))
    for _ in range(50):
        cmd = m.step(*inputs(report_0x30(), right_up_right, cal), dt=0.01)
    assert cmd.torso[3] == pytest.approx(-0.6 * 0.5)  # waist yaw, sign reversed as in the original
    assert cmd.torso[2] == pytest.approx(-0.5 * 0.5)  # up = forward lean = torso_joint3 decreases
    np.testing.assert_allclose(cmd.base, 0.0)


def chest_pitch(q_torso: np.ndarray) -> float:
    """Pitch of torso_link4 from the R1 kinematics data: joints 1–3 turn about parallel axes (their origins
    have no relative rotation), so the chest pitch is the axis-signed sum of their angles."""
    joints = {j["name"]: j for j in r1.kinematics()["joints"]}
    assert all(joints[f"torso_joint{i}"]["origin"]["rpy"] == [0.0, 0.0, 0.0] for i in (2, 3))
    pitch = 0.0
    for i, q in enumerate(q_torso[:3]):
        axis_z = joints[f"torso_joint{i + 1}"]["axis"][2]  # all three rotate about the (rotated) z axis
        pitch += axis_z * q
    return pitch


def test_arrows_squat_along_the_line_keeping_the_chest_upright():
    m = WholeBodyMapping(MappingConfig(squat_time_s=2.0))
    m.reset(np.zeros(4))
    left_down = JoyConInput(buttons=frozenset({"down"}))
    poses = [m.step(left_down, JoyConInput(), dt=0.01).torso for _ in range(250)]
    full = poses[-1]
    np.testing.assert_allclose(full[:2], layout.TORSO_SQUAT_J12)  # reached the squat after 2 s, clamped
    np.testing.assert_allclose(poses[99][:2], 0.5 * np.asarray(layout.TORSO_SQUAT_J12))  # halfway at 1 s
    for q in poses:
        assert chest_pitch(q) == pytest.approx(0.0, abs=1e-12)  # upright all along
        assert np.all(q >= layout.TORSO_LOW) and np.all(q <= layout.TORSO_HIGH)
    up = JoyConInput(buttons=frozenset({"up"}))
    for _ in range(300):
        q = m.step(up, JoyConInput(), dt=0.01).torso
    np.testing.assert_allclose(q, 0.0, atol=1e-12)


def test_lean_is_kept_relative_to_upright_while_squatting():
    m = WholeBodyMapping()
    start = torso_pose(0.3, -0.2, 0.1)
    m.reset(start)
    assert (m.height, m.lean, m.yaw) == pytest.approx((0.3, -0.2, 0.1))
    q = m.step(JoyConInput(buttons=frozenset({"down"})), JoyConInput(), dt=0.5).torso
    assert chest_pitch(q) == pytest.approx(chest_pitch(start))


def test_torso_state_is_its_own_not_the_measured_array():
    m = WholeBodyMapping()
    measured = np.array([0.5, -0.8, -0.3, 0.2])
    m.reset(measured)
    snapshot = measured.copy()
    cmd = m.step(JoyConInput(), JoyConInput(stick=(1.0, 0.0)), dt=0.1)
    np.testing.assert_array_equal(measured, snapshot)  # the original aliased and edited it
    assert cmd.torso is not measured


def test_triggers_toggle_grippers_and_buttons_fire_once():
    m = WholeBodyMapping()
    m.reset(np.zeros(4))
    zl = JoyConInput(buttons=frozenset({"zl"}))
    none = JoyConInput()
    assert m.step(zl, none, 0.01).grippers == {"left": 1.0, "right": 0.0}
    assert m.step(zl, none, 0.01).grippers["left"] == 1.0  # held: no re-toggle
    m.step(none, none, 0.01)
    assert m.step(zl, none, 0.01).grippers["left"] == 0.0
    hold = WholeBodyMapping(MappingConfig(gripper_toggle=False))
    assert hold.step(none, JoyConInput(buttons=frozenset({"zr"})), 0.01).grippers["right"] == 1.0
    assert hold.step(none, none, 0.01).grippers["right"] == 0.0
    events = []
    for b in ("a", "a", None, "b", "y", "x"):
        right = JoyConInput(buttons=frozenset({b} if b else set()))
        events.append(m.step(none, right, 0.01).events)
    assert events == [{"start_stop"}, set(), set(), {"pause"}, {"save"}, {"discard"}]


def test_home_or_capture_is_the_estop_and_plus_releases_it():
    m = WholeBodyMapping()
    none = JoyConInput()
    home, capture = JoyConInput(buttons=frozenset({"home"})), JoyConInput(buttons=frozenset({"capture"}))
    plus = JoyConInput(buttons=frozenset({"plus"}))
    assert m.step(none, home, 0.01).estop and m.step(capture, none, 0.01).estop  # either Joy-Con
    assert m.step(none, home, 0.01).estop  # held: still stopping
    assert not m.step(none, none, 0.01).estop
    both = m.step(capture, JoyConInput(buttons=frozenset({"plus"})), 0.01)
    assert both.estop and not both.release  # an e-stop held down wins over the release
    m.step(none, none, 0.01)
    cmd = m.step(none, plus, 0.01)
    assert cmd.release and not cmd.estop and not m.step(none, plus, 0.01).release  # once per press


def test_device_reader_sets_report_mode_and_keeps_the_newest_report():
    hid = FakeJoyConHID()
    dev = JoyConDevice("right", hid).open()
    try:
        assert hid.mode == 0x30  # subcommand 0x03 with argument 0x30
        assert hid.written[0][0] == 0x01 and len(hid.written[0]) == 12
        for t in range(3):
            hid.push(report_0x30(timer=t, right_stick=(100 + t, 200), buttons=["a"] if t == 2 else []))
        deadline = time.monotonic() + 5
        while (dev.latest() is None or dev.latest()[1].timer != 2) and time.monotonic() < deadline:
            time.sleep(0.005)
        _, r = dev.latest()
        assert r.timer == 2 and r.sticks["right"] == (102, 200) and r.buttons == {"a"}
        assert dev.reports == 3
    finally:
        dev.close()
    assert hid.closed


def test_opening_without_a_controller_or_library_explains(monkeypatch):
    no_devices = types.SimpleNamespace(enumerate=lambda *a: [], device=object)
    monkeypatch.setitem(sys.modules, "hid", no_devices)
    with pytest.raises(JoyConError, match="pair it over Bluetooth"):
        JoyConDevice("left").open()
    monkeypatch.setitem(sys.modules, "hid", None)  # hidapi not installed
    with pytest.raises(JoyConError, match=r"brs-jax\[hw\]"):
        JoyConDevice("left").open()
