"""``FollowController``: the one façade the daemon calls every tick.

``update(observation | None, vehicle_state, now_s) -> Setpoint`` validates its inputs, fuses a new
observation into the bearing/range filter, runs the lost-target supervisor and the follow law, and
limits the result. It is pure and deterministic (time only comes in as arguments) and never raises:
any problem gives a zero-velocity setpoint with the reason, logged when it changes.
"""

from __future__ import annotations

import bisect
import logging
import math
import numbers
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from control.attitude import AttitudeHistory
from control.bearing import Bearing, BearingModel
from control.config import ControlConfig
from control.follow_law import FollowCommand, follow_command
from control.kalman import BearingRangeFilter, Estimate
from control.limits import ScalarLimiter, VectorLimiter
from control.range import HiddenBottomCheck, RangeEstimate, box_axis_tilt_rad, estimate_range, unleaned_size
from control.rotations import Matrix, yaw_of
from control.supervisor import Supervisor
from control.types import AttitudeSample, FollowState, Setpoint, TargetObservation, VehicleState

log = logging.getLogger(__name__)

_MAX_HEIGHT_M = 10_000.0
_MEAN_CLOSING_MIN_S = 0.1  # a gap longer than this is predicted with its mean closing speed
_MAX_VEHICLE_SPEED_M_S = 100.0
_MAX_BOX_SCALE = 4.0  # a box larger than this many frames is nonsense
_MAX_SIGMA_FOR_YAW_RAD = math.radians(45.0)  # bearing too uncertain to steer by
# Within ~6 degrees of straight below, a pixel's noise swings the azimuth by tens of degrees (the
# filter's 1/cos(elevation) noise model is capped there): no yaw is steered by it.
_MIN_COS_EL_FOR_YAW = 0.1
_LEAVING_FRAME = "box centre outside the image"
_BORDER_PX = 1.0  # a box edge this close to the image border is cut by it
# beyond this lean of the box's axis its upright shape is too uncertain to tell what is hidden
_MAX_SHAPE_TILT_RAD = math.radians(20.0)
_MISSING_TARGET = frozenset({"observation is stale", _LEAVING_FRAME})


@dataclass(frozen=True)
class _Vehicle:
    """A vehicle state that passed validation."""

    height_agl_m: float
    velocity_ne_m_s: tuple[float, float] | None
    yaw_rad: float


class FollowController:
    """Tracked box + vehicle state in, body-frame velocity and yaw-rate setpoint out."""

    def __init__(self, cfg: ControlConfig | None = None) -> None:
        self.cfg = cfg or ControlConfig()
        self._model = BearingModel(self.cfg.camera)
        self._attitude = AttitudeHistory(self.cfg.attitude)
        self._filter = BearingRangeFilter(self.cfg.filter)
        self._supervisor = Supervisor(self.cfg.supervisor)
        f = self.cfg.follow
        self._horizontal = VectorLimiter(
            2, f.max_horizontal_speed_m_s, f.max_horizontal_accel_m_s2, f.max_horizontal_jerk_m_s3
        )
        self._vertical = ScalarLimiter(
            -f.max_climb_m_s, f.max_descent_m_s, f.max_vertical_accel_m_s2, f.max_vertical_jerk_m_s3
        )
        yaw_max = math.radians(f.max_yaw_rate_deg_s)
        self._yaw = ScalarLimiter(
            -yaw_max, yaw_max, math.radians(f.max_yaw_accel_deg_s2), math.radians(f.max_yaw_jerk_deg_s3)
        )
        self._last_now_s: float | None = None
        self._last_obs_t_s: float | None = None
        self._was_in_follow_mode = False
        self._last_reason = ""
        self._last_setpoint: Setpoint | None = None
        self._last_bearing: Bearing | None = None
        self._last_range: RangeEstimate | None = None
        self._last_estimate: Estimate | None = None
        self._last_command: FollowCommand | None = None
        self._obs_note = ""
        self._attitude_problem: str | None = None
        # (t_s, north, east) of the vehicle's velocity (or our command when it is unknown), for the
        # range filter's known closing-speed input
        self._velocity_history: deque[tuple[float, float, float]] = deque(maxlen=256)
        r = self.cfg.range
        self._hidden_bottom = HiddenBottomCheck(r.hidden_aspect_drop, r.hidden_window_s)

    # ------------------------------------------------------------------ public API
    @property
    def state(self) -> FollowState:
        return self._supervisor.state

    def zero_sent(self, seconds: float = math.inf, vertical: bool = True) -> None:
        """The caller flew zero velocity instead of the last setpoints for ``seconds`` (a stalled
        stream), or stopped on purpose (a camera fault, an exact stop on HOLD: the default): the
        limits resume from what the vehicle may still be doing, the old speed less the acceleration
        limit over that time, so the next command does not step from nothing to the speed they had
        kept. ``vertical=False``: the vertical command was sent as it was (a climb above the floor)."""
        self._horizontal.brake(seconds)
        self._yaw.brake(seconds)
        if vertical:
            self._vertical.brake(seconds)

    def reset(self) -> None:
        """Forget the target (a new one was selected); the attitude history is kept."""
        self._filter.reset()
        self._supervisor.reset()
        self._was_in_follow_mode = False  # a new selection is a new engagement, not a take-over
        self._last_obs_t_s = None
        self._last_bearing = None
        self._last_range = None
        self._last_estimate = None
        self._hidden_bottom.reset()

    def operator_confirm(self) -> None:
        """Operator says "this is the target, follow it": re-engages after a take-over or give-up."""
        self._supervisor.confirm()

    def add_attitude(self, sample: AttitudeSample) -> None:
        """Record an attitude sample (the daemon may feed every ATTITUDE message here)."""
        self._attitude_status(self._attitude.add(sample))

    def update(
        self, observation: TargetObservation | None, vehicle: VehicleState | None, now_s: float
    ) -> Setpoint:
        """One control tick. ``observation`` is a new tracker result or None (prediction only)."""
        try:
            return self._update(observation, vehicle, now_s)
        except Exception as exc:  # the control loop must never die: stop and say why
            log.exception("control update failed")
            self._reset_limiters()
            t = float(now_s) if _finite(now_s) else 0.0
            return self._emit(self._zero(t, self._engaged(), f"internal error: {type(exc).__name__}: {exc}"))

    def telemetry(self) -> dict[str, Any]:
        """Plain values for logs: supervisor, bearing, range, filter state, last setpoint."""
        est = self._last_estimate
        sp = self._last_setpoint
        rng = self._last_range
        cmd = self._last_command
        return {
            "state": self.state.value,
            "state_reason": self._supervisor.reason,
            "reason": sp.reason if sp else "",
            "bearing_az_deg": math.degrees(self._last_bearing.azimuth_rad) if self._last_bearing else None,
            "bearing_el_deg": math.degrees(self._last_bearing.elevation_rad) if self._last_bearing else None,
            "kf_az_deg": math.degrees(est.azimuth_rad) if est else None,
            "kf_az_rate_deg_s": math.degrees(est.azimuth_rate_rad_s) if est else None,
            "kf_el_deg": math.degrees(est.elevation_rad) if est else None,
            "kf_el_rate_deg_s": math.degrees(est.elevation_rate_rad_s) if est else None,
            "kf_az_sigma_deg": math.degrees(est.azimuth_sigma_rad) if est else None,
            "kf_range_m": est.range_m if est else None,
            "kf_range_rate_m_s": est.range_rate_m_s if est else None,
            "kf_target_speed_along_m_s": est.target_speed_along_m_s if est else None,
            "kf_range_sigma_m": est.range_sigma_m if est else None,
            "range_ground_m": rng.ground_m if rng else None,
            "range_size_m": rng.size_m if rng else None,
            "range_note": rng.note if rng else "",
            "azimuth_error_deg": math.degrees(cmd.azimuth_error_rad) if cmd else None,
            "range_error_m": cmd.range_error_m if cmd else None,
            "target_velocity_ne_m_s": cmd.target_velocity_ne_m_s if cmd else None,
            "range_weight": cmd.range_weight if cmd else None,
            "lost_for_s": self._supervisor.lost_for_s(self._last_now_s)
            if self._last_now_s is not None
            else None,
            "setpoint": None
            if sp is None
            else {
                "vx_m_s": sp.vx_m_s,
                "vy_m_s": sp.vy_m_s,
                "vz_m_s": sp.vz_m_s,
                "yaw_rate_rad_s": sp.yaw_rate_rad_s,
                "active": sp.active,
            },
        }

    # ------------------------------------------------------------------ one tick
    def _update(self, obs: TargetObservation | None, vehicle: VehicleState | None, now_s: float) -> Setpoint:
        self._obs_note = ""
        if not _finite(now_s):
            self._reset_limiters()
            return self._emit(self._zero(0.0, self._engaged(), "now_s is not finite"))
        dt = 0.0 if self._last_now_s is None else now_s - self._last_now_s
        if dt < 0.0:
            self._last_now_s = now_s
            self._filter.reset()
            self._supervisor.on_clock_reset(now_s)
            self._last_obs_t_s = None
            # stamped on the old clock, these would refuse every new sample until it catches up
            self._attitude.clear()
            self._velocity_history.clear()
            self._reset_limiters()
            return self._emit(self._zero(now_s, self._engaged(), "time went backwards"))
        self._last_now_s = now_s
        if dt > self.cfg.follow.max_tick_s:
            # a stalled loop: what the vehicle flew meanwhile is unknown (a caller with a setpoint
            # timeout sent zeros), so the limits restart from standstill now, not from the old
            # speed, nor with the whole gap's worth of acceleration at once
            self._reset_limiters()
            dt = 0.0

        if vehicle is not None and vehicle.attitude is not None:
            self.add_attitude(vehicle.attitude)
        if self._attitude.prune(now_s, self.cfg.supervisor.max_future_s):
            self._attitude_status("attitude sample from the future")
        self._record_velocity(vehicle, now_s)
        height = vehicle.height_agl_m if vehicle is not None else None
        if obs is not None:
            self._ingest(obs, now_s, height if _finite(height) else None)
        if not self._filter.finite:
            # a broken state would never gate anything again: start over on the next good frame
            self._filter.reset()
            self._note("filter state not finite: restarted")
            self._supervisor.on_invalid("filter state not finite")
        self._supervisor.tick(now_s)

        # who is in charge of the vehicle
        if vehicle is None:
            self._reset_limiters()
            # active only while we command: after a take-over the pilot's GUIDED is not ours to zero
            return self._emit(self._zero(now_s, self._engaged(), "no vehicle state"))
        if not vehicle.in_follow_mode or not vehicle.armed:
            if self._was_in_follow_mode and self.state is not FollowState.DISENGAGED:
                self._supervisor.disengage("pilot changed mode: not commanding until confirmed")
            self._was_in_follow_mode = False
            self._reset_limiters()
            why = "vehicle disarmed" if not vehicle.armed else "vehicle not in the follow mode"
            return self._emit(self._zero(now_s, False, why))
        self._was_in_follow_mode = True
        if self.state is FollowState.DISENGAGED:
            self._reset_limiters()
            return self._emit(self._zero(now_s, False, self._supervisor.reason))

        checked = self._check_vehicle(vehicle, now_s)
        if isinstance(checked, str):
            self._reset_limiters()
            return self._emit(self._zero(now_s, True, checked))
        return self._emit(self._command(checked, now_s, dt))

    def _command(self, veh: _Vehicle, now_s: float, dt: float) -> Setpoint:
        cfg = self.cfg.follow
        state = self.state
        est = None
        if self._filter.initialized:
            est = self._filter.estimate_at(now_s, self._closing_speed(now_s, self._filter.azimuth_rad()))
        self._last_estimate = est
        reason = self._obs_note
        cmd: FollowCommand | None = None
        if state in (FollowState.TRACKING, FollowState.COASTING) and est is not None:
            scale = 1.0
            if state is FollowState.COASTING:
                lost = self._supervisor.lost_for_s(now_s) or 0.0
                coast = self.cfg.supervisor.coast_time_s
                scale = max(0.0, 1.0 - lost / coast) if coast > 0 else 0.0
                reason = reason or self._supervisor.reason
            v_ne = veh.velocity_ne_m_s
            if v_ne is None:  # the autopilot tracks our command; the best guess without telemetry
                v_ne = (float(self._horizontal.value[0]), float(self._horizontal.value[1]))
            cmd = follow_command(
                est, veh.yaw_rad, self._model.mount_yaw_rad, v_ne, veh.height_agl_m, cfg, scale
            )
            want_h = np.array([cmd.vn_m_s, cmd.ve_m_s])
            if cmd.range_weight < 1.0:
                reason = reason or "range too uncertain: horizontal speed reduced"
            want_yaw = cmd.yaw_rate_rad_s
            if est.azimuth_sigma_rad > _MAX_SIGMA_FOR_YAW_RAD:
                want_h, want_yaw = np.zeros(2), 0.0
                reason = reason or "bearing too uncertain"
            elif math.cos(est.elevation_rad) < _MIN_COS_EL_FOR_YAW:
                want_yaw = 0.0  # it spun at 25-50 deg/s over a target standing below
                reason = reason or "target below: no yaw"
            want_vd = cmd.vd_m_s
        else:
            want_h, want_yaw = np.zeros(2), 0.0
            # zero velocity, except that a vehicle below the floor climbs back above it
            want_vd = -cfg.floor_climb_m_s if veh.height_agl_m <= cfg.min_height_m else 0.0
            reason = reason or self._supervisor.reason
        self._last_command = cmd

        h = self._horizontal.step(want_h, dt)
        vd = self._vertical.step(want_vd, dt)
        yaw_rate = self._yaw.step(want_yaw, dt)
        if veh.height_agl_m <= cfg.min_height_m and vd > 0.0:
            vd = 0.0  # the floor is hard: drop the descent at once, limits or not
            self._vertical.reset(0.0)
        c, s = math.cos(veh.yaw_rad), math.sin(veh.yaw_rad)
        vx = c * h[0] + s * h[1]
        vy = -s * h[0] + c * h[1]
        return Setpoint(now_s, float(vx), float(vy), float(vd), float(yaw_rate), state, True, reason)

    # ------------------------------------------------------------------ observations
    def _ingest(self, obs: TargetObservation, now_s: float, height_agl_m: float | None) -> None:
        problem = self._observation_problem(obs, now_s)
        if problem == "duplicate":
            return
        if problem:
            # a stale frame (slow tracker) or a target leaving the frame is merely a missing target;
            # anything else is a broken input: stop, decelerating within the limits, until re-acquired
            self._reject(obs, problem, malformed=problem not in _MISSING_TARGET)
            return
        self._last_obs_t_s = obs.t_capture_s
        t_exp = obs.t_capture_s - self.cfg.camera.capture_latency_s
        r_ned_body = self._attitude.at(t_exp)
        if isinstance(r_ned_body, str):
            self._reject(obs, r_ned_body)
            return
        gimbal = (obs.gimbal_roll_rad or 0.0, obs.gimbal_pitch_rad or 0.0, obs.gimbal_yaw_rad or 0.0)
        size = (
            (int(obs.image_width_px), int(obs.image_height_px))
            if obs.image_width_px and obs.image_height_px
            else None
        )
        bearing = self._model.bearing(obs.cx_px, obs.cy_px, r_ned_body, gimbal, size)
        if not (math.isfinite(bearing.azimuth_rad) and math.isfinite(bearing.elevation_rad)):
            # undistortion can fail for some pixels with some (rational) distortion models
            self._reject(obs, "bearing not finite (camera model fails at this pixel)", malformed=True)
            return
        self._last_bearing = bearing
        conf = float(obs.confidence)
        if obs.tracker_state == "lost":
            self._supervisor.on_frame(obs.t_capture_s, False, conf, "tracker lost")
            return
        if conf < self.cfg.supervisor.min_confidence:
            # counts as a missing frame, not as a loss: one such frame among frames of middling
            # confidence coasted at once, and those frames (below the re-acquire confidence) could
            # not bring it back: HOLD, then GIVE_UP, on a target tracked throughout
            self._supervisor.on_frame(obs.t_capture_s, False, conf, "low confidence", at_once=False)
            return
        if self._filter.initialized and self._filter.t_s is not None and t_exp <= self._filter.t_s:
            self._reject(obs, "frame older than the filter state", malformed=True)
            return
        gap_s = t_exp - self._filter.t_s if self._filter.t_s is not None else 0.0  # None: not started
        restart = gap_s > self.cfg.supervisor.coast_time_s
        # The filter predicts over the whole gap with one closing speed: the mean over the gap, or
        # a vehicle that slowed while the target was hidden credits its own braking to the target.
        # (A restarted filter starts from the speed now; its gap is not predicted over.)
        closing = self._closing_speed(t_exp, bearing.azimuth_rad, since_s=None if restart else t_exp - gap_s)
        if restart:
            if conf < self.cfg.supervisor.reacquire_confidence:
                # a fresh filter on a weak box would gate out the real target's next bearings
                self._supervisor.on_frame(obs.t_capture_s, False, conf, "low confidence after a gap")
                return
            # the rates it carries are a guess by now: fed forward, a target standing still after
            # the gap was turned after at the old rate for many frames
            self._filter.start(t_exp, bearing.azimuth_rad, bearing.elevation_rad, conf)
            self._hidden_bottom.reset()  # the shape before the gap says nothing of the one now
            self._note(f"filter restarted after {gap_s:.1f} s without a bearing")
            result = None
        else:
            result = self._filter.update_angles(
                t_exp, bearing.azimuth_rad, bearing.elevation_rad, conf, closing, self._border_scale(obs)
            )
        if result is not None and not result.accepted:
            if (
                self._filter.rejections_in_row >= self.cfg.filter.reset_after_rejections
                and conf >= self.cfg.supervisor.reacquire_confidence
            ):
                # a new place, perhaps another object: followed only after the re-acquire streak
                self._supervisor.on_frame(obs.t_capture_s, False, 0.0, "bearings jumped: a new track")
                self._filter.start(t_exp, bearing.azimuth_rad, bearing.elevation_rad, conf)
                self._hidden_bottom.reset()
                self._note(
                    f"filter restarted after {self.cfg.filter.reset_after_rejections} rejected bearings"
                )
            else:
                self._reject(obs, result.reason)
                return
        target_class = (
            obs.target_class if obs.target_class in self.cfg.range.targets else self.cfg.range.default_class
        )
        if obs.target_class is not None and obs.target_class not in self.cfg.range.targets:
            self._note(f"unknown target class {obs.target_class!r}: using {target_class!r}")
        rng = self._range(obs, t_exp, r_ned_body, gimbal, size, height_agl_m, target_class)
        self._last_range = rng
        if rng is not None:
            if rng.note:
                self._note(rng.note)
            r_result = self._filter.update_range(t_exp, rng.range_m, rng.sigma_m, closing)
            if not r_result.accepted and r_result.reason:
                self._note(r_result.reason)
        # the loss clock runs from a good frame's arrival, not its capture: with capture times a
        # pipeline 0.3 s behind (frames still fresh, within max_observation_age_s) coasted for good
        self._supervisor.on_frame(now_s, True, conf)

    def _range(
        self,
        obs: TargetObservation,
        t_exp: float,
        r_ned_body: Matrix,
        gimbal: tuple[float, float, float],
        size: tuple[int, int] | None,
        height_agl_m: float | None,
        target_class: str,
    ) -> RangeEstimate | None:
        """The range of this box; from its top alone while its lower part looks hidden, however
        long that lasts: a target that is lower than its class's height (a person who sat down)
        reads nearer from the top, never further."""
        target = self.cfg.range.targets[target_class]
        box = (obs.x_px, obs.y_px, obs.w_px, obs.h_px)
        hidden = False
        if target.axis == "height":
            tilt = box_axis_tilt_rad(self._model, box, r_ned_body, gimbal, size)
            # judged upright: a lean (roll, perspective off the centre) squeezes the box by itself
            w_up, h_up = unleaned_size(obs.w_px, obs.h_px, tilt)
            hidden = self._hidden_bottom.hidden(
                t_exp, w_up, h_up, tilt > _MAX_SHAPE_TILT_RAD or any(self._border_cuts(obs))
            )
        return estimate_range(
            self._model,
            box,
            r_ned_body,
            gimbal,
            size,
            height_agl_m,
            target,
            self.cfg.range,
            self._filter.predicted_range(),
            hidden,
        )

    def _observation_problem(self, obs: TargetObservation, now_s: float) -> str | None:
        nums = (obs.x_px, obs.y_px, obs.w_px, obs.h_px, obs.confidence, obs.t_capture_s)
        if not all(_finite(v) for v in nums):
            return "observation has non-finite values"
        if self._last_obs_t_s is not None and obs.t_capture_s == self._last_obs_t_s:
            return "duplicate"
        for g in (obs.gimbal_roll_rad, obs.gimbal_pitch_rad, obs.gimbal_yaw_rad):
            if g is not None and not (_finite(g) and abs(g) <= 2 * math.pi):
                return "gimbal angle not finite or out of range"
        if not 0.0 <= obs.confidence <= 1.0:
            return f"confidence {obs.confidence} outside [0, 1]"
        if bool(obs.image_width_px) != bool(obs.image_height_px):
            # rays would use the calibrated size while the box is checked against the other
            return "image size has only one of width and height"
        width = obs.image_width_px or self._model.camera.width_px
        height = obs.image_height_px or self._model.camera.height_px
        if not (
            isinstance(width, numbers.Integral)
            and isinstance(height, numbers.Integral)
            and 0 < width <= 65536
            and 0 < height <= 65536
        ):
            return "image size out of range"
        if obs.w_px <= 0.0 or obs.h_px <= 0.0:
            return "box has no area"
        if obs.w_px > _MAX_BOX_SCALE * width or obs.h_px > _MAX_BOX_SCALE * height:
            return "box far larger than the image"
        if not (-width <= obs.cx_px <= 2 * width and -height <= obs.cy_px <= 2 * height):
            return "box centre far outside the image"
        if not (0.0 <= obs.cx_px <= width and 0.0 <= obs.cy_px <= height):
            return _LEAVING_FRAME
        sup = self.cfg.supervisor
        if obs.t_capture_s > now_s + sup.max_future_s:
            return "observation from the future"
        if now_s - obs.t_capture_s > sup.max_observation_age_s:
            return "observation is stale"
        if self._last_obs_t_s is not None and obs.t_capture_s < self._last_obs_t_s:
            return "observation timestamp went backwards"
        return None

    def _border_scale(self, obs: TargetObservation) -> tuple[float, float]:
        """Noise scale of (azimuth, elevation) for a box cut by the image border: its centre is no
        longer the target's centre along that axis."""
        cut_x, cut_y = self._border_cuts(obs)
        k = self.cfg.filter.border_sigma_scale
        return (k if cut_x else 1.0, k if cut_y else 1.0)

    def _border_cuts(self, obs: TargetObservation) -> tuple[bool, bool]:
        """Whether the image border cuts the box across (left or right edge) and along (top or
        bottom edge)."""
        width = obs.image_width_px or self._model.camera.width_px
        height = obs.image_height_px or self._model.camera.height_px
        b = _BORDER_PX
        return (
            obs.x_px <= b or obs.x_px + obs.w_px >= width - b,
            obs.y_px <= b or obs.y_px + obs.h_px >= height - b,
        )

    def _reject(self, obs: TargetObservation, why: str, malformed: bool = False) -> None:
        self._note(f"observation rejected: {why}")
        if malformed:
            self._supervisor.on_invalid(f"invalid observation ({why})")
        else:
            # a box leaving the image ends TRACKING at once; any other (a gated bearing, a frame
            # without attitude) is a missing frame: one outlier among frames below the re-acquire
            # confidence had coasted at once, and those frames could not bring it back (GIVE_UP)
            t = obs.t_capture_s if _finite(obs.t_capture_s) else (self._last_now_s or 0.0)
            self._supervisor.on_frame(t, False, 0.0, why, at_once=why == _LEAVING_FRAME)

    # ------------------------------------------------------------------ helpers
    def _record_velocity(self, vehicle: VehicleState | None, now_s: float) -> None:
        v = vehicle.velocity_ned_m_s if vehicle is not None else None
        if (
            v is not None
            and len(v) == 3
            and all(_finite(x) for x in v)
            and math.hypot(*v) < _MAX_VEHICLE_SPEED_M_S
        ):
            vn, ve = float(v[0]), float(v[1])
        else:
            vn, ve = float(self._horizontal.value[0]), float(self._horizontal.value[1])
        if self._velocity_history and now_s <= self._velocity_history[-1][0]:
            return
        self._velocity_history.append((now_s, vn, ve))

    def _closing_speed(self, t_s: float, azimuth_rad: float, since_s: float | None = None) -> float:
        """The vehicle's horizontal speed toward ``azimuth_rad`` at about ``t_s``, or its mean over
        ``since_s`` .. ``t_s`` (linear between the recorded velocities) when that is longer than a tick."""
        hist = self._velocity_history
        if not hist:
            return 0.0
        times = [h[0] for h in hist]
        if since_s is not None and t_s - since_s > _MEAN_CLOSING_MIN_S and len(hist) > 1:
            grid = np.linspace(since_s, t_s, max(2, int((t_s - since_s) / 0.01) + 1))
            vn = float(np.mean(np.interp(grid, times, [h[1] for h in hist])))
            ve = float(np.mean(np.interp(grid, times, [h[2] for h in hist])))
        else:
            i = bisect.bisect_left(times, t_s)
            _, vn, ve = hist[min(i, len(hist) - 1)]
        return vn * math.cos(azimuth_rad) + ve * math.sin(azimuth_rad)

    def _check_vehicle(self, vehicle: VehicleState, now_s: float) -> _Vehicle | str:
        sup = self.cfg.supervisor
        if not _finite(vehicle.t_s):
            return "vehicle state time is not finite"
        if vehicle.t_s > now_s + sup.max_future_s:
            return "vehicle state from the future"
        if now_s - vehicle.t_s > sup.max_state_age_s:
            return "vehicle state is stale"
        h = vehicle.height_agl_m
        if h is None:
            return "height above ground unknown"
        if not _finite(h) or not -_MAX_HEIGHT_M < h < _MAX_HEIGHT_M:
            return "height above ground not finite or out of range"
        latest = self._attitude.latest()
        if latest is None:
            return "no attitude received"
        t_att, r_ned_body = latest
        if now_s - t_att > sup.max_state_age_s:
            return "attitude is stale"
        v = vehicle.velocity_ned_m_s
        v_ne: tuple[float, float] | None = None
        if v is not None:
            if len(v) == 3 and all(_finite(x) for x in v) and math.hypot(*v) < _MAX_VEHICLE_SPEED_M_S:
                v_ne = (float(v[0]), float(v[1]))
            else:
                self._note("vehicle velocity invalid: ignored")
        return _Vehicle(float(h), v_ne, yaw_of(r_ned_body))

    def _engaged(self) -> bool:
        """Whether a stop must be sent as an active setpoint: we were commanding, not disengaged."""
        return self._was_in_follow_mode and self.state is not FollowState.DISENGAGED

    def _attitude_status(self, problem: str | None) -> None:
        if problem != self._attitude_problem:  # log changes only: samples come at up to 50 Hz
            if problem:
                log.warning("control: attitude sample refused: %s", problem)
            self._attitude_problem = problem

    def _zero(self, now_s: float, active: bool, reason: str) -> Setpoint:
        return Setpoint(now_s, 0.0, 0.0, 0.0, 0.0, self.state, active, reason)

    def _reset_limiters(self) -> None:
        self._horizontal.reset()
        self._vertical.reset()
        self._yaw.reset()

    def _note(self, text: str) -> None:
        if not self._obs_note:
            self._obs_note = text

    def _emit(self, sp: Setpoint) -> Setpoint:
        sp = self._sanitize(sp)
        if sp.reason != self._last_reason:
            if sp.reason:
                log.warning("control: %s (state %s)", sp.reason, sp.follow_state.value)
            self._last_reason = sp.reason
        self._last_setpoint = sp
        return sp

    def _sanitize(self, sp: Setpoint) -> Setpoint:
        """Last line of defence: finite and inside every speed limit, whatever happened above."""
        f = self.cfg.follow
        vals = (sp.vx_m_s, sp.vy_m_s, sp.vz_m_s, sp.yaw_rate_rad_s)
        if not all(math.isfinite(v) for v in vals):
            self._reset_limiters()
            return Setpoint(
                sp.t_s if math.isfinite(sp.t_s) else 0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                sp.follow_state,
                sp.active,
                "non-finite command replaced by zero",
            )
        vx, vy = sp.vx_m_s, sp.vy_m_s
        n = math.hypot(vx, vy)
        if n > f.max_horizontal_speed_m_s:
            vx, vy = vx * f.max_horizontal_speed_m_s / n, vy * f.max_horizontal_speed_m_s / n
        vz = min(max(sp.vz_m_s, -f.max_climb_m_s), f.max_descent_m_s)
        yaw_max = math.radians(f.max_yaw_rate_deg_s)
        yaw = min(max(sp.yaw_rate_rad_s, -yaw_max), yaw_max)
        if not sp.active:
            vx = vy = vz = yaw = 0.0
        return Setpoint(sp.t_s, vx, vy, vz, yaw, sp.follow_state, sp.active, sp.reason)


def _finite(v: object) -> bool:
    """A real number (numpy scalars included, bools not) that is finite."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(float(v))


__all__ = ["FollowController"]
