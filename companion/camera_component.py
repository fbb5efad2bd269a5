"""MAVLink camera component (compid 100, MAV_TYPE_CAMERA) that lets a GCS or the CLI pick the target.

It answers CAMERA_INFORMATION with the tracking flags, turns TRACK_RECTANGLE / TRACK_POINT / STOP into
daemon actions through ``companion.operator.handle_command`` (the one code path) and streams
CAMERA_TRACKING_IMAGE_STATUS (and CAMERA_INFORMATION, as Mission Planner asks for it) at the rate a
GCS asked for with SET_MESSAGE_INTERVAL.

Anyone on the link may ask the read-only questions, so they cost the sender more than they cost us:
replies are rate-limited per sender (and in total), and on the vehicle link -- where the autopilot
forwards every untargeted message to all its links, the radio too -- a status request gets only the
status message, not the extra values the CLI reads on its direct endpoint. Snapshots (a JPEG encode
and a file each) run on a worker thread, at most ``snapshot_rate_hz``, keeping ``snapshots_kept``.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pymavlink import mavutil

import companion.link  # noqa: F401  (selects MAVLink 2 in mavutil)
from companion.clock import Clock, MonotonicClock, time_boot_ms
from companion.link.pymavlink_link import Sender
from companion.operator import (
    ACCEPTED,
    DENIED,
    FAILED,
    IN_PROGRESS,
    MSG_CAMERA_INFORMATION,
    MSG_CAMERA_TRACKING_IMAGE_STATUS,
    MSG_VIDEO_STREAM_INFORMATION,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
    Action,
    ActionKind,
    CommandIn,
    OperatorContext,
    RecentCommands,
    denial_reason,
    handle_command,
)
from companion.security import CommandPolicy

log = logging.getLogger(__name__)
mavlink = mavutil.mavlink

SENSOR_WIDTH_MM = 6.4  # nominal; only the focal length / sensor width ratio matters to a GCS
STATUS_IDLE, STATUS_ACTIVE, STATUS_ERROR, STATUS_COASTING = 0, 1, 2, 8
TARGET_DATA_IN_STATUS = 4


@dataclass(frozen=True)
class TrackingStatus:
    """What CAMERA_TRACKING_IMAGE_STATUS reports, plus the numbers the CLI's ``status`` prints."""

    status_flags: int = STATUS_IDLE
    tracking_mode: int = 0  # 0 none, 1 point, 2 rectangle
    box_norm: tuple[float, float, float, float] | None = None  # x0, y0, x1, y1
    values: dict[str, float] = field(default_factory=dict)  # NAMED_VALUE_FLOAT name -> value
    text: str = ""  # one STATUSTEXT line (daemon and follow state)


@dataclass
class _Endpoint:
    sender: Sender
    status_interval_s: float = 0.0
    next_status_s: float = 0.0
    info_interval_s: float = 0.0  # CAMERA_INFORMATION, when a GCS asked for it as a stream
    next_info_s: float = 0.0
    next_heartbeat_s: float = 0.0
    routed: bool = False  # the vehicle link: what we send without a target reaches every link


class RateLimiter:
    """Token bucket on ``clock``: ``rate_hz`` on average, up to ``burst`` at once."""

    def __init__(self, rate_hz: float, burst: float, clock: Clock) -> None:
        self.rate_hz = rate_hz
        self.burst = burst
        self.clock = clock
        self._tokens = burst
        self._t_s = clock.now_s()
        self._lock = threading.Lock()

    def allow(self) -> bool:
        with self._lock:
            now = self.clock.now_s()
            # a clock that went back refills nothing (and does not lock the bucket until it catches up)
            self._tokens = min(self.burst, self._tokens + max(0.0, now - self._t_s) * self.rate_hz)
            self._t_s = now
            if self._tokens < 1.0:
                return False
            self._tokens -= 1.0
            return True


class SenderRateLimiter:
    """A :class:`RateLimiter` per sender (system id, component id), plus one for all of them: sender
    ids are whatever the packet says, so a flood from many made-up ids still meets the total."""

    def __init__(
        self,
        rate_hz: float,
        burst: float,
        clock: Clock,
        *,
        total_rate_hz: float,
        total_burst: float,
        max_senders: int = 256,
    ) -> None:
        self.rate_hz, self.burst, self.clock, self.max_senders = rate_hz, burst, clock, max_senders
        self._total = RateLimiter(total_rate_hz, total_burst, clock)
        self._per: OrderedDict[tuple[int, int], RateLimiter] = OrderedDict()
        self._lock = threading.Lock()
        self.limited = 0

    def allow(self, key: tuple[int, int]) -> bool:
        with self._lock:
            bucket = self._per.get(key)
            if bucket is None:
                bucket = self._per[key] = RateLimiter(self.rate_hz, self.burst, self.clock)
                while len(self._per) > self.max_senders:  # bounded memory: forget the least recent
                    self._per.popitem(last=False)
            self._per.move_to_end(key)
        ok = bucket.allow() and self._total.allow()
        if not ok:
            self.limited += 1
            # the first ones, then one in a thousand: a flood must not fill the log
            if self.limited <= 20 or self.limited % 1000 == 0:
                log.warning("request from %d/%d not answered: rate limit (%d so far)", *key, self.limited)
        return ok


def _send_ack(sender: Sender, cmd: CommandIn, result: int) -> None:
    """COMMAND_ACK addressed to the requester (MAVLink 2 target fields), so routing takes it there only."""
    sender.send("command_ack_send", cmd.command, result, 0, 0, cmd.source_system, cmd.source_component)


INT32_MAX = 2**31 - 1


def _int_param(value: int) -> float:
    """A COMMAND_INT x/y as a COMMAND_LONG param: INT32_MAX (unset, as the camera id of a track
    rectangle may be) is NaN (it had been camera id 2147483647: DENIED)."""
    return math.nan if value == INT32_MAX else float(value)


def _command_in(msg: Any) -> CommandIn:
    if msg.get_type() == "COMMAND_LONG":
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
    else:  # COMMAND_INT: x, y are integers, INT32_MAX "unset" (COMMAND_LONG's NaN)
        params = (msg.param1, msg.param2, msg.param3, msg.param4, _int_param(msg.x), _int_param(msg.y), msg.z)
    return CommandIn(
        command=msg.command,
        params=params,
        source_system=msg.get_srcSystem(),
        source_component=msg.get_srcComponent(),
        target_component=msg.target_component,
        confirmation=msg.confirmation if msg.get_type() == "COMMAND_LONG" else 0,
        counted=msg.get_type() == "COMMAND_LONG",
    )


class OwnComponentResponder:
    """Answers UNSUPPORTED to commands addressed to the daemon's own component (``mavlink.compid``,
    191 = onboard computer): it carries out none, and the command protocol wants an answer, or a GCS
    retries and then times out. Broadcasts stay unanswered (the camera or the autopilot answers)."""

    def __init__(self, sysid: int, compid: int, clock: Clock | None = None) -> None:
        self.sysid = sysid
        self.compid = compid
        self.limiter = SenderRateLimiter(
            2.0, 5.0, clock or MonotonicClock(), total_rate_hz=10.0, total_burst=20.0
        )

    def on_message(self, msg: Any, sender: Sender) -> None:
        """A link handler; ``sender`` must be the encoder of our own component."""
        if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
            return
        if msg.target_system not in (0, self.sysid) or msg.target_component != self.compid:
            return
        cmd = _command_in(msg)
        if self.limiter.allow((cmd.source_system, cmd.source_component)):
            _send_ack(sender, cmd, UNSUPPORTED)


class CameraComponent:
    """One camera identity served on several MAVLink endpoints (vehicle link, operator socket)."""

    def __init__(
        self,
        ctx: OperatorContext,
        apply_action: Callable[[Action], tuple[int, str]],
        get_status: Callable[[], TrackingStatus],
        *,
        sysid: int,
        hfov_deg: float,
        video_uri: str = "",
        default_status_rate_hz: float = 0.0,
        clock: Clock | None = None,
        policy: CommandPolicy | None = None,
        reply_rate_hz: float = 5.0,
        reply_burst: int = 10,
        snapshot_rate_hz: float = 2.0,
        snapshots_kept: int = 50,
        frame_size: Callable[[], tuple[int, int]] | None = None,
        take_notices: Callable[[], list[str]] | None = None,
    ) -> None:
        """``reply_rate_hz``/``reply_burst``: answers to read-only requests per sender (ten times that
        in total); ``snapshot_rate_hz``: snapshots accepted (all senders); ``snapshots_kept``: newest
        snapshot files kept in the daemon's folder (older ones are deleted); ``frame_size``: the
        camera's real frame size, (0, 0) before the first frame (then ``ctx``'s configured one);
        ``take_notices``: texts for the operator (why following stopped), each sent once as a
        STATUSTEXT on every endpoint, through the vehicle link to the ground station too."""
        self._configured_ctx = replace(ctx, video_stream=bool(video_uri))
        self._frame_size = frame_size
        self.take_notices = take_notices
        self.policy = policy or CommandPolicy()  # fail closed: only GCS 255 unless configured
        self.commands_refused = 0
        self.apply_action = apply_action
        self.get_status = get_status
        self.sysid = sysid
        self.hfov_deg = hfov_deg
        self.video_uri = video_uri
        self.default_interval_s = 1.0 / default_status_rate_hz if default_status_rate_hz > 0 else 0.0
        self.clock = clock or MonotonicClock()
        self._endpoints: list[_Endpoint] = []
        self._lock = threading.Lock()
        self._images = 0

        def per_sender_limiter() -> SenderRateLimiter:
            return SenderRateLimiter(
                reply_rate_hz,
                reply_burst,
                self.clock,
                total_rate_hz=10 * reply_rate_hz,
                total_burst=10 * reply_burst,
            )

        self.replies = per_sender_limiter()
        self.refusals = per_sender_limiter()  # apart: refusals of forged ids must not use up the replies
        self._snapshot_rate = RateLimiter(snapshot_rate_hz, max(1.0, snapshot_rate_hz), self.clock)
        self.snapshots_kept = snapshots_kept
        self.snapshots_refused = 0
        # one waiting request at most: more while one is being saved are refused, not queued up
        self._snapshots: queue.Queue[tuple[CommandIn, Sender] | None] = queue.Queue(maxsize=1)
        self._worker: threading.Thread | None = None
        # answers already given: a retransmission (confirmation > 0) gets the same, and is not redone
        self.recent = RecentCommands()

    def attach(self, sender: Sender, *, routed: bool = False) -> None:
        """Serve the camera on ``sender``'s endpoint; ``routed``: the vehicle link, whose autopilot
        forwards our untargeted messages to all its links (then only what was asked for is sent)."""
        with self._lock:
            self._endpoints.append(
                _Endpoint(sender, status_interval_s=self.default_interval_s, routed=routed)
            )

    def handler_for(self, sender: Sender) -> Callable[[Any, Any], None]:
        """A link handler that answers through ``sender`` (our camera's encoder on that link) instead
        of the one the link passes (the link's own component)."""

        def handle(msg: Any, _link_sender: Any) -> None:
            self.on_message(msg, sender)

        return handle

    def _endpoint(self, sender: Sender) -> _Endpoint | None:
        with self._lock:
            return next((e for e in self._endpoints if e.sender is sender), None)

    @property
    def ctx(self) -> OperatorContext:
        """The operator context at the camera's real frame size: CAMERA_INFORMATION advertised the
        configured size, so a ground station's pixel boxes landed elsewhere on a camera that gives
        another (a UVC camera ignoring the request, ``width_px: 0``)."""
        configured = self._configured_ctx
        width, height = self._frame_size() if self._frame_size is not None else (0, 0)
        unchanged = (width, height) == (configured.image_width_px, configured.image_height_px)
        if min(width, height) <= 0 or unchanged:
            return configured
        return replace(configured, image_width_px=width, image_height_px=height)

    # -- snapshot worker ---------------------------------------------------------------------------
    def start(self) -> None:
        """Save snapshots on a worker thread (without it they are saved on the receiving thread)."""
        if self._worker is None:
            self._worker = threading.Thread(target=self._snapshot_loop, name="camera-snapshots", daemon=True)
            self._worker.start()

    def close(self) -> None:
        worker, self._worker = self._worker, None
        if worker is not None:
            try:
                self._snapshots.put(None, timeout=1.0)
            except queue.Full:
                log.warning("snapshot worker busy at shutdown")
            worker.join(timeout=2.0)

    def _snapshot_loop(self) -> None:
        while (job := self._snapshots.get()) is not None:
            try:
                self._snapshot(*job)
            except Exception:  # the worker must outlive one bad snapshot, or every later one is refused
                log.exception("snapshot failed")

    def _request_snapshot(self, cmd: CommandIn, sender: Sender) -> None:
        if not self._snapshot_rate.allow():
            self.snapshots_refused += 1
            log.info("snapshot refused: over the snapshot rate limit")
            _send_ack(sender, cmd, TEMPORARILY_REJECTED)
            return
        # until it is saved, a retransmission is answered IN_PROGRESS, not queued again
        self.recent.remember(cmd, IN_PROGRESS, self.clock.now_s())
        if self._worker is None:
            self._snapshot(cmd, sender)
            return
        try:
            self._snapshots.put_nowait((cmd, sender))
        except queue.Full:
            self.snapshots_refused += 1
            self.recent.settle(cmd, TEMPORARILY_REJECTED, self.clock.now_s())
            _send_ack(sender, cmd, TEMPORARILY_REJECTED)

    def _ack(self, sender: Sender, cmd: CommandIn, result: int, reason: str = "") -> None:
        """The final COMMAND_ACK for ``cmd``, remembered (with the reason line sent after it)
        for its retransmissions."""
        self.recent.remember(cmd, result, self.clock.now_s(), reason)
        _send_ack(sender, cmd, result)

    def _snapshot(self, cmd: CommandIn, sender: Sender) -> None:
        try:
            result, path = self.apply_action(Action(ActionKind.SNAPSHOT))
        except Exception:
            log.exception("snapshot failed")
            result, path = FAILED, ""
        if result == ACCEPTED:
            self._prune_snapshots(path)
        try:
            self.recent.settle(cmd, result, self.clock.now_s())
            _send_ack(sender, cmd, result)
            if result == ACCEPTED:
                self._send_captured(sender, path)
        except OSError as exc:
            log.debug("camera endpoint send failed: %s", exc)

    def _prune_snapshots(self, path: str) -> None:
        """Keep the newest ``snapshots_kept`` snapshot files beside the one just written."""
        p = Path(path)
        if not (p.is_absolute() and p.name.startswith("snapshot-") and p.is_file()):
            return  # not a file the daemon wrote: nothing to tidy beside it
        try:
            files = sorted(p.parent.glob("snapshot-*.jpg"), key=lambda f: f.stat().st_mtime)
            for old in files[: max(0, len(files) - self.snapshots_kept)]:
                if old != p:
                    old.unlink(missing_ok=True)
        except OSError as exc:
            log.warning("cannot tidy the snapshots in %s: %s", p.parent, exc)

    # -- receive -----------------------------------------------------------------------------------
    def on_message(self, msg: Any, sender: Sender) -> None:
        """Handler for every received message on an endpoint; acts on commands addressed to us."""
        kind = msg.get_type()
        if kind not in ("COMMAND_LONG", "COMMAND_INT"):
            return
        if msg.target_system not in (0, self.sysid):
            return
        broadcast = msg.target_component == 0
        if not broadcast and msg.target_component != self.ctx.camera_compid:
            return
        cmd = _command_in(msg)
        refusal = self.policy.refusal(cmd, msg.get_signed())
        if refusal is not None:
            self.commands_refused += 1
            # the first ones, then one in a thousand: a flood must not fill the log
            if self.commands_refused <= 20 or self.commands_refused % 1000 == 0:
                log.warning("%s (%d refused so far)", refusal, self.commands_refused)
            # answered, but never remembered: an unauthenticated copy must not change what the
            # sender's real retransmissions get (nor supersede its selection, as a STOP would)
            # rate-limited as read-only replies are, on a limiter of their own: a flood of forged
            # ids must not become a flood of DENIED, nor silence the genuine GCS's replies
            if not broadcast and self.refusals.allow((cmd.source_system, cmd.source_component)):
                _send_ack(sender, cmd, DENIED)
            return
        repeat = self.recent.repeat_result(cmd, self.clock.now_s())
        if repeat is not None:
            repeat_result, repeat_reason = repeat
            log.info(
                "command %d from %d/%d repeated (confirmation %d): answered %d again, not redone",
                cmd.command,
                cmd.source_system,
                cmd.source_component,
                cmd.confirmation,
                repeat_result,
            )
            _send_ack(sender, cmd, repeat_result)
            if repeat_reason:
                sender.send("statustext_send", mavlink.MAV_SEVERITY_INFO, repeat_reason.encode()[:50])
            return
        result, action = handle_command(cmd, self.ctx)
        if broadcast and result != ACCEPTED:
            return  # a broadcast for some other component: stay quiet
        sent_by = (cmd.source_system, cmd.source_component)
        if action is not None and action.kind == ActionKind.SEND_MESSAGE and not self.replies.allow(sent_by):
            return  # no answer at all: a flood of requests must not become a bigger flood
        if action is not None and action.kind == ActionKind.SNAPSHOT:
            self._request_snapshot(cmd, sender)  # answered once saved
            return
        text = ""
        if result == ACCEPTED and action is not None:
            try:
                result, text = self._act(action, sender)
            except Exception:  # the requester still gets an answer, and the receive thread lives on
                log.exception("operator action %s failed", action.kind.value)
                result, text = FAILED, ""
        if result == DENIED and not text:
            text = denial_reason(cmd, self.ctx)
        self._ack(sender, cmd, result, text)
        if text:
            sender.send("statustext_send", mavlink.MAV_SEVERITY_INFO, text.encode()[:50])

    def _act(self, action: Action, sender: Sender) -> tuple[int, str]:
        if action.kind == ActionKind.SEND_MESSAGE:
            self.send_message(action.message_id, sender)
            return ACCEPTED, ""
        if action.kind == ActionKind.SET_INTERVAL:
            ep = self._endpoint(sender)
            if ep is not None:
                interval_s = action.interval_us / 1e6 if action.interval_us > 0 else 0.0
                if action.message_id == MSG_CAMERA_INFORMATION:
                    ep.info_interval_s, ep.next_info_s = interval_s, self.clock.now_s()
                else:
                    ep.status_interval_s, ep.next_status_s = interval_s, self.clock.now_s()
            return ACCEPTED, ""
        return self.apply_action(action)

    # -- send --------------------------------------------------------------------------------------
    def send_message(self, message_id: int, sender: Sender) -> None:
        if message_id == MSG_CAMERA_INFORMATION:
            self._send_information(sender)
        elif message_id == MSG_VIDEO_STREAM_INFORMATION:
            w, h = self.ctx.image_width_px, self.ctx.image_height_px
            sender.send(
                "video_stream_information_send",
                1,
                1,
                mavlink.VIDEO_STREAM_TYPE_RTSP,
                mavlink.VIDEO_STREAM_STATUS_FLAGS_RUNNING if self.video_uri else 0,
                30.0,
                w,
                h,
                0,
                0,
                round(self.hfov_deg),
                b"tracker",
                self.video_uri.encode()[:160],
            )
        elif message_id == MSG_CAMERA_TRACKING_IMAGE_STATUS:
            # the values and the state line carry no target: only on a direct (unrouted) endpoint
            ep = self._endpoint(sender)
            self._send_status(sender, with_values=ep is not None and not ep.routed)

    def _send_captured(self, sender: Sender, path: str) -> None:
        self._images += 1
        t_ms = time_boot_ms(self.clock)
        sender.send(
            "camera_image_captured_send",
            t_ms,
            0,
            0,
            0,
            0,
            0,
            0,
            [1.0, 0.0, 0.0, 0.0],
            self._images - 1,
            1,
            f"file://{path}".encode()[:205],
        )

    def _send_information(self, sender: Sender) -> None:
        w, h = self.ctx.image_width_px, self.ctx.image_height_px
        fx_px = (w / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
        focal_mm = fx_px * SENSOR_WIDTH_MM / w
        flags = mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_POINT | mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_RECTANGLE
        if self.video_uri:
            # only a stream with a URI: QGC's VideoManager makes an announced RTSP stream its video
            # source, and an empty URI had replaced the operator's own (UDP 5600, say) with nothing
            flags |= mavlink.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM
        vendor = list(b"tsiamtpn-follow".ljust(32, b"\0"))
        model = list(b"T-SiamTPN tracker".ljust(32, b"\0"))
        t_ms = time_boot_ms(self.clock)
        sender.send(
            "camera_information_send",
            t_ms,
            vendor,
            model,
            1,
            focal_mm,
            SENSOR_WIDTH_MM,
            SENSOR_WIDTH_MM * h / w,
            w,
            h,
            0,
            flags,
            0,
            b"",
            0,
            0,
        )

    def _send_status(self, sender: Sender, *, with_values: bool = False) -> None:
        st = self.get_status()
        nan = math.nan
        target_data = TARGET_DATA_IN_STATUS
        if st.box_norm is not None and st.status_flags != STATUS_IDLE:
            x0, y0, x1, y1 = st.box_norm
            px, py = (x0 + x1) / 2.0, (y0 + y1) / 2.0
            radius = (x1 - x0) / 2.0 if st.tracking_mode == 1 else nan
        else:
            x0 = y0 = x1 = y1 = px = py = radius = nan
            target_data = 0  # no target: the message carries none
        sender.send(
            "camera_tracking_image_status_send",
            st.status_flags,
            st.tracking_mode,
            target_data,
            px,
            py,
            radius,
            x0,
            y0,
            x1,
            y1,
        )
        if with_values:
            t_ms = time_boot_ms(self.clock)
            for name, value in st.values.items():
                sender.send("named_value_float_send", t_ms, name.encode()[:10], float(value))
            if st.text:
                sender.send("statustext_send", mavlink.MAV_SEVERITY_INFO, st.text.encode()[:50])

    def tick(self) -> None:
        """Heartbeats at 1 Hz and status streams on every endpoint; call it often (>= 20 Hz)."""
        now = self.clock.now_s()
        with self._lock:
            endpoints = list(self._endpoints)
        notices = self.take_notices() if self.take_notices is not None else []
        for ep in endpoints:
            try:
                for text in notices:
                    ep.sender.send("statustext_send", mavlink.MAV_SEVERITY_WARNING, text.encode()[:50])
                if now >= ep.next_heartbeat_s:
                    ep.sender.send(
                        "heartbeat_send",
                        mavlink.MAV_TYPE_CAMERA,
                        mavlink.MAV_AUTOPILOT_INVALID,
                        0,
                        0,
                        mavlink.MAV_STATE_ACTIVE,
                    )
                    ep.next_heartbeat_s = now + 1.0
                if ep.status_interval_s > 0 and now >= ep.next_status_s:
                    self._send_status(ep.sender)
                    ep.next_status_s = max(ep.next_status_s + ep.status_interval_s, now)
                if ep.info_interval_s > 0 and now >= ep.next_info_s:
                    self._send_information(ep.sender)
                    ep.next_info_s = max(ep.next_info_s + ep.info_interval_s, now)
            except OSError as exc:
                log.debug("camera endpoint send failed: %s", exc)
