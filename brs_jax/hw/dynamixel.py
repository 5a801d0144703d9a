"""A Dynamixel protocol-2.0 bus on the ROBOTIS ``dynamixel_sdk``, for the XL330 motors of JoyLo.

One object owns the serial port; every transaction holds its lock (the SDK's port is not thread-safe). A
failed transaction raises :class:`BusError` naming the instruction, the motor and the SDK's reason, so a
caller can bring the hardware to a safe state instead of acting on stale numbers.

Differences from the original driver (``hardware_spec.md`` a): position and velocity come from **one** sync
read of the contiguous range 128–135 (half the bus time of two reads), and packet timeouts follow the
port's real latency timer (the SDK assumes 16 ms, i.e. a 34 ms timeout — over three control periods).
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterable, Sequence

import dynamixel_sdk as sdk
import numpy as np


@dataclasses.dataclass(frozen=True)
class ControlItem:
    """One entry of the XL330 control table (protocol 2.0)."""

    name: str
    address: int
    size: int
    signed: bool = False


# XL330-M288-T control table entries used here (ROBOTIS e-manual; hardware_spec.md a).
MODEL_NUMBER = ControlItem("model_number", 0, 2)
DRIVE_MODE = ControlItem("drive_mode", 10, 1)
OPERATING_MODE = ControlItem("operating_mode", 11, 1)
HOMING_OFFSET = ControlItem("homing_offset", 20, 4, signed=True)
CURRENT_LIMIT = ControlItem("current_limit", 38, 2)
TORQUE_ENABLE = ControlItem("torque_enable", 64, 1)
GOAL_CURRENT = ControlItem("goal_current", 102, 2, signed=True)
GOAL_POSITION = ControlItem("goal_position", 116, 4, signed=True)
PRESENT_VELOCITY = ControlItem("present_velocity", 128, 4, signed=True)
PRESENT_POSITION = ControlItem("present_position", 132, 4, signed=True)

XL330_M288_MODEL = 1200

# Operating modes (address 11) and drive-mode bits (address 10).
MODE_CURRENT = 0
MODE_POSITION = 3
DRIVE_REVERSE = 0x01

TICKS_PER_REV = 4096
VELOCITY_UNIT_RPM = 0.229

_COMM_NAMES = {
    sdk.COMM_PORT_BUSY: "port busy",
    sdk.COMM_TX_FAIL: "transmit failed",
    sdk.COMM_RX_FAIL: "no status packet",
    sdk.COMM_TX_ERROR: "malformed instruction",
    sdk.COMM_RX_TIMEOUT: "timeout (no status packet)",
    sdk.COMM_RX_CORRUPT: "corrupt status packet (CRC or framing)",
    sdk.COMM_NOT_AVAILABLE: "not available",
}


class BusError(RuntimeError):
    """A failed bus transaction: ``op`` (instruction), ``dxl_id`` (motor or None for group ops), ``result``
    (SDK communication result) and ``error`` (the status packet's error byte)."""

    def __init__(self, op: str, dxl_id: int | None, result: int, error: int = 0, detail: str = "") -> None:
        self.op, self.dxl_id, self.result, self.error = op, dxl_id, result, error
        who = f"motor {dxl_id}" if dxl_id is not None else "group"
        why = _COMM_NAMES.get(result, f"result {result}") if result != sdk.COMM_SUCCESS else ""
        if error:
            why = (why + "; " if why else "") + f"status error 0x{error:02x} ({_status_error_text(error)})"
        super().__init__(f"Dynamixel {op} on {who} failed: {why}{'; ' + detail if detail else ''}")

    @property
    def is_timeout(self) -> bool:
        return self.result == sdk.COMM_RX_TIMEOUT

    @property
    def is_corrupt(self) -> bool:
        return self.result == sdk.COMM_RX_CORRUPT


def _status_error_text(error: int) -> str:
    texts = {1: "result fail", 2: "instruction error", 3: "CRC error", 4: "data range error",
             5: "data length error", 6: "data limit error", 7: "access error"}  # fmt: skip
    parts = [texts.get(error & 0x7F, f"code {error & 0x7F}")] if error & 0x7F else []
    if error & 0x80:
        parts.append("hardware alert (see Hardware Error Status, address 70)")
    return ", ".join(parts)


def _to_signed(value: int, size: int) -> int:
    bits = 8 * size
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def _to_bytes(value: int, size: int) -> list[int]:
    return list(int(value & ((1 << (8 * size)) - 1)).to_bytes(size, "little"))


class LatencyPort(sdk.PortHandler):
    """``PortHandler`` whose packet timeout uses the adapter's real USB latency timer.

    The SDK computes ``timeout = bytes · t_byte + 2 · LATENCY_TIMER + 2 ms`` with a hard-coded 16 ms. The
    JoyLo udev rule sets the U2D2's FTDI latency timer to 1 ms, so a lost reply is detected in ~5 ms
    instead of ~35 ms — within one 10 ms control period.
    """

    def __init__(self, port_name: str, latency_ms: float = 1.0, margin_ms: float = 2.0) -> None:
        super().__init__(port_name)
        self.latency_ms = float(latency_ms)
        self.margin_ms = float(margin_ms)

    def timeout_ms(self, packet_length: int) -> float:
        byte_ms = 10_000.0 / self.baudrate  # 8N1: 10 bits per byte
        return byte_ms * packet_length + 2.0 * self.latency_ms + self.margin_ms

    def setPacketTimeout(self, packet_length: int) -> None:
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.timeout_ms(packet_length)


class DynamixelBus:
    """Protocol-2.0 bus: ping, single read/write, group sync read/write, modes and torque."""

    def __init__(self, port: str, baudrate: int = 3_000_000, latency_ms: float = 1.0) -> None:
        self.port_name = port
        self.baudrate = int(baudrate)
        self._port = LatencyPort(port, latency_ms)
        self._port.baudrate = self.baudrate
        self._ph = sdk.PacketHandler(2.0)
        self._lock = threading.Lock()
        self._is_open = False
        self._reads: dict[tuple, sdk.GroupSyncRead] = {}

    # --- lifecycle -----------------------------------------------------------------------------------
    def open(self) -> DynamixelBus:
        try:
            ok = self._port.openPort()
        except Exception as e:  # pyserial raises SerialException/OSError with the OS reason
            raise BusError("open", None, sdk.COMM_TX_FAIL, detail=f"cannot open {self.port_name}: {e}") from e
        if not ok:
            raise BusError("open", None, sdk.COMM_TX_FAIL, detail=f"baud rate {self.baudrate} not supported")
        self._is_open = True
        return self

    def close(self) -> None:
        if self._is_open:
            with self._lock:
                self._port.closePort()
            self._is_open = False

    def __enter__(self) -> DynamixelBus:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._is_open

    def sync_read_timeout_ms(self, n_ids: int, length: int) -> float:
        """The deadline by which a sync read of ``n_ids`` motors × ``length`` bytes is declared lost."""
        return self._port.timeout_ms((11 + length) * n_ids)

    # --- single-motor transactions --------------------------------------------------------------------
    def ping(self, dxl_id: int) -> int:
        """Model number of ``dxl_id``; raises :class:`BusError` if it does not answer."""
        with self._lock:
            model, result, error = self._ph.ping(self._port, dxl_id)
        self._check("ping", dxl_id, result, error)
        return int(model)

    def read(self, dxl_id: int, item: ControlItem) -> int:
        with self._lock:
            data, result, error = self._ph.readTxRx(self._port, dxl_id, item.address, item.size)
        self._check(f"read {item.name}", dxl_id, result, error)
        value = int.from_bytes(bytes(data[: item.size]), "little")
        return _to_signed(value, item.size) if item.signed else value

    def write(self, dxl_id: int, item: ControlItem, value: int) -> None:
        with self._lock:
            result, error = self._ph.writeTxRx(
                self._port, dxl_id, item.address, item.size, _to_bytes(int(value), item.size)
            )
        self._check(f"write {item.name}={value}", dxl_id, result, error)

    # --- group transactions ---------------------------------------------------------------------------
    def sync_read(self, ids: Sequence[int], items: Sequence[ControlItem]) -> dict[str, np.ndarray]:
        """One sync read covering ``items`` (contiguous or not, read as one address span); int64 arrays
        in ``ids`` order, keyed by item name."""
        start = min(i.address for i in items)
        length = max(i.address + i.size for i in items) - start
        key = (tuple(int(i) for i in ids), start, length)
        group = self._reads.get(key)
        if group is None:
            group = self._reads[key] = sdk.GroupSyncRead(self._port, self._ph, start, length)
            for dxl_id in key[0]:
                group.addParam(dxl_id)
        with self._lock:
            for dxl_id in key[0]:
                group.data_dict[dxl_id] = []
            result = group.txRxPacket()
        if result != sdk.COMM_SUCCESS:
            # The SDK reads replies in id order; the first id without data is the one that failed.
            missing = next((i for i in ids if not group.data_dict.get(int(i))), None)
            raise BusError(f"sync read {'+'.join(i.name for i in items)}", missing, result)
        out = {}
        for item in items:
            vals = [group.getData(int(i), item.address, item.size) for i in ids]
            if item.signed:
                vals = [_to_signed(v, item.size) for v in vals]
            out[item.name] = np.asarray(vals, np.int64)
        return out

    def read_state(self, ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """Present position (ticks, multi-turn) and present velocity (0.229 rpm units), one sync read."""
        data = self.sync_read(ids, (PRESENT_VELOCITY, PRESENT_POSITION))
        return data[PRESENT_POSITION.name], data[PRESENT_VELOCITY.name]

    def sync_write(self, item: ControlItem, ids: Sequence[int], values: Iterable[int]) -> None:
        """Broadcast sync write (no status packets): one value per id."""
        values = [int(v) for v in values]
        if len(values) != len(ids):
            raise ValueError(f"sync write {item.name}: {len(ids)} ids but {len(values)} values")
        group = sdk.GroupSyncWrite(self._port, self._ph, item.address, item.size)
        for dxl_id, v in zip(ids, values):
            group.addParam(int(dxl_id), _to_bytes(v, item.size))
        with self._lock:
            result = group.txPacket()
        self._check(f"sync write {item.name}", None, result, 0)

    # --- configuration helpers ------------------------------------------------------------------------
    def set_torque(self, ids: Iterable[int], enabled: bool) -> None:
        for dxl_id in ids:
            self.write(dxl_id, TORQUE_ENABLE, 1 if enabled else 0)

    def set_operating_mode(self, ids: Iterable[int], mode: int) -> None:
        """EEPROM item: the motors must have torque off (the motor answers with an access error otherwise)."""
        for dxl_id in ids:
            self.write(dxl_id, OPERATING_MODE, mode)

    def set_drive_mode(self, ids: Iterable[int], reverse: Iterable[bool]) -> None:
        for dxl_id, rev in zip(ids, reverse):
            self.write(dxl_id, DRIVE_MODE, DRIVE_REVERSE if rev else 0)

    @staticmethod
    def _check(op: str, dxl_id: int | None, result: int, error: int) -> None:
        if result != sdk.COMM_SUCCESS or error:
            raise BusError(op, dxl_id, result, error)
