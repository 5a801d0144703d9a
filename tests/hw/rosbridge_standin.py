"""A local stand-in for the robot side: a websocket server on loopback speaking the rosbridge v2 JSON protocol.

It accepts ``advertise``/``publish``/``subscribe``/``unsubscribe``/``unadvertise`` like ``rosbridge_server``,
checks every published message against the schema of its advertised type (answering ``status`` errors as
rosbridge does), records what arrived on which topic when, publishes state messages to subscribers, and can
drop every connection (a network loss) or refuse new ones for a while. A subscription's ``throttle_rate`` (ms)
is honoured as rosbridge's throttle handler does: a message sooner than that after the last one sent to
that subscriber is dropped; ``subscribe_ops`` keeps every subscribe op as sent, and ``bytes_sent`` counts the
text frames' bytes per topic.
"""

from __future__ import annotations

import base64
import collections
import contextlib
import json
import socket
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import ServerConnection, serve

from brs_jax.hw import ros_msgs as msgs

# Required fields per message type (what the Galaxea nodes read).
SCHEMAS: Mapping[str, Mapping[str, type | tuple[type, ...]]] = {
    msgs.JOINT_STATE: {"header": dict, "name": list, "position": list, "velocity": list, "effort": list},
    msgs.TWIST: {"linear": dict, "angular": dict},
    msgs.FLOAT32: {"data": (int, float)},
    msgs.POINTCLOUD2: {"header": dict, "height": int, "width": int, "fields": list, "is_bigendian": bool,
                       "point_step": int, "row_step": int, "data": str, "is_dense": bool},
}  # fmt: skip


def schema_errors(msg_type: str, msg: Mapping[str, Any]) -> list[str]:
    schema = SCHEMAS.get(msg_type)
    if schema is None:
        return [f"unknown message type {msg_type!r}"]
    errors = [f"field {k!r} missing or not {t}" for k, t in schema.items() if not isinstance(msg.get(k), t)]
    if msg_type == msgs.TWIST:
        for part in ("linear", "angular"):
            if not all(isinstance(msg.get(part, {}).get(a), (int, float)) for a in "xyz"):
                errors.append(f"{part} needs numeric x, y, z")
    if msg_type == msgs.JOINT_STATE and not all(isinstance(v, (int, float)) for v in msg.get("position", [])):
        errors.append("position must be numbers")
    if msg_type == msgs.POINTCLOUD2 and not errors:
        n = msg["height"] * msg["width"]
        if msg["row_step"] != msg["point_step"] * msg["width"] or len(msg["data"]) != 4 * -(
            -n * msg["point_step"] // 3
        ):
            errors.append(
                f"data/row_step do not hold {msg['height']} x {msg['width']} points of {msg['point_step']} bytes"
            )
    return errors


class RosbridgeStandIn:
    def __init__(self) -> None:
        self._server = serve(self._handle, "127.0.0.1", 0, compression=None, ping_interval=None)
        self.port = self._server.socket.getsockname()[1]
        self.url = f"ws://127.0.0.1:{self.port}"
        self.lock = threading.Lock()
        self.adverts: dict[str, dict[str, Any]] = {}
        self.subs: dict[str, str] = {}
        self.subscribe_ops: dict[str, dict[str, Any]] = {}
        self.bytes_sent: dict[str, int] = collections.defaultdict(int)
        self.received: dict[str, list[tuple[float, dict[str, Any]]]] = collections.defaultdict(list)
        self.errors: list[str] = []
        self.connections_accepted = 0
        self._conns: set[ServerConnection] = set()
        self._refuse_until = 0.0
        self._thread = threading.Thread(
            target=self._server.serve_forever, name="rosbridge-standin", daemon=True
        )

    def start(self) -> RosbridgeStandIn:
        self._thread.start()
        return self

    def stop(self) -> None:
        self.drop()
        self._server.shutdown()
        self._thread.join(5.0)

    def __enter__(self) -> RosbridgeStandIn:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- robot-side actions --------------------------------------------------------------------------
    def publish(self, topic: str, msg: Mapping[str, Any]) -> int:
        """Send ``msg`` to every client subscribed to ``topic``; returns how many got it."""
        text = json.dumps({"op": "publish", "topic": topic, "msg": msg})
        n = 0
        now = time.monotonic()
        with self.lock:
            conns = []
            for c in self._conns:
                throttle_s = c.subs.get(topic)  # type: ignore[attr-defined]
                if throttle_s is None or now - c.last_sent.get(topic, -1e9) < throttle_s:  # type: ignore[attr-defined]
                    continue
                c.last_sent[topic] = now  # type: ignore[attr-defined]
                conns.append(c)
        for c in conns:
            try:
                c.send(text)
                n += 1
                with self.lock:
                    self.bytes_sent[topic] += len(text)
            except ConnectionClosed:
                pass
        return n

    def drop(self, refuse_s: float = 0.0) -> None:
        """Cut every connection at the TCP level (no closing handshake), refusing new ones for ``refuse_s``."""
        with self.lock:
            self._refuse_until = time.monotonic() + refuse_s
            conns = list(self._conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.socket.shutdown(socket.SHUT_RDWR)

    def messages(self, topic: str, since: float = 0.0) -> list[tuple[float, dict[str, Any]]]:
        with self.lock:
            return [(t, m) for t, m in self.received.get(topic, []) if t >= since]

    @property
    def connected_clients(self) -> int:
        with self.lock:
            return len(self._conns)

    # --- the protocol --------------------------------------------------------------------------------
    def _handle(self, ws: ServerConnection) -> None:
        with self.lock:
            if time.monotonic() < self._refuse_until:
                return
            ws.subs = {}  # type: ignore[attr-defined]  # topic -> throttle (s)
            ws.last_sent = {}  # type: ignore[attr-defined]
            self._conns.add(ws)
            self.connections_accepted += 1
        try:
            for text in ws:
                self._on_op(ws, json.loads(text))
        except ConnectionClosed:
            pass
        finally:
            with self.lock:
                self._conns.discard(ws)

    def _status(self, ws: ServerConnection, level: str, msg: str, op_id: str | None) -> None:
        with self.lock:
            self.errors.append(msg)
        with contextlib.suppress(ConnectionClosed):
            ws.send(json.dumps({"op": "status", "level": level, "msg": msg, "id": op_id}))

    def _on_op(self, ws: ServerConnection, op: dict[str, Any]) -> None:
        kind, topic = op.get("op"), op.get("topic", "")
        if kind == "advertise":
            if not isinstance(op.get("type"), str):
                return self._status(ws, "error", f"advertise {topic}: no type", op.get("id"))
            with self.lock:
                self.adverts[topic] = {"type": op["type"], "latch": bool(op.get("latch", False)),
                                       "queue_size": op.get("queue_size")}  # fmt: skip
        elif kind == "subscribe":
            with self.lock:
                self.subs[topic] = op.get("type", "")
                self.subscribe_ops[topic] = dict(op)
                ws.subs[topic] = float(op.get("throttle_rate", 0)) / 1e3  # type: ignore[attr-defined]
        elif kind == "unsubscribe":
            with self.lock:
                ws.subs.pop(topic, None)  # type: ignore[attr-defined]
        elif kind == "publish":
            with self.lock:
                advert = self.adverts.get(topic)
            if advert is None:
                return self._status(ws, "error", f"publish on {topic} without advertise", op.get("id"))
            problems = schema_errors(advert["type"], op.get("msg", {}))
            if problems:
                return self._status(ws, "error", f"{topic} ({advert['type']}): {problems}", op.get("id"))
            with self.lock:
                self.received[topic].append((time.monotonic(), op["msg"]))
        elif kind != "unadvertise":
            self._status(ws, "error", f"unknown op {kind!r}", op.get("id"))
        return None


# --- robot-side message builders (what HDAS, the T265 and the fusion node publish) --------------------
def joint_feedback(position: Any, velocity: Any, effort: Any, t: float, seq: int) -> dict[str, Any]:
    return {"header": msgs.header(t, seq), "name": [], "position": [float(v) for v in position],
            "velocity": [float(v) for v in velocity], "effort": [float(v) for v in effort]}  # fmt: skip


def odometry(position: Any, quat_xyzw: Any, lin: Any, ang: Any, t: float) -> dict[str, Any]:
    xyz = lambda v: dict(zip("xyz", map(float, v)))  # noqa: E731
    return {
        "header": msgs.header(t, frame_id="camera_odom_frame"), "child_frame_id": "camera_pose_frame",
        "pose": {"pose": {"position": xyz(position), "orientation": dict(zip("xyzw", map(float, quat_xyzw)))},
                 "covariance": [0.0] * 36},
        "twist": {"twist": {"linear": xyz(lin), "angular": xyz(ang)}, "covariance": [0.0] * 36},
    }  # fmt: skip


def image(pixels: Any, encoding: str, t: float, *, pad: int = 0, big_endian: bool = False) -> dict[str, Any]:
    """A sensor_msgs/Image as rosbridge relays the ZED driver's: ``data`` base64, each row padded by ``pad``
    bytes (``step`` > width · bytes per pixel, as drivers may align rows)."""
    a = np.asarray(pixels)
    a = a.astype(a.dtype.newbyteorder(">" if big_endian else "<"))
    h, w = a.shape[:2]
    rows = np.ascontiguousarray(a).view(np.uint8).reshape(h, -1)
    data = np.concatenate([rows, np.zeros((h, pad), np.uint8)], axis=1)
    return {"header": msgs.header(t, frame_id="zed2_left_camera_optical_frame"), "height": h, "width": w,
            "encoding": encoding, "is_bigendian": int(big_endian), "step": data.shape[1],
            "data": base64.b64encode(data.tobytes()).decode("ascii")}  # fmt: skip
