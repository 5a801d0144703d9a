"""The low-dimensional streams of an episode (proprioception, actions, goal) in robot units, from either layout,
and the odometry post-processing that turns raw T265 readings into the base-frame velocity.

Only numpy and h5py: the hardware process reuses :func:`odom_to_base_velocity` for its live odometry.
"""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np

from brs_jax import layout
from brs_jax.data import keys
from brs_jax.data.h5io import DataError, EpisodeRef

# Rotation of the T265 pose-tracking frame in the base frame: the URDF chain t265_mount_joint (rpy 0) ·
# t265_joint (π/2, 0, π/2) · t265_pose_tracking_joint (−π/2, π/2, 0), i.e. the camera yawed 180° at the rear
# (r1_kinematics.json, fk_oracles.zero_pose.t265_pose_tracking_frame). Rounded: the product is exact to 1e-11.
T265_TO_BASE_ROTATION = np.diag([-1.0, -1.0, 1.0])
# Odometry deadband of the reference post-processing (hardware_spec c, wbvima_spec a.1): smaller is zeroed.
ODOM_LINEAR_DEADBAND = 1e-2  # m/s, on v_x and v_y
ODOM_ANGULAR_DEADBAND = 5e-3  # rad/s, on ω_z


def odom_to_base_velocity(linear_velocity: np.ndarray, angular_velocity: np.ndarray) -> np.ndarray:
    """(..., 3) T265 linear/angular velocities → (..., 3) float32 ``(v_x, v_y, ω_z)`` in the base frame, with the
    reference's zeroing of |v| ≤ 1e-2 and |ω| ≤ 5e-3. A rotation only: like the reference, no lever-arm term."""
    lin = np.asarray(linear_velocity, np.float64) @ T265_TO_BASE_ROTATION.T
    ang = np.asarray(angular_velocity, np.float64) @ T265_TO_BASE_ROTATION.T
    out = np.stack([lin[..., 0], lin[..., 1], ang[..., 2]], axis=-1)
    dead = np.array([ODOM_LINEAR_DEADBAND, ODOM_LINEAR_DEADBAND, ODOM_ANGULAR_DEADBAND])
    return np.where(np.abs(out) <= dead, 0.0, out).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class LowDim:
    """One episode's raw low-dimensional streams: ``prop`` keyed by ``layout.PROP_KEYS`` (arms cut to 6 columns,
    grippers (T,) strokes), ``action`` keyed by ``layout.ACTION_KEYS``, the (T, G) goal when present, and whether
    the episode has point clouds (read separately, by the cache)."""

    prop: dict[str, np.ndarray]
    action: dict[str, np.ndarray]
    goal: np.ndarray | None
    has_pointcloud: bool

    @property
    def length(self) -> int:
        return int(self.action["mobile_base"].shape[0])


def _get(group: h5py.Group, key: str, where: str) -> np.ndarray:
    if key not in group:
        raise DataError(f"{where}: missing key {key!r}")
    return np.asarray(group[key][()])


def _fit(x: np.ndarray, width: int, key: str, where: str) -> np.ndarray:
    """Grippers come as (T,) or (T, 1) → (T,); wider keys keep their first ``width`` columns."""
    if width == 1:
        if x.ndim == 2 and x.shape[1] == 1:
            x = x[:, 0]
        if x.ndim != 1:
            raise DataError(f"{where}: {key!r} expected shape (T,) or (T, 1), found {x.shape}")
        return x
    if x.ndim != 2 or x.shape[1] < width:
        raise DataError(
            f"{where}: {key!r} expected shape (T, {width}) (extra columns allowed), found {x.shape}"
        )
    return x[:, :width]


def read_lowdim_group(group: h5py.Group, layout_: str, where: str) -> LowDim:
    """:class:`LowDim` of an open episode group; recordings get their odometry post-processed here."""
    prop = {}
    for k, src in keys.PROP_SOURCE.items():
        if k == "odom/base_velocity" and layout_ == keys.RECORDING and src not in group:
            x = odom_to_base_velocity(
                _get(group, keys.ODOM_LINEAR_VELOCITY, where), _get(group, keys.ODOM_ANGULAR_VELOCITY, where)
            )
        else:
            x = _get(group, src, where)
        prop[k] = _fit(x, layout.PROP_DIMS[k], src, where)
    action = {
        k: _fit(_get(group, src, where), layout.ACTION_DIMS[k], src, where) for k, src in keys.ACTION.items()
    }
    goal = None
    if keys.GOAL in group:
        goal = _get(group, keys.GOAL, where)
        if goal.ndim != 2:
            raise DataError(f"{where}: {keys.GOAL!r} expected shape (T, G), found {goal.shape}")
    return LowDim(prop, action, goal, keys.PCD_XYZ in group)


def read_lowdim(ref: EpisodeRef) -> LowDim:
    with h5py.File(ref.path, "r") as f:
        return read_lowdim_group(f[ref.group] if ref.group else f, ref.layout, ref.name)
