"""A ROS-free rosbridge (v2 JSON protocol) client over a websocket, for the R1's ROS1 topics.

On the robot, ``rosbridge_server``'s websocket node relays topics; the workstation needs no ROS install.
Ops used: ``advertise`` (with ``latch``/``queue_size``), ``publish``, ``subscribe`` (``throttle_rate``,
``queue_length``), and incoming ``publish``/``status``. The client reconnects on its own; advertisements and
subscriptions are replayed on every new connection; :attr:`RosbridgeClient.connected` tells the robot
backend (and so the interface, which then stops the base) whether the link is up.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import ClientConnection, connect

Callback = Callable[[Mapping[str, Any]], None]


@dataclasses.dataclass(frozen=True)
class _Advert:
    topic: str
    type: str
    latch: bool
    queue_size: int


@dataclasses.dataclass(frozen=True)
class _Sub:
    topic: str
    type: str
    throttle_ms: int
    queue_length: int


class RosbridgeClient:
    """``RosbridgeClient("ws://10.0.0.20:9090")``; :meth:`start` connects (and keeps reconnecting)."""

    def __init__(
        self,
        url: str,
        *,
        reconnect_s: float = 0.5,
        open_timeout_s: float = 3.0,
        max_message_bytes: int = 64 << 20,
    ) -> None:
        self.url = url
        self.reconnect_s = reconnect_s
        self.open_timeout_s = open_timeout_s
        self.max_message_bytes = max_message_bytes
        self._adverts: dict[str, _Advert] = {}
        self._subs: dict[str, _Sub] = {}
        self._callbacks: dict[str, list[Callback]] = {}
        self._ws: ClientConnection | None = None
        self._send_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._connected = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ids = itertools.count()
        self.dropped_publishes = 0
        self.callback_errors = 0
        self.bytes_received = 0  # text frames' bytes: what the subscriptions cost the link
        self.last_error: str = ""
        self.status_messages: list[Mapping[str, Any]] = []

    # --- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> RosbridgeClient:
        self._thread = threading.Thread(target=self._run, name="rosbridge-client", daemon=True)
        self._thread.start()
        return self

    def wait_connected(self, timeout: float) -> bool:
        return self._connected.wait(timeout)

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def close(self) -> None:
        self._stop.set()
        ws = self._ws
        if ws is not None:
            ws.close()
        if self._thread is not None:
            self._thread.join(5.0)

    # --- API -----------------------------------------------------------------------------------------
    def advertise(self, topic: str, msg_type: str, *, latch: bool = False, queue_size: int = 10) -> None:
        adv = _Advert(topic, msg_type, latch, queue_size)
        with self._state_lock:
            self._adverts[topic] = adv
        self._send_op(self._advert_op(adv))

    def subscribe(
        self, topic: str, msg_type: str, callback: Callback, *, throttle_ms: int = 0, queue_length: int = 1
    ) -> None:
        """Subscribe ``callback`` to ``topic``. rosbridge sends at most one message per ``throttle_ms`` (0: every
        one) and buffers ``queue_length`` for a slow link, so 1 means the newest only. A second subscription to a
        topic replaces the first's throttle and queue (rosbridge keeps one per client and topic)."""
        sub = _Sub(topic, msg_type, throttle_ms, queue_length)
        with self._state_lock:
            self._subs[topic] = sub
            self._callbacks.setdefault(topic, []).append(callback)
        self._send_op(self._sub_op(sub))

    def publish(self, topic: str, msg: Mapping[str, Any]) -> bool:
        """Send one message on an advertised topic; False (and counted) when the link is down."""
        if topic not in self._adverts:
            raise KeyError(f"publish on {topic!r} before advertise()")
        ok = self._send_op({"op": "publish", "topic": topic, "msg": msg})
        if not ok:
            self.dropped_publishes += 1
        return ok

    # --- internals -----------------------------------------------------------------------------------
    def _advert_op(self, a: _Advert) -> dict[str, Any]:
        return {"op": "advertise", "id": f"advertise:{a.topic}:{next(self._ids)}", "topic": a.topic,
                "type": a.type, "latch": a.latch, "queue_size": a.queue_size}  # fmt: skip

    def _sub_op(self, s: _Sub) -> dict[str, Any]:
        return {"op": "subscribe", "id": f"subscribe:{s.topic}:{next(self._ids)}", "topic": s.topic,
                "type": s.type, "throttle_rate": s.throttle_ms, "queue_length": s.queue_length,
                "compression": "none"}  # fmt: skip

    def _send_op(self, op: Mapping[str, Any]) -> bool:
        ws = self._ws
        if ws is None or not self._connected.is_set():
            return False
        try:
            with self._send_lock:
                ws.send(json.dumps(op, separators=(",", ":")))
            return True
        except (ConnectionClosed, OSError):
            return False

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                with connect(
                    self.url,
                    open_timeout=self.open_timeout_s,
                    compression=None,
                    proxy=None,
                    max_size=self.max_message_bytes,
                    ping_interval=1.0,
                    ping_timeout=2.0,
                    close_timeout=1.0,
                ) as ws:
                    self._session(ws)
            except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as e:
                self.last_error = f"cannot connect to {self.url}: {e}"
            if not self._stop.is_set():
                self._stop.wait(self.reconnect_s)

    def _session(self, ws: ClientConnection) -> None:
        """One connection: replay advertisements and subscriptions, receive until it ends."""
        self._ws = ws
        with self._state_lock:
            ops = [self._advert_op(a) for a in self._adverts.values()]
            ops += [self._sub_op(s) for s in self._subs.values()]
        self._connected.set()
        try:
            for op in ops:
                self._send_op(op)
            self._receive(ws)
        finally:
            self._connected.clear()
            self._ws = None

    def _receive(self, ws: ClientConnection) -> None:
        while not self._stop.is_set():
            try:
                text = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except (ConnectionClosed, OSError) as e:
                self.last_error = f"connection to {self.url} lost: {e}"
                return
            self.bytes_received += len(text)
            try:
                op = json.loads(text)
            except json.JSONDecodeError:
                self.last_error = "rosbridge sent invalid JSON"
                continue
            kind = op.get("op")
            if kind == "publish":
                topic = op.get("topic", "")
                for cb in self._callbacks.get(topic, ()):
                    try:
                        cb(op.get("msg", {}))
                    except Exception as e:  # one bad message must not end the link
                        self.callback_errors += 1
                        self.last_error = f"message on {topic} rejected: {e}"
            elif kind == "status":
                self.status_messages.append(op)


def wait_until(predicate: Callable[[], bool], timeout: float, poll_s: float = 0.005) -> bool:
    """Poll ``predicate`` until true or ``timeout`` seconds pass."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()
