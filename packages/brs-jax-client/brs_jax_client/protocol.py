"""The policy server's wire format, shared by the robot-side client and the server (``brs_jax.serve``).

numpy and msgpack only. ``docs/deployment.md`` of brs-jax is the normative description; this module is its
implementation. What an observation must hold is the server's business (``brs_jax.observation``): a client
sends what it has and the server names the field it rejects.

A message is one binary websocket frame holding one msgpack map with a ``type``. Arrays travel as maps
``{"dtype": name, "shape": [d0, ...], "data": <bin: little-endian, C order>}`` and are decoded with
``np.frombuffer`` (no copy of the payload beyond msgpack's own).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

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

# Wire dtype names. Byte order is always little-endian.
_DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in ("bool", "uint8", "int32", "uint32", "int64", "float16", "float32", "float64")
}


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


def request_id_of(msg: Any) -> int | None:
    """The ``id`` of a (possibly invalid) message, for addressing an error reply."""
    if isinstance(msg, dict):
        rid = msg.get("id")
        if isinstance(rid, int) and not isinstance(rid, bool) and 0 <= rid <= MAX_ID:
            return rid
    return None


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
