"""The link interface the daemon talks to, and the vehicle telemetry it gets back."""

from __future__ import annotations

import logging
import math
import os
import threading
from collections import deque
from dataclasses import dataclass, replace
from typing import Protocol

from companion.clock import Clock

log = logging.getLogger(__name__)

FOLLOW_MODES = {"ardupilot": "GUIDED", "px4": "OFFBOARD"}


MAV_CMD_DO_SET_MODE = 176


def addressed_to(target_system: int, target_component: int, sysid: int, compid: int) -> bool:
    """Whether a reply's MAVLink 2 target fields name us (0: not filled in, as MAVLink 1 has none)."""
    return target_system in (0, sysid) and target_component in (0, compid)


def statustext(text: str | bytes) -> str:
    """A STATUSTEXT's text (bytes or str from the decoders, NUL-padded to 50)."""
    raw = text.decode("utf-8", "replace") if isinstance(text, bytes) else str(text)
    return raw.split("\0", 1)[0].strip()


# The worst STATUSTEXT severity read as a possible refusal reason: ArduPilot's "Mode change to X
# failed: ..." is a WARNING, PX4's "Switching to mode ... not possible" a CRITICAL; the INFO chatter
# around a request (ArduPilot's "No ap_message for mavlink id (N)" answering our stream requests) is not.
REASON_SEVERITY_MAX = 4  # MAV_SEVERITY_WARNING


def is_reason_text(severity: int) -> bool:
    """Whether a STATUSTEXT of ``severity`` may say why the vehicle refused a request."""
    return 0 <= severity <= REASON_SEVERITY_MAX


def follow_mode_params(autopilot: str) -> tuple[float, float]:
    """MAV_CMD_DO_SET_MODE's param1 and param2 asking for the follow mode: the custom-mode flag,
    then PX4's main mode OFFBOARD (6) or ArduCopter's GUIDED (4)."""
    return 1.0, 6.0 if autopilot == "px4" else 4.0


# PX4's Hold: main mode AUTO (4), sub-mode LOITER (3), with the custom-mode flag
PX4_HOLD_MODE_PARAMS = (1.0, 4.0, 3.0)


# SET_POSITION_TARGET_LOCAL_NED as both backends send it: MAV_FRAME_BODY_NED, velocity + yaw rate used
FRAME_BODY_NED = 8
MASK_VELOCITY_YAW_RATE = 1479
HEIGHT_MAX_AGE_S = 1.0  # an older height is unknown, as an older velocity is (the daemon's rule)

# how fast the vehicle-to-our-clock offset may rise (vehicle clock slower than ours): above the
# drift of two crystals (±50 ppm each), far below a delay that would hide in it
CLOCK_DRIFT_PPM = 200.0
# A faster drift is measured: the smallest delay of each DRIFT_WINDOW_S window rising from one
# window to the next twice in a row, each time by more than jitter moves it (DRIFT_STEP_S): a
# simulator below real time, NTP slewing ours
DRIFT_WINDOW_S = 5.0
DRIFT_STEP_S = 0.001
DRIFT_MAX = 0.2  # a clock 20 % slower than ours: faster than any drift, a time base gone wrong
REORDER_WINDOW_MS = 1000  # an older timed sample within this is a late copy; beyond, a clock restart


SERIAL_APPEAR_POLL_S = 0.5  # how often a serial device not there yet is looked for at start


def wait_for_device(path: str, wait_s: float, clock: Clock, stop: threading.Event | None = None) -> None:
    """A serial device not there yet (a USB flight controller still powering up, enumerating) is
    waited for as long as a silent vehicle is (``wait_s``, or until ``stop`` is set): it failed at
    once, and a service restarting every few seconds hit systemd's start limit within two minutes
    and stayed down."""
    if os.path.exists(path):
        return
    log.warning("serial device %s not there: waiting up to %.0f s", path, wait_s)
    stop = stop or threading.Event()
    deadline = clock.now_s() + wait_s
    while not os.path.exists(path) and clock.now_s() < deadline and not stop.is_set():
        stop.wait(SERIAL_APPEAR_POLL_S)


class VehicleClock:
    """Our clock at the vehicle's ``time_boot_ms``: receive time minus the smallest delay seen.

    The offset is the running minimum of (receive time - vehicle time), which removes link and
    scheduling delay, allowed to rise by :data:`CLOCK_DRIFT_PPM` of the time since: a vehicle
    clock slower than ours (a crystal's tolerance, NTP slewing ours) otherwise left it behind,
    50 ppm lagged 150 ms after 51 min, and frames were rejected as "attitude too old". A faster
    drift is measured from the smallest delay of successive windows and followed (a SITL at a
    real-time factor of 0.95 had lagged up to a second, and 82 % of frames were refused). A
    vehicle reboot (time going back by seconds) restarts it, and :meth:`take_reboot` says so once
    (a rebooted vehicle is back at its default stream rates: the link asks for its streams again).
    """

    def __init__(self) -> None:
        self._offset_s: float | None = None  # our clock minus the vehicle's time_boot
        self._aged_s = 0.0  # our time when the offset last rose by the drift allowance
        self._outliers = 0
        self._newest_ms = -1  # the newest time_boot_ms the offset has seen
        # our time, and the lag, at the first of the current run of lagging samples
        self._outliers_since_s, self._outliers_first_lag_s = 0.0, 0.0
        self.rebooted = False
        self._drift_per_s = CLOCK_DRIFT_PPM * 1e-6  # how fast the offset may rise now
        self._window_start_s: float | None = None
        self._window_min_s = math.inf  # the smallest (receive - vehicle time) of this window
        self._window_min_at_s = 0.0  # and when it came
        self._window_mins: deque[tuple[float, float]] = deque(maxlen=3)  # (when, smallest) of the last

    def take_reboot(self) -> bool:
        """Whether the vehicle restarted since last asked (logged as the streams' reason)."""
        if not self.rebooted:
            return False
        self.rebooted = False
        log.warning("vehicle restarted: requesting the telemetry streams again")
        return True

    def _measure_drift(self, diff: float, now_s: float) -> None:
        """Follow a vehicle clock that falls behind ours faster than the allowance: three windows
        whose smallest delays rise in turn, by more than jitter, give the rate; the offset then
        rises at it, from the newest window's smallest delay. A single step (a link that got
        slower and stays so) rises once, not in turn: it is not followed."""
        if self._window_start_s is None:
            self._window_start_s = now_s
        if diff < self._window_min_s:
            self._window_min_s, self._window_min_at_s = diff, now_s
        if now_s - self._window_start_s < DRIFT_WINDOW_S:
            return
        self._window_mins.append((self._window_min_at_s, self._window_min_s))
        self._window_start_s, self._window_min_s = now_s, math.inf
        rising = False
        if len(self._window_mins) == 3:
            (t0, m0), (_, m1), (t2, m2) = self._window_mins
            rising = m1 - m0 > DRIFT_STEP_S and m2 - m1 > DRIFT_STEP_S
        if rising and t2 > t0:
            self._drift_per_s = min(max((m2 - m0) / (t2 - t0), CLOCK_DRIFT_PPM * 1e-6), DRIFT_MAX)
            caught_up = m2 + self._drift_per_s * (now_s - t2)  # the newest smallest, risen since
            if self._offset_s is not None and self._offset_s < caught_up:
                self._offset_s = caught_up
        else:
            self._drift_per_s = CLOCK_DRIFT_PPM * 1e-6

    def to_local_s(self, time_boot_ms: int, now_s: float) -> float:
        diff = now_s - time_boot_ms / 1000.0
        if self._offset_s is not None:
            self._offset_s += self._drift_per_s * max(now_s - self._aged_s, 0.0)
        self._aged_s = now_s
        self._measure_drift(diff, now_s)
        if self._offset_s is None or diff < self._offset_s:
            self._offset_s = diff
            self._outliers = 0
        elif diff - self._offset_s > 1.0:
            # Re-synced on a clock that went back (a reboot), or on a lag that lasts over a second
            # of ours (a vehicle clock slower than the drift allowance, a simulator below real
            # time). A burst of messages only late (our receive thread stalled) comes within
            # milliseconds and keeps the offset: they map into the past, where they belong.
            if self._outliers == 0:
                self._outliers_since_s, self._outliers_first_lag_s = now_s, diff
            self._outliers += 1
            went_back = time_boot_ms < self._newest_ms - 1000
            # a lag that keeps (a slow clock), not one that shrinks (a backlog draining)
            lagging = now_s - self._outliers_since_s > 1.0 and diff >= self._outliers_first_lag_s
            if self._outliers >= 5 and (went_back or lagging):
                if went_back:
                    log.warning("vehicle clock jumped (reboot?): re-syncing")
                    self.rebooted = True
                else:
                    log.info("vehicle clock %.1f s behind ours: re-syncing", diff - self._offset_s)
                self._offset_s = diff
                self._outliers = 0
                self._newest_ms = time_boot_ms
                if went_back:  # the drift measured before is not this clock's
                    self._window_mins.clear()
                    self._drift_per_s = CLOCK_DRIFT_PPM * 1e-6
        else:
            self._outliers = 0
        self._newest_ms = max(self._newest_ms, time_boot_ms)
        return min(now_s, time_boot_ms / 1000.0 + self._offset_s)


class SampleOrder:
    """Drops a timed sample no newer than one already taken of its kind: a copy that came by a
    slower route (serial and a router both carry the vehicle), or reordered. It overwrote the newer
    attitude, velocity and height. A step back of more than :data:`REORDER_WINDOW_MS` is the
    vehicle's clock restarting (a reboot, the 49.7-day wrap): taken."""

    def __init__(self) -> None:
        self._newest_ms: dict[object, int] = {}

    def superseded(self, kind: object, time_boot_ms: int) -> bool:
        newest = self._newest_ms.get(kind)
        if newest is not None and newest - REORDER_WINDOW_MS <= time_boot_ms <= newest:
            return True
        self._newest_ms[kind] = time_boot_ms
        return False


# The autopilot's own verdict on its position estimate: ArduPilot's EKF_STATUS_REPORT (193) and
# PX4's ESTIMATOR_STATUS (230) carry the same low flag bits (EKF_STATUS_FLAGS, ESTIMATOR_STATUS_FLAGS).
ESTIMATE_MESSAGES = {"ardupilot": 193, "px4": 230}
ESTIMATE_VELOCITY_HORIZ = 2
ESTIMATE_POS_HORIZ_REL = 8
ESTIMATE_POS_HORIZ_ABS = 16
ESTIMATE_CONST_POS_MODE = 128  # no position at all: the estimator holds a constant one
# No report says nothing: a vehicle that never sends one flies as before. A bad verdict stands until
# a good report, however old: a report stream that stops after one must not bring the steering back.
# Bad reports in a row before the estimate counts as lost: one flicker (PX4 clears its solution
# flags on any momentary fault, accelerometer clipping included) must not brake the vehicle.
ESTIMATE_BAD_REPORTS = 2
ESTIMATE_COPY_S = 0.04  # reports closer together than this are one report twice (10 Hz asked for)
ESTIMATE_COPY_MAX_S = 0.5  # an estimator report's copy comes this soon (a sequence number wraps)


class EstimateReportCopies:
    """Tells the last estimator report again (by a second route: serial and a router) from a new
    one, for :meth:`Telemetry.with_estimate_report`'s ``copy``. PX4's ESTIMATOR_STATUS carries its
    time, which every route keeps: a new time is a new report, however soon. ArduPilot's report
    carries none, but a copy forwarded from one port has that port's sequence number (from another
    port it has another, or the link has none to give: then arrival time tells, None). Shared by
    both links: the MAVSDK one had left PX4's to arrival time, and at 50 Hz took every bad report
    for a copy (the fault never counted two)."""

    def __init__(self) -> None:
        self._header: tuple[int, int | None, int] | None = None
        self._t_s = -math.inf

    def copy(self, msg_id: int, stamp: int | None, flags: int, now_s: float, *, stamped: bool) -> bool | None:
        """``stamp``: PX4's ``time_usec`` (``stamped``), or ArduPilot's sequence number if known."""
        header = (msg_id, stamp, flags)
        same = stamp is not None and header == self._header and now_s - self._t_s < ESTIMATE_COPY_MAX_S
        self._header, self._t_s = header, now_s
        if stamped:
            return same
        return True if same else None


def estimate_fault(flags: int) -> str:
    """Why an estimate with these flags cannot fly velocity setpoints ('' when it can): the
    body-frame velocity commands need the horizontal velocity and a horizontal position (relative
    will do, as with optical flow) to be held."""
    if flags & ESTIMATE_CONST_POS_MODE:
        return "constant-position mode"
    if not flags & ESTIMATE_VELOCITY_HORIZ:
        return "no horizontal velocity"
    if not flags & (ESTIMATE_POS_HORIZ_REL | ESTIMATE_POS_HORIZ_ABS):
        return "no horizontal position"
    return ""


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
    attitude_t_s: float = math.nan
    north_m: float = math.nan
    east_m: float = math.nan
    down_m: float = math.nan
    vn_m_s: float = math.nan
    ve_m_s: float = math.nan
    vd_m_s: float = math.nan
    position_t_s: float = math.nan
    # height above ground, one value and receive time per source: ``height_agl`` picks one
    rangefinder_height_m: float = math.nan  # downward DISTANCE_SENSOR in range, tilt-corrected
    rangefinder_t_s: float = math.nan
    relative_alt_m: float = math.nan  # GLOBAL_POSITION_INT.relative_alt: above home
    relative_alt_t_s: float = math.nan
    local_height_m: float = math.nan  # -LOCAL_POSITION_NED.z, from home's z when the vehicle sent it
    local_height_t_s: float = math.nan
    # rangefinder height less relative altitude when both were last read together: the ground's
    # height below home there, carried over to the above-home sources while the rangefinder is out
    terrain_offset_m: float = math.nan
    # a multirotor or helicopter (heartbeat MAV_TYPE): only these fly our body-frame velocity
    # setpoints in GUIDED/OFFBOARD; "GUIDED" on a plane or rover is not a follow mode for us
    multirotor: bool = True
    # the vehicle's answer to our last mode request (COMMAND_ACK of DO_SET_MODE; -1 none yet) and
    # its last STATUSTEXT of WARNING or worse (why it refused, often: REASON_SEVERITY_MAX)
    mode_ack_result: int = -1
    mode_ack_t_s: float = math.nan
    vehicle_text: str = ""
    vehicle_text_t_s: float = math.nan
    # the flags of the autopilot's last estimator report (ESTIMATE_MESSAGES; -1 none yet), and how
    # many reports in a row up to it said the estimate cannot be flown on
    estimate_flags: int = -1
    estimate_t_s: float = math.nan
    estimate_bad_reports: int = 0

    @property
    def in_follow_mode(self) -> bool:
        return self.multirotor and FOLLOW_MODES.get(self.autopilot) == self.mode

    @property
    def position_estimate_fault(self) -> str:
        """Why the vehicle's own position estimate cannot be flown on now: ``ESTIMATE_BAD_REPORTS``
        bad reports in a row, however old the last ('' when it can be, or nothing says otherwise)."""
        if self.estimate_bad_reports < ESTIMATE_BAD_REPORTS:
            return ""
        return f"vehicle estimate: {estimate_fault(self.estimate_flags)}"

    def with_estimate_report(self, flags: int, now_s: float, copy: bool | None = None) -> Telemetry:
        """This telemetry after an estimator report with ``flags``, received at ``now_s``; ``copy``:
        whether it is the last report again, by a second route (serial and a router), where the
        link can tell (PX4's report time); None: one within ESTIMATE_COPY_S is taken for a copy
        (at a rate over 25 Hz, which another client may ask for, every report is then)."""
        bad = self.estimate_bad_reports + 1 if estimate_fault(flags) else 0
        if copy is None:
            copy = now_s - self.estimate_t_s < ESTIMATE_COPY_S  # the reports have no timestamp
        if bad > 1 and copy:
            bad -= 1
        return replace(self, estimate_flags=flags, estimate_t_s=now_s, estimate_bad_reports=bad)

    def height_agl(self, now_s: float) -> float | None:
        """Height above ground from the first fresh source, None when none is.

        A rangefinder sees the terrain actually below; relative altitude is above home, with the
        autopilot's baro/GPS fusion; local z is the fallback for vehicles that send neither. Out of
        the rangefinder's range (or its readings invalid), the above-home sources are corrected by
        the terrain offset last seen with it: over ground 5 m above home the switch read 5 m too
        high, and the height hold descended to 3 m above the ground.
        """
        if _fresh(self.rangefinder_height_m, self.rangefinder_t_s, now_s):
            return self.rangefinder_height_m
        above_home = self.above_home_m(now_s)
        if above_home is None:
            return None
        return above_home + (self.terrain_offset_m if math.isfinite(self.terrain_offset_m) else 0.0)

    def above_home_m(self, now_s: float) -> float | None:
        """Height above home from the first fresh source (relative altitude, then local z)."""
        for value, t_s in (
            (self.relative_alt_m, self.relative_alt_t_s),
            (self.local_height_m, self.local_height_t_s),
        ):
            if _fresh(value, t_s, now_s):
                return value
        return None


def _fresh(value: float, t_s: float, now_s: float) -> bool:
    return math.isfinite(value) and math.isfinite(t_s) and now_s - t_s <= HEIGHT_MAX_AGE_S


def local_position_fields(
    x: float,
    y: float,
    z: float,
    vx: float,
    vy: float,
    vz: float,
    t_s: float,
    home_down_m: float,
    now_s: float,
) -> dict[str, float]:
    """Telemetry fields of a LOCAL_POSITION_NED (``t_s``: when it was measured, on our clock; its
    local height above home's local z), as both backends read it."""
    return {
        "north_m": x,
        "east_m": y,
        "down_m": z,
        "vn_m_s": vx,
        "ve_m_s": vy,
        "vd_m_s": vz,
        "position_t_s": t_s,
        "local_height_m": home_down_m - z,
        "local_height_t_s": now_s,
    }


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

    def request_px4_hold(self) -> None:
        """Ask PX4 for Hold (AUTO.LOITER), as MAVSDK's ``offboard.stop()`` does: left in OFFBOARD
        without a stream, it runs its offboard-loss failsafe (``COM_OBL_RC_ACT``, Land at worst)."""

    def close(self) -> None: ...
