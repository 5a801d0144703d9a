"""Forward kinematics of the R1 in numpy, batched over time, from ``brs_jax/sim/assets/r1_kinematics.json``
(the URDF as data, the file the simulator's MJCF is generated from).

The reference computes link poses with PyBullet (brs-ctrl ``R1Kinematics.get_link_poses_in_base_link``,
called by brs-algo ``scripts/post_process.py``): the robot loaded at the origin, so poses are in the
*base-COM* frame (``base_link`` shifted by its inertial origin, ``derived.base_link_com_offset…``), and
``getLinkStates``' first entry is each link's inertial frame — the link frame itself for the massless
frames used (gripping points, ``head_point``, camera frames). :func:`link_poses` gives exactly what
post_process stores as ``obs/link_poses/{left_eef,right_eef,head}``: (T, 7) position + quaternion (x, y, z, w).

Only numpy: the hardware recorder uses it without importing the simulator (or JAX).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from importlib import resources
from typing import Any

import numpy as np

KINEMATICS_FILE = "sim/assets/r1_kinematics.json"  # inside the brs_jax package
# post_process.py's link names for the stored keys (R1Kinematics' link arguments).
LINK_POSE_FRAMES: Mapping[str, str] = {
    "left_eef": "left_gripping_point",
    "right_eef": "right_gripping_point",
    "head": "head_point",
}
CAMERA_FRAMES: Mapping[str, str] = {  # the fused cloud's cameras (R1Kinematics' camera links)
    "head": "zed2_left_camera_frame",
    "left_wrist": "left_zedm_left_camera_frame",
    "right_wrist": "right_zedm_left_camera_frame",
}
JOINT_GROUPS: Mapping[str, tuple[str, ...]] = {
    "torso": tuple(f"torso_joint{i}" for i in range(1, 5)),
    "left_arm": tuple(f"left_arm_joint{i}" for i in range(1, 7)),
    "right_arm": tuple(f"right_arm_joint{i}" for i in range(1, 7)),
}


@functools.cache
def kinematics() -> dict[str, Any]:
    """The kinematics data (read through the ``brs_jax`` package, so ``brs_jax.sim`` is not imported)."""
    return json.loads(resources.files("brs_jax").joinpath(KINEMATICS_FILE).read_text())


def base_com_offset() -> np.ndarray:
    """The base COM in ``base_link`` (the origin of the base-COM frame)."""
    return np.asarray(kinematics()["derived"]["base_link_com_offset_used_by_pybullet_kinematics"], np.float64)


def rpy_to_mat(rpy: Any) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _axis_rotation(axis: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(T,) angles about a unit axis → (T, 3, 3) (Rodrigues)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(q)[:, None, None], np.cos(q)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def _chain(tip: str) -> list[dict[str, Any]]:
    joints = {j["child"]: j for j in kinematics()["joints"]}
    out = []
    link = tip
    while link in joints:
        out.append(joints[link])
        link = joints[link]["parent"]
    if link != "base_link":
        raise KeyError(f"R1 link {tip!r} is not below base_link")
    return out[::-1]


def frame_poses(frame: str, q: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Pose of URDF frame ``frame`` in ``base_link`` for joint positions ``q`` ({joint name: (T,)}; joints
    not given are at 0) → ((T, 3) position, (T, 3, 3) rotation), float64."""
    n = len(next(iter(q.values()))) if q else 1
    pos, rot = np.zeros((n, 3)), np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    for j in _chain(frame):
        o = j["origin"]
        pos = pos + rot @ np.asarray(o["xyz"], np.float64)
        rot = rot @ rpy_to_mat(o["rpy"])
        if j["type"] == "fixed":
            continue
        axis = np.asarray(j["axis"], np.float64)
        angle = np.asarray(q.get(j["name"], np.zeros(n)), np.float64).reshape(n)
        if j["type"] == "prismatic":
            pos = pos + rot @ axis * angle[:, None]
        else:  # revolute, continuous
            rot = rot @ _axis_rotation(axis, angle)
    return pos, rot


def joint_positions(groups: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """{"torso": (T, 4), "left_arm": (T, ≥6), "right_arm": (T, ≥6)} → {joint name: (T,)} (first columns)."""
    out = {}
    for g, names in JOINT_GROUPS.items():
        a = np.asarray(groups[g], np.float64)
        if a.ndim != 2 or a.shape[1] < len(names):
            raise ValueError(
                f"{g} joint positions must be (T, {len(names)}) (more columns allowed), got {a.shape}"
            )
        out.update({name: a[:, i] for i, name in enumerate(names)})
    return out


def mat_to_quat_xyzw(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations → (..., 4) unit quaternions (x, y, z, w) with w ≥ 0 (Shepperd's method)."""
    m = np.asarray(rot, np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = np.stack(  # 4·(w², x², y², z²) from the trace and diagonal; pick the largest for stability
        [1 + tr, 1 + 2 * m[..., 0, 0] - tr, 1 + 2 * m[..., 1, 1] - tr, 1 + 2 * m[..., 2, 2] - tr], axis=-1
    )
    k = np.argmax(cands, axis=-1)
    r = np.sqrt(np.maximum(np.take_along_axis(cands, k[..., None], -1)[..., 0], 1e-300))
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s21, s02, s10 = m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1]
    q = np.select(
        [k[..., None] == i for i in range(4)],
        [
            np.stack([d21, d02, d10, r * r], -1),
            np.stack([r * r, s10, s02, d21], -1),
            np.stack([s10, r * r, s21, d02], -1),
            np.stack([s02, s21, r * r, d10], -1),
        ],
    ) / (2.0 * r[..., None])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0, -q, q)


def link_poses(groups: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Measured joint positions {"torso", "left_arm", "right_arm"} (T, …) → post_process.py's link poses
    {"left_eef", "right_eef", "head"}: (T, 7) float64, position in the base-COM frame + quaternion xyzw."""
    q = joint_positions(groups)
    out = {}
    for key, frame in LINK_POSE_FRAMES.items():
        pos, rot = frame_poses(frame, q)
        out[key] = np.concatenate([pos - base_com_offset(), mat_to_quat_xyzw(rot)], axis=-1)
    return out
