"""The robot side of deployment: a policy-server client and the asynchronous chunk runner. numpy, msgpack and
websockets only — importing this never imports JAX.

* :class:`PolicyClient` — synchronous ``infer(obs)`` (and ``act``, ``observe``, ``reset``, ``metadata``)
  over the protocol of ``docs/deployment.md``; it reconnects with exponential backoff and resends the
  interrupted request, which the server answers from its stored reply if it had already run it (``seq``).
* :class:`AsyncChunkRunner` — executes chunks at 10 Hz on a :class:`RobotBackend` while the next chunk is
  computed, dropping the actions that the measured latency has made stale (the reference's
  ``action_execute_start_idx``, derived from the latency unless given). :class:`ChunkScheduler` is its
  clock-free decision logic.
* :class:`RobotBackend` — what the runner drives: ``brs_jax.client.R1Robot`` (over brs-jax's
  ``R1Interface``, simulated or real) or any robot stack's own.

Anything with ``act(obs) -> {part: (T_a, d)}``, ``observe(obs)`` and ``reset()`` drives the runner: a
:class:`PolicyClient`, or ``brs_jax.policy.Policy`` in-process.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import itertools
import math
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np

from brs_jax_client import protocol
from brs_jax_client.rate import RateLoop

DEFAULT_URL = "ws://127.0.0.1:8765"
POLICY_HZ = 10  # the reference's policy rate (brs_jax.layout.POLICY_HZ; the server's metadata "policy_hz")
_CLOSE_MESSAGE_TOO_BIG = 1009


class ServerError(RuntimeError):
    """The server answered with an ``error`` reply: ``code``, ``field`` and its message."""

    def __init__(self, code: str, field: str, message: str) -> None:
        super().__init__(f"server error {code} at {field or '<message>'}: {message}")
        self.code, self.field, self.message = code, field, message


@dataclasses.dataclass(frozen=True)
class InferResult:
    """One chunk: raw ``actions`` {ACTION_KEYS: (T_a, d)}, the ``normalized`` (T_a, 21) model output, the
    ``key`` the server sampled with, the session's ``step`` (observations in its history), the server's
    ``timing`` (ms) and the client-measured round trip ``rtt_ms``."""

    actions: dict[str, np.ndarray]
    normalized: np.ndarray
    key: np.ndarray
    step: int
    timing: dict[str, float]
    rtt_ms: float
    replayed: bool


class PolicyClient:
    """A synchronous client of ``python -m brs_jax.serve`` (thread-safe: one request at a time).

    ``session`` names the server-side history (default: a fresh random id); a new client with the same
    ``session`` resumes that history (or calls :meth:`reset`). Lost connections are re-opened with delays
    ``backoff_s · 2^i`` (capped at ``max_backoff_s``) for up to ``retries`` attempts per request.
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        session: str | None = None,
        timeout_s: float = 30.0,
        connect_timeout_s: float = 5.0,
        retries: int = 6,
        backoff_s: float = 0.05,
        max_backoff_s: float = 2.0,
        max_reply_bytes: int = 2**24,
    ) -> None:
        self.url = url
        self.session = session or uuid.uuid4().hex
        self.timeout_s = timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.max_reply_bytes = max_reply_bytes
        self.reconnects = 0  # connections opened after the first one
        self._opened = 0
        self._ws: Any = None
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._seq = itertools.count(int(time.time() * 1e6))  # increasing across clients of one session

    # --- connection -----------------------------------------------------------------------------------
    def connect(self) -> PolicyClient:
        """Open the connection now (otherwise the first request does)."""
        with self._lock:
            self._connection()
        return self

    def _connection(self) -> Any:
        if self._ws is None:
            from websockets.sync.client import connect

            self._ws = connect(
                self.url,
                compression=None,  # deflating point clouds costs more than the inference
                open_timeout=self.connect_timeout_s,
                max_size=self.max_reply_bytes,
                close_timeout=1.0,
            ).__enter__()  # the connection itself (websockets ≥ 17 warns when connect() is used bare)
            self.reconnects, self._opened = self._opened, self._opened + 1
        return self._ws

    def _drop_connection(self) -> None:
        if self._ws is not None:
            with contextlib.suppress(Exception):  # already broken: nothing more to do with it
                self._ws.close()
            self._ws = None

    def close(self) -> None:
        with self._lock:
            self._drop_connection()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- requests -------------------------------------------------------------------------------------
    def _request(self, message: dict[str, Any]) -> dict[str, Any]:
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

        message = message | {"id": next(self._ids)}
        data = protocol.pack(message)
        with self._lock:
            last_error: BaseException | None = None
            for attempt in range(self.retries + 1):
                if attempt:
                    time.sleep(min(self.max_backoff_s, self.backoff_s * 2 ** (attempt - 1)))
                try:
                    ws = self._connection()
                    ws.send(data)
                    while True:
                        reply = protocol.unpack(ws.recv(timeout=self.timeout_s))
                        if reply.get("id") in (
                            message["id"],
                            None,
                        ):  # None: an error about an unreadable frame
                            break
                    break
                except ConnectionClosed as e:
                    self._drop_connection()
                    if e.rcvd is not None and e.rcvd.code == _CLOSE_MESSAGE_TOO_BIG:
                        raise ServerError(
                            "message_too_big", "", f"the server closed the connection: {e.rcvd.reason} "
                            f"({len(data)} bytes sent; see max_message_bytes in metadata())"
                        ) from None  # fmt: skip
                    last_error = e
                except TimeoutError:
                    self._drop_connection()  # a late reply must not answer the next request
                    raise
                except InvalidURI:
                    raise
                except (OSError, InvalidHandshake) as e:  # refused, reset, unreachable
                    self._drop_connection()
                    last_error = e
            else:
                raise ConnectionError(
                    f"no answer from {self.url} after {self.retries + 1} attempts: {last_error}"
                ) from last_error
        if reply.get("type") == protocol.ERROR:
            raise ServerError(str(reply.get("code")), str(reply.get("field")), str(reply.get("message")))
        return reply

    def metadata(self) -> dict[str, Any]:
        """The server's model config, norm stats, observation contract, buckets, versions and stats."""
        return self._request({"type": protocol.METADATA})

    def infer(self, obs: Mapping[str, Any], *, key: Any = None) -> InferResult:
        """Send one raw observation (§1 of ``docs/architecture.md``), get its chunk. ``key``: (2,) uint32
        PRNG key data for a reproducible sample (default: the server draws one)."""
        msg = {"type": protocol.INFER, "session": self.session, "seq": next(self._seq),
               "obs": protocol.encode_observation(obs)}  # fmt: skip
        if key is not None:
            msg["key"] = protocol.encode_array(np.asarray(key, np.uint32))
        t = time.perf_counter()
        reply = self._request(msg)
        rtt = 1e3 * (time.perf_counter() - t)
        if reply.get("type") != protocol.ACTIONS:
            raise ServerError("bad_reply", "type", f"expected an 'actions' reply, got {reply.get('type')!r}")
        d = protocol.decode_arrays({k: reply[k] for k in ("actions", "normalized", "key")}, "")
        return InferResult(
            d["actions"], d["normalized"], d["key"], int(reply["step"]), dict(reply["timing"]), rtt,
            bool(reply.get("replayed")),
        )  # fmt: skip

    def act(self, obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """``infer(obs).actions`` (the interface :class:`AsyncChunkRunner` drives)."""
        return self.infer(obs).actions

    def observe(self, obs: Mapping[str, Any]) -> int:
        """Push an observation into the session's history without sampling; returns the session's step."""
        msg = {"type": protocol.OBSERVE, "session": self.session, "seq": next(self._seq),
               "obs": protocol.encode_observation(obs)}  # fmt: skip
        return int(self._request(msg)["step"])

    def reset(self) -> None:
        """Empty the session's history (a new episode)."""
        self._request({"type": protocol.RESET, "session": self.session, "seq": next(self._seq)})


# --- robots ---------------------------------------------------------------------------------------------
class RobotBackend(Protocol):
    """What the runner needs of a robot: a raw observation (§1) and applying one action's raw parts
    ({ACTION_KEYS: (d,)}: base velocity, joint targets, gripper closedness in [0, 1])."""

    def get_observation(self) -> dict[str, np.ndarray]: ...

    def apply(self, action: Mapping[str, np.ndarray]) -> None: ...


class ChunkPolicy(Protocol):
    def act(self, obs: Mapping[str, Any]) -> Mapping[str, np.ndarray]: ...

    def observe(self, obs: Mapping[str, Any]) -> Any: ...

    def reset(self) -> None: ...


# --- the asynchronous runner -----------------------------------------------------------------------------
@dataclasses.dataclass
class ChunkInfo:
    """One chunk's life: captured at ``capture_tick``, received after ``latency_s``; first executed at
    ``start_tick`` from ``start_index`` (the actions before it were stale), or ``dropped`` unexecuted."""

    id: int
    capture_tick: int
    latency_s: float
    start_tick: int | None = None
    start_index: int | None = None
    executed: int = 0
    dropped: bool = False


@dataclasses.dataclass(frozen=True)
class TickRecord:
    """What tick ``tick`` executed: action ``index`` of chunk ``chunk`` (both −1 for a hold: no chunk)."""

    tick: int
    chunk: int
    index: int


@dataclasses.dataclass(frozen=True)
class Decision:
    chunk: int
    index: int
    action: dict[str, np.ndarray]
    capture: bool


class ChunkScheduler:
    """Which action each 10 Hz tick executes, and when to capture the next observation — no clock, no
    threads (so every case can be tested exactly).

    Action i of a chunk whose observation was captured at tick c is meant for tick c + i. A chunk is
    executed to its end; then the next chunk takes over at tick k from index ``k − c`` (the actions whose
    time has passed are dropped), or from ``start_index`` when one is given (the reference's
    ``action_execute_start_idx``). The next observation is captured ``lead`` ticks before the current chunk
    runs out, where ``lead`` = ``start_index``, or ⌈(max recent latency + margin) / dt⌉ ≥ 1, so that its
    chunk arrives just in time. If it is late, the robot holds (base stopped, joints at the last targets)
    until it arrives; a chunk with nothing left that is not stale is dropped.
    """

    def __init__(
        self,
        horizon: int,
        dt: float,
        *,
        start_index: int | None = None,
        latency_margin_s: float = 0.02,
        latency_window: int = 10,
    ) -> None:
        if start_index is not None and not 0 <= start_index < horizon:
            raise ValueError(f"action_execute_start_idx must be in [0, {horizon}), got {start_index}")
        self.horizon, self.dt = horizon, dt
        self.start_index = start_index
        self.latency_margin_s = latency_margin_s
        self.latencies: collections.deque[float] = collections.deque(maxlen=latency_window)
        self.chunks: list[ChunkInfo] = []
        self._actions: dict[int, dict[str, np.ndarray]] = {}
        self._current: int | None = None
        self._index = 0
        self._pending: int | None = None  # arrived, waiting for the current chunk to finish
        self._last_action: dict[str, np.ndarray] | None = None

    @property
    def lead(self) -> int:
        """Ticks between capturing an observation and executing its chunk."""
        if self.start_index is not None:
            return max(self.start_index, 1)
        worst = max(self.latencies, default=0.0)
        return max(1, math.ceil((worst + self.latency_margin_s) / self.dt))

    def begin(self, actions: Mapping[str, np.ndarray], latency_s: float) -> None:
        """The episode's first chunk, captured at tick 0 with the robot standing still until it came: it runs
        from index 0."""
        if self.chunks:
            raise RuntimeError("begin() starts an episode; this scheduler already has chunks")
        self.arrive(actions, 0, latency_s)
        self._pending = None
        self._current, self._index = 0, 0
        self.chunks[0].start_tick, self.chunks[0].start_index = 0, 0

    def arrive(self, actions: Mapping[str, np.ndarray], capture_tick: int, latency_s: float) -> int:
        """A chunk {part: (T_a, d)} came back for the observation of ``capture_tick``; returns its id."""
        if self._pending is not None:
            raise RuntimeError("a chunk arrived while another one waits; capture only when none is pending")
        cid = len(self.chunks)
        self.chunks.append(ChunkInfo(cid, capture_tick, latency_s))
        self._actions[cid] = {k: np.asarray(v) for k, v in actions.items()}
        self.latencies.append(latency_s)
        self._pending = cid
        return cid

    def _drop(self, cid: int) -> None:
        self.chunks[cid].dropped = True
        self._actions.pop(cid, None)

    def step(self, tick: int, in_flight: bool) -> Decision:
        """Decide tick ``tick``: switch chunks if the current one is done, pick the action, and say whether
        to capture the next observation now (only when no request is ``in_flight``)."""
        if (self._current is None or self._index >= self.horizon) and self._pending is not None:
            cid, self._pending = self._pending, None
            info = self.chunks[cid]
            start = self.start_index if self.start_index is not None else tick - info.capture_tick
            if self._current is not None:
                self._actions.pop(self._current, None)
            if start >= self.horizon:
                self._drop(cid)
                self._current = None
            else:
                self._current, self._index = cid, start
                info.start_tick, info.start_index = tick, start
        current = self._current if self._current is not None and self._index < self.horizon else None
        capture = (
            not in_flight
            and self._pending is None
            and (current is None or self.horizon - self._index <= self.lead)
        )
        if current is None:
            return Decision(-1, -1, self._hold(), capture)
        index = self._index
        action = {k: v[index] for k, v in self._actions[current].items()}
        self._index += 1
        self.chunks[current].executed += 1
        self._last_action = action
        return Decision(current, index, action, capture)

    def _hold(self) -> dict[str, np.ndarray]:
        if self._last_action is None:
            raise RuntimeError("no chunk has been executed yet, so there is no pose to hold")
        return {k: (np.zeros_like(v) if k == "mobile_base" else v) for k, v in self._last_action.items()}


@dataclasses.dataclass
class RunLog:
    ticks: list[TickRecord]
    chunks: list[ChunkInfo]
    missed_ticks: int  # deadlines skipped because a tick overran by more than a period
    achieved_hz: float

    @property
    def holds(self) -> int:
        """Ticks that had no action to execute (the next chunk was late)."""
        return sum(t.chunk < 0 for t in self.ticks)


class AsyncChunkRunner:
    """Run a policy on a robot at ``hz`` with chunks computed in the background (spec e.5, with latency
    compensation): the main loop executes one action per tick (:class:`ChunkScheduler` decides which) while
    an inference thread computes the next chunk from an observation captured ``lead`` ticks before the
    current chunk runs out.

    Start as the reference (e.1): ``policy.reset()``, ``observe`` one read, wait one period, then ``act`` on
    a second read and wait for that first chunk (the robot stands still meanwhile, so it runs from index 0).
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        robot: RobotBackend,
        *,
        hz: float = POLICY_HZ,
        action_execute_start_idx: int | None = None,
        latency_margin_s: float = 0.02,
        latency_window: int = 10,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.policy, self.robot = policy, robot
        self.hz = hz
        self.start_index = action_execute_start_idx
        self.latency_margin_s = latency_margin_s
        self.latency_window = latency_window
        self._clock, self._sleep = clock, sleep
        self._cv = threading.Condition()
        self._job: tuple[dict[str, np.ndarray], int, float] | None = None
        self._result: tuple[dict[str, np.ndarray], int, float] | None = None
        self._error: BaseException | None = None
        self._stop = False

    def _infer_loop(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                obs, tick, t_capture = self._job
            try:
                actions = dict(self.policy.act(obs))
                result = (actions, tick, self._clock() - t_capture)
            except BaseException as e:  # handed to the main loop, which stops the robot and raises
                with self._cv:
                    self._error, self._job = e, None
                return
            with self._cv:
                self._result, self._job = result, None

    def run(
        self,
        num_ticks: int,
        stop: threading.Event | None = None,
        on_tick: Callable[[TickRecord], None] | None = None,
    ) -> RunLog:
        """Execute ``num_ticks`` ticks (fewer if ``stop`` is set); returns what happened, tick by tick.
        ``on_tick`` sees each tick's record (progress display)."""
        dt = 1.0 / self.hz
        self.policy.reset()
        self.policy.observe(self.robot.get_observation())
        self._sleep(dt)
        t = self._clock()
        first = dict(self.policy.act(self.robot.get_observation()))
        sched = ChunkScheduler(
            _horizon(first), dt, start_index=self.start_index,
            latency_margin_s=self.latency_margin_s, latency_window=self.latency_window,
        )  # fmt: skip
        sched.begin(first, self._clock() - t)
        ticks: list[TickRecord] = []
        self._stop, self._job, self._result, self._error = False, None, None, None
        worker = threading.Thread(target=self._infer_loop, name="brs-chunk-inference", daemon=True)
        worker.start()
        tick, t0 = 0, self._clock()
        loop = RateLoop(self.hz, clock=self._clock, sleep=self._sleep)
        try:
            while tick < num_ticks and not (stop is not None and stop.is_set()):
                with self._cv:
                    if self._error is not None:
                        raise RuntimeError(f"inference failed: {self._error}") from self._error
                    result, self._result = self._result, None
                    in_flight = self._job is not None
                if result is not None:
                    sched.arrive(*result)
                decision = sched.step(tick, in_flight)
                if decision.capture:
                    obs = self.robot.get_observation()
                    with self._cv:
                        self._job = (obs, tick, self._clock())
                        self._cv.notify()
                self.robot.apply(decision.action)
                ticks.append(TickRecord(tick, decision.chunk, decision.index))
                if on_tick is not None:
                    on_tick(ticks[-1])
                loop.sleep()
                # The tick is the deadline reached: after an overrun of more than a period the loop skips the
                # missed deadlines, and so does the tick count (their actions are stale by then).
                tick = max(tick + 1, int((self._clock() - t0) / dt))
        finally:
            with self._cv:
                self._stop = True
                self._cv.notify()
            worker.join(timeout=5.0)
        missed = (ticks[-1].tick + 1 - len(ticks)) if ticks else 0
        return RunLog(ticks, sched.chunks, missed, loop.achieved_hz())


def _horizon(actions: Mapping[str, np.ndarray]) -> int:
    lengths = {np.shape(v)[0] for v in actions.values()}
    if len(lengths) != 1:
        raise ValueError(
            f"action parts disagree on the chunk length: { {k: np.shape(v) for k, v in actions.items()} }"
        )
    return lengths.pop()
