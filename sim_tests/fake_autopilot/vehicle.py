"""Multicopter: first-order velocity response, acceleration, speed and yaw-rate limits, and a tilt
that lags the acceleration it is asked for.

The velocity loop asks for an acceleration; the thrust axis turns towards the tilt that produces it
(``tilt_from_accel``) through a first-order lag with a tilt-rate limit, as a real attitude loop does,
and the horizontal acceleration actually achieved is the one the current thrust axis gives. The
thrust axis is held in the world frame while the vehicle yaws (the attitude controllers of PX4 and
ArduCopter steer the thrust vector, and yaw about it). Vertical acceleration is the commanded one.
Frames: NED world (x north, y east, z down), body FRD, ZYX Euler angles.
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
    # how fast the horizontal acceleration asked for may change (ArduCopter shapes its velocity
    # targets with PSC_JERK_XY; PX4's offboard velocity goes to its velocity loop unshaped)
    max_jerk_xy_m_s3: float = math.inf
    max_tilt_rad: float = math.radians(35.0)
    # tilt response, first order: PX4's angle gain MC_ROLL_P 6.5 is 1/0.15 s, ArduCopter shapes its
    # input with ATC_INPUT_TC 0.15 s; a little quicker here (a well-tuned small quad). <= 0: at once
    attitude_time_constant_s: float = 0.12
    # how fast the thrust axis may turn: PX4 MC_ROLLRATE_MAX / MC_PITCHRATE_MAX are 220 deg/s;
    # ArduCopter's ATC_RATE_R_MAX / _P_MAX are off by default (180 = "Medium")
    max_tilt_rate_rad_s: float = math.radians(200.0)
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


# What the airframe itself can fly when its autopilot clamps no speed (a small multirotor's
# tilt and drag limit, not a parameter)
AIRFRAME_SPEED_LIMITS = SpeedLimits(max_xy_m_s=20.0, max_up_m_s=6.0, max_down_m_s=4.0)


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
    yaw_rate_rad_s: float  # heading rate d(yaw)/dt, what a yaw-rate setpoint commands
    body_rates_rad_s: tuple[float, float, float]  # p, q, r: FRD angular velocity (ATTITUDE's *speed)
    on_ground: bool

    @property
    def height_m(self) -> float:
        """Height above the ground plane (z = 0)."""
        return -self.position_ned_m[2]

    @property
    def ground_speed_m_s(self) -> float:
        return math.hypot(self.velocity_ned_m_s[0], self.velocity_ned_m_s[1])


def tilt_from_accel(accel_ned_m_s2: np.ndarray, yaw_rad: float, max_tilt_rad: float) -> tuple[float, float]:
    """Roll and pitch of a thrust vector that produces ``accel`` at heading ``yaw``, its lean from
    vertical limited to ``max_tilt_rad`` as a cone (ArduCopter's ANGLE_MAX, PX4's MPC_TILTMAX_AIR
    bound the total lean, not roll and pitch each: a diagonal demand leans no further)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    a_fwd = c * accel_ned_m_s2[0] + s * accel_ned_m_s2[1]
    a_right = -s * accel_ned_m_s2[0] + c * accel_ned_m_s2[1]
    lift = max(GRAVITY_M_S2 - accel_ned_m_s2[2], 0.1)  # thrust cannot pull downwards
    horizontal = math.hypot(a_fwd, a_right)
    limit = lift * math.tan(max_tilt_rad)
    if horizontal > limit:  # the direction kept, the lean cut to the cone's edge
        a_fwd, a_right = a_fwd * limit / horizontal, a_right * limit / horizontal
    pitch = math.atan2(-a_fwd, lift)
    roll = math.atan2(a_right, math.hypot(a_fwd, lift))
    return float(roll), float(pitch)


def accel_from_tilt(roll_rad: float, pitch_rad: float, yaw_rad: float, accel_down_m_s2: float) -> np.ndarray:
    """Acceleration of a thrust axis at this attitude whose thrust gives ``accel_down`` vertically
    (the inverse of :func:`tilt_from_accel`)."""
    axis = thrust_axis(roll_rad, pitch_rad, yaw_rad)
    thrust = max(GRAVITY_M_S2 - accel_down_m_s2, 0.1) / -axis[2]
    return np.array([thrust * axis[0], thrust * axis[1], accel_down_m_s2])


def thrust_axis(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Unit vector (NED) along the thrust, i.e. body -z, at this attitude."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return -np.array([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr])


def tilt_of_axis(axis_ned: np.ndarray, yaw_rad: float) -> tuple[float, float]:
    """Roll and pitch that point the thrust along ``axis_ned`` at heading ``yaw`` (inverse of
    :func:`thrust_axis`)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    # body z in the heading frame is (sin(pitch) cos(roll), -sin(roll), cos(pitch) cos(roll))
    fwd = -(c * axis_ned[0] + s * axis_ned[1])
    right = -(-s * axis_ned[0] + c * axis_ned[1])
    down = -float(axis_ned[2])
    return math.atan2(-right, math.hypot(fwd, down)), math.atan2(fwd, down)


def body_rates(
    roll_rad: float, pitch_rad: float, roll_rate_rad_s: float, pitch_rate_rad_s: float, yaw_rate_rad_s: float
) -> tuple[float, float, float]:
    """Body (FRD) angular rates p, q, r from ZYX Euler angles and their rates."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    return (
        roll_rate_rad_s - yaw_rate_rad_s * sp,
        pitch_rate_rad_s * cr + yaw_rate_rad_s * cp * sr,
        -pitch_rate_rad_s * sr + yaw_rate_rad_s * cp * cr,
    )


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def _sqrt_controller(error: np.ndarray, gain_1_s: float, accel_m_s2: float) -> np.ndarray:
    """Velocity towards a position ``error`` away: proportional near it, and farther off the speed
    from which ``accel_m_s2`` still stops in time (ArduPilot's sqrt_controller; a plain P gain
    overshoots once the acceleration is limited)."""
    distance = float(np.linalg.norm(error))
    if distance < 1e-12 or not math.isfinite(distance):
        return gain_1_s * error
    linear = accel_m_s2 / gain_1_s**2
    if distance <= linear:
        return gain_1_s * error
    return error / distance * math.sqrt(2.0 * accel_m_s2 * (distance - 0.5 * linear))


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
        self.acc = np.zeros(3)  # achieved, from the thrust axis
        self.acc_cmd = np.zeros(3)  # what the velocity loop asked for
        self.yaw = wrap_pi(yaw_rad)
        self.yaw_rate = 0.0
        self.roll = 0.0
        self.pitch = 0.0
        self.body_rates = (0.0, 0.0, 0.0)

    @property
    def on_ground(self) -> bool:
        return bool(self.pos[2] >= -0.02)

    def teleport(self, position_ned_m: tuple[float, float, float], yaw_rad: float | None = None) -> None:
        """Place the vehicle at rest (test set-up)."""
        self.pos = np.array(position_ned_m, dtype=float)
        self.pos[2] = min(self.pos[2], 0.0)
        self.vel[:] = 0.0
        self.acc[:] = 0.0
        self.acc_cmd[:] = 0.0
        self.yaw_rate = 0.0
        self.roll = self.pitch = 0.0
        self.body_rates = (0.0, 0.0, 0.0)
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
        p = self.params
        with np.errstate(over="ignore", invalid="ignore"):  # absurd targets are clamped just below
            error = np.where(controlled, target - self.pos, 0.0)
            cmd[:2] += _sqrt_controller(error[:2], p.position_gain_1_s, p.max_accel_xy_m_s2)
            cmd[2:] += _sqrt_controller(error[2:], p.position_gain_1_s, p.max_accel_z_m_s2)
            cmd[feed_forward] += p.velocity_time_constant_s * accel[feed_forward]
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
        sitting = self.on_ground and vel_cmd[2] >= 0.0
        if sitting:
            # Sitting on the ground: no sliding, no spinning.
            self.vel[:] = 0.0
            self.acc[:] = 0.0
            vel_cmd[:2] = 0.0
            rate_cmd = 0.0
            self.yaw_rate = 0.0
        acc = (vel_cmd - self.vel) / p.velocity_time_constant_s
        acc[:2] = _clip_norm(acc[:2], p.max_accel_xy_m_s2)
        if math.isfinite(p.max_jerk_xy_m_s3):
            acc[:2] = self.acc_cmd[:2] + _clip_norm(acc[:2] - self.acc_cmd[:2], p.max_jerk_xy_m_s3 * dt_s)
        acc[2] = float(np.clip(acc[2], -p.max_accel_z_m_s2, p.max_accel_z_m_s2))
        self.acc_cmd = acc.copy()
        yaw_before = self.yaw
        yaw_acc = (rate_cmd - self.yaw_rate) / p.yaw_rate_time_constant_s
        yaw_acc = float(np.clip(yaw_acc, -p.max_yaw_accel_rad_s2, p.max_yaw_accel_rad_s2))
        self.yaw_rate = float(
            np.clip(self.yaw_rate + yaw_acc * dt_s, -p.max_yaw_rate_rad_s, p.max_yaw_rate_rad_s)
        )
        self.yaw = wrap_pi(self.yaw + self.yaw_rate * dt_s)
        if motors_on and not sitting:
            roll_before, pitch_before = self.roll, self.pitch
            self._tilt_towards(acc, yaw_before, dt_s)
            acc[:2] = accel_from_tilt(self.roll, self.pitch, self.yaw, acc[2])[:2]
        else:
            # Level on its legs, or falling unpowered (braked as if by drag; attitude not modelled).
            self.roll = self.pitch = roll_before = pitch_before = 0.0
        self.vel = self.vel + acc * dt_s
        self.pos = self.pos + self.vel * dt_s
        if self.pos[2] > 0.0:
            self.pos[2] = 0.0
            self.vel[2] = min(self.vel[2], 0.0)
        self.acc = acc
        self.body_rates = body_rates(
            0.5 * (roll_before + self.roll),  # mid-step angles: the rates are over the whole step
            0.5 * (pitch_before + self.pitch),
            (self.roll - roll_before) / dt_s,
            (self.pitch - pitch_before) / dt_s,
            self.yaw_rate,
        )
        self.t_s += dt_s

    def _tilt_towards(self, accel_cmd: np.ndarray, yaw_before: float, dt_s: float) -> None:
        """Turn the thrust axis towards the tilt that gives ``accel_cmd``: first-order lag, rate limit.

        The axis is kept in the world frame across the yaw step (yawing turns about the thrust axis).
        """
        p = self.params
        want = thrust_axis(*tilt_from_accel(accel_cmd, self.yaw, p.max_tilt_rad), self.yaw)
        axis = thrust_axis(self.roll, self.pitch, yaw_before)
        normal = np.cross(axis, want)
        error = math.atan2(float(np.linalg.norm(normal)), float(axis @ want))
        tau = p.attitude_time_constant_s
        turn = error * (1.0 - math.exp(-dt_s / tau)) if tau > 0.0 else error
        turn = min(turn, p.max_tilt_rate_rad_s * dt_s)
        if error <= turn or error < 1e-9:
            axis = want
        else:  # Rodrigues about the axis normal to both: the shortest way round
            k = normal / np.linalg.norm(normal)
            axis = axis * math.cos(turn) + np.cross(k, axis) * math.sin(turn)
        # both ends lie inside the tilt cone and so does the shortest way between them: no clip
        self.roll, self.pitch = tilt_of_axis(axis, self.yaw)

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
            yaw_rate_rad_s=self.yaw_rate,
            body_rates_rad_s=self.body_rates,
            on_ground=bool(self.on_ground),
        )
