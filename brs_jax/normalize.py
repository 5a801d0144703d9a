"""Normalisation of actions, proprioception and camera images: the one implementation used by training, the simulator,
evaluation and the inference server.

The statistics live in a versioned, self-describing :class:`NormStats` that is written as JSON next to every
checkpoint and bundle and validated when loaded. The functions work on numpy arrays (data loader, robot side;
jax is then never imported) and on jax arrays or tracers (jitted simulator and sampler) alike.

Reference conventions (``wbvima_spec.md`` a.2, e.2):
  * torso / arms: min-max with the fixed joint ranges to [-1, 1], not clipped (values far outside, beyond
    ``MAX_SPANS`` ranges from the interval, are clamped there first so that no finite input overflows);
  * mobile base action and odometry observation: min-max with the task's base-velocity range, clipped;
  * grippers: binarised, stroke <= 50 mm is closed = +1, otherwise -1 — actions compared as given (float64
    recordings in float64), gripper states after a float32 cast, as the reference's dataset; un-normalised
    to the [0, 1] "closedness" command of ``R1Interface`` (1.0 if the prediction is > 0, else 0.0).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

from brs_jax import layout
from brs_jax.atomic import write_text_atomic

FORMAT_VERSION = 1
# An unclipped min-max input is clamped to [low - MAX_SPANS·span, high + MAX_SPANS·span] before scaling:
# 2 (x - low) overflows float32 to inf for |x| ≳ 1.7e38 (and inf - inf is NaN downstream), while no real
# reading is anywhere near that far out, so the clamp is the identity for every real value (bit for bit)
# and keeps normalised values within ±(2·MAX_SPANS + 1), finite through the network.
MAX_SPANS = 1e4


class NormStatsError(ValueError):
    """Raised for malformed or mismatched normalisation statistics."""


def _xp(x: Any) -> Any:
    """numpy for host arrays, jax.numpy for jax arrays and tracers (imported only when needed)."""
    if isinstance(x, (np.ndarray, np.generic, float, int, list, tuple)):
        return np
    import jax.numpy as jnp

    return jnp


@dataclasses.dataclass(frozen=True)
class FieldNorm:
    """How one key is normalised. ``minmax``: 2 (x - low) / (high - low) - 1, optionally clipped to [-1, 1].
    ``binary``: +1 where x <= threshold, else -1 (the gripper convention)."""

    kind: Literal["minmax", "binary"]
    width: int
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()
    clip: bool = False
    threshold: float = layout.GRIPPER_HALF_STROKE

    def __post_init__(self) -> None:
        if self.kind not in ("minmax", "binary"):
            raise NormStatsError(f"FieldNorm.kind must be 'minmax' or 'binary', got {self.kind!r}")
        if self.kind == "minmax":
            if len(self.low) != self.width or len(self.high) != self.width:
                raise NormStatsError(
                    f"minmax FieldNorm of width {self.width} needs low/high of that length, "
                    f"got {len(self.low)} and {len(self.high)}"
                )
            span = np.asarray(self.high, np.float64) - np.asarray(self.low, np.float64)
            if not np.all(span > 0):
                raise NormStatsError(
                    f"minmax FieldNorm needs high > low everywhere, got {self.low} / {self.high}"
                )

    def normalize(self, x: Any) -> Any:
        xp = _xp(x)
        if self.kind == "binary":
            # Compared in the input's own dtype, as the reference's dataset compares the stored float64 gripper
            # actions: a float32 cast first would close a stroke just above the threshold.
            return xp.where(xp.asarray(x) <= self.threshold, 1.0, -1.0).astype(xp.float32)
        x = xp.asarray(x, dtype=xp.float32)
        low = np.asarray(self.low, np.float32)
        high = np.asarray(self.high, np.float32)
        if not self.clip:
            x = xp.clip(x, *self._bounds)
        y = 2.0 * (x - low) / (high - low) - 1.0
        return xp.clip(y, -1.0, 1.0) if self.clip else y

    @property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The clamp of unclipped min-max inputs (``MAX_SPANS``), float32 like the inputs."""
        low, high = np.asarray(self.low, np.float64), np.asarray(self.high, np.float64)
        span = high - low
        return (low - MAX_SPANS * span).astype(np.float32), (high + MAX_SPANS * span).astype(np.float32)

    def unnormalize(self, y: Any) -> Any:
        xp = _xp(y)
        y = xp.asarray(y, dtype=xp.float32)
        if self.kind == "binary":
            # The reference's deploy convention: a closedness command, 1.0 = close.
            return xp.where(y > 0, 1.0, 0.0).astype(xp.float32)
        low = np.asarray(self.low, np.float32)
        high = np.asarray(self.high, np.float32)
        if self.clip:
            y = xp.clip(y, -1.0, 1.0)
        return (y + 1.0) / 2.0 * (high - low) + low


@dataclasses.dataclass(frozen=True, eq=False)
class NormStats:
    """Everything needed to go between raw robot units and the model's normalised space."""

    action: Mapping[str, FieldNorm]
    prop: Mapping[str, FieldNorm]
    pcd_xyz_min: tuple[float, float, float]
    pcd_xyz_max: tuple[float, float, float]
    goal: FieldNorm | None = None
    # Data statistics (min/max/mean/std/count per low-dimensional key) for inspection; not used to normalise.
    observed: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    source: str = ""
    version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        for group, keys, dims in (
            ("action", layout.ACTION_KEYS, layout.ACTION_DIMS),
            ("prop", layout.PROP_KEYS, layout.PROP_DIMS),
        ):
            fields = getattr(self, group)
            if tuple(fields) != keys:
                raise NormStatsError(
                    f"NormStats.{group} must have keys {list(keys)} in this order, got {list(fields)}"
                )
            for k in keys:
                if fields[k].width != dims[k]:
                    raise NormStatsError(
                        f"NormStats.{group}[{k!r}] has width {fields[k].width}, expected {dims[k]}"
                    )
        if not all(hi > lo for lo, hi in zip(self.pcd_xyz_min, self.pcd_xyz_max)):
            raise NormStatsError(
                f"pcd_xyz_max must exceed pcd_xyz_min, got {self.pcd_xyz_min} / {self.pcd_xyz_max}"
            )

    # --- construction ---------------------------------------------------------------------------------
    @classmethod
    def reference(
        cls,
        task: layout.TaskSpec,
        *,
        deploy: bool = False,
        source: str = "",
    ) -> NormStats:
        """The released code's normalisation for ``task``. ``deploy=True`` uses the rollout scripts'
        base-velocity range instead of the training yaml's (spec e.3; the reference's pitfall, kept reachable).
        """
        if deploy and task.deploy_mobile_base_vel is not None:
            vel = task.deploy_mobile_base_vel
            base_lo, base_hi = tuple(-v for v in vel), tuple(vel)
        else:
            base_lo, base_hi = task.mobile_base_vel_action_min, task.mobile_base_vel_action_max
        base = FieldNorm("minmax", 3, tuple(base_lo), tuple(base_hi), clip=True)
        torso = FieldNorm("minmax", 4, layout.TORSO_LOW, layout.TORSO_HIGH)
        arm = FieldNorm("minmax", 6, layout.ARM_LOW, layout.ARM_HIGH)
        grip = FieldNorm("binary", 1)
        action = {
            "mobile_base": base, "torso": torso, "left_arm": arm,
            "left_gripper": grip, "right_arm": arm, "right_gripper": grip,
        }  # fmt: skip
        prop = {
            "odom/base_velocity": base, "qpos/torso": torso, "qpos/left_arm": arm,
            "qpos/left_gripper": grip, "qpos/right_arm": arm, "qpos/right_gripper": grip,
        }  # fmt: skip
        goal = None
        if task.goal_low is not None and task.goal_high is not None:
            goal = FieldNorm("minmax", len(task.goal_low), tuple(task.goal_low), tuple(task.goal_high))
        return cls(
            action=action,
            prop=prop,
            pcd_xyz_min=tuple(float(v) for v in task.pcd_xyz_min),
            pcd_xyz_max=tuple(float(v) for v in task.pcd_xyz_max),
            goal=goal,
            source=source,
        )

    def replace(self, **changes: Any) -> NormStats:
        return dataclasses.replace(self, **changes)

    # --- (de)serialisation ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "brs_jax.NormStats",
            "version": self.version,
            "source": self.source,
            "action": {k: dataclasses.asdict(v) for k, v in self.action.items()},
            "prop": {k: dataclasses.asdict(v) for k, v in self.prop.items()},
            "pcd_xyz_min": list(self.pcd_xyz_min),
            "pcd_xyz_max": list(self.pcd_xyz_max),
            "goal": None if self.goal is None else dataclasses.asdict(self.goal),
            "observed": {k: dict(v) for k, v in self.observed.items()},
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, sort_keys=False)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "<dict>") -> NormStats:
        if d.get("format") != "brs_jax.NormStats":
            raise NormStatsError(f"{where}: not a brs_jax NormStats (format={d.get('format')!r})")
        if d.get("version") != FORMAT_VERSION:
            raise NormStatsError(
                f"{where}: NormStats version {d.get('version')!r} is not supported (expected {FORMAT_VERSION})"
            )

        def field(name: str, fd: Mapping[str, Any]) -> FieldNorm:
            try:
                return FieldNorm(
                    kind=fd["kind"], width=int(fd["width"]), low=tuple(fd.get("low", ())),
                    high=tuple(fd.get("high", ())), clip=bool(fd.get("clip", False)),
                    threshold=float(fd.get("threshold", layout.GRIPPER_HALF_STROKE)),
                )  # fmt: skip
            except (KeyError, TypeError, NormStatsError) as e:
                raise NormStatsError(f"{where}: field {name!r}: {e}") from e

        try:
            return cls(
                action={k: field(f"action/{k}", v) for k, v in d["action"].items()},
                prop={k: field(f"prop/{k}", v) for k, v in d["prop"].items()},
                pcd_xyz_min=tuple(float(v) for v in d["pcd_xyz_min"]),
                pcd_xyz_max=tuple(float(v) for v in d["pcd_xyz_max"]),
                goal=None if d.get("goal") is None else field("goal", d["goal"]),
                observed=d.get("observed", {}),
                source=d.get("source", ""),
            )
        except KeyError as e:
            raise NormStatsError(f"{where}: missing key {e}") from e
        except NormStatsError as e:
            if str(e).startswith(where):
                raise
            raise NormStatsError(f"{where}: {e}") from e

    @classmethod
    def from_json(cls, text: str, where: str = "<json>") -> NormStats:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise NormStatsError(f"{where}: invalid JSON: {e}") from e
        return cls.from_dict(d, where)

    def save(self, path: str) -> None:
        """Atomic write (``brs_jax.atomic``), so a crash never leaves half a file."""
        write_text_atomic(path, self.to_json())

    @classmethod
    def load(cls, path: str) -> NormStats:
        with open(path) as f:
            return cls.from_json(f.read(), where=str(path))

    # --- comparison -----------------------------------------------------------------------------------
    def differences(self, other: NormStats) -> list[str]:
        """Human-readable list of what differs in the normalisation itself (``observed`` is ignored)."""
        a, b = self.to_dict(), other.to_dict()
        out = []
        for key in ("version", "pcd_xyz_min", "pcd_xyz_max", "goal"):
            if a[key] != b[key]:
                out.append(f"{key}: {a[key]} != {b[key]}")
        for group in ("action", "prop"):
            for k in sorted(set(a[group]) | set(b[group])):
                if a[group].get(k) != b[group].get(k):
                    out.append(f"{group}/{k}: {a[group].get(k)} != {b[group].get(k)}")
        return out

    def check_compatible(self, other: NormStats, what: str = "normalisation statistics") -> None:
        diff = self.differences(other)
        if diff:
            raise NormStatsError(f"{what} differ: " + "; ".join(diff))

    # --- the transforms -------------------------------------------------------------------------------
    def normalize_actions(self, parts: Mapping[str, Any]) -> Any:
        """Raw action parts (``ACTION_KEYS``; grippers as strokes, shape (...,) or (..., 1)) → (..., 21)."""
        return _concat(self.action, layout.ACTION_KEYS, parts, "action")

    def unnormalize_actions(self, a: Any) -> dict[str, Any]:
        """(..., 21) normalised actions → raw parts; grippers become the [0, 1] closedness command."""
        return {k: self.action[k].unnormalize(a[..., layout.ACTION_SLICES[k]]) for k in layout.ACTION_KEYS}

    def normalize_prop(self, raw: Mapping[str, Any]) -> Any:
        """Raw proprioception (``PROP_KEYS``; grippers as strokes, arms may carry extra columns) → (..., 21)."""
        # The reference's dataset binarises gripper *states* after a float32 cast (actions: as stored).
        f32 = {k: _xp(raw[k]).asarray(raw[k], dtype=_xp(raw[k]).float32)
               for k, f in self.prop.items() if f.kind == "binary" and k in raw}  # fmt: skip
        return _concat(self.prop, layout.PROP_KEYS, {**raw, **f32}, "proprioception")

    def normalize_goal(self, goal: Any) -> Any:
        if self.goal is None:
            raise NormStatsError("these NormStats have no goal normalisation (a point-cloud task?)")
        return self.goal.normalize(goal)


_INV_255 = np.float32(1.0 / 255.0)


def normalize_image(images: Any, name: str = "images") -> Any:
    """Camera images (..., H, W, 3) → the model's input: uint8 (0–255) divided by 255 to float32 in [0, 1]
    (torchvision's ``ToTensor``); float images are taken as already in [0, 1]. The one image preprocessing of
    the training loader, the policy (evaluation and the server) and the image encoders; numpy in, numpy out,
    jax in, jax out, the same values: a product with 1/255 (XLA turns a division by a constant into that
    product, numpy does not, so a division would differ by an ulp between the loader and the policy)."""
    xp = _xp(images)
    x = xp.asarray(images)
    if x.dtype == np.uint8:
        return x.astype(np.float32) * _INV_255
    if xp.issubdtype(x.dtype, np.floating):
        return x.astype(np.float32)
    raise ValueError(f"{name}: expected uint8 (0..255) or float in [0, 1] images, got dtype {x.dtype}")


def _concat(fields: Mapping[str, FieldNorm], keys: tuple[str, ...], raw: Mapping[str, Any], what: str) -> Any:
    missing = [k for k in keys if k not in raw]
    if missing:
        raise NormStatsError(f"{what}: missing keys {missing} (got {sorted(raw)})")
    # Leading (batch/time) shape from the first multi-column key; grippers may come as (...,) strokes.
    wide = next(k for k in keys if fields[k].width > 1)
    lead = tuple(_xp(raw[wide]).asarray(raw[wide]).shape[:-1])
    cols = []
    for k in keys:
        f = fields[k]
        x = raw[k]
        xp = _xp(x)
        x = xp.asarray(x)
        if f.width == 1 and tuple(x.shape) == lead:
            x = x[..., None]
        if x.ndim == 0 or tuple(x.shape[:-1]) != lead or x.shape[-1] < f.width:
            raise NormStatsError(
                f"{what}[{k!r}]: expected shape {(*lead, f.width)} (extra trailing columns allowed), got {tuple(x.shape)}"
            )
        cols.append(f.normalize(x[..., : f.width]))  # arms may carry > 6 columns (reference uses [:6])
    return _xp(cols[0]).concatenate(cols, axis=-1)
