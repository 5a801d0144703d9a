"""The raw-observation contract (``docs/architecture.md`` §1) shared by :mod:`brs_jax.policy`, the server and
the hardware process: :class:`ObsSpec` (what one step must hold for a model) and
:func:`validate_observation` (its check, naming the field it rejects, and the canonical form). numpy only;
a rejected observation raises the wire format's ``ProtocolError`` (code ``bad_observation``), which the
server sends back as is.

The physical ranges of the R1's proprioception (``PHYSICAL_RANGES``) are what a raw observation must lie in
and what ``brs_jax.data verify`` expects of recorded joint states and actions. Built from ``layout``'s
limits.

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
from collections.abc import Mapping
from typing import Any

import numpy as np

from brs_jax import layout
from brs_jax_client.protocol import BAD_OBSERVATION, ProtocolError, brief

JOINT_MARGIN_RAD = 0.2
BASE_VEL_MARGIN = 0.5  # a fraction of layout.BASE_VEL_LIMIT
GRIPPER_MARGIN_MM = 10.0
MAX_ARM_COLUMNS = 64  # arms may carry extra columns (the reference reads the first 6)
_FLOATS = ("float16", "float32", "float64")  # the wire's float dtypes, accepted and converted to float32
MODALITIES = ("pointcloud", "goal", "image")  # what carries the scene: a cloud, a goal vector, camera images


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


@dataclasses.dataclass(frozen=True)
class ObsSpec:
    """What one raw observation step must hold for a model: proprioception always; the point cloud
    (≤ ``max_points`` points) or the goal (``goal_dim``), depending on the modality (``"image"``: neither,
    the image models); and the image ``rgb/<camera>`` (H, W, 3) uint8 of each of ``cameras``, of exactly
    ``image_size`` (H, W) when that is given (a model compiled for one size)."""

    modality: str  # "pointcloud", "goal" or "image"
    max_points: int = layout.NUM_POINTS
    goal_dim: int = 3
    cameras: tuple[str, ...] = ()
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.modality not in MODALITIES:
            raise ValueError(f"ObsSpec.modality must be one of {MODALITIES}, got {self.modality!r}")
        if any(c not in layout.CAMERAS for c in self.cameras):
            raise ValueError(f"ObsSpec.cameras={self.cameras}: expected names of {layout.CAMERAS}")
        if self.modality == "image" and not self.cameras:
            raise ValueError("ObsSpec(modality='image') needs the cameras whose images it reads")
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) < 1):
            raise ValueError(f"ObsSpec.image_size={self.image_size}: expected (H, W) of positive sizes")

    @property
    def required(self) -> tuple[str, ...]:
        extra = {
            "pointcloud": (layout.POINTCLOUD_XYZ, layout.POINTCLOUD_RGB),
            "goal": (layout.GOAL,),
            "image": (),
        }[self.modality]
        return (*layout.PROP_KEYS, *extra, *(layout.rgb_key(c) for c in self.cameras))

    @property
    def allowed(self) -> tuple[str, ...]:
        return (*self.required, layout.POINTCLOUD_MASK) if self.modality == "pointcloud" else self.required

    def describe(self) -> dict[str, dict[str, Any]]:
        """Per key: shape (``M`` = points, ``K`` ≥ 6 columns), dtype and whether it is required."""
        out: dict[str, dict[str, Any]] = {}
        for k in layout.PROP_KEYS:
            width = layout.PROP_DIMS[k]
            shape = ["K"] if k in ("qpos/left_arm", "qpos/right_arm") else ([] if width == 1 else [width])
            out[k] = {"shape": shape, "dtype": "float32", "required": True}
        if self.modality == "pointcloud":
            out[layout.POINTCLOUD_XYZ] = {"shape": ["M", 3], "dtype": "float32", "required": True}
            out[layout.POINTCLOUD_RGB] = {"shape": ["M", 3], "dtype": "uint8", "required": True}
            out[layout.POINTCLOUD_MASK] = {"shape": ["M"], "dtype": "bool", "required": False}
        elif self.modality == "goal":
            out[layout.GOAL] = {"shape": [self.goal_dim], "dtype": "float32", "required": True}
        image_shape = ["H", "W"] if self.image_size is None else list(self.image_size)
        for c in self.cameras:
            out[layout.rgb_key(c)] = {"shape": [*image_shape, 3], "dtype": "uint8", "required": True}
        return out

    def to_dict(self) -> dict[str, Any]:
        extra: dict[str, Any] = {"cameras": list(self.cameras)} if self.cameras else {}
        if self.image_size is not None:
            extra["image_size"] = list(self.image_size)
        return {"modality": self.modality, "max_points": self.max_points, "goal_dim": self.goal_dim,
                **extra, "keys": self.describe()}  # fmt: skip


def _float(field: str, a: np.ndarray, shape_text: str) -> np.ndarray:
    if a.dtype.name not in _FLOATS:
        raise ProtocolError(
            BAD_OBSERVATION, field, f"expected float32 {shape_text}, got {a.dtype.name} {tuple(a.shape)}"
        )
    a = a.astype(np.float32, copy=False)
    bad = ~np.isfinite(a)
    if bad.any():
        first = np.unravel_index(int(np.argmax(bad)), a.shape) if a.ndim else ()
        raise ProtocolError(
            BAD_OBSERVATION, field, f"{int(bad.sum())} non-finite value(s) (NaN/inf), first at index "
            f"{tuple(int(i) for i in first)}; send only finite numbers (drop invalid points from the cloud)"
        )  # fmt: skip
    return a


def _in_range(field: str, key: str, a: np.ndarray) -> np.ndarray:
    """``a`` if every value lies in the key's physical range (``observation.PHYSICAL_RANGES``), else the
    error naming the key, the first bad value and the range."""
    r = PHYSICAL_RANGES[key]
    bad = r.outside(a)
    if bad is not None:
        count, index, value = bad
        raise ProtocolError(
            BAD_OBSERVATION, field, f"{count} value(s) outside the robot's range; {value:.6g} at index {index} "
            f"is not in {r.bounds(index)}; check the units and the joint order"
        )  # fmt: skip
    return a


def validate_observation(raw: Mapping[str, Any], spec: ObsSpec) -> dict[str, np.ndarray]:
    """Check one raw observation step (§1) and return it in canonical form: float32 (float16/64 are
    converted), arms cut to 6 columns, grippers as () scalars, the cloud's mask as bool. Proprioception
    must lie in the robot's physical ranges (``observation.PHYSICAL_RANGES``). Raises :class:`ProtocolError`
    naming the key (``obs/<key>``), what was expected and what came."""
    if not isinstance(raw, Mapping):
        raise ProtocolError(BAD_OBSERVATION, "obs", f"expected a dict of arrays, got {type(raw).__name__}")
    unknown = sorted(str(k) for k in raw if k not in spec.allowed)
    if unknown:
        raise ProtocolError(
            BAD_OBSERVATION,
            f"obs/{unknown[0][:60]}",
            f"unknown key(s) {brief(unknown)}; expected {list(spec.allowed)}",
        )
    missing = [k for k in spec.required if k not in raw]
    if missing:
        raise ProtocolError(BAD_OBSERVATION, f"obs/{missing[0]}", f"missing key(s) {missing}")
    out: dict[str, np.ndarray] = {}
    for k in layout.PROP_KEYS:
        field, a = f"obs/{k}", np.asarray(raw[k])
        width = layout.PROP_DIMS[k]
        if k in ("qpos/left_arm", "qpos/right_arm"):
            if a.ndim != 1 or not 6 <= a.shape[0] <= MAX_ARM_COLUMNS:
                raise ProtocolError(
                    BAD_OBSERVATION, field, f"expected float32 of shape (K,) with 6 ≤ K ≤ {MAX_ARM_COLUMNS} "
                    f"(the first 6 are used), got {a.dtype.name} {tuple(a.shape)}"
                )  # fmt: skip
            out[k] = _in_range(field, k, _float(field, a[:6], "(6,)"))
        elif width == 1:
            if a.shape not in ((), (1,)):
                raise ProtocolError(
                    BAD_OBSERVATION,
                    field,
                    f"expected a float32 scalar (stroke in mm), got {a.dtype.name} {tuple(a.shape)}",
                )
            out[k] = _in_range(field, k, _float(field, a.reshape(()), "()"))
        else:
            if a.shape != (width,):
                raise ProtocolError(
                    BAD_OBSERVATION,
                    field,
                    f"expected float32 of shape ({width},), got {a.dtype.name} {tuple(a.shape)}",
                )
            out[k] = _in_range(field, k, _float(field, a, f"({width},)"))
    for c in spec.cameras:
        key = layout.rgb_key(c)
        img = np.asarray(raw[key])
        size = "(H, W, 3)" if spec.image_size is None else f"{(*spec.image_size, 3)}"
        if (
            img.dtype != np.uint8
            or img.ndim != 3
            or img.shape[-1] != 3
            or (spec.image_size is not None and img.shape[:2] != tuple(spec.image_size))
        ):
            raise ProtocolError(
                BAD_OBSERVATION, f"obs/{key}", f"expected uint8 of shape {size}, got {img.dtype.name} {tuple(img.shape)}"
            )  # fmt: skip
        out[key] = img
    if spec.modality == "image":
        return out
    if spec.modality == "goal":
        a = np.asarray(raw[layout.GOAL])
        if a.shape != (spec.goal_dim,):
            raise ProtocolError(
                BAD_OBSERVATION,
                "obs/goal",
                f"expected float32 of shape ({spec.goal_dim},), got {a.dtype.name} {tuple(a.shape)}",
            )
        out[layout.GOAL] = _float("obs/goal", a, f"({spec.goal_dim},)")
        return out
    xyz = np.asarray(raw[layout.POINTCLOUD_XYZ])
    f_xyz = f"obs/{layout.POINTCLOUD_XYZ}"
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] > spec.max_points:
        raise ProtocolError(
            BAD_OBSERVATION, f_xyz, f"expected float32 of shape (M, 3) with M ≤ {spec.max_points}, "
            f"got {xyz.dtype.name} {tuple(xyz.shape)}"
        )  # fmt: skip
    m = xyz.shape[0]
    out[layout.POINTCLOUD_XYZ] = _float(f_xyz, xyz, f"(M, 3) with M ≤ {spec.max_points}")
    rgb = np.asarray(raw[layout.POINTCLOUD_RGB])
    if rgb.dtype != np.uint8 or rgb.shape != (m, 3):
        raise ProtocolError(
            BAD_OBSERVATION, f"obs/{layout.POINTCLOUD_RGB}",
            f"expected uint8 of shape ({m}, 3) (one colour per point of pointcloud/xyz), got {rgb.dtype.name} {tuple(rgb.shape)}",
        )  # fmt: skip
    out[layout.POINTCLOUD_RGB] = rgb
    if layout.POINTCLOUD_MASK in raw:
        mask = np.asarray(raw[layout.POINTCLOUD_MASK])
        if mask.dtype != np.bool_ or mask.shape != (m,):
            raise ProtocolError(
                BAD_OBSERVATION, f"obs/{layout.POINTCLOUD_MASK}",
                f"expected bool of shape ({m},) (True = real point), got {mask.dtype.name} {tuple(mask.shape)}",
            )  # fmt: skip
        out[layout.POINTCLOUD_MASK] = mask
    return out
