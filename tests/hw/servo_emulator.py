"""A Dynamixel protocol-2.0 servo bus of XL330 motors behind a pseudo-terminal.

The real ``dynamixel_sdk`` opens :attr:`ServoBusEmulator.port_name` like a U2D2 and talks the wire protocol:
header FF FF FD 00, id, length, instruction, parameters, CRC-16 (ROBOTIS polynomial 0x8005), byte stuffing,
status packets with an error byte. Instructions: ping (also broadcast), read, write, sync read, sync write,
reboot. The control table follows the XL330 e-manual, written independently of ``brs_jax.hw.dynamixel`` so
that driver mistakes show up: EEPROM items are write-protected while torque is on, goal currents beyond
the current limit and goal positions outside one turn (position mode) are refused with a data-limit error.

Motors sit on physical joints (two back-to-back motors share a coupled JoyLo joint) with simple dynamics:
``J·θ̈ = Σ kt·I − b·θ̇``; current mode applies the goal current, position modes run the motor's own PD loop.
Present Position is multi-turn, re-wrapped into one turn at power-up and when torque is enabled in position
mode (as the real motor does). A test can hold a joint "by hand" (kinematic), and inject faults: dropped
replies (timeouts), corrupt CRCs, a motor that loses power (stops answering) and comes back rebooted.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
import os
import select
import threading
import time
import tty

# --- protocol constants (ROBOTIS protocol 2.0) -----------------------------------------------------------
HEADER = b"\xff\xff\xfd\x00"
BROADCAST = 0xFE
INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08
INST_STATUS, INST_SYNC_READ, INST_SYNC_WRITE = 0x55, 0x82, 0x83
ERR_INSTRUCTION, ERR_CRC, ERR_RANGE, ERR_LENGTH, ERR_LIMIT, ERR_ACCESS = 2, 3, 4, 5, 6, 7

# --- XL330-M288-T control table (address: (size, signed, default)) ----------------------------------------
MODEL_XL330_M288 = 1200
ADDR_MODEL, ADDR_FIRMWARE, ADDR_ID, ADDR_BAUD, ADDR_RETURN_DELAY = 0, 6, 7, 8, 9
ADDR_DRIVE_MODE, ADDR_OPERATING_MODE, ADDR_HOMING_OFFSET, ADDR_CURRENT_LIMIT = 10, 11, 20, 38
ADDR_TORQUE_ENABLE = 64
ADDR_GOAL_CURRENT, ADDR_GOAL_POSITION = 102, 116
ADDR_PRESENT_CURRENT, ADDR_PRESENT_VELOCITY, ADDR_PRESENT_POSITION = 126, 128, 132
EEPROM_END = 64  # addresses below are EEPROM: writable only with torque off
READ_ONLY_FROM = 122  # Moving Status, Present *, ... are read-only
TABLE_SIZE = 256
DEFAULT_CURRENT_LIMIT = 1750
OPERATING_MODES = {0, 1, 3, 4, 5, 16}

TICKS_PER_REV = 4096
TICKS_PER_RAD = TICKS_PER_REV / (2 * math.pi)
VEL_UNIT_RAD_S = 0.229 * 2 * math.pi / 60.0
KT_NM_PER_MA = 0.52 / 1470.0  # stall torque / stall current (datasheet, 5 V)
MAX_SUBSTEPS, MAX_DT = 20, 4e-3  # physics integration bounds (semi-implicit Euler stays stable)


def _crc16_bitwise(data: bytes) -> int:
    """CRC-16 of the ROBOTIS protocol 2.0 (polynomial 0x8005, initial 0, no reflection), bit by bit."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


# Byte-wise table from the bitwise definition (the emulator answers every packet; speed matters).
_CRC_TABLE = [_crc16_bitwise(bytes([i])) for i in range(256)]


def crc16(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def stuff(payload: bytes, prefix: bytes = b"") -> bytes:
    """Insert 0xFD after every FF FF FD in ``payload`` (``prefix`` = bytes preceding it in the packet)."""
    out = bytearray()
    window = bytearray(prefix[-2:])
    for b in payload:
        out.append(b)
        window = (window + bytes([b]))[-3:]
        if bytes(window) == b"\xff\xff\xfd":
            out.append(0xFD)
            window = bytearray()
    return bytes(out)


def unstuff(payload: bytes, prefix: bytes = b"") -> bytes:
    out = bytearray()
    window = bytearray(prefix[-2:])
    skip = False
    for b in payload:
        if skip:
            skip = False
            if b == 0xFD:
                continue
        out.append(b)
        window = (window + bytes([b]))[-3:]
        if bytes(window) == b"\xff\xff\xfd":
            skip = True
            window = bytearray()
    return bytes(out)


def make_packet(dxl_id: int, instruction: int, params: bytes = b"", *, error: int | None = None) -> bytes:
    """An instruction (``error is None``) or status packet with stuffing and CRC."""
    body = bytes([instruction]) + (bytes([error]) if error is not None else b"") + params
    prefix = HEADER + bytes([dxl_id])
    body = stuff(body, prefix + b"\x00\x00")
    length = len(body) + 2
    pkt = prefix + length.to_bytes(2, "little") + body
    return pkt + crc16(pkt).to_bytes(2, "little")


@dataclasses.dataclass
class Joint:
    """A physical joint: angle (rad), velocity, inertia, viscous friction; optionally held by a hand."""

    inertia: float = 1e-3
    damping: float = 0.05
    angle: float = 0.0
    velocity: float = 0.0
    held: bool = False


class Motor:
    """One XL330: its control table and its shaft's relation to a joint."""

    def __init__(self, dxl_id: int, joint: int, mount: int, shaft_at_zero: int) -> None:
        self.dxl_id = dxl_id
        self.joint = joint
        self.mount = mount  # +1 / -1: shaft direction relative to the joint angle
        self.shaft_at_zero = shaft_at_zero  # raw single-turn reading at joint angle 0 (assembly)
        self.powered = True
        self._reset_table()

    def _reset_table(self) -> None:
        t = bytearray(TABLE_SIZE)
        t[ADDR_MODEL : ADDR_MODEL + 2] = MODEL_XL330_M288.to_bytes(2, "little")
        t[ADDR_FIRMWARE] = 52
        t[ADDR_ID] = self.dxl_id
        t[ADDR_BAUD] = 1
        t[ADDR_RETURN_DELAY] = 250
        t[ADDR_OPERATING_MODE] = 3
        t[ADDR_CURRENT_LIMIT : ADDR_CURRENT_LIMIT + 2] = DEFAULT_CURRENT_LIMIT.to_bytes(2, "little")
        self.table = t
        self.turn_offset = 0
        self.current_ma = 0.0
        self.wrap_pending = True  # re-wrap Present Position into one turn at the next physics read

    def get(self, addr: int, size: int, signed: bool = False) -> int:
        return int.from_bytes(self.table[addr : addr + size], "little", signed=signed)

    def set(self, addr: int, size: int, value: int, signed: bool = False) -> None:
        self.table[addr : addr + size] = int(value).to_bytes(size, "little", signed=signed)

    @property
    def direction(self) -> int:
        return -1 if self.get(ADDR_DRIVE_MODE, 1) & 1 else 1

    @property
    def torque_on(self) -> bool:
        return bool(self.table[ADDR_TORQUE_ENABLE])

    def position(self, joint: Joint) -> int:
        shaft = self.mount * joint.angle * TICKS_PER_RAD + self.shaft_at_zero
        raw = self.direction * shaft
        if self.wrap_pending:
            self.turn_offset = -TICKS_PER_REV * math.floor(raw / TICKS_PER_REV)
            self.wrap_pending = False
        return round(raw + self.turn_offset) + self.get(ADDR_HOMING_OFFSET, 4, signed=True)

    def velocity_units(self, joint: Joint) -> int:
        return round(self.direction * self.mount * joint.velocity / VEL_UNIT_RAD_S)

    def torque_nm(self, joint: Joint) -> float:
        """Torque on the joint, updating Present Current (motor convention)."""
        if not (self.powered and self.torque_on):
            self.current_ma = 0.0
            return 0.0
        limit = self.get(ADDR_CURRENT_LIMIT, 2)
        mode = self.table[ADDR_OPERATING_MODE]
        if mode == 0:
            i = self.get(ADDR_GOAL_CURRENT, 2, signed=True)
        elif mode in (3, 4, 5):
            err = self.get(ADDR_GOAL_POSITION, 4, signed=True) - self.position(joint)
            i = 400 / 128 * err - 3.0 * self.velocity_units(joint)
            if mode == 5:
                limit = min(limit, abs(self.get(ADDR_GOAL_CURRENT, 2, signed=True)))
        else:
            i = 0.0
        self.current_ma = max(-limit, min(limit, i))
        return KT_NM_PER_MA * self.current_ma * self.direction * self.mount


class ServoBusEmulator:
    """Motors on a pseudo-terminal; start with :meth:`start` (or as a context manager)."""

    def __init__(self, motors: list[Motor], joints: list[Joint], *, physics_dt: float = 1e-3) -> None:
        self.motors = {m.dxl_id: m for m in motors}
        self.joints = joints
        self.physics_dt = physics_dt
        self.lock = threading.RLock()
        self.log: collections.deque[tuple[float, int, int, bytes]] = collections.deque(maxlen=4096)
        self.crc_errors_seen = 0
        self._drop = 0
        self._corrupt = 0
        self.error: BaseException | None = None
        self._t_phys = time.monotonic()
        for m in motors:
            self._rewrap(m)  # power-up: Present Position within one turn
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port_name = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="servo-bus-emulator", daemon=True)

    # --- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> ServoBusEmulator:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        os.write(self._wake_w, b"x")
        if self._thread.is_alive():
            self._thread.join(5.0)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            os.close(fd)
        if self.error is not None:
            raise RuntimeError("servo bus emulator thread failed") from self.error

    def __enter__(self) -> ServoBusEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- test controls -------------------------------------------------------------------------------
    def hold_joint(self, joint: int, angle: float, velocity: float = 0.0) -> None:
        """A hand holds ``joint`` at ``angle`` (rad from the assembly zero), moving at ``velocity``."""
        with self.lock:
            self._advance()
            j = self.joints[joint]
            j.held, j.angle, j.velocity = True, float(angle), float(velocity)

    def release_joint(self, joint: int) -> None:
        with self.lock:
            self._advance()
            self.joints[joint].held = False
            self.joints[joint].velocity = 0.0

    def drop_replies(self, n: int) -> None:
        """The next ``n`` instructions get no status packet (the host times out)."""
        with self.lock:
            self._drop = n

    def corrupt_replies(self, n: int) -> None:
        """The next ``n`` status packets carry a wrong CRC."""
        with self.lock:
            self._corrupt = n

    def power_off(self, dxl_id: int) -> None:
        """The motor loses power: it neither answers nor acts (its joint goes limp)."""
        with self.lock:
            self._advance()
            self.motors[dxl_id].powered = False

    def power_on(self, dxl_id: int) -> None:
        """Power returns: the motor boots with its defaults, torque off, Present Position in one turn."""
        with self.lock:
            self._advance()
            m = self.motors[dxl_id]
            m.powered = True
            m._reset_table()
            self._rewrap(m)

    def read_item(self, dxl_id: int, addr: int, size: int, signed: bool = True) -> int:
        with self.lock:
            self._advance()
            self._refresh_present(self.motors[dxl_id])
            return self.motors[dxl_id].get(addr, size, signed)

    def writes_to(self, addr: int, since: float = 0.0) -> list[tuple[float, int, bytes]]:
        """(time, id, data) of every write or sync write to ``addr`` logged after ``since``."""
        out = []
        with self.lock:
            for t, inst, dxl_id, params in self.log:
                if t < since:
                    continue
                if inst == INST_WRITE and int.from_bytes(params[:2], "little") == addr:
                    out.append((t, dxl_id, params[2:]))
                elif inst == INST_SYNC_WRITE and int.from_bytes(params[:2], "little") == addr:
                    size = int.from_bytes(params[2:4], "little")
                    for k in range(4, len(params), size + 1):
                        out.append((t, params[k], params[k + 1 : k + 1 + size]))
        return out

    # --- physics -------------------------------------------------------------------------------------
    def _advance(self) -> None:
        # Lazily, up to the present, in at most MAX_SUBSTEPS steps of at most MAX_DT (a long idle gap is
        # cut short) so that a reply is never late because of the physics.
        now = time.monotonic()
        elapsed = now - self._t_phys
        if elapsed < self.physics_dt:
            return
        self._t_phys = now
        steps = min(math.ceil(elapsed / self.physics_dt), MAX_SUBSTEPS)
        dt = min(elapsed / steps, MAX_DT)
        for _ in range(steps):
            torques = [0.0] * len(self.joints)
            for m in self.motors.values():
                torques[m.joint] += m.torque_nm(self.joints[m.joint])
            for j, tau in zip(self.joints, torques):
                if j.held:
                    j.angle += j.velocity * dt
                    continue
                j.velocity += dt * (tau - j.damping * j.velocity) / j.inertia
                j.angle += dt * j.velocity

    def _refresh_present(self, m: Motor) -> None:
        joint = self.joints[m.joint]
        m.set(ADDR_PRESENT_POSITION, 4, m.position(joint), signed=True)
        m.set(ADDR_PRESENT_VELOCITY, 4, m.velocity_units(joint), signed=True)
        m.torque_nm(joint)
        m.set(ADDR_PRESENT_CURRENT, 2, round(m.current_ma), signed=True)

    # --- the wire ------------------------------------------------------------------------------------
    def _serve(self) -> None:
        try:
            self._serve_forever()
        except BaseException as e:  # surfaced by stop(): an emulator bug must fail the test, not hang it
            self.error = e
            raise

    def _serve_forever(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master, self._wake_r], [], [], 0.5)
            if self._wake_r in ready:
                return
            if self._master not in ready:
                continue
            try:
                buf += os.read(self._master, 4096)
            except OSError:
                return
            while True:
                pkt = self._take_packet(buf)
                if pkt is None:
                    break
                self._on_packet(pkt)

    @staticmethod
    def _take_packet(buf: bytearray) -> bytes | None:
        start = buf.find(HEADER)
        if start < 0:
            del buf[: max(0, len(buf) - 3)]
            return None
        if len(buf) < start + 7:
            return None
        length = int.from_bytes(buf[start + 5 : start + 7], "little")
        end = start + 7 + length
        if len(buf) < end:
            return None
        pkt = bytes(buf[start:end])
        del buf[:end]
        return pkt

    def _on_packet(self, pkt: bytes) -> None:
        dxl_id = pkt[4]
        with self.lock:
            if crc16(pkt[:-2]) != int.from_bytes(pkt[-2:], "little"):
                self.crc_errors_seen += 1
                m = self.motors.get(dxl_id)
                if m is not None and m.powered:
                    self._reply([(dxl_id, ERR_CRC, b"")])
                return
            body = unstuff(pkt[7:-2], pkt[:7])
            inst, params = body[0], body[1:]
            self.log.append((time.monotonic(), inst, dxl_id, params))
            self._advance()
            replies = self._execute(dxl_id, inst, params)
            if self._drop > 0 and replies:
                self._drop -= 1
                return
        if replies:
            self._reply(replies)

    def _execute(self, dxl_id: int, inst: int, params: bytes) -> list[tuple[int, int, bytes]]:
        """Apply one instruction; the status packets to send as (id, error, params)."""
        live = {i: m for i, m in self.motors.items() if m.powered}
        if inst == INST_SYNC_WRITE:
            addr = int.from_bytes(params[:2], "little")
            size = int.from_bytes(params[2:4], "little")
            for k in range(4, len(params) - size, size + 1):
                m = live.get(params[k])
                if m is not None:
                    self._write(m, addr, params[k + 1 : k + 1 + size])
            return []
        if inst == INST_SYNC_READ:
            addr = int.from_bytes(params[:2], "little")
            size = int.from_bytes(params[2:4], "little")
            out = []
            for i in params[4:]:
                if i in live:
                    self._refresh_present(live[i])
                    out.append((i, 0, bytes(live[i].table[addr : addr + size])))
            return out
        if inst == INST_PING and dxl_id == BROADCAST:
            return [(i, 0, self._ping_params(m)) for i, m in sorted(live.items())]
        m = live.get(dxl_id)
        if m is None:
            return []
        if inst == INST_PING:
            return [(dxl_id, 0, self._ping_params(m))]
        if inst == INST_READ:
            addr = int.from_bytes(params[:2], "little")
            size = int.from_bytes(params[2:4], "little")
            if addr + size > TABLE_SIZE:
                return [(dxl_id, ERR_ACCESS, b"")]
            self._refresh_present(m)
            return [(dxl_id, 0, bytes(m.table[addr : addr + size]))]
        if inst == INST_WRITE:
            return [(dxl_id, self._write(m, int.from_bytes(params[:2], "little"), params[2:]), b"")]
        if inst == INST_REBOOT:
            m._reset_table()
            self._rewrap(m)
            return [(dxl_id, 0, b"")]
        return [(dxl_id, ERR_INSTRUCTION, b"")]

    @staticmethod
    def _ping_params(m: Motor) -> bytes:
        return MODEL_XL330_M288.to_bytes(2, "little") + bytes([m.table[ADDR_FIRMWARE]])

    def _write(self, m: Motor, addr: int, data: bytes) -> int:
        """Write ``data`` at ``addr`` as the XL330 firmware would; returns the status error byte."""
        if addr + len(data) > TABLE_SIZE or addr >= READ_ONLY_FROM or addr < ADDR_ID:
            return ERR_ACCESS
        if addr < EEPROM_END and m.torque_on:
            return ERR_ACCESS
        value = int.from_bytes(data, "little", signed=True)
        if addr == ADDR_OPERATING_MODE and data[0] not in OPERATING_MODES:
            return ERR_RANGE
        if addr == ADDR_GOAL_CURRENT and len(data) == 2 and abs(value) > m.get(ADDR_CURRENT_LIMIT, 2):
            return ERR_LIMIT
        position_mode = m.table[ADDR_OPERATING_MODE] == 3
        if addr == ADDR_GOAL_POSITION and len(data) == 4 and position_mode and not 0 <= value < TICKS_PER_REV:
            return ERR_LIMIT
        was_on = m.torque_on
        m.table[addr : addr + len(data)] = data
        if addr == ADDR_DRIVE_MODE:
            self._rewrap(m)
        if addr == ADDR_TORQUE_ENABLE and m.torque_on and not was_on and m.table[ADDR_OPERATING_MODE] == 3:
            self._rewrap(m)  # position mode works within one turn
        return 0

    def _rewrap(self, m: Motor) -> None:
        m.wrap_pending = True
        m.position(self.joints[m.joint])

    def _reply(self, replies: list[tuple[int, int, bytes]]) -> None:
        out = bytearray()
        with self.lock:
            for dxl_id, error, params in replies:
                pkt = bytearray(make_packet(dxl_id, INST_STATUS, params, error=error))
                if self._corrupt > 0:
                    self._corrupt -= 1
                    pkt[-1] ^= 0x5A
                out += pkt
        with contextlib.suppress(OSError):  # the host closed the port
            os.write(self._master, bytes(out))


# --- JoyLo wiring (hardware_spec.md a) --------------------------------------------------------------------
# Per arm: (master offset, slave offset or None) relative to the arm's first id; 6 joints per arm.
JOYLO_ARM_MOTORS = ((0, 1), (2, 3), (4, None), (5, None), (6, None), (7, None))
# Shaft angle of each joint's master at the neutral pose, degrees (left joint1 mirrored to 90°).
JOYLO_NEUTRAL_SHAFT_DEG = {"left": (90, 90, 180, 180, 180, 180), "right": (270, 90, 180, 180, 180, 180)}


def make_joylo_emulator(
    assembly_error_ticks: int = 9, neutral_shaft: dict[int, int] | None = None
) -> ServoBusEmulator:
    """The 16 XL330 of both JoyLo arms; joints 0–5 left, 6–11 right (angles from the neutral pose).

    Slaves of the coupled joints are mounted back to back (opposite shaft direction) with a small assembly
    error, so a driver that forgets their reverse drive mode makes the pair fight each other.
    ``neutral_shaft`` overrides a master's shaft reading at neutral (a re-assembled horn), e.g. near 0 so
    that the joint's working range crosses the encoder's wrap.
    """
    motors, joints = [], []
    for side, base_id in (("left", 0), ("right", 8)):
        for j, (master, slave) in enumerate(JOYLO_ARM_MOTORS):
            joint = len(joints)
            joints.append(Joint(inertia=2e-3 if slave is not None else 1e-3))
            shaft = round(JOYLO_NEUTRAL_SHAFT_DEG[side][j] / 360 * TICKS_PER_REV)
            shaft = (neutral_shaft or {}).get(base_id + master, shaft)
            motors.append(Motor(base_id + master, joint, +1, shaft))
            if slave is not None:
                slave_shaft = (TICKS_PER_REV - shaft + assembly_error_ticks) % TICKS_PER_REV
                motors.append(Motor(base_id + slave, joint, -1, slave_shaft))
    return ServoBusEmulator(motors, joints)


def barrier(emu: ServoBusEmulator, bus: object) -> None:
    """Wait until the emulator has processed everything sent so far: a sync write has no reply, but the
    byte stream is in order, so the reply to a ping of a live motor comes after it."""
    bus.ping(next(i for i, m in sorted(emu.motors.items()) if m.powered))  # type: ignore[attr-defined]


def main() -> None:
    """Serve an emulated JoyLo (held in the neutral pose) on a pty until stdin closes; prints the port name.

    ``python -m tests.hw.servo_emulator`` — e.g. for ``benchmarks/bench_hw.py`` (its own process, so it does
    not share the GIL with what it measures) or to try ``--joylo-port`` without hardware.
    """
    import sys

    with make_joylo_emulator() as emu:
        for k in range(len(emu.joints)):
            emu.hold_joint(k, 0.0)
        print(emu.port_name, flush=True)
        sys.stdin.read()


if __name__ == "__main__":
    main()
