"""The Dynamixel bus driver on the real dynamixel_sdk against the protocol-2.0 emulator behind a pty."""

from __future__ import annotations

import math
import time

import dynamixel_sdk as sdk
import numpy as np
import pytest

from brs_jax.hw import dynamixel as dxl
from tests.hw.servo_emulator import (
    ADDR_GOAL_CURRENT,
    ADDR_TORQUE_ENABLE,
    TICKS_PER_RAD,
    Joint,
    Motor,
    ServoBusEmulator,
    barrier,
    crc16,
    make_packet,
    stuff,
    unstuff,
)

# Generous latency (a ~105 ms packet timeout) so that a loaded machine never fakes a timeout (15 ms timed out
# once at load 7); fault tests inject real ones.
TEST_LATENCY_MS = 50.0


@pytest.fixture
def two_motors():
    """Motor 1 alone on joint 0, motor 2 alone on joint 1."""
    emu = ServoBusEmulator([Motor(1, 0, +1, 100), Motor(2, 1, +1, 3000)], [Joint(), Joint()]).start()
    bus = dxl.DynamixelBus(emu.port_name, latency_ms=TEST_LATENCY_MS).open()
    yield emu, bus
    bus.close()
    emu.stop()


def test_crc16_matches_robotis_example_and_sdk(rng):
    # ROBOTIS e-manual, protocol 2.0 ping example: FF FF FD 00 01 03 00 01 | CRC 19 4E.
    assert crc16(bytes.fromhex("fffffd0001030001")) == 0x4E19
    ph = sdk.PacketHandler(2.0)
    for n in (1, 7, 64):
        data = rng.integers(0, 256, n).tolist()
        assert crc16(bytes(data)) == ph.updateCRC(0, data, n)


def test_byte_stuffing_round_trip():
    payload = bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0x01, 0xFF, 0xFF, 0xFD])
    stuffed = stuff(payload)
    assert stuffed == bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0xFD, 0x01, 0xFF, 0xFF, 0xFD, 0xFD])
    assert unstuff(stuffed) == payload
    pkt = make_packet(3, 0x55, bytes([0xFF, 0xFF, 0xFD, 0x07]), error=0)
    assert int.from_bytes(pkt[5:7], "little") == len(pkt) - 7  # length counts the stuffed byte


def test_an_instruction_with_a_bad_crc_gets_a_crc_error_status(two_motors):
    import serial

    emu, bus = two_motors
    bus.close()  # talk raw on the wire
    with serial.Serial(emu.port_name, 3_000_000, timeout=2.0) as port:
        pkt = bytearray(make_packet(1, 0x01))  # ping motor 1 ...
        pkt[-1] ^= 0xFF  # ... with a broken CRC
        port.write(bytes(pkt))
        reply = port.read(11)
    assert reply[:5] == bytes.fromhex("fffffd0001") and reply[7] == 0x55  # a status packet from motor 1
    assert reply[8] == 0x03 and crc16(reply[:-2]) == int.from_bytes(reply[-2:], "little")  # error: CRC
    assert emu.crc_errors_seen == 1


def test_ping_read_write(two_motors):
    _emu, bus = two_motors
    assert bus.ping(1) == dxl.XL330_M288_MODEL == 1200
    assert bus.read(2, dxl.PRESENT_POSITION) == 3000
    bus.write(1, dxl.OPERATING_MODE, dxl.MODE_CURRENT)
    assert bus.read(1, dxl.OPERATING_MODE) == 0
    assert bus.read(1, dxl.CURRENT_LIMIT) == 1750


def test_values_that_need_byte_stuffing_cross_the_wire(two_motors):
    emu, bus = two_motors
    # Present Position 0xFFFDFFFF (= -131073 ticks, 32 turns back) is "FF FF FD FF" on the wire.
    assert bus.read(1, dxl.PRESENT_POSITION) == 100  # powered up within one turn
    emu.hold_joint(0, -(131073 + 100) / TICKS_PER_RAD)  # then turned back (multi-turn count)
    assert bus.read(1, dxl.PRESENT_POSITION) == -131073
    pos, vel = bus.read_state([1, 2])
    assert pos.tolist() == [-131073, 3000] and vel.tolist() == [0, 0]
    # The SDK stuffs our instruction; the emulator must unstuff it.
    bus.write(1, dxl.HOMING_OFFSET, -131073)
    assert bus.read(1, dxl.HOMING_OFFSET) == -131073


def test_sync_write_and_read_address_each_motor(two_motors):
    emu, bus = two_motors
    bus.set_operating_mode([1, 2], dxl.MODE_CURRENT)
    bus.sync_write(dxl.GOAL_CURRENT, [1, 2], [-321, 654])
    barrier(emu, bus)
    assert emu.read_item(1, ADDR_GOAL_CURRENT, 2) == -321
    assert emu.read_item(2, ADDR_GOAL_CURRENT, 2) == 654
    got = bus.sync_read([2, 1], (dxl.GOAL_CURRENT,))["goal_current"]
    assert got.tolist() == [654, -321]


def test_eeprom_is_write_protected_with_torque_on(two_motors):
    emu, bus = two_motors
    bus.set_torque([1], True)
    with pytest.raises(dxl.BusError, match="access error") as e:
        bus.set_operating_mode([1], dxl.MODE_CURRENT)
    assert e.value.error == 7 and e.value.dxl_id == 1
    assert emu.read_item(1, ADDR_TORQUE_ENABLE, 1) == 1


def test_goal_current_beyond_the_limit_is_refused(two_motors):
    emu, bus = two_motors
    bus.set_operating_mode([1], dxl.MODE_CURRENT)
    with pytest.raises(dxl.BusError, match="data limit"):
        bus.write(1, dxl.GOAL_CURRENT, 1751)
    bus.write(1, dxl.GOAL_CURRENT, -1750)
    assert emu.read_item(1, ADDR_GOAL_CURRENT, 2) == -1750


def test_position_mode_moves_to_the_goal(two_motors):
    _emu, bus = two_motors
    bus.set_operating_mode([1], dxl.MODE_POSITION)
    bus.set_torque([1], True)
    bus.write(1, dxl.GOAL_POSITION, 600)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and abs(bus.read(1, dxl.PRESENT_POSITION) - 600) > 5:
        time.sleep(0.02)
    assert abs(bus.read(1, dxl.PRESENT_POSITION) - 600) <= 5
    with pytest.raises(dxl.BusError, match="data limit"):
        bus.write(1, dxl.GOAL_POSITION, 4096)  # one turn only in position mode


def test_current_mode_accelerates_in_the_current_direction_and_torque_off_is_limp(two_motors):
    _emu, bus = two_motors
    bus.set_operating_mode([1, 2], dxl.MODE_CURRENT)
    bus.sync_write(dxl.GOAL_CURRENT, [1, 2], [200, 200])
    bus.set_torque([1], True)  # motor 2 stays off
    p0 = bus.read_state([1, 2])[0]
    time.sleep(0.2)
    p1, v1 = bus.read_state([1, 2])
    assert p1[0] - p0[0] > 20 and v1[0] > 0
    assert p1[1] == p0[1] and v1[1] == 0
    bus.sync_write(dxl.GOAL_CURRENT, [1], [-200])
    time.sleep(0.4)
    assert bus.read_state([1])[1][0] < 0


def test_torque_on_in_position_mode_rewraps_present_position(two_motors):
    emu, bus = two_motors
    emu.hold_joint(0, 2.0 * 2 * math.pi)  # two turns forward while torque is off: multi-turn count
    assert bus.read(1, dxl.PRESENT_POSITION) == 100 + 2 * 4096
    bus.set_torque([1], True)
    assert bus.read(1, dxl.PRESENT_POSITION) == 100


def test_reverse_drive_mode_mirrors_position(two_motors):
    emu, bus = two_motors
    bus.set_drive_mode([2], [True])
    p = bus.read(2, dxl.PRESENT_POSITION)
    emu.hold_joint(1, 0.1)
    assert bus.read(2, dxl.PRESENT_POSITION) == p - round(0.1 * TICKS_PER_RAD)


def test_faults_raise_typed_bus_errors(two_motors):
    emu, bus = two_motors
    emu.drop_replies(1)
    with pytest.raises(dxl.BusError) as e:
        bus.read_state([1, 2])
    assert e.value.is_timeout
    emu.corrupt_replies(1)
    with pytest.raises(dxl.BusError) as e:
        bus.read_state([1, 2])
    assert e.value.is_corrupt and e.value.dxl_id == 1
    emu.power_off(2)
    with pytest.raises(dxl.BusError, match="motor 2") as e:
        bus.read_state([1, 2])
    assert e.value.is_timeout
    emu.power_on(2)
    assert bus.read_state([1, 2])[0].tolist() == [100, 3000]


def test_packet_timeout_follows_latency_and_fits_a_control_period():
    # With the U2D2's latency timer at 1 ms a lost 16-motor reply is declared within one 10 ms period;
    # the SDK's own 16 ms assumption would take ~35 ms.
    bus = dxl.DynamixelBus("/dev/null", latency_ms=1.0)
    t = bus.sync_read_timeout_ms(16, 8)
    assert 4.0 < t < 10.0
    assert dxl.DynamixelBus("/dev/null", latency_ms=16.0).sync_read_timeout_ms(16, 8) > 34.0


def test_lost_reply_is_detected_after_the_deadline_not_before(two_motors):
    emu, bus = two_motors
    emu.drop_replies(1)
    t0 = time.perf_counter()
    with pytest.raises(dxl.BusError):
        bus.read_state([1, 2])
    took_ms = 1e3 * (time.perf_counter() - t0)
    assert took_ms >= bus.sync_read_timeout_ms(2, 8) - 1.0
    assert took_ms < 2000  # liveness only


def test_open_missing_port_names_it():
    with pytest.raises(dxl.BusError, match="/dev/does-not-exist"):
        dxl.DynamixelBus("/dev/does-not-exist").open()


def test_sync_write_needs_one_value_per_id(two_motors):
    _, bus = two_motors
    with pytest.raises(ValueError, match="2 ids but 1 values"):
        bus.sync_write(dxl.GOAL_CURRENT, [1, 2], np.array([0]))
