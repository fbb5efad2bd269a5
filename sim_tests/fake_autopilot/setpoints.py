"""How each personality reads SET_POSITION_TARGET_LOCAL_NED (#84), per notes §1.2-1.3.

ArduCopter: any ignore bit of a group ignores the whole group; FORCE is rejected; frames 1, 7, 8, 9;
an unsupported frame or a non-finite used value stops the vehicle; BODY_NED yaw is relative.
PX4: per-axis ignore bits; frames 1 and 8 only (others dropped); body positions ignored; yaw absolute.
Body-frame vectors are rotated by the heading at receipt time only (roll and pitch ignored).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from sim_tests.fake_autopilot.personality import MAV_AUTOPILOT_ARDUPILOTMEGA, Personality
from sim_tests.fake_autopilot.vehicle import Guidance, wrap_pi

FRAME_LOCAL_NED = 1
FRAME_LOCAL_OFFSET_NED = 7
FRAME_BODY_NED = 8
FRAME_BODY_OFFSET_NED = 9

IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_ACC = 0b111 << 6
FORCE_SET = 512
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048

MASK_VELOCITY_YAW_RATE = 1479  # what MAVSDK set_velocity_body() sends


@dataclass(frozen=True)
class SetpointDecision:
    """``guidance`` to fly (None = nothing to fly); ``stop`` = hold position instead (ArduCopter's
    reaction to a bad target); ``proof_of_life`` = counts for PX4's offboard stream check."""

    guidance: Guidance | None
    stop: bool
    proof_of_life: bool
    reason: str


def _rotate_heading(x: float, y: float, yaw_rad: float) -> tuple[float, float]:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return (c * x - s * y, s * x + c * y)


def decode_setpoint(
    personality: Personality,
    fields: dict[str, Any],
    position_ned_m: tuple[float, float, float],
    yaw_rad: float,
    face_travel_default: bool,
) -> SetpointDecision:
    """Interpret one SET_POSITION_TARGET_LOCAL_NED given the vehicle's pose at receipt."""
    if personality.autopilot_type == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return _decode_arducopter(fields, position_ned_m, yaw_rad, face_travel_default)
    return _decode_px4(fields, yaw_rad)


def _vectors(fields: dict[str, Any]) -> tuple[list[float], list[float], float, float]:
    pos = [float(fields["x"]), float(fields["y"]), float(fields["z"])]
    vel = [float(fields["vx"]), float(fields["vy"]), float(fields["vz"])]
    return pos, vel, float(fields["yaw"]), float(fields["yaw_rate"])


def _decode_arducopter(
    fields: dict[str, Any],
    position_ned_m: tuple[float, float, float],
    yaw_rad: float,
    face_travel_default: bool,
) -> SetpointDecision:
    frame = int(fields["coordinate_frame"])
    mask = int(fields["type_mask"])
    if mask & FORCE_SET:
        return SetpointDecision(None, False, False, "FORCE bit set: target rejected")
    if frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
        return SetpointDecision(None, True, False, f"unsupported frame {frame}: stopping")
    pos, vel, yaw, yaw_rate = _vectors(fields)
    use_pos, use_vel = not mask & IGNORE_POS, not mask & IGNORE_VEL
    use_yaw, use_rate = not mask & IGNORE_YAW, not mask & IGNORE_YAW_RATE
    used = (pos if use_pos else []) + (vel if use_vel else []) + ([yaw] if use_yaw else [])
    used += [yaw_rate] if use_rate else []
    if not all(math.isfinite(v) for v in used):
        return SetpointDecision(None, True, False, "non-finite target: stopping")
    if not use_pos and not use_vel:
        # ArduCopter would fly acceleration-only targets; the fake does not model them.
        return SetpointDecision(None, True, False, "no position or velocity target: stopping")
    body = frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
    target = (math.nan, math.nan, math.nan)
    if use_pos:
        if frame == FRAME_LOCAL_NED:
            target = (pos[0], pos[1], pos[2])
        else:
            dx, dy = _rotate_heading(pos[0], pos[1], yaw_rad) if body else (pos[0], pos[1])
            target = (position_ned_m[0] + dx, position_ned_m[1] + dy, position_ned_m[2] + pos[2])
    velocity = (0.0, 0.0, 0.0)
    if use_vel:
        vx, vy = _rotate_heading(vel[0], vel[1], yaw_rad) if body else (vel[0], vel[1])
        velocity = (vx, vy, vel[2])
    yaw_target = None
    if use_yaw:
        yaw_target = wrap_pi(yaw_rad + yaw) if body else wrap_pi(yaw)
    guidance = Guidance(
        velocity_ned_m_s=velocity,
        position_ned_m=target,
        yaw_rad=yaw_target,
        yaw_rate_rad_s=yaw_rate if use_rate else None,
        face_travel=face_travel_default and not use_yaw and not use_rate,
    )
    return SetpointDecision(guidance, False, True, "")


def _decode_px4(fields: dict[str, Any], yaw_rad: float) -> SetpointDecision:
    frame = int(fields["coordinate_frame"])
    mask = int(fields["type_mask"])
    if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
        return SetpointDecision(None, False, False, f"coordinate frame {frame} unsupported")
    pos, vel, yaw, yaw_rate = _vectors(fields)
    pos_used = [frame == FRAME_LOCAL_NED and not mask & (1 << i) and math.isfinite(pos[i]) for i in range(3)]
    vel_used = [not mask & (8 << i) and math.isfinite(vel[i]) for i in range(3)]
    if not any(pos_used) and not any(vel_used):
        return SetpointDecision(None, False, False, "no usable position or velocity")
    v = [vel[i] if vel_used[i] else 0.0 for i in range(3)]
    if frame == FRAME_BODY_NED:
        v[0], v[1] = _rotate_heading(v[0], v[1], yaw_rad)
    target = tuple(pos[i] if pos_used[i] else math.nan for i in range(3))
    use_yaw = not mask & IGNORE_YAW and math.isfinite(yaw)
    use_rate = not mask & IGNORE_YAW_RATE and math.isfinite(yaw_rate)
    guidance = Guidance(
        velocity_ned_m_s=(v[0], v[1], v[2]),
        position_ned_m=(target[0], target[1], target[2]),
        yaw_rad=wrap_pi(yaw) if use_yaw else None,
        yaw_rate_rad_s=yaw_rate if use_rate else None,
    )
    return SetpointDecision(guidance, False, True, "")
