"""The link interface the daemon talks to, and the vehicle telemetry it gets back."""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Protocol

FOLLOW_MODES = {"ardupilot": "GUIDED", "px4": "OFFBOARD"}


class LinkError(RuntimeError):
    """The vehicle could not be reached or refused something essential."""


@dataclass(frozen=True)
class Telemetry:
    """Latest vehicle state as received; every ``*_t_s`` is the daemon clock at receive time."""

    heartbeat_t_s: float
    autopilot: str  # "ardupilot" | "px4" | "unknown"
    mode: str  # e.g. "GUIDED", "LOITER", "OFFBOARD", "POSCTL"
    armed: bool
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    attitude_t_s: float = math.nan
    north_m: float = math.nan
    east_m: float = math.nan
    down_m: float = math.nan
    vn_m_s: float = math.nan
    ve_m_s: float = math.nan
    vd_m_s: float = math.nan
    position_t_s: float = math.nan
    height_agl_m: float = math.nan

    @property
    def in_follow_mode(self) -> bool:
        return FOLLOW_MODES.get(self.autopilot) == self.mode


@dataclass(frozen=True)
class AttitudeSample:
    t_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


class AttitudeHistory:
    """A few seconds of ATTITUDE samples, so control can use the attitude at a frame's capture time."""

    def __init__(self, horizon_s: float = 3.0) -> None:
        self.horizon_s = horizon_s
        self._samples: deque[AttitudeSample] = deque()
        self._lock = threading.Lock()

    def add(self, sample: AttitudeSample) -> None:
        with self._lock:
            self._samples.append(sample)
            while self._samples and self._samples[0].t_s < sample.t_s - self.horizon_s:
                self._samples.popleft()

    def since(self, t_s: float) -> list[AttitudeSample]:
        """Samples received after ``t_s``, oldest first."""
        with self._lock:
            return [s for s in self._samples if s.t_s > t_s]


class Link(Protocol):
    """What the daemon needs from a vehicle link; both backends implement it."""

    attitude: AttitudeHistory

    def start(self) -> None:
        """Connect, start heartbeats, wait for the vehicle (raises LinkError on timeout)."""

    def telemetry(self) -> Telemetry | None: ...

    def send_velocity_body(
        self, forward_m_s: float, right_m_s: float, down_m_s: float, yaw_rate_rad_s: float
    ) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED, frame BODY_NED (8), mask 1479 (velocity + yaw rate)."""

    def request_follow_mode(self) -> None:
        """Ask for GUIDED (ArduPilot) or OFFBOARD (PX4); the result shows in ``telemetry().mode``."""

    def close(self) -> None: ...
