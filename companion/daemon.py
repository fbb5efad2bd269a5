"""The daemon loop: newest frame -> tracker -> control -> latest setpoint, and a 20 Hz setpoint streamer.

Threads: capture (one-slot mailbox), this main loop, the streamer (which is also the watchdog for the
vehicle link and for stale setpoints), the link's receive thread and the operator endpoint. Every way
out of commanding -- target loss, link loss, pilot mode change, a signal, an error -- ends in explicit
zero-velocity setpoints (none to a vehicle that disarmed while engaging). A target is selected only
on an armed vehicle, and a selection the vehicle does not follow within ``engage_limit_s`` expires.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import cv2

from companion.camera_component import (
    STATUS_ACTIVE,
    STATUS_COASTING,
    STATUS_ERROR,
    STATUS_IDLE,
    TrackingStatus,
)
from companion.clock import Clock
from companion.frames import Frame, Mailbox
from companion.link.base import Link, Telemetry
from companion.logs import JsonlLog, VideoLog, draw_grid
from companion.operator import (
    ACCEPTED,
    DENIED,
    FAILED,
    TEMPORARILY_REJECTED,
    Action,
    ActionKind,
    NormBox,
)
from companion.security.vision import Pose, VisionGuard
from companion.trackers import FrameTracker, result_is_sane
from control.types import AttitudeSample, FollowState, Setpoint, TargetObservation, VehicleState
from tracker.types import Box

log = logging.getLogger(__name__)


# COMMAND_ACK results refusing a mode request. DENIED and UNSUPPORTED are final (MAVLink: do not
# retry); FAILED is how ArduCopter refuses a mode it cannot enter yet (no position estimate), so it
# is retried like a temporary rejection, and named when the daemon gives up.
MODE_REFUSED = {2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED"}
MODE_REFUSED_FINAL = frozenset({2, 3})
HOLD_REFUSED = {TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED", **MODE_REFUSED}
# Modes the autopilot flies itself home or down in (ArduCopter's and PX4's names as decoded), and
# PX4's take-off: a selection then would switch the vehicle out of them into the follow mode.
RETURN_OR_LAND_MODES = frozenset({"RTL", "SMART_RTL", "AUTO_RTL", "LAND", "RTGS", "PRECLAND"})
TAKEOFF_MODES = frozenset({"TAKEOFF", "VTOL_TAKEOFF"})
VEHICLE_TEXT_WINDOW_S = 2.0  # a STATUSTEXT this close to the request is taken as its reason
# After we ask PX4 for Hold, its heartbeats may show OFFBOARD for this long: a new selection waits
# it out before it reads the mode (else it "follows" for a moment, then sees the vehicle leave).
HAND_BACK_SETTLE_S = 2.0
# After a stop PX4 may be in OFFBOARD (or about to show it: our request granted, no heartbeat since):
# for this long zeros go on streaming, so that its offboard-loss failsafe (COM_OF_LOSS_T, 0.5-1 s)
# does not act, and Hold is asked for, again every HAND_BACK_RETRY_S while unanswered, until a
# heartbeat after the answer shows it out of OFFBOARD.
HAND_BACK_WINDOW_S = 3.0
HAND_BACK_RETRY_S = 0.5
HAND_BACK_PENDING = "?"  # engage_mode of a selection made while a Hold request settles
# At shutdown, zeros go on at most this long after the stop burst while our OFFBOARD request is
# unanswered (then Hold is asked for if it was granted); within systemd's TimeoutStopSec (10 s).
EXIT_ANSWER_WAIT_S = 3.0


def _mode_refusal(tel: Telemetry, requested_s: float) -> tuple[str, bool]:
    """Why the vehicle refused our last mode request ("" when it did not, or has not answered),
    and whether the refusal is final."""
    if not (math.isfinite(requested_s) and tel.mode_ack_t_s >= requested_s):
        return "", False
    name = MODE_REFUSED.get(tel.mode_ack_result)
    if name is None:
        return "", False
    text = tel.vehicle_text if abs(tel.vehicle_text_t_s - requested_s) <= VEHICLE_TEXT_WINDOW_S else ""
    why = f"vehicle refused the follow mode ({name})" + (f": {text}" if text else "")
    return why, tel.mode_ack_result in MODE_REFUSED_FINAL


class Offboard(enum.Enum):
    """What the daemon knows of a PX4's OFFBOARD after it stopped commanding it."""

    YES = "in it, or granted with no heartbeat since"
    UNSURE = "our request not yet answered"
    NO = "out of it"


class DaemonState(enum.StrEnum):
    IDLE = "idle"  # no target selected; nothing commanded
    ENGAGING = "engaging"  # selected; waiting (at most engage_limit_s) for GUIDED/OFFBOARD (PX4: zeros)
    FOLLOWING = "following"  # in the follow mode, streaming the control setpoints
    PILOT = "pilot"  # the pilot left the follow mode: we stopped commanding until a new selection
    LINK_LOST = "link_lost"  # vehicle heartbeat lost: we stopped commanding until a new selection
    STOPPED = "stopped"


COMMANDING_STATES = frozenset({DaemonState.ENGAGING, DaemonState.FOLLOWING})


class Controller(Protocol):
    """What the daemon needs of ``control.FollowController``."""

    def update(
        self, observation: TargetObservation | None, vehicle: VehicleState | None, now_s: float
    ) -> Setpoint: ...

    def reset(self) -> None: ...

    def zero_sent(self, seconds: float = math.inf, vertical: bool = True) -> None: ...

    def operator_confirm(self) -> None: ...

    def add_attitude(self, sample: AttitudeSample) -> None: ...

    def telemetry(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class StreamerConfig:
    rate_hz: float = 20.0
    setpoint_timeout_s: float = 0.3
    heartbeat_timeout_s: float = 2.0
    px4_prestream_s: float = 1.0
    stop_burst_s: float = 0.5
    request_mode: bool = True
    mode_retry_s: float = 1.5  # > the 1 s heartbeat period, so a granted switch shows before a retry
    max_mode_requests: int = 3  # then give up (refused, or the pilot keeps switching away)
    # ENGAGING lasts at most this long, then the selection expires (0: the PX4 pre-stream and every
    # mode request's retry period, plus ENGAGE_MARGIN_S). Without a bound a selection the vehicle
    # never followed stays armed for whenever the vehicle next enters GUIDED/OFFBOARD.
    engage_timeout_s: float = 0.0
    # a selection on a vehicle below this height (the follow law's floor) is refused: below it the
    # law climbs, so a selection on an armed vehicle on the ground would be an autonomous take-off
    min_select_height_m: float = 0.0
    max_horizontal_m_s: float = 10.0
    max_vertical_m_s: float = 2.0
    max_yaw_rate_rad_s: float = math.radians(60.0)

    @property
    def engage_limit_s(self) -> float:
        if self.engage_timeout_s > 0:
            return self.engage_timeout_s
        return self.px4_prestream_s + self.max_mode_requests * self.mode_retry_s + ENGAGE_MARGIN_S


ENGAGE_MARGIN_S = 2.0  # > one heartbeat period: the last request's grant has time to show
NOTICES_KEPT = 8  # operator notices not yet taken: a flood of state changes is not queued up
NOTICE_REPEAT_MIN_S = 10.0
STATE_CHANGES_KEPT = 1000  # the newest state changes kept for status and summaries (bounded memory)


@dataclass
class Rates:
    """Event counters over a sliding window, reported as Hz."""

    window_s: float = 2.0
    _times: dict[str, deque[float]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)  # ticked and read from different threads

    def tick(self, name: str, t_s: float) -> None:
        with self._lock:
            q = self._times.setdefault(name, deque())
            q.append(t_s)
            while q and q[0] < t_s - self.window_s:
                q.popleft()

    def hz(self, name: str, now_s: float) -> float:
        with self._lock:
            recent = [t for t in self._times.get(name, ()) if t >= now_s - self.window_s]
        return len(recent) / self.window_s


ZERO = (0.0, 0.0, 0.0, 0.0)


def guard_setpoint(sp: Setpoint, cfg: StreamerConfig) -> tuple[tuple[float, float, float, float], str]:
    """The velocity to send for ``sp``: zero if anything is non-finite, otherwise clamped to the limits."""
    values = (sp.vx_m_s, sp.vy_m_s, sp.vz_m_s, sp.yaw_rate_rad_s)
    if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
        return ZERO, "non-finite setpoint replaced by zero"
    vx, vy, vz, yr = (float(v) for v in values)
    note = ""
    h = math.hypot(vx, vy)
    if h > cfg.max_horizontal_m_s:
        vx, vy = vx * cfg.max_horizontal_m_s / h, vy * cfg.max_horizontal_m_s / h
        note = "horizontal speed clamped"
    if abs(vz) > cfg.max_vertical_m_s:
        vz = math.copysign(cfg.max_vertical_m_s, vz)
        note = "vertical speed clamped"
    if abs(yr) > cfg.max_yaw_rate_rad_s:
        yr = math.copysign(cfg.max_yaw_rate_rad_s, yr)
        note = "yaw rate clamped"
    return (vx, vy, vz, yr), note


@dataclass
class _Shared:
    """State the main loop, the streamer and the operator threads share (under ``Daemon._lock``)."""

    state: DaemonState = DaemonState.IDLE
    # operator selection not yet applied to a frame: box, tracking mode, daemon time of the ACK,
    # size (w, h) of the frame it was drawn on (None: the frame it is applied to)
    pending: tuple[NormBox, int, float, tuple[int, int] | None] | None = None
    tracking_mode: int = 0
    selection_gen: int = 0  # bumped by an operator STOP: a selection popped before it is void
    setpoint: Setpoint | None = None
    setpoint_made_s: float = -math.inf
    engaged_s: float = math.inf  # when the current selection was made (PX4 pre-stream, expiry)
    engage_mode: str = ""  # the vehicle's mode when the selection was made (pilot take-over check)
    commanding_ended_s: float = -math.inf  # when we last left ENGAGING/FOLLOWING (shutdown burst)
    # our last follow-mode request, of any selection (what the vehicle may be doing: a re-selection
    # does not undo a request granted), and the current selection's own (its retries, refusals)
    last_mode_request_s: float = -math.inf
    engage_request_s: float = -math.inf
    mode_requests: int = 0
    burst_until_s: float = -math.inf
    # until when a stopped PX4 is handed back to Hold (HAND_BACK_WINDOW_S), and our last Hold request
    hand_back_until_s: float = -math.inf
    hold_asked_s: float = -math.inf
    hold_refusal_told_s: float = -math.inf  # hand_back_until_s of the hand-back whose refusal was told
    last_sent: tuple[float, float, float, float] = ZERO
    last_box: Box | None = None
    last_confidence: float = 0.0
    selection_score: float = math.nan  # the tracker's first-frame score of the current target
    follow_state: str = ""
    frame_size: tuple[int, int] = (0, 0)
    diagnostics: dict[str, float] = field(default_factory=dict)
    state_changes: deque[tuple[float, str]] = field(default_factory=lambda: deque(maxlen=STATE_CHANGES_KEPT))


class Daemon:
    def __init__(
        self,
        *,
        link: Link,
        mailbox: Mailbox,
        tracker: FrameTracker,
        controller: Controller,
        clock: Clock,
        streamer: StreamerConfig,
        out_dir: Path,
        frame_timeout_s: float = 0.5,
        duration_s: float = 0.0,
        jsonl: JsonlLog | None = None,
        video: VideoLog | None = None,
        auto_select: Callable[[Frame], Box | None] | None = None,
        on_step: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.link = link
        self.mailbox = mailbox
        self.tracker = tracker
        self.controller = controller
        self.clock = clock
        self.cfg = streamer
        self.out_dir = out_dir
        self.frame_timeout_s = frame_timeout_s
        self.duration_s = duration_s
        self.jsonl = jsonl
        self.video = video
        self.auto_select = auto_select
        self.on_step = on_step
        self.rates = Rates()
        self.latencies_ms: deque[float] = deque(maxlen=100_000)
        self.vision = VisionGuard()
        # why the vehicle is held instead of steered by vision now, per kind ('' = fine)
        self.hold_faults = {"vision": "", "vehicle": ""}
        # why following stopped or holds, for the operator's ground station (take_notices)
        self._notices: deque[str] = deque(maxlen=NOTICES_KEPT)
        self._noticed_s: dict[str, float] = {}  # per fault kind: when a hold was last announced
        self._lock = threading.Lock()
        self._s = _Shared()
        # Set by request_stop, which a signal handler runs on the main thread, possibly while this
        # thread holds self._lock: plain attributes, no lock (threading.Event.set takes one too).
        self._stop_requested = False
        self._stop_why = ""
        self._tracking = False
        self._tracked_size = (0, 0)  # the frame size the target was selected in
        self._final_burst_taken = False
        self._last_frame: Frame | None = None
        self._last_attitude_t_s = -math.inf
        self._streamer = threading.Thread(target=self._stream_loop, name="streamer", daemon=True)
        self._streamer_done = threading.Event()
        self.frames_processed = 0
        self.tracker_time_s = 0.0
        self.zero_setpoints_sent = 0
        self.setpoints_sent = 0
        self.tickers: list[Callable[[], None]] = []  # run by the streamer every tick (camera component)
        self.cfg_period_s = 1.0 / streamer.rate_hz
        self.last_stream_tick_s = -math.inf  # clock time of the streamer's latest tick (sim lockstep)

    # -- operator actions (any thread) ------------------------------------------------------------
    def apply_action(self, action: Action) -> tuple[int, str]:
        """Carry out an accepted operator action; returns the final ACK result and a status text.

        Never raises: a failed action is answered FAILED (a GCS waiting for the ACK would otherwise
        retransmit, then report a timeout instead of the failure)."""
        try:
            return self._apply_action(action)
        except Exception as exc:
            log.exception("operator action %s failed", action.kind.value)
            return FAILED, f"{action.kind.value} failed: {type(exc).__name__}"

    def _selection_refusal(self, now_s: float) -> tuple[int, str] | None:
        """Why a target selection must not start now (ACK result and reason), or None.

        Disarmed is DENIED, not TEMPORARILY_REJECTED: waiting does not fix it, and a GCS that
        retries a temporary rejection would have its old selection accepted the moment the pilot
        arms, turning arming into an autonomous take-off. The pilot arms and flies, then selects."""
        tel = self.link.telemetry()
        if tel is None or now_s - tel.heartbeat_t_s > self.cfg.heartbeat_timeout_s:
            return TEMPORARILY_REJECTED, "no vehicle heartbeat"
        if not tel.armed:
            return DENIED, "vehicle disarmed: arm and fly first"
        if tel.mode in RETURN_OR_LAND_MODES:
            # a failsafe's return or landing (battery, radio) must not become a follow
            return DENIED, f"vehicle in {tel.mode}: take it back, then select"
        if tel.mode in TAKEOFF_MODES:
            return TEMPORARILY_REJECTED, f"vehicle in {tel.mode}: select once it is up"
        estimate = tel.position_estimate_fault
        if estimate:
            return TEMPORARILY_REJECTED, estimate  # the follow mode needs it (and refuses without)
        floor = self.cfg.min_select_height_m
        if floor > 0.0:
            height = tel.height_agl(now_s)
            if height is None:
                return TEMPORARILY_REJECTED, "height above ground unknown"
            if height < floor:
                return DENIED, f"at {height:.1f} m, below the {floor:g} m floor: take off first"
        last = self._last_frame
        if last is None or now_s - last.t_arrival_s > self.frame_timeout_s:
            # accepted, it would be dropped at the next frame (or never applied): the operator is
            # told the camera is the problem instead of seeing ACCEPTED and nothing happen
            return TEMPORARILY_REJECTED, "no camera frame" if last is None else "camera silent"
        return None

    def _apply_action(self, action: Action) -> tuple[int, str]:
        if action.kind == ActionKind.SELECT and action.box is not None:
            refusal = self._selection_refusal(self.clock.now_s())
            if refusal is not None:
                # the reason alone (the ACK says refused): a STATUSTEXT carries 50 characters
                log.warning("target selection refused: %s", refusal[1])
                return refusal
        with self._lock:
            if action.kind == ActionKind.SELECT and action.box is not None:
                if self._stop_requested:
                    return TEMPORARILY_REJECTED, "daemon stopping"
                shown = self._last_frame
                size = None if shown is None else (shown.image_rgb.shape[1], shown.image_rgb.shape[0])
                self._s.pending = (action.box, action.tracking_mode, self.clock.now_s(), size)
                return ACCEPTED, "target selected"
            if action.kind == ActionKind.STOP:
                self._s.pending = None
                self._s.selection_gen += 1
                self._drop_target_locked("operator stop", announce=False)
                return ACCEPTED, "tracking stopped"
            if action.kind == ActionKind.SNAPSHOT:
                frame = self._last_frame
        if action.kind == ActionKind.SNAPSHOT:
            if frame is None:
                return TEMPORARILY_REJECTED, "no frame yet"
            path = self.save_snapshot(frame)
            return (ACCEPTED, path) if path else (FAILED, "snapshot failed")
        return FAILED, "unknown action"

    def save_snapshot(self, frame: Frame) -> str:
        """The frame with a pixel grid as a JPEG in the output folder; its absolute path ('' = failed)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / f"snapshot-{frame.index:06d}.jpg"
        ok = cv2.imwrite(str(path), cv2.cvtColor(draw_grid(frame.image_rgb), cv2.COLOR_RGB2BGR))
        return str(path.resolve()) if ok else ""

    def request_stop(self, why: str = "stop requested") -> None:
        """Make ``run`` stop (zero velocity first). Takes no lock: safe in a signal handler."""
        self._stop_why = why
        self._stop_requested = True

    @property
    def state(self) -> DaemonState:
        with self._lock:
            return self._s.state

    def take_notices(self) -> list[str]:
        """What the operator should be told since the last call (why following stopped, or holds),
        oldest first; the camera component sends each as a STATUSTEXT on every endpoint."""
        with self._lock:
            notices = list(self._notices)
            self._notices.clear()
        return notices

    @property
    def state_changes(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self._s.state_changes)

    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the newest camera frame, (0, 0) before the first."""
        with self._lock:
            return self._s.frame_size

    def tracking_status(self) -> TrackingStatus:
        now = self.clock.now_s()
        with self._lock:
            s = self._s
            values = dict(s.diagnostics)
            values.update(
                {
                    "conf": s.last_confidence,
                    "sel_score": s.selection_score,
                    "sp_vx": s.last_sent[0],
                    "sp_vy": s.last_sent[1],
                    "sp_vz": s.last_sent[2],
                    "sp_yawr": s.last_sent[3],
                    "fps_trk": self.rates.hz("frame", now),
                    "hz_sp": self.rates.hz("setpoint", now),
                }
            )
            text = f"{s.state.value} {s.follow_state or '-'}"
            if not self._tracking:
                return TrackingStatus(STATUS_IDLE, 0, None, values, text)
            flags = STATUS_ACTIVE
            commanding = s.state in COMMANDING_STATES
            if not commanding:
                # still tracked, no longer followed (pilot took over, link lost, selection expired
                # or refused): a ground station drawing an active box would tell the operator it is
                flags |= STATUS_ERROR
            elif s.follow_state == FollowState.COASTING.value:
                flags |= STATUS_COASTING
            else:
                # stopped: the supervisor's hold or give-up, or held for a camera, tracker or
                # estimate fault
                stopped = s.follow_state in (FollowState.HOLD.value, FollowState.GIVE_UP.value)
                if stopped or any(self.hold_faults.values()):
                    flags |= STATUS_ERROR
            box_norm = None
            w, h = s.frame_size
            if s.last_box is not None and w > 0 and h > 0:
                b = s.last_box
                box_norm = (
                    max(0.0, b.x / w),
                    max(0.0, b.y / h),
                    min(1.0, (b.x + b.w) / w),
                    min(1.0, (b.y + b.h) / h),
                )
            return TrackingStatus(flags, s.tracking_mode, box_norm, values, text)

    # -- state helpers (hold the lock) --------------------------------------------------------------
    def _set_state_locked(self, state: DaemonState, why: str) -> None:
        if state != self._s.state:
            log.info("daemon %s -> %s (%s)", self._s.state.value, state.value, why)
            self._s.state = state
            self._s.state_changes.append((self.clock.now_s(), f"{state.value}: {why}"))

    def _drop_target_locked(self, why: str, *, announce: bool = True) -> None:
        """Stop tracking and commanding (IDLE, zero burst); the status forgets the target."""
        self._s.tracking_mode = 0
        self._stop_commanding_locked(DaemonState.IDLE, why, announce=announce)
        self._tracking = False
        # the status must not go on showing the dropped target's state, range and score
        self._s.follow_state = ""
        self._s.diagnostics = {}
        self._s.last_box = None
        self._s.last_confidence = 0.0
        self._s.selection_score = math.nan
        self._forget_setpoint_locked()

    def _forget_setpoint_locked(self) -> None:
        """The last target's command is not the next one's: a selection within the setpoint
        timeout of a STOP streamed the stopped target's velocity (cutting into the STOP's zero
        burst) while the tracker worked on the new target's first frame."""
        self._s.setpoint = None
        # timed out as of now, not for ever: the controller then hears of the zeros really sent
        # (from -inf it braked its limits to rest on a re-selection at 6 m/s)
        self._s.setpoint_made_s = self.clock.now_s() - self.cfg.setpoint_timeout_s

    def _stop_commanding_locked(
        self, state: DaemonState, why: str, *, burst: bool = True, announce: bool = True
    ) -> None:
        """Leave ENGAGING/FOLLOWING for ``state``; ``burst``: end with zero-velocity setpoints;
        ``announce``: tell the operator why (not for their own STOP)."""
        now = self.clock.now_s()
        if announce and self._s.state in COMMANDING_STATES:
            self._notices.append(f"stopped: {why}")  # 50 characters go out
        # no burst (a disarmed vehicle): no shutdown burst either
        if burst and self._s.state in COMMANDING_STATES:
            self._s.burst_until_s = now + self.cfg.stop_burst_s
            self._s.commanding_ended_s = now
            if self.cfg.request_mode:  # a deployment that changes no modes gets none here either
                self._s.hand_back_until_s = now + HAND_BACK_WINDOW_S
        self._s.engaged_s = math.inf
        self._set_state_locked(state, why)

    # -- vehicle state ------------------------------------------------------------------------------
    def _vehicle_state(self, now_s: float) -> VehicleState:
        tel = self.link.telemetry()
        if tel is None:
            return VehicleState(
                t_s=-math.inf, height_agl_m=None, velocity_ned_m_s=None, in_follow_mode=False, armed=False
            )
        # every ATTITUDE since the last tick goes into the controller's history (frame-time alignment)
        for a in self.link.attitude.since(self._last_attitude_t_s):
            self.controller.add_attitude(AttitudeSample(a.t_s, a.roll_rad, a.pitch_rad, a.yaw_rad))
            self._last_attitude_t_s = a.t_s
        fresh_pos = math.isfinite(tel.position_t_s) and now_s - tel.position_t_s < 1.0
        fresh_pos = fresh_pos and not tel.position_estimate_fault  # a lost estimate's velocity
        velocity = (tel.vn_m_s, tel.ve_m_s, tel.vd_m_s) if fresh_pos else None
        height = tel.height_agl(now_s)
        t_s = tel.attitude_t_s if math.isfinite(tel.attitude_t_s) else tel.heartbeat_t_s
        with self._lock:
            commanding = self._s.state in COMMANDING_STATES
        return VehicleState(
            t_s=t_s,
            height_agl_m=height,
            velocity_ned_m_s=velocity,
            in_follow_mode=tel.in_follow_mode and commanding,
            armed=tel.armed,
        )

    # -- main loop ----------------------------------------------------------------------------------
    def run(self) -> int:
        """Run until stopped, the duration passes or the frame source ends; returns an exit code."""
        start_s = self.clock.now_s()
        self._streamer.start()
        code = 0
        try:
            while True:
                if self._stop_requested:
                    log.info("stopping: %s", self._stop_why)
                    break
                if self._streamer_done.is_set():  # nothing would reach the vehicle any more
                    log.error("setpoint streamer stopped; stopping with zero velocity")
                    code = 1
                    break
                if self.duration_s > 0 and self.clock.now_s() - start_s >= self.duration_s:
                    break
                frame = self.mailbox.get(timeout_s=0.05)
                if frame is None:
                    if self.mailbox.closed:
                        break
                    self._no_frame()
                    continue
                self._step(frame)
        except Exception:
            log.exception("daemon loop failed; stopping with zero velocity")
            code = 1
        finally:
            self._shutdown()
        return code

    def _no_frame(self) -> None:
        """Camera watchdog: without a frame for ``frame_timeout_s`` the control law gets no observation."""
        now = self.clock.now_s()
        last = self._last_frame
        if last is not None and now - last.t_arrival_s < self.frame_timeout_s:
            return
        if self._tracking:
            sp = self.controller.update(None, self._vehicle_state(now), now)
            why = f"camera silent for {now - (last.t_arrival_s if last else now):.2f} s"
            self._note_fault("vision", why)
            self._publish(self._hold(sp, why), now)

    def _apply_selection(self, frame: Frame) -> None:
        with self._lock:
            pending = self._s.pending
            self._s.pending = None
            generation = self._s.selection_gen
        now = self.clock.now_s()
        automatic = False
        if pending is None and not self._tracking and self.auto_select is not None:
            box = self.auto_select(frame)
            if box is not None:
                h, w = frame.image_rgb.shape[:2]
                pending = (
                    NormBox(box.x / w, box.y / h, (box.x + box.w) / w, (box.y + box.h) / h),
                    2,
                    now,
                    None,
                )
                automatic = True
        if pending is None:
            return
        # the vehicle may have disarmed since the ACK (or this is the simulator's auto-selection)
        refusal = self._selection_refusal(now)
        if automatic:
            if refusal is not None and refusal[0] == TEMPORARILY_REJECTED:
                return  # the simulator's selection waits for the vehicle's heartbeat and height
            self.auto_select = None
        if refusal is not None:
            log.warning("target selection dropped: %s", refusal[1])
            return
        norm, mode, selected_s, drawn_on = pending
        age_s = frame.t_capture_s - selected_s
        if age_s > self.frame_timeout_s:
            # the camera stalled after the ACK: this frame may show another scene than the operator's
            log.warning("target selection dropped: the next frame came %.1f s after it", age_s)
            return
        h, w = frame.image_rgb.shape[:2]
        if drawn_on is not None and drawn_on != (w, h):
            # the camera came back in another mode: the box would land on another part of the view
            log.warning(
                "target selection dropped: drawn on a %dx%d frame, the camera now gives %dx%d",
                *drawn_on,
                w,
                h,
            )
            return
        box = Box(*norm.to_pixels(w, h))
        try:
            self.tracker.initialize(frame, box)
        except Exception as exc:  # a bad selection must not take the daemon down
            log.error("cannot track the selected box %s: %s", box, exc)
            self._tracking = False
            with self._lock:
                self._stop_commanding_locked(DaemonState.IDLE, f"selection refused by the tracker: {exc}")
            return
        self.controller.reset()
        self.controller.operator_confirm()  # the operator's box is the target: acquire on the first frame
        score = self.tracker.selection_score
        tel = self.link.telemetry()  # (the link's lock is never taken under ours)
        with self._lock:
            if self._s.selection_gen != generation or self._stop_requested:
                # the operator's STOP (already acknowledged) or a shutdown came during initialize()
                log.info("selection %s dropped: stopped while the tracker initialised", box)
                return
            self._tracking = True
            self._tracked_size = (w, h)
            self._s.selection_score = math.nan if score is None else score
            self._s.tracking_mode = mode
            self._s.last_box = box
            self._s.engaged_s = self.clock.now_s()
            settling = self.clock.now_s() - self._s.hold_asked_s < HAND_BACK_SETTLE_S
            self._s.engage_mode = HAND_BACK_PENDING if settling else tel.mode if tel is not None else ""
            self._s.engage_request_s = -math.inf
            self._s.mode_requests = 0
            self._forget_setpoint_locked()  # a re-selection (A to B) must not fly A's command
            scored = "" if score is None else f" (selection score {score:.2f})"
            self._set_state_locked(
                DaemonState.ENGAGING, f"target selected at {[round(v) for v in box.as_tuple()]}{scored}"
            )
        log.info("tracking %s with %s", box, self.tracker.name)

    def _frame_fault(self, frame: Frame) -> str:
        """Why ``frame`` must not steer the vehicle (black, frozen), or ''."""
        tel = self.link.telemetry()
        pose = None
        if tel is not None:
            pose = Pose(tel.north_m, tel.east_m, tel.down_m, tel.roll_rad, tel.pitch_rad, tel.yaw_rad)
        return self.vision.check(frame.image_rgb, frame.t_capture_s, pose) or ""

    def _note_fault(self, kind: str, fault: str) -> None:
        """Log a fault of one kind ("vision": camera or tracker; "vehicle": its estimate) once when
        it starts and once when it clears."""
        was = self.hold_faults[kind]
        if fault and not was:
            log.warning("holding (zero velocity): %s", fault)
            now = self.clock.now_s()
            with self._lock:
                # told only while we command the vehicle, and once per NOTICE_REPEAT_MIN_S a kind: a
                # fault that comes and goes each frame (dusk near the black threshold) must not
                # flood the radio and the ground station
                commanding = self._s.state in COMMANDING_STATES
                if commanding and now - self._noticed_s.get(kind, -math.inf) >= NOTICE_REPEAT_MIN_S:
                    self._noticed_s[kind] = now
                    self._notices.append(f"holding: {fault}")
        elif was and not fault:
            log.info("fault cleared (%s)", was)
        self.hold_faults[kind] = fault

    def _hold(self, sp: Setpoint, why: str) -> Setpoint:
        """``sp`` with zero velocity: a sensor fault is not a lost target, so no coasting on the
        estimate. The controller is told, so that following resumes as a ramp from standstill."""
        self.controller.zero_sent()
        return replace(sp, vx_m_s=0.0, vy_m_s=0.0, vz_m_s=0.0, yaw_rate_rad_s=0.0, reason=why)

    def _step(self, frame: Frame) -> None:
        self._last_frame = frame
        h, w = frame.image_rgb.shape[:2]
        with self._lock:
            self._s.frame_size = (w, h)
            if self._tracking and (w, h) != self._tracked_size:
                # a camera reconnected in another mode: the box is in the old frame's pixels
                old_w, old_h = self._tracked_size
                self._drop_target_locked(
                    f"camera frame size changed {old_w}x{old_h} -> {w}x{h}: target dropped, select it again"
                )
                log.warning("camera frame size changed %dx%d -> %dx%d: target dropped", old_w, old_h, w, h)
        self._apply_selection(frame)
        record: dict[str, Any] = {
            "frame": frame.index,
            "t_capture_s": frame.t_capture_s,
            "truth_box": frame.truth_box.as_tuple() if frame.truth_box else None,
        }
        observation: TargetObservation | None = None
        fault = self._frame_fault(frame) if self._tracking else ""
        if self._tracking and not fault:
            t0 = time.perf_counter()
            try:
                result = self.tracker.track(frame)
            except Exception as exc:  # a tracker failure is a sensor fault: hold, keep running
                fault = f"tracker error: {type(exc).__name__}: {exc}"
            self.tracker_time_s += time.perf_counter() - t0
            if fault:
                record.update(tracker_state="error")
            elif result_is_sane(result, w, h):
                b = result.box
                observation = TargetObservation(
                    b.x,
                    b.y,
                    b.w,
                    b.h,
                    float(result.confidence),
                    frame.t_capture_s,
                    tracker_state=result.state.value,
                    image_width_px=w,
                    image_height_px=h,
                )
                record.update(
                    box=b.as_tuple(), confidence=result.confidence, tracker_state=result.state.value
                )
                with self._lock:
                    if self._tracking:  # an operator STOP meanwhile cleared them
                        self._s.last_box = b
                        self._s.last_confidence = float(result.confidence)
            else:
                log.warning("tracker returned an unusable result %s; treated as no observation", result)
                record.update(tracker_state="invalid")
        now = self.clock.now_s()
        vehicle = self._vehicle_state(now)
        with self._lock:
            zeros_s = now - self._s.setpoint_made_s - self.cfg.setpoint_timeout_s
        if zeros_s > 0.0:  # the streamer has been sending zeros for this long
            self.controller.zero_sent(zeros_s)
        sp = self.controller.update(observation, vehicle, now) if self._tracking else None
        # the vehicle's own estimate lost: the target is still tracked, but the autopilot cannot
        # hold velocity commands (its failsafe follows within about a second)
        tel = self.link.telemetry()
        estimate = tel.position_estimate_fault if tel is not None else ""
        if self._tracking:
            self._note_fault("vision", fault)
            self._note_fault("vehicle", estimate)
        if sp is not None and (fault or estimate):
            sp = self._hold(sp, fault or estimate)
            if fault:
                record["vision_fault"] = fault
            if estimate:
                record["vehicle_fault"] = estimate
        elif sp is not None and sp.follow_state in (FollowState.HOLD, FollowState.GIVE_UP):
            # streamed as an exact stop, a climb excepted (_current_setpoint_locked)
            self.controller.zero_sent(vertical=sp.vz_m_s >= 0.0)
        made_s = self.clock.now_s()
        if sp is not None:
            self._publish(sp, made_s)
            # a stepped simulation's clock stands still while we compute: its 0 ms is no
            # measurement (the report had plotted it as one)
            if getattr(self.clock, "advances_by_itself", True):
                latency_ms = (made_s - frame.t_arrival_s) * 1000.0 / getattr(self.clock, "speed", 1.0)
                self.latencies_ms.append(latency_ms)
                record["latency_ms"] = latency_ms
        self.frames_processed += 1
        self.rates.tick("frame", made_s)
        record.update(self._record_tail(sp, made_s))
        if self.jsonl is not None:
            self.jsonl.write(record)
        if self.video is not None:
            self.video.write(frame.image_rgb, record)
        if self.on_step is not None:
            self.on_step(record)

    def _record_tail(self, sp: Setpoint | None, now_s: float) -> dict[str, Any]:
        tel = self.link.telemetry()
        with self._lock:
            s = self._s
            out: dict[str, Any] = {
                "t_s": now_s,
                "daemon_state": s.state.value,
                "follow_state": sp.follow_state.value if sp else None,
                "setpoint": None
                if sp is None
                else {
                    "vx_m_s": sp.vx_m_s,
                    "vy_m_s": sp.vy_m_s,
                    "vz_m_s": sp.vz_m_s,
                    "yaw_rate_rad_s": sp.yaw_rate_rad_s,
                    "active": sp.active,
                    "reason": sp.reason,
                },
                "sent": list(s.last_sent),
                **s.diagnostics,
            }
        if sp is not None:
            control = self.controller.telemetry()
            control.pop("setpoint", None)
            out["control"] = control
        if tel is not None:
            out["vehicle"] = {
                "mode": tel.mode,
                "armed": tel.armed,
                "yaw_rad": tel.yaw_rad,
                "north_m": tel.north_m,
                "east_m": tel.east_m,
                "down_m": tel.down_m,
                "height_agl_m": tel.height_agl(now_s),
            }
        return out

    def _publish(self, sp: Setpoint, made_s: float) -> None:
        diag = self._diagnostics()
        with self._lock:
            if not self._tracking:
                # the target was dropped (an operator STOP) while this frame was computed: its
                # setpoint and state are void, and would have stayed in the status for ever
                return
            if sp.follow_state.value != self._s.follow_state:
                self._s.state_changes.append((made_s, f"follow {sp.follow_state.value}"))
            self._s.setpoint = sp
            self._s.setpoint_made_s = made_s
            self._s.follow_state = sp.follow_state.value
            self._s.diagnostics = diag

    def _diagnostics(self) -> dict[str, float]:
        """Bearing and range for the status report (NAMED_VALUE_FLOAT names, at most 10 chars)."""
        t = self.controller.telemetry()
        out = {}
        for name, key in (("brg_deg", "kf_az_deg"), ("elev_deg", "kf_el_deg"), ("range_m", "kf_range_m")):
            v = t.get(key)
            out[name] = float(v) if isinstance(v, int | float) else math.nan
        return out

    # -- streamer / watchdog ------------------------------------------------------------------------
    def _stream_loop(self) -> None:
        period_s = 1.0 / self.cfg.rate_hz
        next_s = self.clock.now_s()
        try:
            while not self._stop_requested:
                self._stream_tick(self.clock.now_s())
                for tick in self.tickers:
                    tick()
                self.last_stream_tick_s = self.clock.now_s()
                next_s += period_s
                now = self.clock.now_s()
                if next_s < now - period_s:  # fell behind (slow machine): do not burst to catch up
                    next_s = now
                elif next_s > now + period_s:  # the clock went back: do not stall the stream
                    next_s = now + period_s
                self.clock.sleep(next_s - now)
            # the stop's zeros at once, from here: the main thread may be inside a slow (or hung)
            # tracker call, and until it reaches _shutdown the vehicle would hear nothing
            if self._take_final_burst():
                self._send_final_burst()
        except Exception:
            log.exception("streamer failed")
        finally:
            self._streamer_done.set()

    def _take_final_burst(self) -> bool:
        """Whether the stop needs its zero burst; True once at most (the streamer or the
        shutdown, whichever comes first, sends it)."""
        with self._lock:
            if self._final_burst_taken:
                return False
            self._final_burst_taken = True
            # Only our own commanding ends in zeros: a vehicle in GUIDED/OFFBOARD that we were not
            # commanding may be flying a GCS's target, which a restart must not override.
            was_commanding = self._s.state in COMMANDING_STATES
            # a stop burst cut short by the shutdown, or a setpoint of ours the vehicle may still fly
            recent_s = max(self.cfg.setpoint_timeout_s, self.cfg.stop_burst_s)
            now = self.clock.now_s()
            # or PX4 being handed back to Hold: the zeros it was kept in OFFBOARD with end here
            handing_back = now < self._s.hand_back_until_s
            return was_commanding or handing_back or now - self._s.commanding_ended_s <= recent_s

    def _send_final_burst(self) -> None:
        # PX4 left in OFFBOARD by a daemon that is going: Hold at once, and once more after the
        # zeros if it has not answered (nobody streams to OFFBOARD afterwards)
        if self._px4_hold_due_at_exit():
            self._request_px4_hold()
        # A fixed count at the stream rate, not "until the time is up": a starved process (or a
        # simulated clock run ahead) must still send the whole burst.
        period_s = 1.0 / self.cfg.rate_hz
        burst = max(1, math.ceil(self.cfg.stop_burst_s * self.cfg.rate_hz))
        # and on while an OFFBOARD request of ours is unanswered (a slow radio): PX4 may be in it,
        # and leaving then asks for no Hold (UNSURE ends heartbeat_timeout_s after the request;
        # at most EXIT_ANSWER_WAIT_S more here, within systemd's stop timeout)
        longest = burst + math.ceil(EXIT_ANSWER_WAIT_S * self.cfg.rate_hz)
        for sent in range(longest):
            if sent >= burst and self._px4_offboard_at_exit() is not Offboard.UNSURE:
                break
            self._send(ZERO, self.clock.now_s())
            self.clock.sleep(period_s)
        if self._px4_hold_due_at_exit():
            self._request_px4_hold()

    def _px4_offboard_at_exit(self) -> Offboard:
        """At shutdown: whether PX4 is in OFFBOARD (NO where we change no modes)."""
        tel = self.link.telemetry()
        if not self.cfg.request_mode or tel is None:
            return Offboard.NO
        with self._lock:
            return self._px4_offboard_locked(tel, self.clock.now_s())

    def _px4_hold_due_at_exit(self) -> bool:
        """At shutdown: whether to ask PX4 for Hold now: it is in OFFBOARD, and no Hold asked for
        in the last HAND_BACK_WINDOW_S has been answered."""
        if not self.cfg.request_mode:
            return False
        tel = self.link.telemetry()
        now = self.clock.now_s()
        with self._lock:
            if tel is None or self._px4_offboard_locked(tel, now) is not Offboard.YES:
                return False
            return self._ask_hold_locked(tel, now, since_s=now - HAND_BACK_WINDOW_S, retry_s=-math.inf)

    def _send(self, values: tuple[float, float, float, float], now_s: float) -> None:
        try:
            self.link.send_velocity_body(*values)
        except (OSError, ValueError) as exc:
            log.warning("setpoint send failed: %s", exc)
            return
        self.setpoints_sent += 1
        if values == ZERO:
            self.zero_setpoints_sent += 1
        self.rates.tick("setpoint", now_s)
        with self._lock:
            self._s.last_sent = values

    def _stream_tick(self, now_s: float) -> None:
        tel = self.link.telemetry()
        link_ok = tel is not None and now_s - tel.heartbeat_t_s <= self.cfg.heartbeat_timeout_s
        send: tuple[float, float, float, float] | None = None
        request_mode = False
        with self._lock:
            s = self._s
            if not link_ok and s.state in COMMANDING_STATES:
                self._stop_commanding_locked(DaemonState.LINK_LOST, "vehicle heartbeat lost")
            elif link_ok and tel is not None:
                send, request_mode = self._decide_locked(tel, now_s)
            hand_back, keep_streaming = False, False
            if link_ok and tel is not None:
                hand_back, keep_streaming = self._hand_back_locked(tel, now_s)
            if send is None and (now_s < s.burst_until_s or keep_streaming):
                send = ZERO
        if send is not None:
            self._send(send, now_s)
        if hand_back:
            self._request_px4_hold()
        if request_mode:
            try:
                self.link.request_follow_mode()
            except OSError as exc:
                log.warning("mode request failed: %s", exc)

    def _granted_unshown_locked(self, tel: Telemetry) -> bool:
        """Our last follow-mode request was ACCEPTED and no heartbeat has come since the ACK to show
        the outcome (only one after it does: one sent before it arrives late over a radio)."""
        asked = self._s.last_mode_request_s
        return (
            math.isfinite(asked)
            and tel.mode_ack_t_s >= asked
            and tel.mode_ack_result == ACCEPTED
            and tel.heartbeat_t_s <= tel.mode_ack_t_s
        )

    def _hold_answered_locked(self, tel: Telemetry) -> bool:
        """The latest COMMAND_ACK answers our Hold request (asked after the last follow request)."""
        return tel.mode_ack_t_s >= self._s.hold_asked_s > self._s.last_mode_request_s

    def _px4_offboard_locked(self, tel: Telemetry, now_s: float) -> Offboard:
        """Whether an armed PX4 is in OFFBOARD: its heartbeat shows it, or our request was granted
        with no heartbeat since; unsure while that request is unanswered."""
        if tel.autopilot != "px4" or not tel.armed:
            return Offboard.NO
        if tel.in_follow_mode:
            return Offboard.YES
        asked = self._s.last_mode_request_s
        if not math.isfinite(asked) or now_s - asked >= self.cfg.heartbeat_timeout_s:
            return Offboard.NO
        if not tel.mode_ack_t_s >= asked:
            return Offboard.UNSURE
        if self._hold_answered_locked(tel) and tel.heartbeat_t_s <= tel.mode_ack_t_s:
            # the latest answer is our Hold's (asked only once OFFBOARD was known): a heartbeat
            # after it tells, until then it may still be in OFFBOARD
            return Offboard.YES
        return Offboard.YES if self._granted_unshown_locked(tel) else Offboard.NO

    def _ask_hold_locked(self, tel: Telemetry, now_s: float, *, since_s: float, retry_s: float) -> bool:
        """Whether to ask for Hold now (then noted as asked): none asked since ``since_s`` and
        after the last follow request, or the last one has had no COMMAND_ACK (or one saying
        TEMPORARILY_REJECTED: try again) for ``retry_s``."""
        s = self._s
        # a follow request after our Hold supersedes it, and its ACK is not the Hold's answer
        asked = s.hold_asked_s >= since_s and s.hold_asked_s > s.last_mode_request_s
        again = not self._hold_answered_locked(tel) or tel.mode_ack_result == TEMPORARILY_REJECTED
        if asked and not (again and now_s - s.hold_asked_s >= retry_s):
            return False
        s.hold_asked_s = now_s
        return True

    def _hand_back_locked(self, tel: Telemetry, now_s: float) -> tuple[bool, bool]:
        """After our stop, while PX4 is or may be in OFFBOARD (within HAND_BACK_WINDOW_S): whether
        to ask for Hold now (first, or again after HAND_BACK_RETRY_S without an ACK), and whether to
        keep streaming zeros meanwhile. Ends once it is known out of OFFBOARD (Hold, the pilot's
        mode, a refusal), or at a new selection."""
        s = self._s
        if now_s >= s.hand_back_until_s:
            return False, False
        offboard = self._px4_offboard_locked(tel, now_s)
        if s.state in COMMANDING_STATES or offboard is Offboard.NO:
            s.hand_back_until_s = -math.inf
            return False, False
        if offboard is Offboard.UNSURE:
            return False, True
        self._tell_hold_refusal_locked(tel, now_s)
        window_start_s = s.hand_back_until_s - HAND_BACK_WINDOW_S
        return self._ask_hold_locked(tel, now_s, since_s=window_start_s, retry_s=HAND_BACK_RETRY_S), True

    def _tell_hold_refusal_locked(self, tel: Telemetry, now_s: float) -> None:
        """PX4 answered our Hold with a refusal: the zeros end with the hand-back window and its
        offboard-loss failsafe (COM_OBL_RC_ACT) then acts; said once per hand-back, to the log and
        the operator (before, the failsafe came unexplained). TEMPORARILY_REJECTED is asked again:
        said only if still the answer in the window's last retry period (a retry granted had been
        announced as a refusal)."""
        s = self._s
        if not self._hold_answered_locked(tel) or s.hold_refusal_told_s == s.hand_back_until_s:
            return
        name = HOLD_REFUSED.get(tel.mode_ack_result)
        if name is None:
            return
        if tel.mode_ack_result == TEMPORARILY_REJECTED and now_s < s.hand_back_until_s - HAND_BACK_RETRY_S:
            return
        s.hold_refusal_told_s = s.hand_back_until_s
        log.warning(
            "PX4 refused Hold (%s): zeros until %.1f s after the stop, then its offboard-loss failsafe "
            "(COM_OBL_RC_ACT) acts",
            name,
            HAND_BACK_WINDOW_S,
        )
        self._notices.append(f"PX4 refused Hold ({name})")

    def _request_px4_hold(self) -> None:
        log.info("stopped commanding PX4 in OFFBOARD: asking for Hold (AUTO.LOITER)")
        try:
            self.link.request_px4_hold()
        except OSError as exc:
            log.warning("Hold request failed: %s", exc)

    def _decide_locked(
        self, tel: Telemetry, now_s: float
    ) -> tuple[tuple[float, float, float, float] | None, bool]:
        s = self._s
        if s.state == DaemonState.FOLLOWING:
            if not tel.in_follow_mode or not tel.armed:
                # no zeros to a disarmed vehicle (PX4 takes a stream as leave to arm in OFFBOARD)
                why = f"vehicle left the follow mode ({tel.mode}{'' if tel.armed else ', disarmed'})"
                self._stop_commanding_locked(DaemonState.PILOT, why, burst=tel.armed)
                return None, False
            if tel.position_estimate_fault:
                return ZERO, False  # at once, not at the next frame (the main loop holds then)
            return self._current_setpoint_locked(now_s), False
        if s.state != DaemonState.ENGAGING:
            return None, False
        if not tel.armed:
            # never wait through a disarm: the next arming would become a mode switch and a take-off
            # (and no zeros to a disarmed vehicle: PX4 takes a stream as leave to arm in OFFBOARD)
            self._stop_commanding_locked(
                DaemonState.IDLE, f"vehicle disarmed ({tel.mode}): selection dropped", burst=False
            )
            return None, False
        if now_s - s.hold_asked_s < HAND_BACK_SETTLE_S:
            return ZERO, False  # our Hold request may not show yet (PX4: this is the pre-stream)
        if s.engage_mode == HAND_BACK_PENDING:
            if tel.mode in RETURN_OR_LAND_MODES:  # a failsafe acted meanwhile: not taken from it
                self._stop_commanding_locked(DaemonState.IDLE, f"vehicle in {tel.mode}: selection dropped")
                return None, False
            s.engage_mode = tel.mode  # the mode found once our Hold request has settled
        if tel.in_follow_mode:
            self._set_state_locked(DaemonState.FOLLOWING, f"vehicle in {tel.mode}")
            return self._current_setpoint_locked(now_s), False
        refusal, final = _mode_refusal(tel, s.engage_request_s)
        if final:
            # the autopilot said no for good: asking again changes nothing
            self._stop_commanding_locked(DaemonState.IDLE, refusal)
            return None, False
        if s.engage_mode and tel.mode != s.engage_mode:
            # not the mode we found, not the one we asked for: the pilot chose another; do not retry
            self._stop_commanding_locked(
                DaemonState.PILOT, f"pilot switched {s.engage_mode} -> {tel.mode} while engaging"
            )
            return None, False
        # the follow mode needs a position: no requests (refused, each counted) while it is lost
        estimate = tel.position_estimate_fault
        # our last request granted but no heartbeat showing it yet (one lost): neither ask again nor
        # give up (nor expire) until one does; giving up here left the vehicle in GUIDED/OFFBOARD
        # moments later with nobody commanding it
        granted = self._granted_unshown_locked(tel)
        if now_s - s.engaged_s >= self.cfg.engage_limit_s and not granted:
            self._stop_commanding_locked(
                DaemonState.IDLE,
                f"selection expired: vehicle still in {tel.mode} after {now_s - s.engaged_s:.1f} s"
                + (f" ({estimate})" if estimate else ""),
            )
            return None, False
        want_request = (
            self.cfg.request_mode
            and not estimate
            and not granted
            and now_s - s.engage_request_s >= self.cfg.mode_retry_s
        )
        if want_request and s.mode_requests >= self.cfg.max_mode_requests:
            # never fight the pilot or a refusing autopilot: stop and wait for a new selection
            self._stop_commanding_locked(
                DaemonState.IDLE,
                f"vehicle stayed in {tel.mode} after {s.mode_requests} mode requests"
                + (f" ({refusal})" if refusal else ""),
            )
            return None, False
        if want_request and (tel.autopilot != "px4" or now_s - s.engaged_s >= self.cfg.px4_prestream_s):
            s.mode_requests += 1
        if tel.autopilot == "px4":
            # PX4 refuses OFFBOARD unless setpoints already stream: pre-stream zeros
            ready = now_s - s.engaged_s >= self.cfg.px4_prestream_s
            if want_request and ready:
                s.last_mode_request_s = s.engage_request_s = now_s
                return ZERO, True
            return ZERO, False
        if want_request:
            s.last_mode_request_s = s.engage_request_s = now_s
            return None, True
        return None, False

    def _current_setpoint_locked(self, now_s: float) -> tuple[float, float, float, float]:
        s = self._s
        sp = s.setpoint
        if sp is None or now_s - s.setpoint_made_s > self.cfg.setpoint_timeout_s:
            return ZERO  # tracker or camera stalled: stop rather than fly an old command
        if not sp.active or sp.follow_state is FollowState.DISENGAGED:
            return ZERO
        if sp.follow_state in (FollowState.HOLD, FollowState.GIVE_UP):
            # stopped, except a climb back above the floor (the controller's only motion there)
            climb = min(sp.vz_m_s, 0.0) if isinstance(sp.vz_m_s, int | float) else sp.vz_m_s
            sp = replace(sp, vx_m_s=0.0, vy_m_s=0.0, vz_m_s=climb, yaw_rate_rad_s=0.0)
        values, note = guard_setpoint(sp, self.cfg)
        if note:
            log.warning("%s: %s", note, sp)
        return values

    # -- shutdown -----------------------------------------------------------------------------------
    def _shutdown(self) -> None:
        self._stop_requested = True
        burst = self._take_final_burst()  # unless the streamer has taken it already
        with self._lock:
            self._set_state_locked(DaemonState.STOPPED, "shutdown")
        # the streamer may be sending the burst: the link must stay open until it is out
        self._streamer_done.wait(timeout=2.0 + self.cfg.stop_burst_s + EXIT_ANSWER_WAIT_S)
        if burst:
            self._send_final_burst()
        log.info(
            "daemon stopped: %d frames, %d setpoints (%d zero)",
            self.frames_processed,
            self.setpoints_sent,
            self.zero_setpoints_sent,
        )
