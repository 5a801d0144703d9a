"""Operator devices for users without JoyLo, for the simulated R1: the terminal keyboard and a Linux gamepad.

Both produce the same Joy-Con inputs as the real station, so the one whole-body mapping
(:mod:`brs_jax.hw.joycon_mapping`) drives the base, torso, grippers and recorder.

Keyboard (the terminal in raw mode; a key counts as held for ``hold_s`` after its last auto-repeat):

| keys | action |
|---|---|
| w / s, a / d | base forward / back, left / right |
| q / e | base yaw left / right |
| r / f | torso up (stand) / down (squat) |
| i / k, j / l | chest lean forward / back, waist left / right |
| [ / ] | select the left / right arm; 1–6 select its joint |
| + (=) / - | jog the selected joint by ``jog_step`` rad |
| z / c | left / right gripper (toggle) |
| space / p / Enter / x | start-stop / pause / save / discard an episode |
| Backspace / u | software e-stop (base zeroed, arms held) / release it |
| Esc, Ctrl-C | quit |

Gamepad (Linux joystick API, ``/dev/input/js*``, Xbox layout of the ``xpad`` driver): left stick → base
(click: yaw), right stick → waist/lean, d-pad up/down → torso height, LB/RB → grippers, A/B/Y/X →
start-stop/pause/save/discard, Back/Start → e-stop/release; the arms hold their pose.
"""

from __future__ import annotations

import os
import select
import struct
import sys
import termios
import time
import tty
from collections.abc import Callable, Mapping
from typing import IO

import numpy as np

from brs_jax import layout
from brs_jax.hw.joycon import AxisCalibration
from brs_jax.hw.joycon_mapping import JoyConInput
from brs_jax.hw.operator_device import OperatorInput
from brs_jax.hw.robot import ARM_SIDES

_ARM_LOW, _ARM_HIGH = np.asarray(layout.ARM_LOW), np.asarray(layout.ARM_HIGH)
# key → (which stick, axis index, value); "left+click" is the clicked left stick (yaw).
_STICK_KEYS = {
    "w": ("left", 1, 1.0), "s": ("left", 1, -1.0), "a": ("left", 0, -1.0), "d": ("left", 0, 1.0),
    "q": ("yaw", 0, -1.0), "e": ("yaw", 0, 1.0),
    "i": ("right", 1, 1.0), "k": ("right", 1, -1.0), "j": ("right", 0, -1.0), "l": ("right", 0, 1.0),
}  # fmt: skip
_HELD_BUTTONS = {"r": "up", "f": "down"}
_PRESS_BUTTONS = {"z": "zl", "c": "zr", " ": "a", "p": "b", "\r": "y", "\n": "y", "x": "x",
                  "\x7f": "home", "\b": "home", "u": "plus"}  # fmt: skip
_QUIT = {"\x1b", "\x03"}


class KeyboardDevice:
    """Keys from ``stream`` (default: this terminal, switched to raw mode while open)."""

    def __init__(
        self,
        stream: IO[str] | None = None,
        *,
        hold_s: float = 0.35,
        jog_step: float = 0.05,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._stream = stream if stream is not None else sys.stdin
        self._fd = self._stream.fileno()
        self._saved_tty = None
        if stream is None and os.isatty(self._fd):
            self._saved_tty = termios.tcgetattr(self._fd)
            tty.setcbreak(self._fd)
        self.hold_s = hold_s
        self.jog_step = jog_step
        self._clock = clock
        self._seen: dict[str, float] = {}
        self.arm, self.joint = "right", 0
        self._arms: dict[str, np.ndarray] | None = None

    def reset(self, q_arms: Mapping[str, np.ndarray]) -> None:
        self._arms = {s: np.asarray(q_arms[s], float).copy() for s in ARM_SIDES}

    def _keys(self) -> str:
        out = ""
        while select.select([self._fd], [], [], 0)[0]:
            chunk = os.read(self._fd, 64).decode(errors="ignore")
            if not chunk:
                break
            out += chunk
        return out

    def poll(self) -> OperatorInput:
        now = self._clock()
        pressed = set()
        quit_ = False
        for ch in self._keys():
            if ch in _QUIT:
                quit_ = True
            elif ch in "[]":
                self.arm = "left" if ch == "[" else "right"
            elif ch in "123456":
                self.joint = int(ch) - 1
            elif ch in "+=-" and self._arms is not None:
                q = self._arms[self.arm]
                q[self.joint] = np.clip(q[self.joint] + (self.jog_step if ch != "-" else -self.jog_step),
                                        _ARM_LOW[self.joint], _ARM_HIGH[self.joint])  # fmt: skip
            elif ch.lower() in _PRESS_BUTTONS or ch in _PRESS_BUTTONS:
                pressed.add(_PRESS_BUTTONS.get(ch, _PRESS_BUTTONS.get(ch.lower())))
            if ch.lower() in _STICK_KEYS or ch.lower() in _HELD_BUTTONS:
                self._seen[ch.lower()] = now
        held = {k for k, t in self._seen.items() if now - t <= self.hold_s}
        sticks = {"left": [0.0, 0.0], "right": [0.0, 0.0], "yaw": [0.0, 0.0]}
        for k in held & set(_STICK_KEYS):
            stick, axis, value = _STICK_KEYS[k]
            sticks[stick][axis] = value
        left_buttons = {_HELD_BUTTONS[k] for k in held & set(_HELD_BUTTONS)} | (pressed & {"zl"})
        if any(sticks["yaw"]):
            sticks["left"] = sticks["yaw"]
            left_buttons.add("left_stick")
        left = JoyConInput(tuple(sticks["left"]), frozenset(left_buttons))  # type: ignore[arg-type]
        right = JoyConInput(tuple(sticks["right"]), frozenset(pressed - {"zl"}))  # type: ignore[arg-type]
        arms = {s: v.copy() for s, v in self._arms.items()} if self._arms is not None else None
        return OperatorInput(left, right, arms, None, True, quit_)

    def feedback(
        self, inp: OperatorInput, q_robot: Mapping[str, np.ndarray], qd_robot: Mapping[str, np.ndarray]
    ) -> None:
        pass

    def recover(self) -> None:
        pass

    def close(self) -> None:
        if self._saved_tty is not None:
            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved_tty)


# --- gamepad ----------------------------------------------------------------------------------------
JS_EVENT = struct.Struct("<IhBB")  # time (ms), value, type, number — linux/joystick.h
JS_BUTTON, JS_AXIS, JS_INIT = 0x01, 0x02, 0x80
_PAD_BUTTONS = {0: "a", 1: "b", 2: "x", 3: "y", 4: "zl", 5: "zr", 6: "home", 7: "plus", 9: "left_stick"}
_PAD_AXIS = AxisCalibration(center_range=(-2500.0, 2500.0), limits=(-32767.0, 32767.0))


class GamepadDevice:
    """A gamepad through the kernel's joystick interface (no extra library)."""

    def __init__(self, path: str = "/dev/input/js0", *, fd: int | None = None) -> None:
        self.path = path
        self._fd = fd if fd is not None else os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        self.axes: dict[int, int] = {}
        self.buttons: dict[int, int] = {}

    def _drain(self) -> None:
        while select.select([self._fd], [], [], 0)[0]:
            try:
                data = os.read(self._fd, JS_EVENT.size * 64)
            except BlockingIOError:
                return
            if not data:
                return
            for k in range(0, len(data) - JS_EVENT.size + 1, JS_EVENT.size):
                _, value, kind, number = JS_EVENT.unpack_from(data, k)
                if kind & JS_AXIS:
                    self.axes[number] = value
                elif kind & JS_BUTTON:
                    self.buttons[number] = value

    def poll(self) -> OperatorInput:
        self._drain()
        ax = lambda i: _PAD_AXIS.normalize(float(self.axes.get(i, 0)), 0.0)  # noqa: E731
        # Joystick axes grow down; the Joy-Con convention (and the mapping) wants up positive.
        left_stick, right_stick = (ax(0), -ax(1)), (ax(3), -ax(4))
        pressed = {name for b, name in _PAD_BUTTONS.items() if self.buttons.get(b)}
        hat_y = self.axes.get(7, 0)
        if hat_y < 0:
            pressed.add("up")
        elif hat_y > 0:
            pressed.add("down")
        left = JoyConInput(left_stick, frozenset(pressed & {"zl", "left_stick", "up", "down"}))
        right = JoyConInput(right_stick, frozenset(pressed & {"zr", "a", "b", "x", "y", "home", "plus"}))
        return OperatorInput(left, right)

    def feedback(
        self, inp: OperatorInput, q_robot: Mapping[str, np.ndarray], qd_robot: Mapping[str, np.ndarray]
    ) -> None:
        pass

    def reset(self, q_arms: Mapping[str, np.ndarray]) -> None:
        pass

    def recover(self) -> None:
        pass

    def close(self) -> None:
        os.close(self._fd)
