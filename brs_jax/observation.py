"""The physical ranges of the R1's proprioception: what the server and :class:`~brs_jax.policy.Policy` accept
in a raw observation (``protocol.validate_observation``) and what ``brs_jax.data verify`` expects of
recorded joint states and actions. Built from ``layout``'s limits; numpy only.

The ranges are the limits widened by a margin. They reject readings no R1 can produce (a glitch, degrees
sent as radians, garbage such as 2e38), never a real one: encoders read a few hundredths of a radian past
the URDF limits (calibration offsets, the simulator's soft joint limits), so 0.2 rad (11.5°) is far outside
what a joint reaches and still far inside a unit error (1 rad read as degrees is 57). Odometry
differentiates wheel encoders and spikes past the base's velocity limits on wheel slip, hence half the limit
again; gripper strokes get 10 mm on their 0–100 mm range (sensor offsets).
"""

from __future__ import annotations

import dataclasses
import types

import numpy as np

from brs_jax import layout

JOINT_MARGIN_RAD = 0.2
BASE_VEL_MARGIN = 0.5  # a fraction of layout.BASE_VEL_LIMIT
GRIPPER_MARGIN_MM = 10.0


@dataclasses.dataclass(frozen=True, eq=False)
class Range:
    """Per-column bounds of one proprioception key (``layout.PROP_KEYS``), the unit and where they come
    from (for error messages)."""

    low: np.ndarray
    high: np.ndarray
    unit: str
    source: str

    def outside(self, x: np.ndarray, slack: float = 0.0) -> tuple[int, tuple[int, ...], float] | None:
        """Values of ``x`` (shape (..., width) or (...) for one column) outside the range, widened by
        ``slack`` times its width on each side: (how many, the index of the first, its value), or None."""
        x = np.asarray(x)
        span = self.high - self.low
        low, high = self.low - slack * span, self.high + slack * span
        if len(self.low) == 1:  # a gripper: (...) or (..., 1)
            low, high = low[0], high[0]
        bad = (x < low) | (x > high)
        if not bad.any():
            return None
        first = np.unravel_index(int(np.argmax(bad)), bad.shape)
        return int(bad.sum()), tuple(int(i) for i in first), float(x[first])

    def bounds(self, index: tuple[int, ...], slack: float = 0.0) -> str:
        """``[low, high] unit (source)`` of the column of ``index``, widened by ``slack`` as in :meth:`outside`."""
        col = index[-1] if len(self.low) > 1 and index else 0
        span = self.high[col] - self.low[col]
        low, high = self.low[col] - slack * span, self.high[col] + slack * span
        return f"[{low:.4g}, {high:.4g}] {self.unit} ({self.source})"


def _joint(low: tuple[float, ...], high: tuple[float, ...], name: str) -> Range:
    lo, hi = np.asarray(low, np.float64), np.asarray(high, np.float64)
    return Range(
        lo - JOINT_MARGIN_RAD,
        hi + JOINT_MARGIN_RAD,
        "rad",
        f"layout.{name}_LOW/HIGH ± {JOINT_MARGIN_RAD} rad",
    )


_VEL = np.asarray(layout.BASE_VEL_LIMIT, np.float64) * (1.0 + BASE_VEL_MARGIN)
_STROKE = Range(
    np.asarray([layout.GRIPPER_STROKE_RANGE[0] - GRIPPER_MARGIN_MM]),
    np.asarray([layout.GRIPPER_STROKE_RANGE[1] + GRIPPER_MARGIN_MM]),
    "mm",
    f"layout.GRIPPER_STROKE_RANGE ± {GRIPPER_MARGIN_MM} mm",
)
PHYSICAL_RANGES: types.MappingProxyType[str, Range] = types.MappingProxyType(
    {
        "odom/base_velocity": Range(
            -_VEL,
            _VEL,
            "(m/s, m/s, rad/s)",
            f"{1 + BASE_VEL_MARGIN} × layout.BASE_VEL_LIMIT {layout.BASE_VEL_LIMIT}",
        ),
        "qpos/torso": _joint(layout.TORSO_LOW, layout.TORSO_HIGH, "TORSO"),
        "qpos/left_arm": _joint(layout.ARM_LOW, layout.ARM_HIGH, "ARM"),
        "qpos/right_arm": _joint(layout.ARM_LOW, layout.ARM_HIGH, "ARM"),
        "qpos/left_gripper": _STROKE,
        "qpos/right_gripper": _STROKE,
    }
)
