"""Speed, acceleration and jerk limiters for the commanded velocities and yaw rate.

Each limiter keeps the last output and its rate. Per tick it picks the acceleration that would
reach the target without overshoot under the jerk limit, moves the acceleration toward it by at
most ``jerk * dt``, caps it, and integrates; it lands on the target once that fits every limit.
Speed bounds are hard: when momentum would carry the output past one (a new target arriving while
still accelerating toward the bound), the tick that lands on the bound brakes harder than the jerk
limit.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

Vec = npt.NDArray[np.float64]


class VectorLimiter:
    """Limits a vector command (any dimension) by norms of speed, acceleration and jerk."""

    def __init__(self, dim: int, max_speed: float, max_accel: float, max_jerk: float) -> None:
        self.max_speed = max_speed
        self.max_accel = max_accel
        self.max_jerk = max_jerk
        self.value: Vec = np.zeros(dim)
        self.rate: Vec = np.zeros(dim)

    def reset(self, value: Vec | None = None) -> None:
        self.value = (
            np.zeros_like(self.value) if value is None else np.asarray(value, dtype=np.float64).copy()
        )
        self.rate = np.zeros_like(self.value)

    def brake(self, seconds: float) -> None:
        """Zero was flown for ``seconds`` instead of the output: what the vehicle may still be
        doing is the output slowed by at most the acceleration limit over that time, at rest."""
        n = float(np.linalg.norm(self.value))
        left = max(0.0, n - self.max_accel * seconds) if math.isfinite(seconds) else 0.0
        self.value = self.value * (left / n) if n > 0.0 else self.value
        self.rate = np.zeros_like(self.value)

    def step(self, target: Vec, dt: float) -> Vec:
        target = clip_norm(np.asarray(target, dtype=np.float64), self.max_speed)
        if dt <= 0.0:
            return self.value.copy()
        err = target - self.value
        snap_rate = err / dt
        jdt = self.max_jerk * dt
        snap = float(np.linalg.norm(snap_rate))
        if snap <= min(jdt, self.max_accel) and float(np.linalg.norm(snap_rate - self.rate)) <= jdt:
            # close enough to land on the target this tick within every limit
            self.rate = snap_rate
            self.value = target.copy()
            return target.copy()
        e = float(np.linalg.norm(err))
        a_want = err / e * min(self.max_accel, _braking_accel(e, self.max_jerk, dt)) if e > 0.0 else 0.0 * err
        da = clip_norm(a_want - self.rate, self.max_jerk * dt)
        rate = clip_norm(self.rate + da, self.max_accel)
        value = clip_norm(self.value + rate * dt, self.max_speed)
        self.rate = (value - self.value) / dt
        self.value = value
        return value.copy()


class ScalarLimiter:
    """Limits a scalar command with asymmetric speed bounds ``[lo, hi]``, acceleration and jerk."""

    def __init__(self, lo: float, hi: float, max_accel: float, max_jerk: float) -> None:
        self.lo, self.hi = lo, hi
        self._inner = VectorLimiter(1, max(abs(lo), abs(hi)), max_accel, max_jerk)

    @property
    def value(self) -> float:
        return float(self._inner.value[0])

    @property
    def rate(self) -> float:
        return float(self._inner.rate[0])

    def reset(self, value: float = 0.0) -> None:
        self._inner.reset(np.array([value]))

    def brake(self, seconds: float) -> None:
        self._inner.brake(seconds)

    def step(self, target: float, dt: float) -> float:
        t = min(max(target, self.lo), self.hi)
        out = float(self._inner.step(np.array([t]), dt)[0])
        clipped = min(max(out, self.lo), self.hi)
        if clipped != out and dt > 0.0:
            # overshoot past an asymmetric bound: keep value and rate consistent
            self._inner.rate[0] += (clipped - out) / dt
            self._inner.value[0] = clipped
        return clipped


def _braking_accel(distance: float, jerk: float, dt: float) -> float:
    """Largest rate from which a jerk-limited, discretely stepped ramp to zero still stops within
    ``distance``: a^2/(2j) + 1.5 a dt <= distance (the continuous sqrt(2 j d) law overshoots)."""
    return jerk * (-1.5 * dt + math.sqrt(2.25 * dt * dt + 2.0 * distance / jerk))


def clip_norm(v: Vec, limit: float) -> Vec:
    """``v`` shortened to length ``limit`` if longer."""
    n = float(np.linalg.norm(v))
    if n > limit and n > 0.0:
        return v * (limit / n)
    return v
