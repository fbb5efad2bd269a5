"""Follow law: desired NED velocity and yaw rate from the filtered bearing and range.

Along the line of sight the forward speed closes the range error (no faster than it can still brake
to the follow distance) and feeds forward the target's own speed; across it an optional follow angle
steers the vehicle around the target; yaw turns the camera onto the target with the filtered azimuth
rate fed forward; vertical speed holds the height above ground and never descends through the floor;
at or below the floor the vehicle only climbs (no horizontal motion, as PX4 follow below its safety
altitude), ramping horizontal speed back in over ``FLOOR_RAMP_M`` above it. All horizontal motion
rests on the range filter, so it fades out as the range's relative uncertainty grows (no range fix
for a while: the range is only dead-reckoned with the target's last speed), while yaw keeps
following the bearing. Horizontal speed and yaw rate are clipped to their limits before these fades,
so a fade acts on what can be flown; acceleration and jerk limits are applied afterwards
(``limits.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control.config import FollowConfig
from control.kalman import Estimate
from control.limits import clip_norm
from control.rotations import wrap_pi

FLOOR_RAMP_M = 1.0  # horizontal speed grows from zero at the floor to full this far above it


@dataclass(frozen=True)
class FollowCommand:
    """Speed-limited command (no acceleration limits yet): horizontal velocity in NED, vertical speed
    (down positive), yaw rate."""

    vn_m_s: float
    ve_m_s: float
    vd_m_s: float
    yaw_rate_rad_s: float
    azimuth_error_rad: float
    range_error_m: float | None
    target_velocity_ne_m_s: tuple[float, float] | None
    range_weight: float = 1.0  # share of the horizontal command the range's uncertainty allows


def deadband(value: float, width: float) -> float:
    """Continuous deadband: zero inside ±width, shifted linear outside."""
    return math.copysign(max(abs(value) - width, 0.0), value)


def closing_speed(error_m: float, gain_per_s: float, brake_accel_m_s2: float) -> float:
    """Speed that closes ``error_m`` (a square-root controller, as ArduPilot's position loops):
    ``gain·error`` near zero, and beyond ``accel / gain²`` the speed from which braking at
    ``brake_accel_m_s2`` stops exactly at zero error; continuous, with a continuous slope."""
    if gain_per_s <= 0.0:
        return 0.0
    linear_m = brake_accel_m_s2 / (gain_per_s * gain_per_s)
    e = abs(error_m)
    if e <= linear_m:
        return gain_per_s * error_m
    return math.copysign(math.sqrt(2.0 * brake_accel_m_s2 * (e - 0.5 * linear_m)), error_m)


def vertical_speed(height_agl_m: float, cfg: FollowConfig) -> float:
    """Down-positive speed that holds the follow height and keeps above the hard floor."""
    if height_agl_m <= cfg.min_height_m:
        return -cfg.floor_climb_m_s
    vd = cfg.height_gain_per_s * deadband(height_agl_m - cfg.follow_height_m, cfg.height_deadband_m)
    # approach the floor no faster than the gain allows, so the descent ends at the floor
    return min(vd, cfg.height_gain_per_s * (height_agl_m - cfg.min_height_m))


def range_weight(range_m: float, range_sigma_m: float | None, cfg: FollowConfig) -> float:
    """Share of the horizontal command the range estimate supports: 1 while its sigma relative to
    max(range, follow distance) is at most ``range_trust_rel_sigma``, fading linearly to 0 at
    ``range_ignore_rel_sigma``. (Relative to the follow distance at least, so a close target, whose
    range is well known in metres, can still be backed away from.)"""
    if range_sigma_m is None:
        return 1.0
    rel = range_sigma_m / max(range_m, cfg.follow_distance_m)
    if not math.isfinite(rel):
        return 0.0
    lo, hi = cfg.range_trust_rel_sigma, cfg.range_ignore_rel_sigma  # hi > lo: config check
    return min(max((hi - rel) / (hi - lo), 0.0), 1.0)


def floor_scale(height_agl_m: float, cfg: FollowConfig) -> float:
    """Share of the horizontal command allowed at this height: 0 at or below the floor, 1 from
    ``FLOOR_RAMP_M`` above it (at most half-way to the follow height, so holding that is unaffected)."""
    # ramp > 0: the config requires min_height_m below follow_height_m
    ramp = min(FLOOR_RAMP_M, 0.5 * (cfg.follow_height_m - cfg.min_height_m))
    if height_agl_m <= cfg.min_height_m:
        return 0.0
    return min((height_agl_m - cfg.min_height_m) / ramp, 1.0)


def follow_command(
    est: Estimate,
    vehicle_yaw_rad: float,
    mount_yaw_rad: float,
    vehicle_velocity_ne_m_s: tuple[float, float],
    height_agl_m: float,
    cfg: FollowConfig,
    scale: float = 1.0,
) -> FollowCommand:
    """The follow law for one tick; ``scale`` in [0, 1] shrinks the horizontal and yaw parts
    (COASTING decelerates with it)."""
    az = est.azimuth_rad
    u_los = np.array([math.cos(az), math.sin(az)])
    u_right = np.array([-math.sin(az), math.cos(az)])

    az_err = wrap_pi(az - mount_yaw_rad - vehicle_yaw_rad)
    yaw_rate = cfg.yaw_gain_per_s * deadband(az_err, math.radians(cfg.yaw_deadband_deg))
    yaw_rate += cfg.yaw_rate_ff_gain * est.azimuth_rate_rad_s

    v_h = np.zeros(2)
    range_err = None
    target_v = None
    w_range = 1.0
    if est.range_m is not None and est.target_speed_along_m_s is not None:
        r = est.range_m
        v_vehicle = np.asarray(vehicle_velocity_ne_m_s, dtype=np.float64)
        # along the line of sight the range filter estimates the target's speed itself; across it,
        # target velocity = vehicle velocity + r * azimuth rate
        t_along = est.target_speed_along_m_s
        t_across = float(v_vehicle @ u_right) + r * est.azimuth_rate_rad_s
        tv = t_along * u_los + t_across * u_right
        target_v = (float(tv[0]), float(tv[1]))
        range_err = r - cfg.follow_distance_m
        along = closing_speed(
            deadband(range_err, cfg.range_deadband_m), cfg.range_gain_per_s, cfg.range_brake_accel_m_s2
        )
        along += cfg.velocity_ff_gain * t_along
        across = cfg.lateral_ff_gain * t_across
        speed = float(np.linalg.norm(tv))
        if cfg.follow_angle_deg is not None and speed >= cfg.follow_angle_min_speed_m_s:
            course = math.atan2(tv[1], tv[0])
            az_wanted = course + math.radians(cfg.follow_angle_deg) + math.pi
            # holding a place beside the target means matching all of its velocity; moving right of
            # the line of sight turns the azimuth to the target anticlockwise
            err = wrap_pi(az - az_wanted)
            # the vehicle's motion round the target (its own sideways speed less the target's):
            # moving right of the line of sight turns the azimuth anticlockwise
            going = -r * est.azimuth_rate_rad_s
            if abs(err) > 0.75 * math.pi and abs(going) > 0.2 and err * going < 0.0:
                # near the far side either way round will do: keep going round the way the vehicle
                # already goes (noise flipped the error's sign, and ±10 m/s sideways commands with it)
                err -= math.copysign(2.0 * math.pi, err)
            # at most the push of a quarter turn: the range term keeps its share of the speed limit
            # (at ±180° the full term filled it, and a target walking back at the drone left the frame)
            err = min(max(err, -0.5 * math.pi), 0.5 * math.pi)
            across = t_across + cfg.follow_angle_gain_per_s * r * err
        w_range = range_weight(r, est.range_sigma_m, cfg)
        v_h = w_range * clip_norm(along * u_los + across * u_right, cfg.max_horizontal_speed_m_s)

    # The fades below act on what can be flown: scaled after the limits, a far target's saturated
    # command would keep the vehicle at full speed through most of a coast.
    yaw_max = math.radians(cfg.max_yaw_rate_deg_s)
    yaw_rate = min(max(yaw_rate, -yaw_max), yaw_max)
    s = min(max(scale, 0.0), 1.0)
    s_h = s * floor_scale(height_agl_m, cfg)  # yaw still turns the camera onto the target
    return FollowCommand(
        vn_m_s=float(v_h[0]) * s_h,
        ve_m_s=float(v_h[1]) * s_h,
        vd_m_s=vertical_speed(height_agl_m, cfg),
        yaw_rate_rad_s=yaw_rate * s,
        azimuth_error_rad=az_err,
        range_error_m=range_err,
        target_velocity_ne_m_s=target_v,
        range_weight=w_range,
    )
