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

from brs_jax import layout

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
FUSED_FRAME = "base_link"  # the reference's label of its base-COM frame cloud (hardware_spec d)
# The ZED driver's clouds that the fusion reads (brs-ctrl jetson/pcd_fusion.py; multicam_single_nodelet.launch).
ZED_CAMERAS = layout.CAMERAS
ZED_POINTCLOUD = {
    cam: f"/zed_multi_cams/zed2_{cam}/zed_nodelet_{cam}/point_cloud/cloud_registered" for cam in ZED_CAMERAS
}
ZED_FRAME = {cam: f"zed2_{cam}_left_camera_frame" for cam in ZED_CAMERAS}
# The images the reference's recorder stores with save_rgbd (brs-ctrl data_recorder.py's rgb/depth topics).
ZED_RGB = {cam: f"/zed_multi_cams/zed2_{cam}/zed_nodelet_{cam}/rgb/image_rect_color" for cam in ZED_CAMERAS}
ZED_DEPTH = {
    cam: f"/zed_multi_cams/zed2_{cam}/zed_nodelet_{cam}/depth/depth_registered" for cam in ZED_CAMERAS
}

JOINT_STATE = "sensor_msgs/JointState"
TWIST = "geometry_msgs/Twist"
FLOAT32 = "std_msgs/Float32"
ODOMETRY_TYPE = "nav_msgs/Odometry"
POINTCLOUD2 = "sensor_msgs/PointCloud2"
IMAGE = "sensor_msgs/Image"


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
_FLOAT32 = 7
# x, y, z, rgb as four float32 at offsets 0, 4, 8, 12 of a 16-byte point: the ZED driver's clouds and the fusion
# node's output (``ros_numpy``'s fields for the reference's ``merge_xyz_rgb`` record).
XYZRGB_FIELDS: tuple[dict[str, Any], ...] = tuple(
    {"name": k, "offset": 4 * i, "datatype": _FLOAT32, "count": 1}
    for i, k in enumerate(("x", "y", "z", "rgb"))
)
XYZRGB_POINT_STEP = 16
_B64_ALPHABET = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/"
_B64_VALUE = np.zeros(256, np.uint32)
_B64_VALUE[np.frombuffer(_B64_ALPHABET, np.uint8)] = np.arange(64)
# Two base64 characters (the low and high byte of a little-endian uint16) → their 12 bits.
_B64_PAIR = (_B64_VALUE[np.arange(65536) & 0xFF] << 6) | _B64_VALUE[np.arange(65536) >> 8]


def pointcloud2(
    xyz: np.ndarray, rgb: np.ndarray, t: float, *, frame_id: str = FUSED_FRAME, seq: int = 0, alpha: int = 0
) -> dict[str, Any]:
    """A PointCloud2 of x, y, z, rgb float32 (NaN allowed), ``data`` base64 as rosbridge sends it.

    ``xyz`` (N, 3) gives height 1, width N (the fusion node: ``ros_numpy.array_to_pointcloud2`` of a 1-D
    record); (H, W, 3) an organized H × W cloud (the ZED driver). The colour is the uint32
    ``alpha << 24 | R << 16 | G << 8 | B`` stored as float32: ``alpha`` 0 is the reference's ``merge_xyz_rgb``,
    255 the ZED SDK's BGRA bytes.
    """
    xyz = np.asarray(xyz, np.float32)
    rgb = np.asarray(rgb)
    if xyz.shape[-1] != 3 or rgb.shape != xyz.shape or xyz.ndim not in (2, 3):
        raise ValueError(
            f"pointcloud2 needs xyz and rgb of one shape (N, 3) or (H, W, 3); got {xyz.shape}, {rgb.shape}"
        )
    height, width = (1, xyz.shape[0]) if xyz.ndim == 2 else xyz.shape[:2]
    rec = np.empty((height * width, 4), "<f4")
    rec[:, :3] = xyz.reshape(-1, 3)
    c = rgb.reshape(-1, 3).astype("<u4")
    rec[:, 3] = ((np.uint32(alpha) << 24) | (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).view("<f4")
    return {
        "header": header(t, seq, frame_id), "height": int(height), "width": int(width),
        "fields": [dict(f) for f in XYZRGB_FIELDS], "is_bigendian": False, "point_step": XYZRGB_POINT_STEP,
        "row_step": XYZRGB_POINT_STEP * int(width), "is_dense": bool(np.isfinite(rec[:, :3]).all()),
        "data": base64.b64encode(rec.tobytes()).decode("ascii"),
    }  # fmt: skip


def _b64_records(text: bytes, idx: np.ndarray, step: int) -> np.ndarray:
    """Records ``idx`` (K,) of ``step`` bytes from base64 ``text`` without decoding the rest: (K, step) uint8.

    Record i spans bytes [step·i, step·(i+1)), inside the 3-byte groups from ⌊step·i / 3⌋ on, which are the
    4-character groups at the same index of the text.
    """
    groups = -(-(step + 2) // 3)  # 3-byte groups a record can straddle
    start = idx.astype(np.int64) * step
    quads = np.frombuffer(text, "<u4", count=len(text) // 4)  # one 4-character group each
    last = len(quads) - 1  # a record's unused tail may point past the end
    quad = quads[np.minimum((start // 3)[:, None] + np.arange(groups), last)]
    word = (_B64_PAIR[quad & 0xFFFF] << 12) | _B64_PAIR[quad >> 16]  # 24 bits per group
    raw = np.stack([word >> 16, word >> 8, word], axis=-1).astype(np.uint8).reshape(len(idx), -1)
    out = np.empty((len(idx), step), np.uint8)
    skip = start % 3
    for k in range(3):
        rows = skip == k
        out[rows] = raw[rows, k : k + step]
    return out


class PointCloud2View:
    """The points of one PointCloud2, decoded when asked: all of them, or only some (``points(idx)``), which on
    a base64 message of the x, y, z, rgb layout decodes just those records (a random subset of a 640 × 360
    cloud costs a fraction of decoding it). NaN points are kept: index i is pixel i of an organized cloud."""

    def __init__(self, msg: Mapping[str, Any], what: str = "PointCloud2") -> None:
        self.what = what
        fields = {f["name"]: f for f in _field(msg, "fields", what)}
        for name in ("x", "y", "z", "rgb"):
            if name not in fields:
                raise MessageError(f"{what}: PointCloud2 needs fields x, y, z, rgb; got {sorted(fields)}")
        self.height, self.width = int(_field(msg, "height", what)), int(_field(msg, "width", what))
        self.size = self.height * self.width
        self.point_step = int(_field(msg, "point_step", what))
        self.stamp = stamp_seconds(msg.get("header", {}))
        self.frame_id = str(msg.get("header", {}).get("frame_id", ""))
        big = bool(msg.get("is_bigendian"))
        self._order = ">" if big else "<"
        self._dtype = np.dtype({
            "names": list(fields),
            "formats": [self._order + _PC2_DTYPES[f["datatype"]] for f in fields.values()],
            "offsets": [f["offset"] for f in fields.values()],
            "itemsize": self.point_step,
        })  # fmt: skip
        self._xyzrgb = (
            not big
            and self.point_step == XYZRGB_POINT_STEP
            and all(
                fields[f["name"]]["offset"] == f["offset"] and fields[f["name"]]["datatype"] == _FLOAT32
                for f in XYZRGB_FIELDS
            )
        )
        data = _field(msg, "data", what)
        self._text = data.encode("ascii") if isinstance(data, str) and self._xyzrgb else None
        self._raw = None if self._text is not None else _bytes(data)
        nbytes = len(self._raw) if self._raw is not None else len(self._text) // 4 * 3
        if nbytes < self.size * self.point_step:
            raise MessageError(
                f"{what}: data holds {nbytes} bytes, {self.height} x {self.width} points of {self.point_step} "
                f"need {self.size * self.point_step}"
            )

    def points(self, idx: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """xyz (K, 3) float32 (NaN where the camera saw nothing) and rgb (K, 3) uint8 of points ``idx``
        (default: all, in row-major order)."""
        # Gathering a record from base64 costs ~8x decoding it with the rest: worth it for a few only.
        if self._raw is None and idx is not None and 8 * len(idx) < self.size:
            idx = np.asarray(idx)
            return _split_xyzrgb(_b64_records(self._text, idx, XYZRGB_POINT_STEP))
        if self._raw is None:
            self._raw = base64.b64decode(self._text)
        raw = self._raw
        if self._xyzrgb:
            rec = np.frombuffer(raw, np.uint8, count=self.size * XYZRGB_POINT_STEP).reshape(
                -1, XYZRGB_POINT_STEP
            )
            return _split_xyzrgb(rec if idx is None else rec[idx])
        pts = np.frombuffer(raw, dtype=self._dtype, count=self.size)
        pts = pts if idx is None else pts[idx]
        xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=-1).astype(np.float32)
        packed = np.ascontiguousarray(pts["rgb"]).astype(self._order + "f4").view(self._order + "u4")
        rgb = np.stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF], axis=-1).astype(np.uint8)
        return xyz, rgb


def _split_xyzrgb(rec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 16) little-endian x, y, z, rgb records → xyz (K, 3) float32, rgb (K, 3) uint8 (bytes R, G, B)."""
    xyz = np.ascontiguousarray(rec[:, :12]).view("<f4").astype(np.float32)
    return xyz, rec[:, [14, 13, 12]]


def decode_pointcloud2(msg: Mapping[str, Any]) -> dict[str, Any]:
    """x, y, z (float32) and the packed ``rgb`` float (0x00RRGGBB) of a PointCloud2 → xyz (N, 3) float32,
    rgb (N, 3) uint8; NaN points dropped."""
    view = PointCloud2View(msg)
    xyz, rgb = view.points()
    keep = np.isfinite(xyz).all(axis=-1)
    return {"xyz": xyz[keep], "rgb": rgb[keep], "stamp": view.stamp}


# sensor_msgs/Image encodings → (channels, dtype): what the ZED driver publishes (bgra8 colour, 32FC1 depth in
# metres; 16UC1 millimetres in its openni mode) and the common others.
_IMAGE_ENCODINGS = {"rgb8": (3, "u1"), "bgr8": (3, "u1"), "rgba8": (4, "u1"), "bgra8": (4, "u1"),
                    "mono8": (1, "u1"), "32FC1": (1, "f4"), "16UC1": (1, "u2"), "mono16": (1, "u2")}  # fmt: skip
RGB_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("32FC1", "16UC1", "mono16")


def _image_array(msg: Mapping[str, Any], what: str, allowed: Sequence[str]) -> tuple[np.ndarray, str]:
    """The pixels of a sensor_msgs/Image as (H, W, C) in the encoding's dtype (native byte order), rows read
    with the message's ``step`` (a row may be padded), and the encoding."""
    enc = str(_field(msg, "encoding", what))
    if enc not in allowed:
        raise MessageError(
            f"{what}: image encoding {enc!r} is not supported here; expected one of {list(allowed)}"
        )
    channels, kind = _IMAGE_ENCODINGS[enc]
    h, w, step = (int(_field(msg, k, what)) for k in ("height", "width", "step"))
    dtype = np.dtype(kind).newbyteorder(">" if msg.get("is_bigendian") else "<")
    row = w * channels * dtype.itemsize
    raw = _bytes(_field(msg, "data", what))
    if step < row or len(raw) < step * (h - 1) + row:
        raise MessageError(
            f"{what}: {enc} image of {h} x {w} needs rows of {row} bytes (step {step}) and "
            f"{step * (h - 1) + row if h else 0} bytes of data; got {len(raw)}"
        )
    rows = np.lib.stride_tricks.as_strided(np.frombuffer(raw, np.uint8), (h, row), (step, 1))
    img = np.ascontiguousarray(rows).view(dtype).reshape(h, w, channels)
    return img.astype(dtype.newbyteorder("="), copy=False), enc


def decode_rgb(msg: Mapping[str, Any], what: str = "Image") -> dict[str, Any]:
    """A colour sensor_msgs/Image → {"rgb": (H, W, 3) uint8 in R, G, B order (``cv_bridge.imgmsg_to_cv2(msg,
    "rgb8")``, as the reference's recorder), "stamp"}."""
    img, enc = _image_array(msg, what, RGB_ENCODINGS)
    order = {"rgb8": [0, 1, 2], "rgba8": [0, 1, 2], "bgr8": [2, 1, 0], "bgra8": [2, 1, 0], "mono8": [0, 0, 0]}
    return {"rgb": np.ascontiguousarray(img[..., order[enc]]), "stamp": stamp_seconds(msg.get("header", {}))}


def decode_depth(msg: Mapping[str, Any], what: str = "Image") -> dict[str, Any]:
    """A depth sensor_msgs/Image → {"depth": (H, W) float32 metres, "stamp"}. 32FC1 as sent (the ZED's NaN and
    ±inf where it measured nothing stay: ``cv_bridge.imgmsg_to_cv2(msg, "32FC1")``, as the reference's
    recorder); 16UC1/mono16 are millimetres (REP 118), converted to metres with 0 (no measurement) → NaN."""
    img, enc = _image_array(msg, what, DEPTH_ENCODINGS)
    depth = img[..., 0]
    if enc != "32FC1":
        depth = np.where(depth == 0, np.nan, depth * 1e-3)
    return {"depth": depth.astype(np.float32), "stamp": stamp_seconds(msg.get("header", {}))}
