"""The one action → robot-command mapping, shared by the simulator (jax arrays, traced inside the step) and
the robot host (numpy, ``brs_jax.hw.robot.R1Interface``), so that an action means the same on both.

Input: the raw action parts of ``NormStats.unnormalize_actions`` — base velocity (m/s, m/s, rad/s), torso
and arm joint targets (rad), gripper closedness in [0, 1] (1 = close). Output, as the reference's
``R1Interface.control`` publishes it:

* base: zeroed below the deadband (``layout.BASE_CMD_DEADBAND``), clipped to ``base_limit``. On the robot the
  reference rollouts un-normalise base actions with their per-task deploy range and clip to the same range
  (``TaskSpec.deploy_mobile_base_vel``); a served policy un-normalises with the training range, so
  :meth:`CommandLimits.for_task` re-maps that range onto the deploy range first (``base_action_range``);
* joints: clipped to the URDF limits;
* grippers: stroke ``close + (1 − a)(open − close)`` in mm, clipped to the 0–100 mm travel, with the task's
  close stroke and the one open stroke ``layout.GRIPPER_OPEN_STROKE``.

Only numpy and ``layout`` are imported; jax arrays are handled with ``jax.numpy`` when they come in.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from brs_jax import layout
from brs_jax.normalize import _xp

JOINT_LOW: Mapping[str, tuple[float, ...]] = {
    "torso": layout.TORSO_LOW,
    "left_arm": layout.ARM_LOW,
    "right_arm": layout.ARM_LOW,
}
JOINT_HIGH: Mapping[str, tuple[float, ...]] = {
    "torso": layout.TORSO_HIGH,
    "left_arm": layout.ARM_HIGH,
    "right_arm": layout.ARM_HIGH,
}

Range3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class CommandLimits:
    """How actions become commands. Defaults: the teleop scripts' (close stroke 1 mm, base ±0.3/0.3/0.4)."""

    base_limit: Range3 = layout.BASE_CMD_LIMIT
    base_deadband: Range3 = layout.BASE_CMD_DEADBAND
    gripper_close_stroke: float = 1.0
    gripper_open_stroke: float = layout.GRIPPER_OPEN_STROKE
    # (low, high) the incoming base velocities were un-normalised with; None: take them as they are.
    base_action_range: tuple[Range3, Range3] | None = None

    @classmethod
    def for_task(cls, spec: layout.TaskSpec) -> CommandLimits:
        """The reference rollout's settings of ``spec``: its close stroke, its deploy base range as the
        limit, and base actions (un-normalised with the training range) re-mapped onto that range."""
        remap = None
        if spec.deploy_mobile_base_vel is not None:
            remap = (spec.mobile_base_vel_action_min, spec.mobile_base_vel_action_max)
        return cls(
            base_limit=spec.deploy_base_limit,
            gripper_close_stroke=spec.gripper_close_stroke,
            base_action_range=remap,
        )


def base_command(base: Any, limits: CommandLimits) -> Any:
    """(…, 3) base velocity → the commanded one: re-mapped (see :class:`CommandLimits`), deadband, clip."""
    xp = _xp(base)
    if limits.base_action_range is not None:
        lo, hi = (np.asarray(r, np.float64) for r in limits.base_action_range)
        lim = np.asarray(limits.base_limit, np.float64)
        # The normalised action y = 2 (v − lo) / (hi − lo) − 1 ∈ [−1, 1], un-normalised with ±limit.
        base = (2.0 * (base - lo) / (hi - lo) - 1.0) * lim
    base = xp.where(xp.abs(base) < np.asarray(limits.base_deadband), 0.0, base)
    limit = np.asarray(limits.base_limit)
    return xp.clip(base, -limit, limit)


def joint_targets(group: str, q: Any) -> Any:
    """Torso (4,) or arm (6,) targets clipped to the joint limits."""
    return _xp(q).clip(q, np.asarray(JOINT_LOW[group]), np.asarray(JOINT_HIGH[group]))


def gripper_stroke(closedness: Any, limits: CommandLimits) -> Any:
    """Closedness a ∈ [0, 1] (1 = close) → stroke in mm, ``close + (1 − a)(open − close)``, in the travel."""
    close, open_ = limits.gripper_close_stroke, limits.gripper_open_stroke
    stroke = close + (1.0 - closedness) * (open_ - close)
    return _xp(stroke).clip(stroke, *layout.GRIPPER_STROKE_RANGE)


def robot_command(parts: Mapping[str, Any], limits: CommandLimits) -> dict[str, Any]:
    """Raw action parts {ACTION_KEYS: array} → {"mobile_base": velocity, "torso"/"left_arm"/"right_arm":
    joint targets, "left_gripper"/"right_gripper": strokes in mm}."""
    out = {"mobile_base": base_command(parts["mobile_base"], limits)}
    for g in ("torso", "left_arm", "right_arm"):
        out[g] = joint_targets(g, parts[g])
    for g in ("left_gripper", "right_gripper"):
        out[g] = gripper_stroke(parts[g], limits)
    return out
