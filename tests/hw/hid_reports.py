"""Joy-Con HID traffic for tests: input report 0x30 builders and a device that speaks it over the hidapi
device API (``write`` output reports, ``read(n, timeout_ms)`` input reports), written from the report layout
(dekuNukem's Switch reverse-engineering notes), independently of ``brs_jax.hw.joycon``."""

from __future__ import annotations

import collections
import threading
from collections.abc import Iterable

# (byte, bit) of each button in report 0x30.
BUTTON_BITS = {
    "y": (3, 0), "x": (3, 1), "b": (3, 2), "a": (3, 3), "right_sr": (3, 4), "right_sl": (3, 5),
    "r": (3, 6), "zr": (3, 7),
    "minus": (4, 0), "plus": (4, 1), "right_stick": (4, 2), "left_stick": (4, 3), "home": (4, 4),
    "capture": (4, 5),
    "down": (5, 0), "up": (5, 1), "right": (5, 2), "left": (5, 3), "left_sr": (5, 4), "left_sl": (5, 5),
    "l": (5, 6), "zl": (5, 7),
}  # fmt: skip


def pack_stick(h: int, v: int) -> bytes:
    """Two 12-bit values in 3 bytes: h low 8 | h high 4 + v low 4 | v high 8."""
    assert 0 <= h < 4096 and 0 <= v < 4096
    return bytes([h & 0xFF, (h >> 8) | ((v & 0x0F) << 4), v >> 4])


def report_0x30(
    *,
    buttons: Iterable[str] = (),
    left_stick: tuple[int, int] = (2048, 2048),
    right_stick: tuple[int, int] = (2048, 2048),
    timer: int = 0,
    battery: int = 8,
    charging: bool = False,
) -> bytes:
    """A 49-byte standard full input report."""
    r = bytearray(49)
    r[0] = 0x30
    r[1] = timer & 0xFF
    r[2] = ((battery | int(charging)) << 4) | 0x0E  # low nibble: connection info (Joy-Con, BT)
    for name in buttons:
        byte, bit = BUTTON_BITS[name]
        r[byte] |= 1 << bit
    r[6:9] = pack_stick(*left_stick)
    r[9:12] = pack_stick(*right_stick)
    r[12] = 0x80  # vibrator input report
    return bytes(r)


class FakeJoyConHID:
    """Replays queued input reports; records output reports. ``read`` blocks up to ``timeout_ms``."""

    def __init__(self) -> None:
        self.written: list[bytes] = []
        self._queue: collections.deque[bytes] = collections.deque()
        self._cv = threading.Condition()
        self.closed = False
        self.mode = None

    def push(self, report: bytes) -> None:
        with self._cv:
            self._queue.append(report)
            self._cv.notify_all()

    def write(self, data: bytes | list[int]) -> int:
        data = bytes(data)
        self.written.append(data)
        if data[0] == 0x01 and data[10] == 0x03:  # subcommand: set input report mode
            self.mode = data[11]
        return len(data)

    def read(self, size: int, timeout_ms: int = 0) -> list[int]:
        with self._cv:
            if not self._queue:
                self._cv.wait(timeout_ms / 1000)
            if self.closed:
                raise OSError("device closed")
            return list(self._queue.popleft()[:size]) if self._queue else []

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()
