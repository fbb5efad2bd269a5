"""Attitude history: the vehicle's orientation at a frame's exposure time by slerp between samples."""

from __future__ import annotations

import bisect
import math
import numbers
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from control.config import AttitudeConfig
from control.rotations import Matrix, euler_to_quaternion, quaternion_to_matrix, slerp
from control.types import AttitudeSample

_MAX_SAMPLES = 4096


@dataclass(frozen=True)
class _Entry:
    t_s: float
    q: npt.NDArray[np.float64]


def attitude_sample_problem(sample: AttitudeSample) -> str | None:
    """Why a sample is unusable, or None when it is fine."""
    values = (sample.t_s, sample.roll_rad, sample.pitch_rad, sample.yaw_rad)
    if not all(isinstance(v, numbers.Real) and math.isfinite(float(v)) for v in values):
        return "attitude sample is not finite"
    if (
        abs(sample.roll_rad) > math.pi
        or abs(sample.pitch_rad) > math.pi / 2
        or abs(sample.yaw_rad) > 4 * math.pi
    ):
        return "attitude sample out of range"
    return None


class AttitudeHistory:
    """Time-ordered attitude samples; out-of-order and invalid samples are refused with a reason."""

    def __init__(self, cfg: AttitudeConfig) -> None:
        self._cfg = cfg
        self._entries: list[_Entry] = []

    def __len__(self) -> int:
        return len(self._entries)

    def clear(self) -> None:
        self._entries.clear()

    def add(self, sample: AttitudeSample) -> str | None:
        """Store a sample; returns a reason string when it was refused."""
        problem = attitude_sample_problem(sample)
        if problem:
            return problem
        if self._entries and sample.t_s <= self._entries[-1].t_s:
            if sample.t_s == self._entries[-1].t_s:
                return None  # the same sample again (the daemon re-sends its latest state)
            return "attitude timestamp went backwards"
        q = euler_to_quaternion(sample.roll_rad, sample.pitch_rad, sample.yaw_rad)
        self._entries.append(_Entry(float(sample.t_s), q))
        if len(self._entries) > _MAX_SAMPLES:  # bounds memory between prunes
            del self._entries[0]
        return None

    def prune(self, now_s: float, max_future_s: float) -> int:
        """Keep the samples within ``history_s`` before ``now_s`` (at least the newest) and drop
        those stamped after ``now_s + max_future_s``: one bad timestamp would otherwise refuse every
        later sample as going backwards. Returns how many future samples were dropped."""
        times = [e.t_s for e in self._entries]
        keep = bisect.bisect_right(times, now_s + max_future_s)
        future = len(self._entries) - keep
        del self._entries[keep:]
        old = bisect.bisect_left(times, now_s - self._cfg.history_s, hi=keep)
        del self._entries[: min(old, len(self._entries) - 1)]
        return future

    def latest(self) -> tuple[float, Matrix] | None:
        if not self._entries:
            return None
        e = self._entries[-1]
        return e.t_s, quaternion_to_matrix(e.q)

    def at(self, t_s: float) -> Matrix | str:
        """Body-to-NED rotation at ``t_s``, or a reason why it is not known."""
        if not self._entries:
            return "no attitude received"
        ents = self._entries
        tol = self._cfg.max_extrapolation_s
        if t_s <= ents[0].t_s:
            if ents[0].t_s - t_s > tol:
                return "frame is older than the attitude history"
            return quaternion_to_matrix(ents[0].q)
        if t_s >= ents[-1].t_s:
            if t_s - ents[-1].t_s > tol:
                return "no attitude at the frame's time (attitude too old)"
            return quaternion_to_matrix(ents[-1].q)
        i = bisect.bisect_right([e.t_s for e in ents], t_s)
        a, b = ents[i - 1], ents[i]
        if b.t_s - a.t_s > self._cfg.max_gap_s:
            # a gap in the stream: only the sample within tolerance of the frame is trusted
            if t_s - a.t_s <= tol:
                return quaternion_to_matrix(a.q)
            if b.t_s - t_s <= tol:
                return quaternion_to_matrix(b.q)
            return "attitude stream has a gap at the frame's time"
        f = (t_s - a.t_s) / (b.t_s - a.t_s)
        return quaternion_to_matrix(slerp(a.q, b.q, f))
