"""Nintendo Joy-Cons over Bluetooth HID: input report 0x30, stick calibration, a rescaling dead-zone.

The HID transport is ``hidapi`` (PyPI ``hidapi``; the ctypes ``hid`` package works too — both import as
``hid``), imported only when a device is opened, so parsing, calibration and tests need no library and no
controller. Report 0x30 ("standard full", ~66 Hz) carries, after the report id: timer (1), battery and
connection (1), buttons (3: right, shared, left), left stick (3), right stick (3), vibrator (1), IMU (36).
Each stick is two 12-bit values: ``h = b0 | (b1 & 0x0F) << 8``, ``v = b1 >> 4 | b2 << 4``.

Dead-zone fix: the original zeroes the centre range and then maps linearly from the centre, so the output
jumps from 0 to about 0.2·max at the dead-zone edge. Here the output is rescaled to start at 0 on the edge
and reach ±1 at the calibrated limits, continuous everywhere.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
from collections.abc import Iterable, Mapping
from typing import Any

from brs_jax.atomic import atomic_open

VENDOR_ID = 0x057E
PRODUCT_ID = {"left": 0x2006, "right": 0x2007}
REPORT_STANDARD_FULL = 0x30
REPORT_LENGTH = 49
SUBCMD_SET_INPUT_MODE = 0x03
NEUTRAL_RUMBLE = bytes([0x00, 0x01, 0x40, 0x40, 0x00, 0x01, 0x40, 0x40])

# Button name → (byte index in the report, bit mask).
BUTTONS: Mapping[str, tuple[int, int]] = {
    "y": (3, 0x01), "x": (3, 0x02), "b": (3, 0x04), "a": (3, 0x08),
    "right_sr": (3, 0x10), "right_sl": (3, 0x20), "r": (3, 0x40), "zr": (3, 0x80),
    "minus": (4, 0x01), "plus": (4, 0x02), "right_stick": (4, 0x04), "left_stick": (4, 0x08),
    "home": (4, 0x10), "capture": (4, 0x20),
    "down": (5, 0x01), "up": (5, 0x02), "right": (5, 0x04), "left": (5, 0x08),
    "left_sr": (5, 0x10), "left_sl": (5, 0x20), "l": (5, 0x40), "zl": (5, 0x80),
}  # fmt: skip
STICK_BYTES = {"left": 6, "right": 9}
AXES = ("horizontal", "vertical")


class JoyConError(RuntimeError):
    """A malformed report, a missing controller or a bad calibration."""


@dataclasses.dataclass(frozen=True)
class JoyConReport:
    """One parsed 0x30 report: raw 12-bit sticks (0–4095), pressed buttons, battery level 0–4."""

    timer: int
    battery_level: int
    charging: bool
    buttons: frozenset[str]
    sticks: Mapping[str, tuple[int, int]]  # "left"/"right" → (horizontal, vertical)


def parse_report(data: bytes | bytearray | Iterable[int]) -> JoyConReport:
    """Parse a standard full input report (id 0x30); raises :class:`JoyConError` on anything else."""
    data = bytes(data)
    if len(data) < 12 or data[0] != REPORT_STANDARD_FULL:
        head = data[:1].hex() or "nothing"
        raise JoyConError(f"expected a Joy-Con input report 0x30 of {REPORT_LENGTH} bytes, got 0x{head} "
                          f"({len(data)} bytes)")  # fmt: skip
    buttons = frozenset(name for name, (byte, mask) in BUTTONS.items() if data[byte] & mask)
    sticks = {}
    for side, i in STICK_BYTES.items():
        b0, b1, b2 = data[i], data[i + 1], data[i + 2]
        sticks[side] = (b0 | (b1 & 0x0F) << 8, b1 >> 4 | b2 << 4)
    battery = data[2] >> 4
    return JoyConReport(data[1], battery >> 1, bool(battery & 1), buttons, sticks)


# --- calibration and dead-zone ------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class AxisCalibration:
    """Raw values of one stick axis: the range it rests in untouched, and the full travel."""

    center_range: tuple[float, float]
    limits: tuple[float, float]

    def __post_init__(self) -> None:
        (c0, c1), (lo, hi) = self.center_range, self.limits
        if not lo < c0 <= c1 < hi:
            raise JoyConError(
                f"stick axis calibration needs limits[0] < center_range[0] <= center_range[1] < limits[1], "
                f"got center_range={self.center_range}, limits={self.limits}; recalibrate the Joy-Cons"
            )

    @property
    def center(self) -> float:
        return 0.5 * (self.center_range[0] + self.center_range[1])

    def normalize(self, raw: float, margin: float = 0.1) -> float:
        """Raw → [-1, 1]. Zero inside the dead-zone (the resting range plus ``margin`` of the half-travel),
        then linear from 0 at the dead-zone edge to ±1 at the limits: continuous, no jump."""
        c = self.center
        if raw >= c:
            half, rest = self.limits[1] - c, self.center_range[1] - c
        else:
            half, rest = c - self.limits[0], c - self.center_range[0]
        x = min(abs(raw - c) / half, 1.0)
        dz = min(rest / half + margin, 0.9)
        out = max(0.0, x - dz) / (1.0 - dz)
        return out if raw >= c else -out


def calibrate_axis(idle: Iterable[float], sweep: Iterable[float]) -> AxisCalibration:
    """From samples with the stick untouched and samples while circling it to its limits."""
    idle, sweep = list(idle), list(sweep)
    if not idle or not sweep:
        raise JoyConError("stick calibration needs samples at rest and while circling the stick")
    return AxisCalibration((min(idle), max(idle)), (min(sweep + idle), max(sweep + idle)))


@dataclasses.dataclass(frozen=True)
class StickCalibration:
    """Both sticks' axes; saved in the original's nested layout
    ``{joystick: {left|right: {horizontal|vertical: {center_range, limits}}}}`` as JSON (or YAML)."""

    axes: Mapping[str, Mapping[str, AxisCalibration]]

    def normalize(self, side: str, raw: tuple[int, int], margin: float = 0.1) -> tuple[float, float]:
        return tuple(self.axes[side][a].normalize(v, margin) for a, v in zip(AXES, raw))  # type: ignore[return-value]

    def to_dict(self) -> dict[str, Any]:
        return {"joystick": {
            side: {a: {"center_range": list(c.center_range), "limits": list(c.limits)} for a, c in ax.items()}
            for side, ax in self.axes.items()
        }}  # fmt: skip

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "Joy-Con calibration") -> StickCalibration:
        try:
            js = d["joystick"]
            axes = {
                side: {a: AxisCalibration(tuple(js[side][a]["center_range"]), tuple(js[side][a]["limits"]))
                       for a in AXES}
                for side in ("left", "right")
            }  # fmt: skip
        except (KeyError, TypeError) as e:
            raise JoyConError(
                f"{where}: expected joystick.{{left,right}}.{{horizontal,vertical}}.{{center_range,limits}}, "
                f"missing {e}"
            ) from e
        return cls(axes)

    def save(self, path: str) -> None:
        """Atomic (temp file + rename); YAML for ``.yaml``/``.yml``, JSON otherwise."""
        with atomic_open(path) as f:
            if path.endswith((".yaml", ".yml")):
                import yaml

                yaml.safe_dump(self.to_dict(), f)
            else:
                json.dump(self.to_dict(), f, indent=1)

    @classmethod
    def load(cls, path: str) -> StickCalibration:
        """Loads our JSON or the original's ``joycon_calibration.yaml``."""
        if not os.path.exists(path):
            raise JoyConError(
                f"no Joy-Con calibration at {path!r}: run python -m brs_jax.hw.teleop --calibrate-joycons"
            )
        with open(path) as f:
            if path.endswith((".yaml", ".yml")):
                import yaml

                doc = yaml.safe_load(f)
            else:
                try:
                    doc = json.load(f)
                except json.JSONDecodeError as e:
                    raise JoyConError(f"{path}: invalid JSON: {e}") from e
        return cls.from_dict(doc, path)


class StickFilter:
    """The original's first-order smoothing of raw stick values, ``s ← 0.9·raw + 0.1·s``."""

    def __init__(self, alpha: float = 0.9) -> None:
        self.alpha = alpha
        self._s: dict[str, tuple[float, float]] = {}

    def __call__(self, side: str, raw: tuple[int, int]) -> tuple[float, float]:
        prev = self._s.get(side)
        s = raw if prev is None else tuple(self.alpha * r + (1 - self.alpha) * p for r, p in zip(raw, prev))
        self._s[side] = s  # type: ignore[assignment]
        return s  # type: ignore[return-value]


# --- the HID device -----------------------------------------------------------------------------------
def subcommand_report(counter: int, subcommand: int, args: bytes = b"") -> bytes:
    """Output report 0x01: packet counter, neutral rumble, subcommand id and arguments."""
    return bytes([0x01, counter & 0x0F]) + NEUTRAL_RUMBLE + bytes([subcommand]) + args


def open_hid(side: str) -> Any:
    """Open the first Joy-Con (L or R) with hidapi; an object with ``read(n, timeout_ms)``/``write(data)``."""
    try:
        import hid
    except ImportError as e:
        raise JoyConError(
            "Joy-Cons need the hidapi package: pip install 'brs-jax[hw]' (and pair them over Bluetooth)"
        ) from e
    pid = PRODUCT_ID[side]
    found = hid.enumerate(VENDOR_ID, pid)
    if not found:
        raise JoyConError(
            f"no {side} Joy-Con (USB id {VENDOR_ID:04x}:{pid:04x}) found: pair it over Bluetooth and check "
            "the udev rule that makes /dev/hidraw* readable (docs/hardware.md)"
        )
    if hasattr(hid, "device"):  # hidapi (Cython)
        dev = hid.device()
        dev.open_path(found[0]["path"])
        return dev
    return hid.Device(path=found[0]["path"])  # the ctypes ``hid`` package


class JoyConDevice:
    """One Joy-Con: switches it to report 0x30 and keeps the newest parsed report (reader thread)."""

    def __init__(self, side: str, device: Any | None = None, *, clock: Any = time.monotonic) -> None:
        if side not in PRODUCT_ID:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        self.side = side
        self._dev = device
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: tuple[float, JoyConReport] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.reports = 0

    def open(self) -> JoyConDevice:
        if self._dev is None:
            self._dev = open_hid(self.side)
        self._dev.write(subcommand_report(0, SUBCMD_SET_INPUT_MODE, bytes([REPORT_STANDARD_FULL])))
        self._thread = threading.Thread(target=self._read_loop, name=f"joycon-{self.side}", daemon=True)
        self._thread.start()
        return self

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._dev.read(REPORT_LENGTH, 50)
            except Exception as e:  # a disconnect: kept for the caller, which sees the reports go stale
                self.error = e
                return
            if len(data) >= 12 and data[0] == REPORT_STANDARD_FULL:  # other reports: subcommand replies
                report = parse_report(data)
                with self._lock:
                    self._latest = (self._clock(), report)
                    self.reports += 1

    def latest(self) -> tuple[float, JoyConReport] | None:
        """(arrival time, report) of the newest report, or None before the first."""
        with self._lock:
            return self._latest

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self._dev is not None:
            self._dev.close()
