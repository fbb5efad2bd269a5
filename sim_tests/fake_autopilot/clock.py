"""Simulation clocks: a wall-clock one (optionally sped up) and a deterministic stepped one.

Both offer ``now_s()`` and ``sleep(duration_s)``, the same shape as ``companion.clock.Clock``, so
the fake autopilot and the daemon can share one clock object.
"""

from __future__ import annotations

import threading
import time


class RealTimeClock:
    """Seconds since construction, running ``speed`` times faster than the wall clock."""

    def __init__(self, speed: float = 1.0) -> None:
        if not speed > 0:
            raise ValueError(f"clock speed must be > 0, got {speed}")
        self.speed = float(speed)
        self._wall0 = time.monotonic()

    def now_s(self) -> float:
        return (time.monotonic() - self._wall0) * self.speed

    def sleep(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s / self.speed)


class SteppedClock:
    """Simulated time that moves only when ``advance`` is called.

    ``sleep`` blocks until another thread has advanced the clock far enough, so a daemon thread
    using this clock runs in lock-step with the test that drives it. ``close`` releases sleepers.
    It stands still while the daemon computes: a latency measured on it is 0 by construction.
    """

    advances_by_itself = False

    def __init__(self, start_s: float = 0.0) -> None:
        self._t_s = float(start_s)
        self._cond = threading.Condition()
        self._closed = False

    def now_s(self) -> float:
        with self._cond:
            return self._t_s

    def advance(self, duration_s: float) -> float:
        """Move time forward by ``duration_s`` (≥ 0) and return the new time."""
        if not duration_s >= 0:
            raise ValueError(f"cannot advance a clock by {duration_s} s")
        with self._cond:
            self._t_s += duration_s
            self._cond.notify_all()
            return self._t_s

    def sleep(self, duration_s: float) -> None:
        with self._cond:
            wake_s = self._t_s + max(duration_s, 0.0)
            while self._t_s < wake_s and not self._closed:
                self._cond.wait(timeout=0.5)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
