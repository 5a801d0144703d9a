"""The server's side of the wire format: parsing requests against the observation contract.

The wire format itself (message types, error codes, arrays, msgpack) is ``brs_jax_client.protocol``, the
robot-side package's (numpy and msgpack only); this module re-exports it, so ``brs_jax.protocol.pack`` etc.
keep working, and adds what only the server needs: :func:`parse_request` checks a message map against the
request schema and its observation against an :class:`~brs_jax.observation.ObsSpec`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from brs_jax.observation import ObsSpec, validate_observation
from brs_jax_client.protocol import (
    ACTIONS,
    BAD_MESSAGE,
    BAD_OBSERVATION,
    BAD_REQUEST,
    ERROR,
    INFER,
    INTERNAL,
    MAX_ID,
    MAX_SESSION_CHARS,
    METADATA,
    OBSERVE,
    OBSERVED,
    OVERLOADED,
    PROTOCOL_VERSION,
    REQUEST_TYPES,
    RESET,
    STALE_SEQ,
    ProtocolError,
    brief,
    decode_array,
    decode_arrays,
    encode_array,
    encode_observation,
    error_reply,
    pack,
    request_id_of,
    unpack,
)

__all__ = [
    "ACTIONS",
    "BAD_MESSAGE",
    "BAD_OBSERVATION",
    "BAD_REQUEST",
    "ERROR",
    "INFER",
    "INTERNAL",
    "MAX_ID",
    "MAX_SESSION_CHARS",
    "METADATA",
    "OBSERVE",
    "OBSERVED",
    "OVERLOADED",
    "PROTOCOL_VERSION",
    "REQUEST_TYPES",
    "RESET",
    "STALE_SEQ",
    "ProtocolError",
    "Request",
    "brief",
    "decode_array",
    "decode_arrays",
    "encode_array",
    "encode_observation",
    "error_reply",
    "pack",
    "parse_request",
    "request_id_of",
    "unpack",
]


@dataclasses.dataclass(frozen=True)
class Request:
    """A parsed client request. ``obs`` is validated (``brs_jax.observation.validate_observation``) for infer/observe."""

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
