"""Mode, arming, takeoff/land/RTL and setpoint-timeout rules of the fake autopilot.

No I/O here: :class:`FlightLogic` is driven with simulation times by the autopilot's receive and
tick paths and tells the airframe model what to do (a :class:`Guidance`) every tick.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from sim_tests.fake_autopilot.personality import MAV_AUTOPILOT_ARDUPILOTMEGA, Personality
from sim_tests.fake_autopilot.setpoints import (
    FRAME_LOCAL_NED,
    KIND_POS,
    KIND_POSVELACCEL,
    NAN3,
    decode_setpoint,
)
from sim_tests.fake_autopilot.vehicle import AIRFRAME_SPEED_LIMITS, Guidance, MulticopterModel, SpeedLimits

log = logging.getLogger(__name__)

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_SEVERITY
SEVERITY_CRITICAL, SEVERITY_WARNING, SEVERITY_INFO = 2, 4, 6
ARDUCOPTER_LAND_DETECT_S = 1.0  # LAND_DETECTOR_TRIGGER_SEC

ARDUCOPTER_NEEDS_POSITION = frozenset(
    {"GUIDED", "LOITER", "POSHOLD", "RTL", "SMART_RTL", "AUTO", "CIRCLE", "BRAKE", "FOLLOW", "DRIFT"}
)
PX4_NO_POSITION_NEEDED = frozenset({"MANUAL", "STABILIZED", "ACRO", "ALTCTL"})
HOLD_CAPTURE_SPEED_M_S = 0.3
PX4_STREAM_MIN_COUNT = 3  # >2 Hz: three setpoints within one second
# ArduCopter's ekf_check (10 Hz, 10 bad iterations) and PX4's estimator invalidating the local
# position: both about one second after the position estimate goes bad
NAV_FAILSAFE_DELAY_S = 1.0
FS_EKF_ACTION_ALTHOLD = 2
FS_EKF_ACTION_LAND_EVEN_STABILIZE = 3

Notify = Callable[[int, str], None]


class FlightLogic:
    """The rules. ``notify(severity, text)`` is called for every STATUSTEXT-worthy event."""

    def __init__(
        self,
        personality: Personality,
        model: MulticopterModel,
        params: dict[str, float],
        notify: Notify | None = None,
    ) -> None:
        self.p = personality
        self.model = model
        self.params = params
        self._notify = notify or (lambda severity, text: None)
        self.mode = personality.boot_mode
        self.armed = False
        self._position_lost_s: float | None = None  # when the position estimate went bad; None: good
        self._nav_failsafe = False  # EKF failsafe (ArduCopter) / no local position (PX4) handled
        self.home_ned_m = (float(model.pos[0]), float(model.pos[1]), 0.0)
        self.task = "hold"  # hold | velocity | takeoff | land | rtl | idle
        self._guidance: Guidance = Guidance()
        self._hold_pos: tuple[float, float, float] | None = None
        self._hold_yaw = model.yaw
        self._takeoff_alt_m = 0.0
        self._rtl_phase = "climb"
        self._last_setpoint_s: float | None = None  # last setpoint flown (ArduCopter GUID_TIMEOUT)
        self._kind = ""  # ArduCopter guided sub-mode of the target being flown
        self._last_tick_s: float | None = None
        self._stream_s: deque[float] = deque(maxlen=PX4_STREAM_MIN_COUNT)  # PX4 proof of life
        self._px4_latest: Guidance | None = None
        self._ground_since_s: float | None = None
        self._flown = False  # airborne since arming (PX4: COM_DISARM_LAND, not _PRFLT, then)
        self.setpoints_flown = 0

    # ----------------------------------------------------------------- helpers
    @property
    def is_arducopter(self) -> bool:
        return self.p.autopilot_type == MAV_AUTOPILOT_ARDUPILOTMEGA

    @property
    def in_follow_mode(self) -> bool:
        return self.mode == self.p.follow_mode

    def _say(self, severity: int, text: str) -> None:
        log.info("%s: %s", self.p.name, text)
        self._notify(severity, text)

    def _reject(self) -> int:
        return FAILED if self.is_arducopter else TEMPORARILY_REJECTED

    def hold_here(self) -> None:
        """Brake, then hold the position where the vehicle stops, keeping the heading."""
        self.task = "hold"
        self._hold_pos = None
        self._hold_yaw = self.model.yaw

    def speed_limits(self) -> SpeedLimits:
        q = self.params
        if self.is_arducopter:
            if self.task == "velocity" and not any(map(math.isfinite, self._guidance.position_ned_m)):
                # GUIDED velocity (and acceleration) targets go to the position controller's
                # input_vel_accel_xy/_z, which shape acceleration and jerk but clamp no speed
                # (mode_guided.cpp velaccel_control_run): only position targets keep to WPNAV_SPEED*
                return AIRFRAME_SPEED_LIMITS
            limits = SpeedLimits(
                q["WPNAV_SPEED"] / 100.0, q["WPNAV_SPEED_UP"] / 100.0, q["WPNAV_SPEED_DN"] / 100.0
            )
            if self.task == "land":
                limits = SpeedLimits(limits.max_xy_m_s, limits.max_up_m_s, q["LAND_SPEED"] / 100.0)
            return limits
        limits = SpeedLimits(q["MPC_XY_VEL_MAX"], q["MPC_Z_VEL_MAX_UP"], q["MPC_Z_VEL_MAX_DN"])
        if self.task == "takeoff":
            limits = SpeedLimits(limits.max_xy_m_s, q["MPC_TKO_SPEED"], limits.max_down_m_s)
        elif self.task == "land":
            limits = SpeedLimits(limits.max_xy_m_s, limits.max_up_m_s, q["MPC_LAND_SPEED"])
        return limits

    def stream_alive(self, now_s: float) -> bool:
        """PX4's offboard precondition: a >2 Hz setpoint stream whose newest sample is fresh."""
        if len(self._stream_s) < PX4_STREAM_MIN_COUNT:
            return False
        return self._stream_s[-1] - self._stream_s[0] < 1.0 and now_s - self._stream_s[-1] < 0.5

    def needs_position(self, mode: str) -> bool:
        if self.is_arducopter:
            return mode in ARDUCOPTER_NEEDS_POSITION
        return mode not in PX4_NO_POSITION_NEEDED

    @property
    def position_ok(self) -> bool:
        return self._position_lost_s is None

    def set_position_ok(self, ok: bool, now_s: float) -> None:
        """The position estimate goes bad (False) or recovers; a failsafe follows ~1 s after a loss."""
        ok = bool(ok)
        if ok and not self.position_ok and self._nav_failsafe:
            self._say(
                SEVERITY_CRITICAL, "EKF failsafe cleared" if self.is_arducopter else "Local position regained"
            )
        if ok:
            self._position_lost_s = None
            self._nav_failsafe = False
        elif self.position_ok:
            self._position_lost_s = now_s

    # ----------------------------------------------------------------- modes
    def set_mode(self, mode: str, now_s: float, tell: bool = True) -> tuple[int, str]:
        """Switch mode as a DO_SET_MODE would; returns (MAV_RESULT, reason). A refusal is said
        in a STATUSTEXT: ArduCopter's always (a WARNING, ``mode_change_failed``); PX4's only when
        ``tell`` (Commander's ``printRejectMode`` answers QGC's component 190 alone, so a
        companion hears a bare TEMPORARILY_REJECTED)."""
        if mode not in self.p.modes:
            return UNSUPPORTED, f"unknown mode {mode}"
        if mode == self.mode:
            return ACCEPTED, ""
        # ArduCopter checks a mode's needs only when armed (set_mode: ignore_checks while disarmed;
        # the arming checks refuse later)
        if self.needs_position(mode) and not self.position_ok and (self.armed or not self.is_arducopter):
            self._refusal_text(f"Mode change to {mode} failed: requires position", mode, tell)
            return self._reject(), "no position estimate"
        if not self.is_arducopter and mode == self.p.follow_mode and not self.stream_alive(now_s):
            self._refusal_text("", mode, tell)
            return TEMPORARILY_REJECTED, "no offboard setpoint stream"
        if not self.is_arducopter and mode == self.p.takeoff_mode and not self.armed:
            return TEMPORARILY_REJECTED, "takeoff needs an armed vehicle"
        self.enter_mode(mode, now_s)
        return ACCEPTED, ""

    def _refusal_text(self, arducopter_text: str, mode: str, tell: bool) -> None:
        if self.is_arducopter:
            self._say(SEVERITY_WARNING, arducopter_text)
        elif tell:
            self._say(SEVERITY_CRITICAL, f"Switching to {mode} is currently not possible")

    def enter_mode(self, mode: str, now_s: float) -> None:
        old = self.mode
        self.mode = mode
        log.info("%s: mode %s -> %s at %.2f s", self.p.name, old, mode, now_s)
        if mode == self.p.follow_mode:
            self._last_setpoint_s = None
            if not self.is_arducopter and self._px4_latest is not None:
                self._fly(self._px4_latest, now_s)
            else:
                self.hold_here()  # ArduCopter GUIDED starts by stopping
        elif mode == self.p.land_mode:
            self.task = "land"
            self._hold_pos = None
        elif mode == self.p.rtl_mode:
            self.task = "rtl"
            self._rtl_phase = "climb"
        elif mode == self.p.takeoff_mode and self.model.on_ground:
            self._begin_takeoff(self.params["MIS_TAKEOFF_ALT"])  # climbs once armed
        else:
            self.hold_here()

    # ----------------------------------------------------------------- arming
    def arm(self, now_s: float, force: bool = False) -> tuple[int, str]:
        if self.armed:
            return ACCEPTED, ""
        if not force:
            reason = ""
            if self.mode in self.p.not_armable:
                reason = f"mode {self.mode} not armable"
            elif not self.position_ok:
                reason = "no position estimate"
            elif not self.is_arducopter and self.mode == self.p.follow_mode and not self.stream_alive(now_s):
                reason = "offboard setpoint stream missing"
            if reason:
                self._say(
                    SEVERITY_CRITICAL, f"{'PreArm' if self.is_arducopter else 'Arming denied'}: {reason}"
                )
                return self._reject(), reason
        self.armed = True
        self._ground_since_s = now_s
        self._flown = False
        self.home_ned_m = (float(self.model.pos[0]), float(self.model.pos[1]), 0.0)
        self._say(SEVERITY_INFO, "Arming motors" if self.is_arducopter else "Armed by external command")
        return ACCEPTED, ""

    def disarm(self, now_s: float, force: bool = False) -> tuple[int, str]:
        if not self.armed:
            return ACCEPTED, ""
        if not self.model.on_ground and not force:
            return self._reject(), "vehicle is flying"
        self.armed = False
        self._ground_since_s = None
        self.hold_here()
        self._say(SEVERITY_INFO, "Disarming motors" if self.is_arducopter else "Disarmed")
        return ACCEPTED, ""

    # ----------------------------------------------------------------- takeoff / land
    def _begin_takeoff(self, alt_m: float) -> None:
        self.task = "takeoff"
        self._takeoff_alt_m = alt_m
        self._hold_pos = (float(self.model.pos[0]), float(self.model.pos[1]), -alt_m)
        self._hold_yaw = self.model.yaw

    def takeoff(self, param7: float, now_s: float, home_amsl_m: float) -> tuple[int, str]:
        """MAV_CMD_NAV_TAKEOFF: ArduCopter needs GUIDED + armed and takes param7 as relative metres;
        PX4 needs an armed vehicle and takes param7 as AMSL metres (NaN = MIS_TAKEOFF_ALT)."""
        if not self.armed:
            return self._reject(), "not armed"
        if not self.model.on_ground:
            return self._reject(), "already flying"
        if self.is_arducopter:
            if self.mode != "GUIDED":
                return FAILED, "takeoff needs GUIDED"
            if not (math.isfinite(param7) and param7 > 0.0):
                return FAILED, f"bad takeoff altitude {param7}"
            self._begin_takeoff(param7)
            return ACCEPTED, ""
        alt_m = param7 - home_amsl_m if math.isfinite(param7) else self.params["MIS_TAKEOFF_ALT"]
        if alt_m <= 0.0:
            return DENIED, f"takeoff altitude {alt_m:.1f} m above home is not positive"
        self.mode = self.p.takeoff_mode or self.mode
        self._begin_takeoff(alt_m)
        return ACCEPTED, ""

    # ----------------------------------------------------------------- setpoints
    def on_setpoint(self, fields: dict[str, Any], now_s: float) -> str:
        """Handle one SET_POSITION_TARGET_LOCAL_NED; returns what was done with it."""
        offset = self.p.home_down_m  # the model's z is relative to home; the wire's local frame is not
        if offset and int(fields["coordinate_frame"]) == FRAME_LOCAL_NED:
            fields = {**fields, "z": float(fields["z"]) - offset}
        decision = decode_setpoint(
            self.p,
            fields,
            (float(self.model.pos[0]), float(self.model.pos[1]), float(self.model.pos[2])),
            self.model.yaw,
            face_travel_default=self.params.get("WP_YAW_BEHAVIOR", 0.0) != 0.0,
            roll_pitch_rad=(self.model.roll, self.model.pitch),
        )
        if decision.notice:
            self._say(SEVERITY_CRITICAL, decision.notice)
        if decision.proof_of_life and not self.is_arducopter:
            self._stream_s.append(now_s)
            self._px4_latest = decision.guidance
        if not self.is_arducopter and decision.guidance is None:
            return f"ignored: {decision.reason}"  # dropped by the MAVLink receiver, in any mode
        if not self.in_follow_mode:
            return f"ignored: mode {self.mode}"
        if decision.stop:
            self.hold_here()
            # silently, as ArduCopter does (mode_guided.init): nothing on the link says why
            log.info("%s: guided target rejected (%s): stopping", self.p.name, decision.reason)
            return f"stopped: {decision.reason}"
        if decision.guidance is None:
            return f"ignored: {decision.reason}"
        if self.model.on_ground and self.is_arducopter:
            return "ignored: landed (take off first)"
        self._fly(decision.guidance, now_s, decision.kind)
        return "flown" if not decision.reason else f"flown: {decision.reason}"

    def _fly(self, guidance: Guidance, now_s: float, kind: str = "") -> None:
        self.task = "velocity"
        self._guidance = guidance
        self._kind = kind
        self._last_setpoint_s = now_s
        self.setpoints_flown += 1

    # ----------------------------------------------------------------- tick
    def tick(self, now_s: float) -> Guidance:
        """Apply timeouts and task progress at ``now_s``; return what the airframe should do."""
        dt = 0.0 if self._last_tick_s is None else max(0.0, now_s - self._last_tick_s)
        self._last_tick_s = now_s
        self._advance_target(dt)
        self._timeouts(now_s)
        self._nav_failsafe_check(now_s)
        self._progress(now_s)
        return self._current_guidance()

    def _advance_target(self, dt: float) -> None:
        """ArduCopter's pos/vel/accel target moves on with its velocity (AC_PosControl shaping)."""
        g = self._guidance
        if self.task != "velocity" or self._kind != KIND_POSVELACCEL or dt <= 0.0:
            return
        pos = tuple(p + v * dt for p, v in zip(g.position_ned_m, g.velocity_ned_m_s, strict=True))
        self._guidance = replace(g, position_ned_m=(pos[0], pos[1], pos[2]))

    def _timeouts(self, now_s: float) -> None:
        if self.in_follow_mode and self.task == "velocity" and self._last_setpoint_s is not None:
            if self.is_arducopter:
                # position-only (waypoint) targets never time out; pos/vel/accel targets lose their
                # velocity and acceleration and go to the position; vel/accel targets stop
                late = now_s - self._last_setpoint_s > self.params["GUID_TIMEOUT"]
                if late and self._kind != KIND_POS:
                    # silently, as ArduCopter does: the daemon must see the stop in telemetry
                    log.info("%s: guided target timed out (GUID_TIMEOUT): stopping", self.p.name)
                    if self._kind == KIND_POSVELACCEL:
                        self._guidance = replace(
                            self._guidance,
                            velocity_ned_m_s=(0.0, 0.0, 0.0),
                            acceleration_ned_m_s2=NAN3,
                            yaw_rate_rad_s=None,
                        )
                        self._kind = KIND_POS
                    else:
                        self.hold_here()
            elif self._stream_s and now_s - self._stream_s[-1] > self.params["COM_OF_LOSS_T"]:
                self._offboard_failsafe(now_s)
        # ArduCopter: auto-disarm only while idling (not taking off or flying a guided target);
        # PX4, whatever the mode or task: COM_DISARM_PRFLT from arming while it has not flown,
        # COM_DISARM_LAND from touchdown once it has (the land detector's "landed", any mode)
        if self.armed and not self.model.on_ground:
            self._flown = True
        idling = self.task not in ("takeoff", "velocity") or not self.is_arducopter
        if self.armed and self.model.on_ground and idling:
            if self._ground_since_s is None:
                self._ground_since_s = now_s
            if self.is_arducopter:
                delay = self.params["DISARM_DELAY"]
            else:
                delay = self.params["COM_DISARM_LAND" if self._flown else "COM_DISARM_PRFLT"]
            if delay > 0 and now_s - self._ground_since_s > delay:
                self.armed = False
                self._ground_since_s = None
                self.hold_here()
                self._say(
                    SEVERITY_INFO,
                    "Auto disarmed: no takeoff"
                    if self.is_arducopter
                    else "Disarmed by landing"
                    if self._flown
                    else "Disarmed by auto preflight disarming",
                )
        elif not self.model.on_ground:
            self._ground_since_s = None

    def _nav_failsafe_check(self, now_s: float) -> None:
        """ArduCopter's EKF failsafe (FS_EKF_ACTION) and PX4's loss of the local position estimate."""
        lost = self._position_lost_s
        if lost is None or self._nav_failsafe or now_s - lost < NAV_FAILSAFE_DELAY_S:
            return
        if not self.armed:
            return  # both only act on an armed vehicle (the check runs again once armed)
        self._nav_failsafe = True
        if self.is_arducopter:
            self._say(SEVERITY_CRITICAL, "EKF variance")
            action = int(self.params.get("FS_EKF_ACTION", 1))
            if not self.needs_position(self.mode) and action != FS_EKF_ACTION_LAND_EVEN_STABILIZE:
                return
            if self.mode == self.p.land_mode:
                return  # already landing (without GPS from now on)
            target = "ALT_HOLD" if action == FS_EKF_ACTION_ALTHOLD else self.p.land_mode
            self._say(SEVERITY_CRITICAL, f"EKF Failsafe: changed to {target} mode")
            self.enter_mode(target, now_s)
            return
        if not self.needs_position(self.mode) or self.mode == self.p.land_mode:
            return
        # OFFBOARD velocity control needs a valid local velocity: offboard_control_signal_lost
        target = self._obl_target() if self.mode == self.p.follow_mode else self.p.land_mode
        if target == "POSCTL":
            target = "ALTCTL"
        elif self.needs_position(target):
            target = self.p.land_mode  # Hold, Return and Land need a position: PX4 descends
        self._say(SEVERITY_CRITICAL, f"Failsafe activated: no local position, switching to {target}")
        self.enter_mode(target, now_s)

    def _obl_target(self) -> str:
        """COM_OBL_RC_ACT's mode: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, else Hold.
        The first three fly on the pilot's sticks: without RC (``manual_control`` False, a vehicle
        flown from a companion and a GCS) PX4 carries out NAV_RCL_ACT instead (1.17 on,
        Failsafe::checkModeFallback's manualControlLossFallbackAction): 1 Hold, 2 Return (its
        default, so a stock PX4 returns home), 3 Land, 7 Hold (1.18's Hold by mode switch). The
        others (no action, terminate, lockdown) are not modelled: Hold."""
        action = int(self.params["COM_OBL_RC_ACT"])
        manual = {0: "POSCTL", 1: "ALTCTL", 2: "MANUAL"}.get(action)
        if manual is not None:
            if self.p.manual_control:
                return manual
            rc_loss = int(self.params["NAV_RCL_ACT"])
            return {2: self.p.rtl_mode, 3: self.p.land_mode}.get(rc_loss, self.p.hold_mode)
        return {3: self.p.rtl_mode, 4: self.p.land_mode}.get(action, self.p.hold_mode)

    def _offboard_failsafe(self, now_s: float) -> None:
        target = self._obl_target()
        self._say(SEVERITY_CRITICAL, f"Failsafe: offboard setpoints lost, switching to {target}")
        self.enter_mode(target, now_s)

    def _progress(self, now_s: float) -> None:
        m = self.model
        if self.task == "hold" and self._hold_pos is None and np.linalg.norm(m.vel) < HOLD_CAPTURE_SPEED_M_S:
            self._hold_pos = (float(m.pos[0]), float(m.pos[1]), float(m.pos[2]))
        elif self.task == "takeoff" and -m.pos[2] >= self._takeoff_alt_m - 0.1:
            if self.is_arducopter:
                self.hold_here()
            else:
                self.enter_mode(self.p.hold_mode, now_s)
        elif self.task == "land" and m.on_ground and self.armed and self.is_arducopter:
            # ArduCopter's LAND disarms once its land detector says landed (LAND_DETECTOR_TRIGGER_SEC,
            # 1 s on the ground at rest); PX4's waits COM_DISARM_LAND after touchdown, as any mode
            if np.linalg.norm(m.vel) >= 0.05 or self._ground_since_s is None:
                self._ground_since_s = now_s
            elif now_s - self._ground_since_s >= ARDUCOPTER_LAND_DETECT_S:
                self.armed = False
                self._ground_since_s = None
                self._say(SEVERITY_INFO, "Landed: disarmed")
        elif self.task == "rtl":
            self._rtl_progress()

    def _rtl_progress(self) -> None:
        m = self.model
        rtl_alt_m = self.params["RTL_ALT"] / 100.0 if self.is_arducopter else self.params["RTL_RETURN_ALT"]
        if self._rtl_phase == "climb" and -m.pos[2] >= min(rtl_alt_m, 100.0) - 0.3:
            self._rtl_phase = "return"
        elif self._rtl_phase == "return":
            d = math.hypot(m.pos[0] - self.home_ned_m[0], m.pos[1] - self.home_ned_m[1])
            if d < 0.5 and np.linalg.norm(m.vel) < 0.5:
                self.task = "land"
                self._hold_pos = (self.home_ned_m[0], self.home_ned_m[1], math.nan)

    def _current_guidance(self) -> Guidance:
        m = self.model
        if self.task == "velocity":
            return self._guidance
        if self.task == "hold":
            if self._hold_pos is None:
                return Guidance(yaw_rad=self._hold_yaw)  # brake first, then hold where it stopped
            return Guidance(position_ned_m=self._hold_pos, yaw_rad=self._hold_yaw)
        if self.task == "takeoff":
            return Guidance(position_ned_m=self._hold_pos or (math.nan,) * 3, yaw_rad=self._hold_yaw)
        if self.task == "land":
            if self._hold_pos is None:
                self._hold_pos = (float(m.pos[0]), float(m.pos[1]), math.nan)
            return Guidance(
                velocity_ned_m_s=(0.0, 0.0, 50.0),  # clamped to the landing speed
                position_ned_m=(self._hold_pos[0], self._hold_pos[1], math.nan),
                yaw_rad=self._hold_yaw,
            )
        if self.task == "rtl":
            rtl_alt_m = (
                self.params["RTL_ALT"] / 100.0 if self.is_arducopter else self.params["RTL_RETURN_ALT"]
            )
            z = -max(rtl_alt_m, -float(m.pos[2]))
            if self._rtl_phase == "climb":
                return Guidance(position_ned_m=(float(m.pos[0]), float(m.pos[1]), z), yaw_rad=m.yaw)
            return Guidance(position_ned_m=(self.home_ned_m[0], self.home_ned_m[1], z), face_travel=True)
        return Guidance()
