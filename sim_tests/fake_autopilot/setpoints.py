"""How each personality reads SET_POSITION_TARGET_LOCAL_NED (#84), per notes §1.2-1.3.

ArduCopter (GCS_Mavlink.cpp ``handle_message_set_position_target_local_ned``, mode_guided.cpp):
frames 1, 7, 8, 9 (any other frame stops the vehicle); any ignore bit of a group ignores the whole
group; FORCE is rejected (the vehicle stops) only when acceleration is used; then by what is used:
position + velocity (+ acceleration) = pos/vel/accel target, velocity (+ acceleration) = vel/accel
target, acceleration alone = accel target, position alone = position (waypoint) target, anything
else (e.g. position + acceleration without velocity, or nothing) stops the vehicle. A non-finite used
value stops the vehicle too (the fake's reading of "insane vector"). BODY_NED yaw is relative.

PX4 (mavlink_receiver.cpp ``handle_message_set_position_target_local_ned``): frames 1 and 8 only
(others dropped with a STATUSTEXT). LOCAL_NED: each ignored axis is NaN. BODY_NED: any of the VX/VY/VZ
bits means "no velocity" (likewise for acceleration), positions are always NaN, velocity is rotated
by heading, acceleration by the full attitude. Yaw absolute. FORCE with an acceleration used is
dropped; a message with no finite position, velocity or acceleration is dropped ("invalid"). Any
other message is the offboard proof of life; in OFFBOARD the position controller needs a setpoint
(position, velocity or acceleration) on every axis and x/y in pairs, else it stops ("stop and wait").
Body-frame vectors are rotated by the heading at receipt time only (roll and pitch ignored), except
PX4's body accelerations.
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

NAN3 = (math.nan, math.nan, math.nan)

# ArduCopter guided sub-modes the dispatch picks (``SetpointDecision.kind``)
KIND_POS, KIND_POSVELACCEL, KIND_VELACCEL, KIND_ACCEL = "pos", "posvelaccel", "velaccel", "accel"


@dataclass(frozen=True)
class SetpointDecision:
    """``guidance`` to fly (None = nothing to fly); ``stop`` = hold position instead (ArduCopter's
    reaction to a bad target); ``proof_of_life`` = counts for PX4's offboard stream check;
    ``kind`` = ArduCopter's guided sub-mode (what GUID_TIMEOUT applies to); ``notice`` = a
    STATUSTEXT the autopilot sends about the message (PX4's mavlink_log_critical)."""

    guidance: Guidance | None
    stop: bool
    proof_of_life: bool
    reason: str
    kind: str = ""
    notice: str = ""


def _rotate_heading(x: float, y: float, yaw_rad: float) -> tuple[float, float]:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return (c * x - s * y, s * x + c * y)


def _rotate_body(v: tuple[float, float, float], roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    """Body FRD to NED with the full ZYX attitude (PX4's body accelerations)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    r = (
        (cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy),
        (cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy),
        (-sp, sr * cp, cr * cp),
    )
    return tuple(r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2] for i in range(3))


def decode_setpoint(
    personality: Personality,
    fields: dict[str, Any],
    position_ned_m: tuple[float, float, float],
    yaw_rad: float,
    face_travel_default: bool,
    roll_pitch_rad: tuple[float, float] = (0.0, 0.0),
) -> SetpointDecision:
    """Interpret one SET_POSITION_TARGET_LOCAL_NED given the vehicle's pose at receipt."""
    if personality.autopilot_type == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return _decode_arducopter(fields, position_ned_m, yaw_rad, face_travel_default)
    return _decode_px4(fields, yaw_rad, roll_pitch_rad)


def _vectors(fields: dict[str, Any]) -> tuple[list[float], list[float], list[float], float, float]:
    pos = [float(fields["x"]), float(fields["y"]), float(fields["z"])]
    vel = [float(fields["vx"]), float(fields["vy"]), float(fields["vz"])]
    acc = [float(fields.get("afx", 0.0)), float(fields.get("afy", 0.0)), float(fields.get("afz", 0.0))]
    return pos, vel, acc, float(fields["yaw"]), float(fields["yaw_rate"])


def _decode_arducopter(
    fields: dict[str, Any],
    position_ned_m: tuple[float, float, float],
    yaw_rad: float,
    face_travel_default: bool,
) -> SetpointDecision:
    frame = int(fields["coordinate_frame"])
    mask = int(fields["type_mask"])
    if frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
        return SetpointDecision(None, True, False, f"unsupported frame {frame}: stopping")
    use_pos, use_vel, use_acc = not mask & IGNORE_POS, not mask & IGNORE_VEL, not mask & IGNORE_ACC
    use_yaw, use_rate = not mask & IGNORE_YAW, not mask & IGNORE_YAW_RATE
    if mask & FORCE_SET and use_acc:
        return SetpointDecision(None, True, False, "FORCE with acceleration: stopping")
    pos, vel, acc, yaw, yaw_rate = _vectors(fields)
    used = (pos if use_pos else []) + (vel if use_vel else []) + (acc if use_acc else [])
    used += ([yaw] if use_yaw else []) + ([yaw_rate] if use_rate else [])
    if not all(math.isfinite(v) for v in used):
        return SetpointDecision(None, True, False, "non-finite target: stopping")
    if use_pos and use_vel:
        kind = KIND_POSVELACCEL
    elif use_vel:
        kind = KIND_VELACCEL
    elif not use_pos and use_acc:
        kind = KIND_ACCEL
    elif use_pos and not use_acc:
        kind = KIND_POS
    else:  # position + acceleration without velocity, or nothing at all
        return SetpointDecision(None, True, False, "invalid type_mask combination: stopping")
    body = frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
    target = NAN3
    if use_pos:
        if frame == FRAME_LOCAL_NED:
            target = (pos[0], pos[1], pos[2])
        else:
            dx, dy = _rotate_heading(pos[0], pos[1], yaw_rad) if body else (pos[0], pos[1])
            target = (position_ned_m[0] + dx, position_ned_m[1] + dy, position_ned_m[2] + pos[2])
    velocity = NAN3 if kind == KIND_ACCEL else (0.0, 0.0, 0.0)
    if use_vel:
        vx, vy = _rotate_heading(vel[0], vel[1], yaw_rad) if body else (vel[0], vel[1])
        velocity = (vx, vy, vel[2])
    accel = NAN3
    if use_acc:
        ax, ay = _rotate_heading(acc[0], acc[1], yaw_rad) if body else (acc[0], acc[1])
        accel = (ax, ay, acc[2])
    yaw_target = None
    if use_yaw:
        yaw_target = wrap_pi(yaw_rad + yaw) if body else wrap_pi(yaw)
    guidance = Guidance(
        velocity_ned_m_s=velocity,
        position_ned_m=target,
        yaw_rad=yaw_target,
        yaw_rate_rad_s=yaw_rate if use_rate else None,
        face_travel=face_travel_default and not use_yaw and not use_rate,
        acceleration_ned_m_s2=accel,
    )
    return SetpointDecision(guidance, False, True, "", kind=kind)


def _any_finite(v: tuple[float, ...]) -> bool:
    return any(math.isfinite(x) for x in v)


def _decode_px4(
    fields: dict[str, Any], yaw_rad: float, roll_pitch_rad: tuple[float, float]
) -> SetpointDecision:
    frame = int(fields["coordinate_frame"])
    mask = int(fields["type_mask"])
    if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
        text = f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} unsupported"
        return SetpointDecision(None, False, False, f"coordinate frame {frame} unsupported", notice=text)
    p, v, a, yaw, yaw_rate = _vectors(fields)
    if frame == FRAME_LOCAL_NED:
        pos = tuple(math.nan if mask & (1 << i) else p[i] for i in range(3))
        vel = tuple(math.nan if mask & (8 << i) else v[i] for i in range(3))
        acc = tuple(math.nan if mask & (64 << i) else a[i] for i in range(3))
    else:
        pos = NAN3
        vel = NAN3 if mask & IGNORE_VEL else (*_rotate_heading(v[0], v[1], yaw_rad), v[2])
        acc = NAN3 if mask & IGNORE_ACC else _rotate_body((a[0], a[1], a[2]), *roll_pitch_rad, yaw_rad)
    has_pos, has_vel, has_acc = _any_finite(pos), _any_finite(vel), _any_finite(acc)
    if has_acc and mask & FORCE_SET:
        return SetpointDecision(
            None,
            False,
            False,
            "FORCE not supported",
            notice="SET_POSITION_TARGET_LOCAL_NED force not supported",
        )
    if not (has_pos or has_vel or has_acc):
        return SetpointDecision(
            None,
            False,
            False,
            "no position, velocity or acceleration",
            notice="SET_POSITION_TARGET_LOCAL_NED invalid",
        )
    # PositionControl::_inputValid(): every axis needs a setpoint, and x/y come in pairs
    valid = all(math.isfinite(pos[i]) or math.isfinite(vel[i]) or math.isfinite(acc[i]) for i in range(3))
    valid = valid and all(math.isfinite(s[0]) == math.isfinite(s[1]) for s in (pos, vel, acc))
    if not valid:
        # the position controller's failsafe setpoint: stop and wait (zero velocity, heading held)
        return SetpointDecision(Guidance(), False, True, "incomplete setpoint: position controller stops")
    use_yaw = not mask & IGNORE_YAW and math.isfinite(yaw)
    use_rate = not mask & IGNORE_YAW_RATE and math.isfinite(yaw_rate)
    # velocity feed-forward is 0 on an axis with a position but no velocity (NaN = acceleration only)
    velocity = tuple(
        vel[i] if math.isfinite(vel[i]) else (0.0 if math.isfinite(pos[i]) else math.nan) for i in range(3)
    )
    guidance = Guidance(
        velocity_ned_m_s=(velocity[0], velocity[1], velocity[2]),
        position_ned_m=(pos[0], pos[1], pos[2]),
        yaw_rad=wrap_pi(yaw) if use_yaw else None,
        yaw_rate_rad_s=yaw_rate if use_rate else None,
        acceleration_ned_m_s2=(acc[0], acc[1], acc[2]),
    )
    return SetpointDecision(guidance, False, True, "")
