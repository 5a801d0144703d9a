"""The policy server's wire format and the raw-observation contract, shared by the server, the robot-side
client and :mod:`brs_jax.policy`.

Importable with numpy and msgpack only (no JAX): the robot side uses it. ``docs/deployment.md`` is the
normative description; this module is its implementation.

A message is one binary websocket frame holding one msgpack map with a ``type``. Arrays travel as maps
``{"dtype": name, "shape": [d0, ...], "data": <bin: little-endian, C order>}`` and are decoded with
``np.frombuffer`` (no copy of the payload beyond msgpack's own).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

from brs_jax import layout
from brs_jax.observation import PHYSICAL_RANGES

PROTOCOL_VERSION = 1

# Client → server message types.
METADATA = "metadata"
INFER = "infer"
OBSERVE = "observe"
RESET = "reset"
REQUEST_TYPES = (METADATA, INFER, OBSERVE, RESET)
# Server → client reply types (metadata and reset replies reuse the request's type).
ACTIONS = "actions"
OBSERVED = "observed"
ERROR = "error"

# Error codes of an ``error`` reply.
BAD_MESSAGE = "bad_message"  # not a binary frame holding a msgpack map
BAD_REQUEST = "bad_request"  # unknown type, a missing or ill-typed field
BAD_OBSERVATION = "bad_observation"  # an observation field with the wrong key, shape, dtype or values
STALE_SEQ = "stale_seq"  # a sequence number older than the session's last one
OVERLOADED = "overloaded"  # too many queued requests; retry later
INTERNAL = "internal"  # the server failed (a bug); the request may be retried

MAX_SESSION_CHARS = 128
MAX_ID = 2**63 - 1
MAX_ARM_COLUMNS = 64  # arms may carry extra columns (the reference reads the first 6)

# Wire dtype names. Byte order is always little-endian.
_DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in ("bool", "uint8", "int32", "uint32", "int64", "float16", "float32", "float64")
}
_FLOATS = ("float16", "float32", "float64")


def brief(x: Any, limit: int = 120) -> str:
    """``repr(x)`` cut to ``limit`` characters: error messages stay small whatever a client sends."""
    r = repr(x)
    return r if len(r) <= limit else r[: limit - 3] + "..."


class ProtocolError(ValueError):
    """A message or observation that breaks the contract: ``code`` (above), the ``field`` it concerns
    (e.g. ``obs/pointcloud/xyz``; empty for the whole message) and what was expected."""

    def __init__(self, code: str, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.code = code
        self.field = field
        self.message = message


# --- arrays --------------------------------------------------------------------------------------------
def encode_array(a: Any) -> dict[str, Any]:
    """numpy array (or scalar) → wire map. The payload is the array's own buffer (copied only when the
    array is not C-contiguous little-endian)."""
    a = np.asarray(a)
    name = a.dtype.name
    if name not in _DTYPES:
        raise ProtocolError(BAD_REQUEST, "", f"dtype {a.dtype} cannot be sent; use one of {sorted(_DTYPES)}")
    if a.dtype.byteorder == ">" or (a.dtype.byteorder == "=" and sys.byteorder == "big"):
        a = a.astype(_DTYPES[name])
    a = np.ascontiguousarray(a)
    return {"dtype": name, "shape": list(a.shape), "data": memoryview(a).cast("B") if a.size else b""}


def decode_array(obj: Any, field: str) -> np.ndarray:
    """Wire map → read-only numpy array viewing the received bytes; errors name ``field``."""
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        got = f"keys {brief(sorted(obj, key=str))}" if isinstance(obj, dict) else type(obj).__name__
        raise ProtocolError(
            BAD_REQUEST, field, f"expected an array map with keys ['data', 'dtype', 'shape'], got {got}"
        )
    name, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(name, str) or name not in _DTYPES:
        raise ProtocolError(BAD_REQUEST, field, f"dtype {brief(name)} is not one of {sorted(_DTYPES)}")
    if (
        not isinstance(shape, list)
        or len(shape) > 8
        or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 2**31 for d in shape)
    ):
        raise ProtocolError(
            BAD_REQUEST, field, f"shape must be a list of ≤ 8 non-negative ints, got {brief(shape)}"
        )
    if not isinstance(data, bytes):
        raise ProtocolError(BAD_REQUEST, field, f"data must be msgpack bin, got {type(data).__name__}")
    dtype = _DTYPES[name]
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise ProtocolError(
            BAD_REQUEST,
            field,
            f"{name} of shape {tuple(shape)} needs {expected} bytes of data, got {len(data)}",
        )
    if name == "bool":  # any non-zero byte is True (a raw view would keep bytes other than 0/1)
        return np.frombuffer(data, np.uint8).reshape(shape) != 0
    return np.frombuffer(data, dtype).reshape(shape)


# --- messages ------------------------------------------------------------------------------------------
def pack(message: Mapping[str, Any]) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


def unpack(data: Any) -> dict[str, Any]:
    """One received frame → the message map; anything else raises ``ProtocolError(BAD_MESSAGE)``."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(
            BAD_MESSAGE, "", "expected a binary frame holding a msgpack map, got a text frame"
        )
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises several unrelated types for garbled input
        raise ProtocolError(BAD_MESSAGE, "", f"not a msgpack message ({type(e).__name__}: {e})") from None
    if not isinstance(msg, dict):
        raise ProtocolError(BAD_MESSAGE, "", f"expected a msgpack map, got {type(msg).__name__}")
    return msg


def error_reply(code: str, field: str, message: str, request_id: int | None = None) -> dict[str, Any]:
    return {"type": ERROR, "id": request_id, "code": code, "field": field, "message": message}


@dataclasses.dataclass(frozen=True)
class Request:
    """A parsed client request. ``obs`` is validated (see :func:`validate_observation`) for infer/observe."""

    type: str
    id: int | None
    session: str | None
    seq: int | None
    obs: dict[str, np.ndarray] | None = None
    key: np.ndarray | None = None  # (2,) uint32 PRNG key data, or None for "server's choice"


_REQUEST_FIELDS = {
    METADATA: {"type", "id"},
    RESET: {"type", "id", "session", "seq"},
    INFER: {"type", "id", "session", "seq", "obs", "key"},
    OBSERVE: {"type", "id", "session", "seq", "obs", "key"},
}


def request_id_of(msg: Any) -> int | None:
    """The ``id`` of a (possibly invalid) message, for addressing an error reply."""
    if isinstance(msg, dict):
        rid = msg.get("id")
        if isinstance(rid, int) and not isinstance(rid, bool) and 0 <= rid <= MAX_ID:
            return rid
    return None


def parse_request(msg: dict[str, Any], spec: ObsSpec) -> Request:
    """Check a message map against the request schema; observations against ``spec``."""
    kind = msg.get("type")
    if kind not in REQUEST_TYPES:
        raise ProtocolError(BAD_REQUEST, "type", f"expected one of {list(REQUEST_TYPES)}, got {brief(kind)}")
    unknown = sorted(set(msg) - _REQUEST_FIELDS[kind], key=str)
    if unknown:
        raise ProtocolError(
            BAD_REQUEST, str(unknown[0])[:60], f"unknown field(s) {brief(unknown)} in a {kind!r} request; "
            f"allowed: {sorted(_REQUEST_FIELDS[kind])}"
        )  # fmt: skip
    rid = msg.get("id")
    if rid is not None and request_id_of(msg) is None:
        raise ProtocolError(BAD_REQUEST, "id", f"expected an int in [0, 2**63), got {brief(rid)}")
    session = msg.get("session")
    if session is not None and (not isinstance(session, str) or not 0 < len(session) <= MAX_SESSION_CHARS):
        raise ProtocolError(
            BAD_REQUEST,
            "session",
            f"expected a string of 1 to {MAX_SESSION_CHARS} characters, got {brief(session)}",
        )
    seq = msg.get("seq")
    if seq is not None and (not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq <= MAX_ID):
        raise ProtocolError(BAD_REQUEST, "seq", f"expected an int in [0, 2**63), got {brief(seq)}")
    obs = key = None
    if kind in (INFER, OBSERVE):
        if "obs" not in msg:
            raise ProtocolError(BAD_REQUEST, "obs", f"an {kind!r} request needs an 'obs' map")
        raw = msg["obs"]
        if not isinstance(raw, dict):
            raise ProtocolError(BAD_REQUEST, "obs", f"expected a map of arrays, got {type(raw).__name__}")
        obs = validate_observation({k: decode_array(v, f"obs/{k}") for k, v in raw.items()}, spec)
        if msg.get("key") is not None:
            key = decode_array(msg["key"], "key")
            if key.dtype != np.uint32 or key.shape != (2,):
                raise ProtocolError(
                    BAD_REQUEST,
                    "key",
                    f"expected uint32 of shape (2,) (PRNG key data), got {key.dtype} {key.shape}",
                )
    return Request(kind, rid, session, seq, obs, key)


# --- the raw observation contract (docs/architecture.md §1) ---------------------------------------------
@dataclasses.dataclass(frozen=True)
class ObsSpec:
    """What one raw observation step must hold for a model: proprioception always; the point cloud
    (≤ ``max_points`` points) or the goal (``goal_dim``), depending on the modality."""

    modality: str  # "pointcloud" or "goal"
    max_points: int = layout.NUM_POINTS
    goal_dim: int = 3

    def __post_init__(self) -> None:
        if self.modality not in ("pointcloud", "goal"):
            raise ValueError(f"ObsSpec.modality must be 'pointcloud' or 'goal', got {self.modality!r}")

    @property
    def required(self) -> tuple[str, ...]:
        extra = (
            (layout.POINTCLOUD_XYZ, layout.POINTCLOUD_RGB)
            if self.modality == "pointcloud"
            else (layout.GOAL,)
        )
        return (*layout.PROP_KEYS, *extra)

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
        else:
            out[layout.GOAL] = {"shape": [self.goal_dim], "dtype": "float32", "required": True}
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"modality": self.modality, "max_points": self.max_points, "goal_dim": self.goal_dim,
                "keys": self.describe()}  # fmt: skip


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


def encode_observation(obs: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Raw observation (numpy arrays or scalars) → the ``obs`` map of a request (no validation: the server
    checks, and names the field it rejects)."""
    return {str(k): encode_array(v) for k, v in obs.items()}


def decode_arrays(tree: Any, field: str) -> Any:
    """Decode every array map of a reply's nested maps (``actions``, ``normalized``, ``key``)."""
    if isinstance(tree, dict) and set(tree) == {"dtype", "shape", "data"}:
        return decode_array(tree, field)
    if isinstance(tree, dict):
        return {k: decode_arrays(v, f"{field}/{k}" if field else str(k)) for k, v in tree.items()}
    return tree
