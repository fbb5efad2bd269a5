"""Point-mass multicopter: first-order velocity response, acceleration, speed and yaw-rate limits.

Attitude is not simulated as a state: roll and pitch are the tilt a multicopter needs to produce
the current acceleration (thrust vector along ``a - g``), which is what a camera on the airframe
sees. Frames: NED world (x north, y east, z down), body FRD, ZYX Euler angles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRAVITY_M_S2 = 9.80665


def wrap_pi(angle_rad: float) -> float:
    """Angle wrapped into [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class VehicleParams:
    """Airframe response. Speed limits the autopilot applies come from its parameters instead."""

    velocity_time_constant_s: float = 0.4
    max_accel_xy_m_s2: float = 5.0
    max_accel_z_m_s2: float = 3.0
    max_tilt_rad: float = math.radians(35.0)
    yaw_rate_time_constant_s: float = 0.15
    max_yaw_rate_rad_s: float = math.radians(90.0)
    max_yaw_accel_rad_s2: float = math.radians(360.0)
    yaw_gain_1_s: float = 2.0  # absolute yaw target -> yaw rate
    position_gain_1_s: float = 1.0  # position target -> velocity


@dataclass(frozen=True)
class SpeedLimits:
    """Commanded-velocity clamp, from the autopilot's parameters."""

    max_xy_m_s: float = 12.0
    max_up_m_s: float = 2.5
    max_down_m_s: float = 1.5


@dataclass(frozen=True)
class Guidance:
    """What the autopilot asks of the airframe this tick.

    For each axis the velocity command is ``velocity_ned_m_s`` plus the position gain times the error
    to ``position_ned_m`` (NaN axis = no position control) plus ``acceleration_ned_m_s2`` times the
    velocity time constant (an acceleration feed-forward; NaN = none). A NaN velocity axis has no
    velocity command: it keeps the current velocity, so an acceleration alone accelerates.
    Yaw: ``yaw_rad`` (absolute target) wins over ``yaw_rate_rad_s``; with neither, ``face_travel``
    turns the nose into the commanded velocity (ArduCopter's default auto-yaw) and otherwise the
    heading is held.
    """

    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_ned_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    face_travel: bool = False
    acceleration_ned_m_s2: tuple[float, float, float] = (math.nan, math.nan, math.nan)


HOLD_HEADING = Guidance()


@dataclass(frozen=True)
class VehicleSnapshot:
    """The airframe at ``t_s`` (simulation seconds)."""

    t_s: float
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    accel_ned_m_s2: tuple[float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    roll_rate_rad_s: float
    pitch_rate_rad_s: float
    yaw_rate_rad_s: float
    on_ground: bool

    @property
    def height_m(self) -> float:
        """Height above the ground plane (z = 0)."""
        return -self.position_ned_m[2]

    @property
    def ground_speed_m_s(self) -> float:
        return math.hypot(self.velocity_ned_m_s[0], self.velocity_ned_m_s[1])


def tilt_from_accel(accel_ned_m_s2: np.ndarray, yaw_rad: float, max_tilt_rad: float) -> tuple[float, float]:
    """Roll and pitch of a thrust vector that produces ``accel`` at heading ``yaw``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    a_fwd = c * accel_ned_m_s2[0] + s * accel_ned_m_s2[1]
    a_right = -s * accel_ned_m_s2[0] + c * accel_ned_m_s2[1]
    lift = max(GRAVITY_M_S2 - accel_ned_m_s2[2], 0.1)  # thrust cannot pull downwards
    pitch = math.atan2(-a_fwd, lift)
    roll = math.atan2(a_right, math.hypot(a_fwd, lift))
    return (
        float(np.clip(roll, -max_tilt_rad, max_tilt_rad)),
        float(np.clip(pitch, -max_tilt_rad, max_tilt_rad)),
    )


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


class MulticopterModel:
    """Integrates the airframe with fixed steps; the ground plane is z = 0."""

    def __init__(
        self,
        params: VehicleParams | None = None,
        position_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
    ) -> None:
        self.params = params or VehicleParams()
        self.t_s = 0.0
        self.pos = np.array(position_ned_m, dtype=float)
        self.pos[2] = min(self.pos[2], 0.0)
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)
        self.yaw = wrap_pi(yaw_rad)
        self.yaw_rate = 0.0
        self.roll = 0.0
        self.pitch = 0.0
        self.roll_rate = 0.0
        self.pitch_rate = 0.0

    @property
    def on_ground(self) -> bool:
        return bool(self.pos[2] >= -0.02)

    def teleport(self, position_ned_m: tuple[float, float, float], yaw_rad: float | None = None) -> None:
        """Place the vehicle at rest (test set-up)."""
        self.pos = np.array(position_ned_m, dtype=float)
        self.pos[2] = min(self.pos[2], 0.0)
        self.vel[:] = 0.0
        self.acc[:] = 0.0
        self.yaw_rate = 0.0
        if yaw_rad is not None:
            self.yaw = wrap_pi(yaw_rad)

    def velocity_command(self, guidance: Guidance, limits: SpeedLimits) -> np.ndarray:
        cmd = np.array(guidance.velocity_ned_m_s, dtype=float)
        no_velocity = ~np.isfinite(cmd)
        cmd[no_velocity] = self.vel[no_velocity]
        target = np.array(guidance.position_ned_m, dtype=float)
        controlled = np.isfinite(target)
        accel = np.array(guidance.acceleration_ned_m_s2, dtype=float)
        feed_forward = np.isfinite(accel)
        with np.errstate(over="ignore", invalid="ignore"):  # absurd targets are clamped just below
            cmd[controlled] += self.params.position_gain_1_s * (target[controlled] - self.pos[controlled])
            cmd[feed_forward] += self.params.velocity_time_constant_s * accel[feed_forward]
        cmd = np.nan_to_num(np.clip(cmd, -1e6, 1e6))
        cmd[:2] = _clip_norm(cmd[:2], limits.max_xy_m_s)
        cmd[2] = float(np.clip(cmd[2], -limits.max_up_m_s, limits.max_down_m_s))
        return cmd

    def _yaw_rate_command(self, guidance: Guidance, vel_cmd: np.ndarray) -> float:
        p = self.params
        if guidance.yaw_rad is not None:
            rate = p.yaw_gain_1_s * wrap_pi(guidance.yaw_rad - self.yaw)
        elif guidance.yaw_rate_rad_s is not None:
            rate = guidance.yaw_rate_rad_s
        elif guidance.face_travel and math.hypot(vel_cmd[0], vel_cmd[1]) > 0.5:
            rate = p.yaw_gain_1_s * wrap_pi(math.atan2(vel_cmd[1], vel_cmd[0]) - self.yaw)
        else:
            rate = 0.0
        return float(np.clip(rate, -p.max_yaw_rate_rad_s, p.max_yaw_rate_rad_s))

    def step(self, dt_s: float, guidance: Guidance, limits: SpeedLimits, motors_on: bool) -> None:
        """Advance ``dt_s`` seconds. With motors off the vehicle falls to the ground and stays."""
        p = self.params
        if motors_on:
            vel_cmd = self.velocity_command(guidance, limits)
            rate_cmd = self._yaw_rate_command(guidance, vel_cmd)
        else:
            vel_cmd = np.array([0.0, 0.0, limits.max_down_m_s * 2.0])
            rate_cmd = 0.0
        if self.on_ground and vel_cmd[2] >= 0.0:
            # Sitting on the ground: no sliding, no spinning.
            self.vel[:] = 0.0
            self.acc[:] = 0.0
            vel_cmd[:2] = 0.0
            rate_cmd = 0.0
            self.yaw_rate = 0.0
        acc = (vel_cmd - self.vel) / p.velocity_time_constant_s
        acc[:2] = _clip_norm(acc[:2], p.max_accel_xy_m_s2)
        acc[2] = float(np.clip(acc[2], -p.max_accel_z_m_s2, p.max_accel_z_m_s2))
        self.vel = self.vel + acc * dt_s
        self.pos = self.pos + self.vel * dt_s
        if self.pos[2] > 0.0:
            self.pos[2] = 0.0
            self.vel[2] = min(self.vel[2], 0.0)
        self.acc = acc
        yaw_acc = (rate_cmd - self.yaw_rate) / p.yaw_rate_time_constant_s
        yaw_acc = float(np.clip(yaw_acc, -p.max_yaw_accel_rad_s2, p.max_yaw_accel_rad_s2))
        self.yaw_rate = float(
            np.clip(self.yaw_rate + yaw_acc * dt_s, -p.max_yaw_rate_rad_s, p.max_yaw_rate_rad_s)
        )
        self.yaw = wrap_pi(self.yaw + self.yaw_rate * dt_s)
        roll, pitch = tilt_from_accel(acc, self.yaw, p.max_tilt_rad) if motors_on else (0.0, 0.0)
        self.roll_rate = (roll - self.roll) / dt_s
        self.pitch_rate = (pitch - self.pitch) / dt_s
        self.roll, self.pitch = roll, pitch
        self.t_s += dt_s

    def snapshot(self) -> VehicleSnapshot:
        def t3(v: np.ndarray) -> tuple[float, float, float]:
            return (float(v[0]), float(v[1]), float(v[2]))

        return VehicleSnapshot(
            t_s=self.t_s,
            position_ned_m=t3(self.pos),
            velocity_ned_m_s=t3(self.vel),
            accel_ned_m_s2=t3(self.acc),
            roll_rad=self.roll,
            pitch_rad=self.pitch,
            yaw_rad=self.yaw,
            roll_rate_rad_s=self.roll_rate,
            pitch_rate_rad_s=self.pitch_rate,
            yaw_rate_rad_s=self.yaw_rate,
            on_ground=bool(self.on_ground),
        )
