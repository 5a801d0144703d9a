"""A fixed-rate loop without ROS: drift-free deadlines and the statistics a status line shows.

``rospy.Rate`` sleeps a fixed period after each iteration's end, so the rate sags with the work done. Here
each iteration has an absolute deadline ``t0 + k·period``; an iteration that overruns by more than a period
skips the missed deadlines instead of bursting to catch up (a burst of control ticks would replay stale
commands). The robot-side runner paces itself with it, and so do brs-jax's hardware threads
(``brs_jax.hw.looping``).
"""

from __future__ import annotations

import collections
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
