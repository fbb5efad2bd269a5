"""Scripted ground paths for targets: straight legs, turns, stops and speed changes.

A path starts at a ground point with a heading and a speed and is a list of segments, each lasting
``duration_s``. It is integrated once at 100 Hz; :meth:`TargetPath.state_at` interpolates. Before
the start the target waits at the start; after the end it stands still at the end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SAMPLE_HZ = 100.0


@dataclass(frozen=True)
class Straight:
    """Keep heading; ``speed_m_s`` None = keep the current speed."""

    duration_s: float
    speed_m_s: float | None = None


@dataclass(frozen=True)
class Turn:
    """Turn at ``rate_deg_s`` (positive = clockwise seen from above, i.e. to the right)."""

    duration_s: float
    rate_deg_s: float
    speed_m_s: float | None = None


@dataclass(frozen=True)
class Stop:
    """Stand still for ``duration_s``, then resume the speed held before the stop."""

    duration_s: float


@dataclass(frozen=True)
class SpeedChange:
    """Ramp the speed linearly to ``to_speed_m_s`` over ``duration_s``, heading kept."""

    duration_s: float
    to_speed_m_s: float


Segment = Straight | Turn | Stop | SpeedChange


@dataclass(frozen=True)
class PathState:
    north_m: float
    east_m: float
    heading_rad: float
    speed_m_s: float


class TargetPath:
    def __init__(
        self,
        start_ne_m: tuple[float, float],
        heading_deg: float,
        speed_m_s: float,
        segments: list[Segment],
        start_time_s: float = 0.0,
    ) -> None:
        for seg in segments:
            if not seg.duration_s >= 0:
                raise ValueError(f"segment {seg} has a negative duration")
        if not speed_m_s >= 0:
            raise ValueError(f"speed must be >= 0, got {speed_m_s}")
        self.start_time_s = start_time_s
        self.segments = list(segments)
        self._t, self._n, self._e, self._h, self._v = self._integrate(
            start_ne_m, math.radians(heading_deg), speed_m_s
        )

    def _integrate(self, start: tuple[float, float], heading: float, speed: float) -> tuple[np.ndarray, ...]:
        dt = 1.0 / SAMPLE_HZ
        t, n, e, h, v = 0.0, float(start[0]), float(start[1]), heading, speed
        rows = [(t, n, e, h, v)]
        for seg in self.segments:
            steps = max(1, round(seg.duration_s * SAMPLE_HZ)) if seg.duration_s > 0 else 0
            resume = v
            v0 = v
            for i in range(steps):
                rate = 0.0
                if isinstance(seg, Straight):
                    v = v if seg.speed_m_s is None else seg.speed_m_s
                elif isinstance(seg, Turn):
                    v = v if seg.speed_m_s is None else seg.speed_m_s
                    rate = math.radians(seg.rate_deg_s)
                elif isinstance(seg, Stop):
                    v = 0.0
                else:
                    v = v0 + (seg.to_speed_m_s - v0) * (i + 1) / steps
                h += rate * dt
                n += v * math.cos(h) * dt
                e += v * math.sin(h) * dt
                t += dt
                rows.append((t, n, e, h, v))
            if isinstance(seg, Stop):
                v = resume
        arr = np.array(rows)
        return arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4]

    @property
    def duration_s(self) -> float:
        return float(self._t[-1])

    @property
    def end_time_s(self) -> float:
        return self.start_time_s + self.duration_s

    def state_at(self, t_s: float) -> PathState:
        tau = t_s - self.start_time_s
        moving = 0.0 <= tau <= self.duration_s
        tau = min(max(tau, 0.0), self.duration_s)
        speed = float(np.interp(tau, self._t, self._v)) if moving else 0.0
        return PathState(
            float(np.interp(tau, self._t, self._n)),
            float(np.interp(tau, self._t, self._e)),
            float(np.interp(tau, self._t, self._h)),
            speed,
        )
