"""Fixed-rate loops without ROS: drift-free deadlines and the statistics a status line shows.

``rospy.Rate`` sleeps a fixed period after each iteration's end, so the rate sags with the work done. Here
each iteration has an absolute deadline ``t0 + k·period``; an iteration that overruns by more than a period
skips the missed deadlines instead of bursting to catch up (a burst of control ticks would replay stale
commands).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable


class RateLoop:
    """Paces a loop at ``hz`` against ``clock`` (seconds, monotonic) and measures what it achieves."""

    def __init__(
        self,
        hz: float,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        window: int = 200,
    ) -> None:
        if hz <= 0:
            raise ValueError(f"RateLoop rate must be positive, got {hz}")
        self.period = 1.0 / hz
        self._clock = clock
        self._sleep = sleep
        self._next = clock() + self.period
        self._starts: collections.deque[float] = collections.deque(maxlen=window)
        self._work: collections.deque[float] = collections.deque(maxlen=window)
        self._iter_start = clock()
        self.overruns = 0

    def sleep(self) -> None:
        """End the current iteration: record its work time, wait for the next deadline."""
        now = self._clock()
        self._work.append(now - self._iter_start)
        if now > self._next + self.period:
            self.overruns += 1
            missed = int((now - self._next) / self.period)
            self._next += missed * self.period
        delay = self._next - now
        if delay > 0:
            self._sleep(delay)
        self._next += self.period
        self._iter_start = self._clock()
        self._starts.append(self._iter_start)

    def achieved_hz(self) -> float:
        """Mean rate over the recent window (0 until two iterations have run)."""
        if len(self._starts) < 2:
            return 0.0
        span = self._starts[-1] - self._starts[0]
        return (len(self._starts) - 1) / span if span > 0 else 0.0

    def work_ms(self) -> float:
        """Median time an iteration spent working (not sleeping), in milliseconds."""
        if not self._work:
            return 0.0
        return 1e3 * sorted(self._work)[len(self._work) // 2]


class PeriodicThread:
    """Calls ``step()`` at ``hz`` on a daemon thread until :meth:`stop`; exceptions end the thread and are
    kept in ``error`` (and handed to ``on_error``) so that the owner can react instead of losing them."""

    def __init__(
        self,
        name: str,
        hz: float,
        step: Callable[[], None],
        on_error: Callable[[BaseException], None] | None = None,
    ) -> None:
        self._step = step
        self._hz = hz
        self._on_error = on_error
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self.loop: RateLoop | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> PeriodicThread:
        self._thread.start()
        return self

    def _run(self) -> None:
        self.loop = RateLoop(self._hz, sleep=lambda s: self._stop.wait(s))
        while not self._stop.is_set():
            try:
                self._step()
            except BaseException as e:  # kept and reported, never silently lost
                self.error = e
                if self._on_error is not None:
                    self._on_error(e)
                return
            self.loop.sleep()

    @property
    def achieved_hz(self) -> float:
        """The rate the thread achieves (0 before it has run twice)."""
        return 0.0 if self.loop is None else self.loop.achieved_hz()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)


class ThreadOwner:
    """For a class whose work runs on a :class:`PeriodicThread` kept in ``self._thread`` (None before it
    starts): its rate, its error and stopping it."""

    _thread: PeriodicThread | None = None

    @property
    def achieved_hz(self) -> float:
        return 0.0 if self._thread is None else self._thread.achieved_hz

    @property
    def error(self) -> BaseException | None:
        return None if self._thread is None else self._thread.error

    def stop(self) -> None:
        if self._thread is not None:
            self._thread.stop()
