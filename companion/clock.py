"""Time sources for the daemon: the wall monotonic clock, or a scaled clock for faster-than-real-time sims."""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now_s(self) -> float: ...

    def sleep(self, duration_s: float) -> None: ...


def time_boot_ms(clock: Clock) -> int:
    """``clock``'s time as a MAVLink ``time_boot_ms`` field (uint32 milliseconds, wrapping)."""
    return int(clock.now_s() * 1000) & 0xFFFFFFFF


class MonotonicClock:
    """``time.monotonic`` seconds; what the daemon uses on a vehicle."""

    def now_s(self) -> float:
        return time.monotonic()

    def sleep(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s)


class ScaledClock:
    """Simulated seconds that run ``speed`` times faster than the wall clock (speed 1 = real time)."""

    def __init__(self, speed: float = 1.0, start_s: float = 0.0) -> None:
        if not speed > 0:
            raise ValueError(f"clock speed must be > 0, got {speed}")
        self.speed = float(speed)
        self._wall0 = time.monotonic()
        self._start_s = float(start_s)

    def now_s(self) -> float:
        return self._start_s + (time.monotonic() - self._wall0) * self.speed

    def sleep(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s / self.speed)
