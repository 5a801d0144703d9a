"""ROS1 messages as rosbridge JSON, without ROS: builders for the R1's command topics and decoders for its
state topics (``hardware_spec.md`` c), in place of ``rospy`` message classes, ``ros_numpy`` and
``cv_bridge``. rosbridge sends ``uint8[]`` fields (PointCloud2 / Image ``data``) as base64 strings.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

# The R1's topics (Galaxea SDK v1.0.4 via brs-ctrl) and their types.
ARM_TARGET = {
    "left": "/motion_target/target_joint_state_arm_left",
    "right": "/motion_target/target_joint_state_arm_right",
}
TORSO_TARGET = "/motion_target/target_joint_state_torso"
CHASSIS_TARGET = "/motion_target/target_speed_chassis"
GRIPPER_TARGET = {
    "left": "/motion_control/position_control_gripper_left",
    "right": "/motion_control/position_control_gripper_right",
}
ARM_FEEDBACK = {"left": "/hdas/feedback_arm_left", "right": "/hdas/feedback_arm_right"}
TORSO_FEEDBACK = "/hdas/feedback_torso"
GRIPPER_FEEDBACK = {"left": "/hdas/feedback_gripper_left", "right": "/hdas/feedback_gripper_right"}
ODOMETRY = "/camera/odom/sample"
FUSED_POINTCLOUD = "/r1_jetson/fused_pcd"

JOINT_STATE = "sensor_msgs/JointState"
TWIST = "geometry_msgs/Twist"
FLOAT32 = "std_msgs/Float32"
ODOMETRY_TYPE = "nav_msgs/Odometry"
POINTCLOUD2 = "sensor_msgs/PointCloud2"


class MessageError(ValueError):
    """A state message that lacks a field or has the wrong shape."""


def stamp(t: float) -> dict[str, int]:
    secs = math.floor(t)
    return {"secs": int(secs), "nsecs": round((t - secs) * 1e9) % 1_000_000_000}


def stamp_seconds(header: Mapping[str, Any]) -> float:
    s = header.get("stamp", {})
    return float(s.get("secs", 0)) + 1e-9 * float(s.get("nsecs", 0))


def header(t: float, seq: int = 0, frame_id: str = "") -> dict[str, Any]:
    return {"seq": int(seq), "stamp": stamp(t), "frame_id": frame_id}


def joint_state(position: Sequence[float], t: float, seq: int = 0) -> dict[str, Any]:
    """A target JointState as the Galaxea tracker reads it: header stamp and positions only."""
    return {"header": header(t, seq), "name": [], "position": [float(v) for v in position],
            "velocity": [], "effort": []}  # fmt: skip


def twist(vx: float, vy: float, wz: float) -> dict[str, Any]:
    return {
        "linear": {"x": float(vx), "y": float(vy), "z": 0.0},
        "angular": {"x": 0.0, "y": 0.0, "z": float(wz)},
    }


def float32(v: float) -> dict[str, float]:
    return {"data": float(v)}


def _field(msg: Mapping[str, Any], key: str, what: str) -> Any:
    if key not in msg:
        raise MessageError(f"{what}: message has no field {key!r} (got {sorted(msg)})")
    return msg[key]


def decode_joint_state(msg: Mapping[str, Any], what: str = "JointState") -> dict[str, Any]:
    """position/velocity/effort as float64 arrays (full message length), seq and stamp."""
    h = _field(msg, "header", what)
    return {
        "position": np.asarray(_field(msg, "position", what), np.float64),
        "velocity": np.asarray(msg.get("velocity") or [], np.float64),
        "effort": np.asarray(msg.get("effort") or [], np.float64),
        "seq": int(h.get("seq", 0)),
        "stamp": stamp_seconds(h),
    }


def _vec(d: Mapping[str, Any], keys: str) -> np.ndarray:
    return np.asarray([float(d[k]) for k in keys], np.float64)


def decode_odometry(msg: Mapping[str, Any]) -> dict[str, Any]:
    pose = _field(msg, "pose", "Odometry")["pose"]
    tw = _field(msg, "twist", "Odometry")["twist"]
    return {
        "position": _vec(pose["position"], "xyz"),
        "orientation": _vec(pose["orientation"], "xyzw"),
        "linear_velocity": _vec(tw["linear"], "xyz"),
        "angular_velocity": _vec(tw["angular"], "xyz"),
        "stamp": stamp_seconds(_field(msg, "header", "Odometry")),
    }


def _bytes(data: Any) -> bytes:
    return base64.b64decode(data) if isinstance(data, str) else bytes(data)


_PC2_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def decode_pointcloud2(msg: Mapping[str, Any]) -> dict[str, Any]:
    """x, y, z (float32) and the packed ``rgb`` float (0x00RRGGBB) of a PointCloud2 → xyz (N, 3) float32,
    rgb (N, 3) uint8; NaN points dropped."""
    fields = {f["name"]: f for f in _field(msg, "fields", "PointCloud2")}
    for name in ("x", "y", "z", "rgb"):
        if name not in fields:
            raise MessageError(f"PointCloud2 needs fields x, y, z, rgb; got {sorted(fields)}")
    order = ">" if msg.get("is_bigendian") else "<"
    dtype = np.dtype({
        "names": list(fields),
        "formats": [order + _PC2_DTYPES[f["datatype"]] for f in fields.values()],
        "offsets": [f["offset"] for f in fields.values()],
        "itemsize": int(msg["point_step"]),
    })  # fmt: skip
    n = int(msg["width"]) * int(msg["height"])
    pts = np.frombuffer(_bytes(msg["data"]), dtype=dtype, count=n)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=-1).astype(np.float32)
    packed = np.ascontiguousarray(pts["rgb"]).astype(order + "f4").view(order + "u4")
    rgb = np.stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF], axis=-1).astype(np.uint8)
    keep = np.isfinite(xyz).all(axis=-1)
    return {"xyz": xyz[keep], "rgb": rgb[keep], "stamp": stamp_seconds(msg.get("header", {}))}
