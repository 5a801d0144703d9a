"""Fixed-rate threads without ROS: :class:`PeriodicThread` and :class:`ThreadOwner`, paced by
:class:`RateLoop` (drift-free deadlines that skip missed ones instead of bursting; it lives in the robot-side
package ``brs_jax_client.rate``, whose runner uses it too, and is re-exported here)."""

from __future__ import annotations

import threading
from collections.abc import Callable

from brs_jax_client.rate import RateLoop

__all__ = ["PeriodicThread", "RateLoop", "ThreadOwner"]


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
