"""What an operator device hands the teleoperation loop: one poll's :class:`OperatorInput`, and the
:class:`OperatorDevice` protocol every device implements (the JoyLo + Joy-Con station of ``teleop.py``, the
keyboard and gamepad of ``fallback_input.py``), so that the loop and the devices import this module and not
each other."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Protocol

import numpy as np

from brs_jax.hw.joycon_mapping import JoyConInput
from brs_jax.hw.joylo import JoyLoReading


@dataclasses.dataclass(frozen=True)
class OperatorInput:
    """One poll of the operator's devices."""

    left: JoyConInput
    right: JoyConInput
    arms: Mapping[str, np.ndarray] | None = None  # R1 arm targets (clipped), None = no arm input
    reading: JoyLoReading | None = None  # JoyLo's raw angles (for the bilateral law)
    fresh: bool = True  # False: the stick/button source went silent → the base must stop
    quit: bool = False


class OperatorDevice(Protocol):
    def poll(self) -> OperatorInput: ...

    def feedback(
        self, inp: OperatorInput, q_robot: Mapping[str, np.ndarray], qd_robot: Mapping[str, np.ndarray]
    ) -> None: ...

    def reset(self, q_arms: Mapping[str, np.ndarray]) -> None: ...

    def recover(self) -> None: ...

    def close(self) -> None: ...
