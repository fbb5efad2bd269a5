"""MAVLink camera component (compid 100, MAV_TYPE_CAMERA) that lets a GCS or the CLI pick the target.

It answers CAMERA_INFORMATION with the tracking flags, turns TRACK_RECTANGLE / TRACK_POINT / STOP into
daemon actions through ``companion.operator.handle_command`` (the one code path) and streams
CAMERA_TRACKING_IMAGE_STATUS at the rate a GCS asked for with SET_MESSAGE_INTERVAL.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink import mavutil

import companion.link  # noqa: F401  (selects MAVLink 2 in mavutil)
from companion.clock import Clock, MonotonicClock
from companion.link.pymavlink_link import Sender
from companion.operator import (
    ACCEPTED,
    DENIED,
    MSG_CAMERA_INFORMATION,
    MSG_CAMERA_TRACKING_IMAGE_STATUS,
    MSG_VIDEO_STREAM_INFORMATION,
    Action,
    ActionKind,
    CommandIn,
    OperatorContext,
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
    next_heartbeat_s: float = 0.0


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
    ) -> None:
        self.ctx = ctx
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

    def attach(self, sender: Sender) -> None:
        with self._lock:
            self._endpoints.append(_Endpoint(sender, status_interval_s=self.default_interval_s))

    def _endpoint(self, sender: Sender) -> _Endpoint | None:
        with self._lock:
            return next((e for e in self._endpoints if e.sender is sender), None)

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
        if kind == "COMMAND_LONG":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        else:  # COMMAND_INT: x, y are integers; only the float params matter for our commands
            params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        cmd = CommandIn(
            command=msg.command,
            params=params,
            source_system=msg.get_srcSystem(),
            source_component=msg.get_srcComponent(),
            target_component=msg.target_component,
        )
        refusal = self.policy.refusal(cmd, msg.get_signed())
        if refusal is not None:
            self.commands_refused += 1
            # the first ones, then one in a thousand: a flood must not fill the log
            if self.commands_refused <= 20 or self.commands_refused % 1000 == 0:
                log.warning("%s (%d refused so far)", refusal, self.commands_refused)
            result, action = DENIED, None
        else:
            result, action = handle_command(cmd, self.ctx)
        if broadcast and result != ACCEPTED:
            return  # a broadcast for some other component: stay quiet
        text = ""
        if result == ACCEPTED and action is not None:
            result, text = self._act(action, sender)
        sender.send("command_ack_send", cmd.command, result, 0, 0, cmd.source_system, cmd.source_component)
        if action is not None and action.kind == ActionKind.SNAPSHOT:
            if result == ACCEPTED:
                self._send_captured(sender, text)
        elif text:
            sender.send("statustext_send", mavlink.MAV_SEVERITY_INFO, text.encode()[:50])

    def _act(self, action: Action, sender: Sender) -> tuple[int, str]:
        if action.kind == ActionKind.SEND_MESSAGE:
            self.send_message(action.message_id, sender)
            return ACCEPTED, ""
        if action.kind == ActionKind.SET_INTERVAL:
            ep = self._endpoint(sender)
            if ep is not None:
                ep.status_interval_s = action.interval_us / 1e6 if action.interval_us > 0 else 0.0
                ep.next_status_s = self.clock.now_s()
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
            self._send_status(sender, with_values=True)

    def _send_captured(self, sender: Sender, path: str) -> None:
        self._images += 1
        t_ms = int(self.clock.now_s() * 1000) & 0xFFFFFFFF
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
        flags = (
            mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_POINT
            | mavlink.CAMERA_CAP_FLAGS_HAS_TRACKING_RECTANGLE
            | mavlink.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM
        )
        vendor = list(b"tsiamtpn-follow".ljust(32, b"\0"))
        model = list(b"T-SiamTPN tracker".ljust(32, b"\0"))
        t_ms = int(self.clock.now_s() * 1000) & 0xFFFFFFFF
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
        if st.box_norm is not None and st.status_flags != STATUS_IDLE:
            x0, y0, x1, y1 = st.box_norm
            px, py = (x0 + x1) / 2.0, (y0 + y1) / 2.0
            radius = (x1 - x0) / 2.0 if st.tracking_mode == 1 else nan
        else:
            x0 = y0 = x1 = y1 = px = py = radius = nan
        sender.send(
            "camera_tracking_image_status_send",
            st.status_flags,
            st.tracking_mode,
            TARGET_DATA_IN_STATUS,
            px,
            py,
            radius,
            x0,
            y0,
            x1,
            y1,
        )
        if with_values:
            t_ms = int(self.clock.now_s() * 1000) & 0xFFFFFFFF
            for name, value in st.values.items():
                sender.send("named_value_float_send", t_ms, name.encode()[:10], float(value))
            if st.text:
                sender.send("statustext_send", mavlink.MAV_SEVERITY_INFO, st.text.encode()[:50])

    def tick(self) -> None:
        """Heartbeats at 1 Hz and status streams on every endpoint; call it often (>= 20 Hz)."""
        now = self.clock.now_s()
        with self._lock:
            endpoints = list(self._endpoints)
        for ep in endpoints:
            try:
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
            except OSError as exc:
                log.debug("camera endpoint send failed: %s", exc)
