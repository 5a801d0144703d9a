"""The Joy-Cons' whole-body mapping: mobile base, torso, grippers and the recorder's buttons.

| input | output |
|---|---|
| left stick (not clicked) | base v_x (up = forward), v_y (right = −y), up to ±0.3 m/s |
| left stick clicked + horizontal | base yaw rate (right = clockwise), up to ±0.4 rad/s; translation 0 |
| right stick horizontal / vertical | waist yaw (torso_joint4) / chest lean (forward when pushed up) |
| ↑ / ↓ (left Joy-Con) | torso height along the stand–squat line of joints 1–2 |
| ZL / ZR | left / right gripper (toggle on press, or hold) |
| A / B / Y / X (right Joy-Con) | start-stop / pause / save / discard an episode |
| HOME (right) or CAPTURE (left) | software e-stop: base zeroed, arms held, latched |
| + (right) | release the e-stop (tracking resumes through engaging; the base after a zero stick) |

Differences from the original (``hardware_spec.md`` b, §11 items 3 and 7): the torso keeps its **own**
commanded state instead of adding to (and aliasing) the measured joint array; speeds are rates per second,
not steps per loop iteration, so they do not depend on the loop rate; and the hip follows the squat so the
**chest stays upright**: the three pitch joints are parallel (torso_joint3's axis is reversed), so the chest
pitch is ``q1 + q2 − q3`` and the mapping keeps ``q3 − (q1 + q2)`` (the operator's lean) fixed while the
arrows move (q1, q2).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from brs_jax import layout

EVENT_BUTTONS: Mapping[str, str] = {"a": "start_stop", "b": "pause", "y": "save", "x": "discard"}
ESTOP_BUTTONS = frozenset({"home", "capture"})  # one on each Joy-Con, away from the sticks and triggers
RELEASE_BUTTON = "plus"


@dataclasses.dataclass(frozen=True)
class JoyConInput:
    """One Joy-Con's sticks normalised to [-1, 1] (right/up positive) and its pressed buttons."""

    stick: tuple[float, float] = (0.0, 0.0)
    buttons: frozenset[str] = frozenset()


@dataclasses.dataclass(frozen=True)
class MappingConfig:
    base_max: tuple[float, float, float] = layout.BASE_CMD_LIMIT  # |v_x|, |v_y| m/s, |ω| rad/s
    waist_rate: float = 0.6  # rad/s at full deflection
    lean_rate: float = 0.5  # rad/s at full deflection
    squat_time_s: float = 3.0  # stand → full squat with an arrow held
    gripper_toggle: bool = True  # True: each press flips; False: closed while held


@dataclasses.dataclass(frozen=True)
class WholeBodyCommand:
    base: np.ndarray  # (3,) v_x, v_y, ω_z
    torso: np.ndarray  # (4,) joint targets, rad
    grippers: Mapping[str, float]  # "left"/"right" → closedness command in [0, 1] (1 = close)
    events: frozenset[str]  # recorder events pressed this step
    estop: bool = False  # an e-stop button is down (held counts: it acts as long as it is pressed)
    release: bool = False  # the release button was pressed this step


_SQUAT = np.asarray(layout.TORSO_SQUAT_J12, np.float64)
_T_LOW = np.asarray(layout.TORSO_LOW)
_T_HIGH = np.asarray(layout.TORSO_HIGH)


def torso_pose(height: float, lean: float, yaw: float) -> np.ndarray:
    """Torso joints for squat fraction ``height`` ∈ [0, 1] (0 = stand), chest ``lean`` (q3 − q1 − q2; 0 is
    upright, negative leans forward) and waist ``yaw``."""
    q12 = height * _SQUAT
    return np.array([q12[0], q12[1], q12[0] + q12[1] + lean, yaw])


class WholeBodyMapping:
    """Stateful Joy-Con → base/torso/gripper mapping; call :meth:`reset` with the measured torso first."""

    def __init__(self, config: MappingConfig = MappingConfig()) -> None:
        self.cfg = config
        self.height = 0.0
        self.lean = 0.0
        self.yaw = 0.0
        self.grippers = {"left": 0.0, "right": 0.0}
        self._prev_buttons: frozenset[str] = frozenset()

    def reset(self, torso_q: np.ndarray, grippers: Mapping[str, float] | None = None) -> None:
        """Start from a measured torso pose (projected onto the stand–squat line)."""
        q = np.asarray(torso_q, np.float64)
        self.height = float(np.clip(q[:2] @ _SQUAT / (_SQUAT @ _SQUAT), 0.0, 1.0))
        q12 = self.height * _SQUAT
        self.lean = float(q[2] - q12.sum())
        self.yaw = float(q[3])
        if grippers is not None:
            self.grippers = dict(grippers)

    def step(self, left: JoyConInput, right: JoyConInput, dt: float) -> WholeBodyCommand:
        cfg = self.cfg
        buttons = left.buttons | right.buttons
        pressed = buttons - self._prev_buttons
        self._prev_buttons = buttons

        lh, lv = left.stick
        if "left_stick" in buttons:
            base = np.array([0.0, 0.0, -lh * cfg.base_max[2]])
        else:
            base = np.array([lv * cfg.base_max[0], -lh * cfg.base_max[1], 0.0])

        rh, rv = right.stick
        self.yaw -= rh * cfg.waist_rate * dt
        self.lean -= rv * cfg.lean_rate * dt
        arrow = ("down" in buttons) - ("up" in buttons)
        self.height = float(np.clip(self.height + arrow * dt / cfg.squat_time_s, 0.0, 1.0))
        # Keep the state inside the joint limits so that a held stick never winds up beyond them.
        q12 = self.height * _SQUAT
        self.lean = float(np.clip(self.lean, _T_LOW[2] - q12.sum(), _T_HIGH[2] - q12.sum()))
        self.yaw = float(np.clip(self.yaw, _T_LOW[3], _T_HIGH[3]))
        torso = np.clip(torso_pose(self.height, self.lean, self.yaw), _T_LOW, _T_HIGH)

        for side, trigger in (("left", "zl"), ("right", "zr")):
            if cfg.gripper_toggle:
                if trigger in pressed:
                    self.grippers[side] = 1.0 - self.grippers[side]
            else:
                self.grippers[side] = 1.0 if trigger in buttons else 0.0

        events = frozenset(EVENT_BUTTONS[b] for b in pressed if b in EVENT_BUTTONS)
        estop = bool(buttons & ESTOP_BUTTONS)
        return WholeBodyCommand(
            base, torso, dict(self.grippers), events, estop, RELEASE_BUTTON in pressed and not estop
        )
