"""The inference server: ``python -m brs_jax.serve --bundle DIR [--host 127.0.0.1 --port 8765]``.

The robot streams raw observations over a websocket (msgpack, raw numpy buffers: ``brs_jax.protocol``,
``docs/deployment.md``); the server keeps each client's observation history (the policy core's state: the
token cache of WB-VIMA, the previous normalised steps of RGB-DP, ACT's ensembling buffer) and answers with
the un-normalised action chunk split by part, with timing in every reply. Any model family's bundle serves
(``brs_jax.policy``); with ``--temporal-ensemble`` (ACT) each chunk is one ensembled action.

* **Ahead of time.** At start-up the policy's :class:`~brs_jax.policy.Engine` compiles every program a
  request can need (``jax.jit(...).lower(...).compile()``) for each batch-size bucket (default 1, 2, 4, 8)
  and cloud-size bucket (N, 2N, … up to ``--max-points``), then runs each once; a request only ever calls
  these executables. This module keeps sessions, batching across clients and I/O; it imports no model.
  The number of compilations after start-up is counted (``compiles_after_ready`` in the metadata).
* **Batching off the I/O loop.** The asyncio loop only decodes and validates messages and sends replies; one
  worker thread takes every queued request at once (at most one per session, so a session's requests stay
  in order), pads the batch to the next bucket (repeating a row whose result is discarded) and runs it.
* **Sessions.** A request names a ``session`` (any string; a reconnecting client resumes or resets it) or
  gets one tied to its connection. Requests with a ``seq`` are idempotent: resending the latest ``seq``
  returns the stored reply instead of pushing the observation twice.
* **Bad input** gets an ``error`` reply naming the field; it never reaches the worker, so other clients
  are not disturbed. A frame over ``--max-message-bytes`` closes its connection (code 1009). A step whose
  actions or state come out non-finite is answered with an ``internal`` error and not stored: the
  session's state stays what it was.
* **Bounded work.** At most ``--max-queue`` requests are outstanding (accepted, not yet answered) in the
  server and ``--max-session-queue`` per session; beyond that a request gets ``overloaded`` at once. Queued
  requests of a connection that closed are dropped unrun (a client that reconnects resends; ``seq`` makes
  that safe).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import dataclasses
import http
import json
import logging
import queue
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

import brs_jax
from brs_jax import config as config_lib
from brs_jax import layout, protocol
from brs_jax.observation import ObsSpec
from brs_jax.policy import BatchResult, Engine, cloud_bucket

log = logging.getLogger("brs_jax.serve")

DEFAULT_PORT = 8765
DEFAULT_BATCH_BUCKETS = (1, 2, 4, 8)
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # jax._src.dispatch.BACKEND_COMPILE_EVENT


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT  # 0: any free port (printed in the READY line)
    batch_buckets: tuple[int, ...] = DEFAULT_BATCH_BUCKETS
    max_points: int | None = None  # default: 4 × the model's num_points
    downsample: str = "fps"  # clouds with more than N points: "fps" or "random"
    max_message_bytes: int | None = None  # default: enough for max_points float64 points + 64 KiB
    session_ttl_s: float = 600.0  # a named session idle this long is forgotten
    max_sessions: int = 1024  # beyond this the least recently used named session is forgotten
    max_queue: int = 256  # outstanding requests (all sessions) beyond this get an "overloaded" error
    max_session_queue: int = 8  # outstanding requests of one session beyond this get "overloaded"
    seed: int = 0  # server-side keys for requests that bring none
    temporal_ensemble: bool = False  # ACT only: one ensembled action per chunk (ACT's --temporal_agg)

    def __post_init__(self) -> None:
        b = self.batch_buckets
        if not b or any(x < 1 for x in b) or list(b) != sorted(set(b)):
            raise ValueError(f"batch_buckets must be increasing positive sizes, got {b}")
        if self.max_queue < 1 or self.max_session_queue < 1:
            raise ValueError(
                f"max_queue and max_session_queue must be >= 1, got {self.max_queue}, {self.max_session_queue}"
            )


# --- compile counting -------------------------------------------------------------------------------------
class CompileCounter:
    """Counts XLA backend compilations (persistent-cache hits included) in this process."""

    def __init__(self) -> None:
        self.count = 0
        jax.monitoring.register_event_duration_secs_listener(self._on_event)

    def _on_event(self, event: str, duration: float, **kwargs: Any) -> None:
        if event == _COMPILE_EVENT:
            self.count += 1


# --- sessions and work items ------------------------------------------------------------------------------
@dataclasses.dataclass
class Session:
    state: Any  # the engine's state of this session (Engine.fresh_state): its history
    count: int  # observations in the history (state.count), the replies' "step"
    rng: np.random.Generator
    last_used: float
    last_seq: int | None = None
    last_reply: dict[str, Any] | None = None


@dataclasses.dataclass(eq=False)
class Connection:
    ws: Any
    id: int
    closed: bool = False


@dataclasses.dataclass(eq=False)
class Work:
    request: protocol.Request
    conn: Connection
    t_recv: float
    points: int = 0

    @property
    def session_key(self) -> tuple[str, Any]:
        s = self.request.session
        return ("named", s) if s is not None else ("conn", self.conn.id)


_STOP = object()


# --- the server -------------------------------------------------------------------------------------------
class PolicyServer:
    """The websocket server around a :class:`~brs_jax.policy.Engine`; ``await server.serve(ready)`` runs it."""

    def __init__(
        self, engine: Engine, config: ServerConfig, compile_counter: CompileCounter | None = None
    ) -> None:
        self.engine = engine
        self.config = config
        self.compiles = compile_counter
        self._compiles_at_ready = compile_counter.count if compile_counter else 0
        self.max_message_bytes = config.max_message_bytes or default_max_message_bytes(engine.spec)
        self._queue: queue.Queue = queue.Queue()
        # Requests accepted and not yet answered (or dropped), per session key: the loop adds, the worker
        # removes, under the lock.
        self._outstanding: collections.Counter = collections.Counter()
        self._outstanding_lock = threading.Lock()
        self._sessions: collections.OrderedDict[tuple[str, Any], Session] = collections.OrderedDict()
        self._seed_seq = np.random.SeedSequence(config.seed)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._next_conn = 0
        self.stats = collections.Counter()
        self._git = git_version()
        self._worker = threading.Thread(target=self._worker_loop, name="brs-serve-worker", daemon=True)
        self._stopped = asyncio.Event()
        self._sends: set[asyncio.Task] = set()
        self.port: int | None = None

    # --- metadata -------------------------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        cfg = self.engine.bundle.model_config
        meta = self.engine.bundle.meta
        horizon = self.engine.core.action_horizon  # 1 for an ensembling ACT
        return {
            "type": protocol.METADATA,
            "protocol": protocol.PROTOCOL_VERSION,
            "server": {
                "brs_jax": brs_jax.__version__,
                "git": self._git,
                "jax": jax.__version__,
                "device": str(jax.devices()[0]),
            },
            "bundle": {k: meta.get(k) for k in ("format", "version", "step", "ema", "created", "workdir")},
            "family": self.engine.bundle.family,
            "model_config": config_lib.to_dict(cfg),
            "norm_stats": self.engine.bundle.norm_stats.to_dict(),
            "observation": self.engine.spec.to_dict(),
            "actions": {k: [horizon, layout.ACTION_DIMS[k]] for k in layout.ACTION_KEYS},
            "obs_window": cfg.obs_window,
            "action_horizon": horizon,
            "temporal_ensemble": self.config.temporal_ensemble,
            "policy_hz": layout.POLICY_HZ,
            "batch_buckets": list(self.engine.batch_buckets),
            "point_buckets": list(self.engine.point_buckets),
            "downsample": self.engine.core.downsample,
            "max_message_bytes": self.max_message_bytes,
            "max_queue": self.config.max_queue,
            "max_session_queue": self.config.max_session_queue,
            "compile_s": dict(self.engine.compile_s),
            "stats": {
                **dict(self.stats),
                "sessions": len(self._sessions),
                "queued": self.outstanding(),
                **self._compile_stats(),
            },
        }

    def _compile_stats(self) -> dict[str, int]:
        if self.compiles is None:
            return {}
        return {
            "compiles_before_ready": self._compiles_at_ready,
            "compiles_after_ready": self.compiles.count - self._compiles_at_ready,
        }

    def _process_http(self, connection: Any, request: Any) -> Any:
        """Plain HTTP ``GET /health`` (or ``/metadata``) answers with the metadata as JSON."""
        if request.path.split("?")[0] in ("/health", "/metadata"):
            return connection.respond(http.HTTPStatus.OK, json.dumps(self.metadata(), default=str) + "\n")
        return None

    # --- I/O loop -------------------------------------------------------------------------------------
    async def serve(self, ready: Callable[[str], None] | None = None) -> None:
        """Serve until :meth:`stop` (or SIGINT/SIGTERM when run as a program)."""
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._worker.start()
        async with serve(
            self._handler,
            self.config.host,
            self.config.port,
            compression=None,  # permessage-deflate would cost more than the whole inference on point clouds
            max_size=self.max_message_bytes,
            process_request=self._process_http,
            ping_interval=20,
            ping_timeout=20,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            url = f"ws://{self.config.host}:{self.port}"
            log.info("serving %s", url)
            if ready is not None:
                ready(url)
            await self._stopped.wait()
        self._queue.put(_STOP)
        self._worker.join(timeout=30)

    def stop(self) -> None:
        """Thread-safe: end :meth:`serve`."""
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._stopped.set)

    async def _handler(self, ws: Any) -> None:
        self._next_conn += 1
        conn = Connection(ws, self._next_conn)
        sock = ws.transport.get_extra_info("socket")
        if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.stats["connections"] += 1
        try:
            async for data in ws:
                t = time.perf_counter()
                reply = self._on_message(conn, data, t)
                if reply is not None:
                    self._send(conn, reply, t)
        except Exception as e:  # ConnectionClosed (incl. 1009 too big), reset by peer: only this client
            log.debug("connection %d ended: %s", conn.id, e)
        finally:
            conn.closed = True
            self._queue.put(("drop", conn.id))

    def _on_message(self, conn: Connection, data: Any, t_recv: float) -> dict[str, Any] | None:
        """Decode and validate in the loop (cheap); queue the work, or return an immediate reply."""
        rid = None
        try:
            msg = protocol.unpack(data)
            rid = protocol.request_id_of(msg)
            req = protocol.parse_request(msg, self.engine.spec)
            if req.type == protocol.METADATA:
                return self.metadata() | {"id": req.id}
            work = Work(req, conn, t_recv)
            if req.obs is not None:
                work.points = cloud_bucket(req.obs, self.engine.point_buckets)
            refusal = self._admit(work)
            if refusal:
                self.stats["overloaded"] += 1
                return protocol.error_reply(protocol.OVERLOADED, "", f"{refusal}; retry later", rid)
            self._queue.put(work)
            return None
        except protocol.ProtocolError as e:
            self.stats["errors"] += 1
            return protocol.error_reply(e.code, e.field, e.message, rid)
        except Exception as e:
            log.exception("unexpected error handling a message")
            self.stats["internal_errors"] += 1
            return protocol.error_reply(protocol.INTERNAL, "", f"{type(e).__name__}: {e}", rid)

    def outstanding(self) -> int:
        """Requests accepted and not yet answered or dropped, over all sessions (``stats.queued``)."""
        with self._outstanding_lock:  # the worker changes the counter while the loop reads it
            return self._outstanding.total()

    def _admit(self, work: Work) -> str:
        """Count ``work`` as outstanding, or say which limit it would break (then it is not counted)."""
        key = work.session_key
        with self._outstanding_lock:
            total = self._outstanding.total()
            if total >= self.config.max_queue:
                return f"{total} requests outstanding in the server (--max-queue {self.config.max_queue})"
            if self._outstanding[key] >= self.config.max_session_queue:
                return (f"{self._outstanding[key]} requests of this session outstanding "
                        f"(--max-session-queue {self.config.max_session_queue})")  # fmt: skip
            self._outstanding[key] += 1
            return ""

    def _release(self, works: Sequence[Work]) -> None:
        with self._outstanding_lock:
            self._outstanding.subtract(w.session_key for w in works)
            self._outstanding += collections.Counter()  # drop the keys that reached zero

    def _send(self, conn: Connection, reply: dict[str, Any], t_recv: float) -> None:
        """In the loop: stamp the timing, pack, send (a closed connection just drops the reply)."""
        if conn.closed:
            return
        timing = dict(reply.get("timing") or {})
        timing["receive_to_reply_ms"] = 1e3 * (time.perf_counter() - t_recv)
        data = protocol.pack(reply | {"timing": timing})
        task = asyncio.get_running_loop().create_task(self._send_bytes(conn, data))
        self._sends.add(task)  # keep a reference until it is done (the loop holds only a weak one)
        task.add_done_callback(self._sends.discard)

    @staticmethod
    async def _send_bytes(conn: Connection, data: bytes) -> None:
        with contextlib.suppress(Exception):  # the peer went away: nothing to tell it
            await conn.ws.send(data)

    def _reply_from_worker(self, work: Work, reply: dict[str, Any]) -> None:
        assert self._loop is not None
        with contextlib.suppress(RuntimeError):  # the loop is closed: the server is shutting down
            self._loop.call_soon_threadsafe(self._send, work.conn, reply, work.t_recv)

    # --- worker ---------------------------------------------------------------------------------------
    def _worker_loop(self) -> None:
        pending: list[Work] = []
        while True:
            items = [] if pending else [self._queue.get()]
            with contextlib.suppress(queue.Empty):
                while True:
                    items.append(self._queue.get_nowait())
            for item in items:
                if item is _STOP:
                    return
                if isinstance(item, tuple):  # ("drop", conn id): forget that connection's own session
                    self._sessions.pop(("conn", item[1]), None)
                else:
                    pending.append(item)
            # Nobody to answer: a reconnecting client resends (seq makes that safe), so running it is waste.
            gone = [w for w in pending if w.conn.closed]
            if gone:
                pending = [w for w in pending if not w.conn.closed]
                self.stats["dropped"] += len(gone)
                self._release(gone)
                log.debug("dropped %d queued request(s) of closed connections", len(gone))
            if not pending:
                continue
            batch, pending = self._select(pending)
            try:
                self._process(batch)
            except Exception as e:  # a bug: answer everyone in the batch, keep serving
                log.exception("worker failed on a batch of %d", len(batch))
                self.stats["internal_errors"] += 1
                for w in batch:
                    self._reply_from_worker(
                        w,
                        protocol.error_reply(protocol.INTERNAL, "", f"{type(e).__name__}: {e}", w.request.id),
                    )
            finally:
                self._release(batch)
            self._expire()

    def _select(self, pending: list[Work]) -> tuple[list[Work], list[Work]]:
        """At most one request per session (a session's requests stay in order) and at most the largest
        bucket of any (kind, cloud bucket) group."""
        taken: set = set()
        groups: collections.Counter = collections.Counter()
        batch, rest = [], []
        limit = self.engine.batch_buckets[-1]
        for w in pending:
            group = (w.request.type, w.points)
            if w.session_key in taken or groups[group] >= limit:
                rest.append(w)
                taken.add(w.session_key)  # later requests of this session wait behind this one
                continue
            taken.add(w.session_key)
            groups[group] += 1
            batch.append(w)
        return batch, rest

    def _session(self, work: Work) -> Session:
        key = work.session_key
        s = self._sessions.get(key)
        if s is None:
            s = Session(
                self.engine.fresh_state(),
                0,
                np.random.default_rng(self._seed_seq.spawn(1)[0]),
                time.monotonic(),
            )
            self._sessions[key] = s
        self._sessions.move_to_end(key)
        s.last_used = time.monotonic()
        return s

    def _expire(self) -> None:
        now = time.monotonic()
        named = [
            k
            for k, s in self._sessions.items()
            if k[0] == "named" and now - s.last_used > self.config.session_ttl_s
        ]
        for k in named:
            del self._sessions[k]
        while len(self._sessions) > self.config.max_sessions:
            self._sessions.popitem(last=False)

    def _process(self, batch: list[Work]) -> None:
        groups: dict[tuple[str, int], list[tuple[Work, Session]]] = collections.defaultdict(list)
        t_start = time.perf_counter()
        for w in batch:
            req, s = w.request, self._session(w)
            if req.seq is not None and s.last_seq is not None:
                if req.seq == s.last_seq and s.last_reply is not None:
                    self.stats["replayed"] += 1
                    self._reply_from_worker(w, s.last_reply | {"id": req.id, "replayed": True})
                    continue
                if req.seq < s.last_seq:
                    self._reply_from_worker(w, protocol.error_reply(
                        protocol.STALE_SEQ, "seq", f"seq {req.seq} is older than the session's last seq {s.last_seq}", req.id))  # fmt: skip
                    continue
            if req.type == protocol.RESET:
                s.state, s.count = self.engine.fresh_state(), 0
                self._finish(w, s, {"type": protocol.RESET, "step": 0})
                continue
            groups[(req.type, w.points)].append((w, s))
        for (kind, points), items in groups.items():
            keys = np.stack([w.request.key if w.request.key is not None
                             else s.rng.integers(0, 2**32, 2, dtype=np.uint32) for w, s in items])  # fmt: skip
            states = self.engine.stack_states([s.state for _, s in items])
            res = self.engine.run(
                "infer" if kind == protocol.INFER else "observe",
                [w.request.obs for w, _ in items],
                states,
                keys,
                points,
            )
            self.stats["batches"] += 1
            for i, (w, s) in enumerate(items):
                if not _finite(res, i):  # never sent to a robot, never kept in the history
                    self.stats["non_finite"] += 1
                    log.warning("non-finite %s result for session %s; history unchanged", kind, w.session_key)
                    self._reply_from_worker(w, protocol.error_reply(
                        protocol.INTERNAL, "", f"the policy produced non-finite values for this observation; "
                        f"nothing was stored, the session stays at step {s.count}", w.request.id))  # fmt: skip
                    continue
                s.state, s.count = res.row(i), int(res.count[i])
                timing = {"queue_ms": 1e3 * (t_start - w.t_recv), "inference_ms": res.inference_ms,
                          "batch_size": len(items), "batch_bucket": res.bucket}  # fmt: skip
                if kind == protocol.INFER:
                    assert res.parts is not None and res.normalized is not None
                    body = {"type": protocol.ACTIONS,
                            "actions": {k: protocol.encode_array(v[i]) for k, v in res.parts.items()},
                            "normalized": protocol.encode_array(res.normalized[i]),
                            "key": protocol.encode_array(keys[i])}  # fmt: skip
                else:
                    body = {"type": protocol.OBSERVED}
                self._finish(w, s, body | {"step": s.count, "timing": timing})

    def _finish(self, work: Work, s: Session, body: dict[str, Any]) -> None:
        req = work.request
        reply = body | {"id": req.id, "session": req.session, "seq": req.seq, "replayed": False}
        if req.seq is not None:
            s.last_seq, s.last_reply = req.seq, reply
        self.stats[f"{req.type}_requests"] += 1
        self._reply_from_worker(work, reply)


def default_max_message_bytes(spec: ObsSpec) -> int:
    """Room for an observation of ``spec`` sent as float64 points (24 + 3 + 1 bytes each) and uint8 images,
    plus 64 KiB for proprioception and the envelope."""
    h, w = spec.image_size or (0, 0)
    return spec.max_points * 28 + len(spec.cameras) * h * w * 3 + 65536


def _finite(res: BatchResult, i: int) -> bool:
    """Whether row ``i`` of a batch (its new state and, for infer, its actions) is all finite."""
    arrays = [np.asarray(x) for x in jax.tree.leaves(res.row(i))]
    if res.normalized is not None and res.parts is not None:
        arrays += [res.normalized[i], *(v[i] for v in res.parts.values())]
    return all(bool(np.isfinite(a).all()) for a in arrays)


def git_version() -> dict[str, Any] | None:
    """The source checkout's commit and whether it has local changes (None outside a git checkout)."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    if head.returncode != 0:
        return None
    return {"commit": head.stdout.strip(), "dirty": bool(dirty.stdout.strip())}


# --- command line -----------------------------------------------------------------------------------------
def _parse_buckets(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers like 1,2,4,8, got {text!r}"
        ) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m brs_jax.serve",
        description="Serve a brs_jax bundle's policy over a websocket (protocol: docs/deployment.md). "
        "Compiles every program ahead of time, then prints 'READY ws://HOST:PORT' on stdout.",
    )
    d = ServerConfig()
    p.add_argument("--bundle", required=True, help="bundle directory (python -m brs_jax.export)")
    p.add_argument(
        "--host", default=d.host, help="interface to listen on (default loopback; 0.0.0.0 for all)"
    )
    p.add_argument(
        "--port", type=int, default=d.port, help="TCP port; 0 picks a free one (see the READY line)"
    )
    p.add_argument("--batch-buckets", type=_parse_buckets, default=d.batch_buckets,
                   help="batch sizes compiled; requests arriving together are padded to the next one (default 1,2,4,8)")  # fmt: skip
    p.add_argument("--max-points", type=int, default=None,
                   help="largest point cloud accepted (default 4 x the model's num_points); clouds above N points "
                   "are downsampled to N, compiled for N, 2N, ... up to this")  # fmt: skip
    p.add_argument("--downsample", choices=("fps", "random"), default=d.downsample,
                   help="how clouds with more than N points are reduced: farthest-point sampling (as the data "
                   "conversion) or a random subset (the reference's deploy script)")  # fmt: skip
    p.add_argument("--max-message-bytes", type=int, default=None,
                   help="largest websocket frame; a larger one closes its connection (default: max-points float64 points + 64 KiB)")  # fmt: skip
    p.add_argument(
        "--session-ttl", type=float, default=d.session_ttl_s, help="seconds a named session survives idle"
    )
    p.add_argument(
        "--max-sessions",
        type=int,
        default=d.max_sessions,
        help="sessions kept (least recently used go first)",
    )
    p.add_argument("--max-queue", type=int, default=d.max_queue,
                   help="requests outstanding in the server (all sessions) before 'overloaded' errors")  # fmt: skip
    p.add_argument("--max-session-queue", type=int, default=d.max_session_queue,
                   help="requests outstanding in one session before 'overloaded' errors")  # fmt: skip
    p.add_argument(
        "--seed", type=int, default=d.seed, help="seed of the keys drawn for requests that send none"
    )
    p.add_argument("--temporal-ensemble", action="store_true",
                   help="ACT bundles only: answer every request with one action, the temporal ensemble of the "
                   "chunks predicted for this step (ACT's --temporal_agg); send an observation every 10 Hz step")  # fmt: skip
    p.add_argument("--log-level", default="INFO", type=str.upper, choices=LOG_LEVELS,
                   help="logging level of the server's lines on stderr (DEBUG shows every dropped connection)")  # fmt: skip
    return p


def configure_logging(level: str) -> None:
    """The ``brs_jax`` loggers print at ``level`` on stderr through a handler of their own: importing orbax
    (absl) already put a handler on the root logger, which makes ``logging.basicConfig`` a no-op."""
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    root = logging.getLogger("brs_jax")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


def main(argv: Sequence[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level)
    from brs_jax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    config = ServerConfig(
        host=args.host, port=args.port, batch_buckets=args.batch_buckets, max_points=args.max_points,
        downsample=args.downsample, max_message_bytes=args.max_message_bytes, session_ttl_s=args.session_ttl,
        max_sessions=args.max_sessions, max_queue=args.max_queue, max_session_queue=args.max_session_queue,
        seed=args.seed, temporal_ensemble=args.temporal_ensemble,
    )  # fmt: skip
    counter = CompileCounter()
    t = time.perf_counter()
    engine = Engine.load(
        args.bundle,
        batch_buckets=config.batch_buckets,
        max_points=config.max_points,
        downsample=config.downsample,
        temporal_ensemble=config.temporal_ensemble,
    ).compile_all()
    log.info("compiled and warmed up %d programs in %.1f s", len(engine.compile_s), time.perf_counter() - t)
    server = PolicyServer(engine, config, counter)

    async def run() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, server.stop)
        await server.serve(lambda url: print(f"READY {url}", flush=True))

    asyncio.run(run())


if __name__ == "__main__":
    main()
