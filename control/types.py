"""Plain data that flows into and out of ``control/``: observations, vehicle state, setpoints.

Frames and units used throughout ``control/``:

* camera frame (OpenCV): x right, y down, z along the optical axis;
* body frame FRD: x forward, y right, z down;
* world frame NED: x north, y east, z down; azimuth is clockwise from north, elevation is positive
  above the horizon (a target below the camera has negative elevation);
* every timestamp is a monotonic time in seconds on the daemon's clock.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class FollowState(enum.StrEnum):
    """Lost-target supervisor state, reported with every setpoint."""

    ACQUIRING = "acquiring"  # target chosen, waiting for enough confident frames (or a confirm)
    TRACKING = "tracking"  # following on fresh measurements
    COASTING = "coasting"  # measurements missing: flying the filter's prediction, decelerating
    HOLD = "hold"  # zero velocity, waiting for the target to come back
    GIVE_UP = "give_up"  # lost for too long: zero velocity, operator notified, needs a confirm
    DISENGAGED = "disengaged"  # the pilot left the follow mode: we command nothing until a confirm


@dataclass(frozen=True)
class TargetObservation:
    """One tracker result for one frame.

    ``x_px, y_px`` is the top-left corner and ``w_px, h_px`` the size of the box in pixels of the
    frame as captured. ``t_capture_s`` is the frame's timestamp as stamped by the capture thread
    (the camera config's ``capture_latency_s`` is subtracted to get the exposure time).
    ``tracker_state`` is the tracker's own health string ("tracking", "uncertain", "lost").
    ``target_class`` picks the known target size (None = the configured default class).
    Gimbal angles, when the camera sits on a gimbal, are relative to the camera mount at the frame's
    time (None = no gimbal or a locked one). ``image_width_px/image_height_px`` are the frame's
    size when it differs from the calibrated resolution (intrinsics are scaled), None = calibrated.
    """

    x_px: float
    y_px: float
    w_px: float
    h_px: float
    confidence: float
    t_capture_s: float
    tracker_state: str = "tracking"
    target_class: str | None = None
    gimbal_roll_rad: float | None = None
    gimbal_pitch_rad: float | None = None
    gimbal_yaw_rad: float | None = None
    image_width_px: int | None = None
    image_height_px: int | None = None

    @property
    def cx_px(self) -> float:
        return self.x_px + self.w_px / 2.0

    @property
    def cy_px(self) -> float:
        return self.y_px + self.h_px / 2.0


@dataclass(frozen=True)
class AttitudeSample:
    """Vehicle attitude (body FRD relative to NED, ZYX Euler angles) at receive time ``t_s``."""

    t_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True)
class VehicleState:
    """What the link knows about the vehicle at ``t_s``.

    ``height_agl_m`` comes from a distance sensor or local position (None = unknown).
    ``velocity_ned_m_s`` is the vehicle's velocity in NED (None = unknown).
    ``in_follow_mode`` is true while the autopilot is in the mode that accepts our setpoints
    (GUIDED / OFFBOARD); ``attitude`` is the newest attitude sample, added to the controller's
    attitude history (None = no new sample).
    """

    t_s: float
    height_agl_m: float | None
    velocity_ned_m_s: tuple[float, float, float] | None
    in_follow_mode: bool
    armed: bool
    attitude: AttitudeSample | None = None


@dataclass(frozen=True)
class Setpoint:
    """Body-frame velocity and yaw-rate command.

    Meant for SET_POSITION_TARGET_LOCAL_NED with MAV_FRAME_BODY_NED and type_mask 1479 (velocity +
    yaw rate; the yaw rate is always sent, 0 when none): ``vx_m_s`` forward, ``vy_m_s`` right,
    ``vz_m_s`` down, all rotated by heading only. ``active`` false means "do not command the
    vehicle at all" (pilot has control, not armed, not yet in the follow mode). ``reason`` says why
    the command is what it is (empty when following normally).
    """

    t_s: float
    vx_m_s: float
    vy_m_s: float
    vz_m_s: float
    yaw_rate_rad_s: float
    follow_state: FollowState
    active: bool
    reason: str = ""

    @property
    def is_zero(self) -> bool:
        return self.vx_m_s == 0.0 and self.vy_m_s == 0.0 and self.vz_m_s == 0.0 and self.yaw_rate_rad_s == 0.0
