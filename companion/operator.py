"""Operator commands (camera-tracking protocol), one code path for the GCS camera component and the CLI.

``handle_command`` is a pure function of (command, context) -> (ack result, action): it touches no
socket and no daemon state, so authorization can wrap it and fuzzers can drive it.
"""

from __future__ import annotations

import enum
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import NamedTuple

# MAVLink ids used here (common.xml)
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_CAMERA_INFORMATION = 521
MAV_CMD_IMAGE_START_CAPTURE = 2000
MAV_CMD_CAMERA_TRACK_POINT = 2004
MAV_CMD_CAMERA_TRACK_RECTANGLE = 2005
MAV_CMD_CAMERA_STOP_TRACKING = 2010

MSG_CAMERA_INFORMATION = 259
MSG_VIDEO_STREAM_INFORMATION = 269
MSG_CAMERA_TRACKING_IMAGE_STATUS = 275

ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED, IN_PROGRESS = 0, 1, 2, 3, 4, 5

SUPPORTED_MESSAGES = (MSG_CAMERA_INFORMATION, MSG_VIDEO_STREAM_INFORMATION, MSG_CAMERA_TRACKING_IMAGE_STATUS)


@dataclass(frozen=True)
class NormBox:
    """Box in normalized image coordinates (0..1, origin top-left): corners (x0, y0) and (x1, y1)."""

    x0: float
    y0: float
    x1: float
    y1: float

    def to_pixels(self, width_px: int, height_px: int) -> tuple[float, float, float, float]:
        """(x, y, w, h) in pixels."""
        return (
            self.x0 * width_px,
            self.y0 * height_px,
            (self.x1 - self.x0) * width_px,
            (self.y1 - self.y0) * height_px,
        )


class ActionKind(enum.Enum):
    SELECT = "select"  # start tracking ``box``
    STOP = "stop"  # stop tracking and commanding
    SEND_MESSAGE = "send_message"  # reply with message ``message_id`` once
    SET_INTERVAL = "set_interval"  # stream ``message_id`` every ``interval_us`` (<= 0: off)
    SNAPSHOT = "snapshot"  # save the current frame with a grid


@dataclass(frozen=True)
class Action:
    kind: ActionKind
    box: NormBox | None = None
    tracking_mode: int = 0  # 1 point, 2 rectangle (CAMERA_TRACKING_MODE)
    message_id: int = 0
    interval_us: int = 0


@dataclass(frozen=True)
class CommandIn:
    """A COMMAND_LONG/COMMAND_INT as received: id, the seven params, and who sent it to whom."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    source_system: int = 255
    source_component: int = 190
    target_component: int = 0
    confirmation: int = 0  # COMMAND_LONG's retransmission counter (COMMAND_INT has none: 0)
    # COMMAND_INT carries no retransmission counter: a copy can only be told by being identical
    counted: bool = True


@dataclass(frozen=True)
class OperatorContext:
    camera_compid: int = 100
    image_width_px: int = 1280
    image_height_px: int = 720
    min_box_px: float = 4.0
    point_default_radius: float = 0.04  # of image width, when TRACK_POINT sends radius 0
    min_interval_us: int = 20_000  # fastest status stream we agree to (50 Hz)
    # a video stream to announce (mavlink.video_uri set): without one, VIDEO_STREAM_INFORMATION is
    # UNSUPPORTED (QGC took an empty RTSP stream for its video source, and the operator's went dark)
    video_stream: bool = True


def _finite(*values: float) -> bool:
    return all(isinstance(v, int | float) and math.isfinite(v) for v in values)


def _camera_id_ok(value: float, cmd: CommandIn, ctx: OperatorContext) -> bool:
    # 0 = all cameras, NaN = unset (older senders), our compid; 1 ("the first camera") only when
    # addressed to our component: in a broadcast, ids 1-6 name the autopilot's own cameras
    if not math.isfinite(value):
        return True
    if value == 1.0:
        return cmd.target_component == ctx.camera_compid
    return value in (0.0, float(ctx.camera_compid))


def rectangle_refusal(x0: float, y0: float, x1: float, y1: float, ctx: OperatorContext) -> str | None:
    """Why the box is not one we track (a line for the operator), or None for a valid,
    non-inverted box inside the image and at least ``min_box_px`` on each side."""
    if not _finite(x0, y0, x1, y1):
        return "box corner not a number"
    if not (0.0 <= x0 < x1 <= 1.0 and 0.0 <= y0 < y1 <= 1.0):
        return "box not inside the image, or inverted"
    if (x1 - x0) * ctx.image_width_px < ctx.min_box_px or (y1 - y0) * ctx.image_height_px < ctx.min_box_px:
        return f"box under {ctx.min_box_px:g} px a side"
    return None


def rectangle_box(x0: float, y0: float, x1: float, y1: float, ctx: OperatorContext) -> NormBox | None:
    """The box if :func:`rectangle_refusal` finds nothing wrong with it, else None."""
    if rectangle_refusal(x0, y0, x1, y1, ctx) is not None:
        return None
    return NormBox(x0, y0, x1, y1)


def point_refusal(x: float, y: float, radius: float) -> str | None:
    """Why the point is not one we track, or None (any valid point gives a box: see point_box)."""
    if not _finite(x, y, radius) or not (0.0 <= x <= 1.0 and 0.0 <= y <= 1.0 and 0.0 <= radius <= 1.0):
        return "point or radius not in 0..1"
    return None


def point_box(x: float, y: float, radius: float, ctx: OperatorContext) -> NormBox | None:
    """Square box of half-side ``radius`` (fraction of image width) around the point, clipped to the image."""
    if point_refusal(x, y, radius) is not None:
        return None
    # "0 is one pixel": any radius gives at least the smallest box we track
    smallest = ctx.min_box_px / (2.0 * ctx.image_width_px) * (1.0 + 1e-9)  # rounding: not below it
    r = max(radius, smallest) if radius > 0 else ctx.point_default_radius
    half_w = r
    half_h = r * ctx.image_width_px / ctx.image_height_px
    x0, x1 = _clip_span(x, half_w, 2.0 * smallest)
    y0, y1 = _clip_span(y, half_h, 2.0 * smallest * ctx.image_width_px / ctx.image_height_px)
    return rectangle_box(x0, y0, x1, y1, ctx)


def _clip_span(centre: float, half: float, least: float) -> tuple[float, float]:
    """``centre`` ± ``half`` clipped to 0..1, and at least ``least`` long: a small box at the edge
    is moved inside rather than cut below the smallest we track (it had been refused)."""
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    if hi - lo < least:
        lo = min(max(0.0, centre - least / 2.0), 1.0 - least)
        hi = lo + least
    return lo, hi


def denial_reason(cmd: CommandIn, ctx: OperatorContext) -> str:
    """The operator's line for a track or stop command :func:`handle_command` answered DENIED
    (a bare DENIED left them guessing: a box 2 px wide, a point off the image)."""
    p = cmd.params
    camera_param = {
        MAV_CMD_CAMERA_TRACK_RECTANGLE: 4,
        MAV_CMD_CAMERA_TRACK_POINT: 3,
        MAV_CMD_CAMERA_STOP_TRACKING: 0,
    }.get(cmd.command)
    if camera_param is None:  # another command's DENIED (a stream interval out of range): no line
        return ""
    if not _camera_id_ok(p[camera_param], cmd, ctx):
        return f"camera id {p[camera_param]:g} is not this camera"
    if cmd.command == MAV_CMD_CAMERA_TRACK_RECTANGLE:
        return rectangle_refusal(p[0], p[1], p[2], p[3], ctx) or ""
    if cmd.command == MAV_CMD_CAMERA_TRACK_POINT:
        return point_refusal(p[0], p[1], p[2]) or ""
    return ""


# Messages a GCS may ask to have streamed (SET_MESSAGE_INTERVAL): (interval for "default" 0, the
# fastest we agree to), µs. Status: QGC's 2 Hz. Camera information: Mission Planner asks for it
# every 30 s and checks its tracking flags before it offers tracking; it hardly changes.
STREAMED_MESSAGES = {
    MSG_CAMERA_TRACKING_IMAGE_STATUS: (500_000, 0),
    MSG_CAMERA_INFORMATION: (30_000_000, 1_000_000),
}


def handle_command(cmd: CommandIn, ctx: OperatorContext) -> tuple[int, Action | None]:
    """COMMAND_ACK result for ``cmd`` and what the daemon should do (None: nothing)."""
    p = cmd.params
    if cmd.command == MAV_CMD_CAMERA_TRACK_RECTANGLE:
        if not _camera_id_ok(p[4], cmd, ctx):
            return DENIED, None
        box = rectangle_box(p[0], p[1], p[2], p[3], ctx)
        if box is None:
            return DENIED, None
        return ACCEPTED, Action(ActionKind.SELECT, box=box, tracking_mode=2)
    if cmd.command == MAV_CMD_CAMERA_TRACK_POINT:
        if not _camera_id_ok(p[3], cmd, ctx):
            return DENIED, None
        box = point_box(p[0], p[1], p[2], ctx)
        if box is None:
            return DENIED, None
        return ACCEPTED, Action(ActionKind.SELECT, box=box, tracking_mode=1)
    if cmd.command == MAV_CMD_CAMERA_STOP_TRACKING:
        if not _camera_id_ok(p[0], cmd, ctx):
            return DENIED, None
        return ACCEPTED, Action(ActionKind.STOP)
    if cmd.command == MAV_CMD_REQUEST_MESSAGE:
        if not _finite(p[0]) or int(p[0]) not in SUPPORTED_MESSAGES:
            return UNSUPPORTED, None
        if int(p[0]) == MSG_VIDEO_STREAM_INFORMATION and not ctx.video_stream:
            return UNSUPPORTED, None
        return ACCEPTED, Action(ActionKind.SEND_MESSAGE, message_id=int(p[0]))
    if cmd.command == MAV_CMD_REQUEST_CAMERA_INFORMATION:
        return ACCEPTED, Action(ActionKind.SEND_MESSAGE, message_id=MSG_CAMERA_INFORMATION)
    if cmd.command == MAV_CMD_SET_MESSAGE_INTERVAL:
        if not _finite(p[0]) or int(p[0]) not in STREAMED_MESSAGES:
            return UNSUPPORTED, None
        # -1 stops the stream, 0 asks for the default rate, others are microseconds (33333.3 is
        # 30 Hz): a value between them means neither (-0.5 and 0.5 had been taken for 0)
        if not _finite(p[1]) or p[1] < -1 or (-1 < p[1] < 1 and p[1] != 0):
            return DENIED, None
        message_id = int(p[0])
        default_us, fastest_us = STREAMED_MESSAGES[message_id]
        interval = int(p[1]) or default_us
        if 0 < interval < max(fastest_us, ctx.min_interval_us):
            return DENIED, None
        return ACCEPTED, Action(ActionKind.SET_INTERVAL, message_id=message_id, interval_us=interval)
    if cmd.command == MAV_CMD_IMAGE_START_CAPTURE:
        # single image only (param3 = 1 image, 0 would mean "until stopped")
        if not _finite(p[2]) or int(p[2]) != 1:
            return UNSUPPORTED, None
        return ACCEPTED, Action(ActionKind.SNAPSHOT)
    return UNSUPPORTED, None


# Commands with an effect a retransmission must not repeat. Requests for information are left out:
# their reply is lost with the ACK as often as not, so answering a repeat again is what the GCS needs.
# STOP is left out too: stopping twice does no harm, and a STOP whose first copy was lost must never
# be taken for a repeat of an earlier one (it would be ACKed and the daemon would keep following).
REPEAT_SENSITIVE = (
    MAV_CMD_CAMERA_TRACK_POINT,
    MAV_CMD_CAMERA_TRACK_RECTANGLE,
    MAV_CMD_IMAGE_START_CAPTURE,
)
# A STOP, or a selection carried out, supersedes the sender's earlier selections: a copy of one of
# those is no longer carried out. (A snapshot or a refused selection changes no target.)
SELECTIONS = (MAV_CMD_CAMERA_TRACK_POINT, MAV_CMD_CAMERA_TRACK_RECTANGLE)
# QGroundControl sends a command at most 3 times, 3-3.5 s apart, every copy with confirmation 0
# (Vehicle::_sendMavCommandFromList): so many identical copies of a selection are taken for copies.
UNCOUNTED_COPIES = 2
SUPERSEDED_REASON = "copy of a selection since replaced: not redone"


class _Answered(NamedTuple):
    """What :class:`RecentCommands` keeps of an answered command."""

    t_s: float  # when its last copy came
    result: int  # the ACK sent
    superseded: bool  # by a STOP or a newer selection of its sender since
    uncounted: int = 0  # copies taken without a count (COMMAND_INT, QGC's confirmation 0)
    reason: str = ""  # the line sent after the ACK (a refusal's reason, say), sent again with a copy's


class RecentCommands:
    """Results of recently answered commands, so a retransmission is re-ACKed, not executed again.

    MAVLink command protocol: a sender that misses the ACK sends the same command again with
    ``confirmation`` incremented; the receiver answers it with the result it already gave. Without
    this a lost ACK re-selects the target (tracker and controller reset) and a late copy re-engages
    after the pilot took over. Keyed on sender (system, component), command and params. Copies
    with no count (COMMAND_INT has no counter; QGroundControl resends COMMAND_LONG with
    confirmation 0): an identical one within ``uncounted_window_s`` of the last copy is taken for
    a copy, up to UNCOUNTED_COPIES of them. A confirmation-0 COMMAND_LONG snapshot is always new
    (every click of it has the same params). An entry lasts ``ttl_s`` after the last copy seen.

    A STOP or an accepted selection from the same sender supersedes its earlier selections: their
    copies are answered DENIED and not carried out, so a selection resent after the operator's
    STOP does not re-engage. (A re-click whose first copy was lost is then DENIED too; the operator
    clicks again.) Thread-safe: the vehicle link and the operator endpoint call it from their own
    receive threads.
    """

    def __init__(self, ttl_s: float = 5.0, max_entries: int = 64, uncounted_window_s: float = 4.0) -> None:
        self.ttl_s = ttl_s
        self.uncounted_window_s = uncounted_window_s  # QGC resends after 3-3.5 s
        self.max_entries = max_entries  # a flood of distinct commands must not grow memory
        self._results: OrderedDict[tuple[object, ...], _Answered] = OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def _key(cmd: CommandIn) -> tuple[object, ...]:
        # NaN never equals itself: map it to None so a NaN "unset" param still matches its repeat
        params = tuple(None if math.isnan(p) else p for p in cmd.params)
        return (cmd.source_system, cmd.source_component, cmd.command, cmd.counted, params)

    def repeat_result(self, cmd: CommandIn, now_s: float) -> tuple[int, str] | None:
        """The result and reason line already sent if ``cmd`` is a retransmission of a recent
        command (``DENIED`` once superseded, with a line that says so), else None."""
        counted_copy = cmd.counted and cmd.confirmation > 0
        if cmd.command not in REPEAT_SENSITIVE or (
            cmd.counted and not counted_copy and cmd.command not in SELECTIONS
        ):
            return None
        with self._lock:
            self._expire_locked(now_s)
            key = self._key(cmd)
            entry = self._results.get(key)
            if entry is None:
                return None
            if not counted_copy and (
                now_s - entry.t_s > self.uncounted_window_s or entry.uncounted >= UNCOUNTED_COPIES
            ):
                return None
            # each copy keeps the entry alive: a late copy counts from the last one seen
            self._results[key] = entry._replace(t_s=now_s, uncounted=entry.uncounted + (not counted_copy))
            self._results.move_to_end(key)  # kept in time order: expiry reads from the front
        if entry.superseded:
            return DENIED, SUPERSEDED_REASON
        return entry.result, entry.reason

    def remember(self, cmd: CommandIn, result: int, now_s: float, reason: str = "") -> None:
        """Record the final result (and reason line) sent for ``cmd``: what its retransmissions
        will get. A STOP or an accepted selection supersedes the sender's earlier selections:
        their copies get DENIED from now on. A temporary rejection is not final: a retry is
        evaluated."""
        if cmd.command not in (*REPEAT_SENSITIVE, MAV_CMD_CAMERA_STOP_TRACKING):
            return
        with self._lock:
            self._expire_locked(now_s)
            key = self._key(cmd)
            self._results.pop(key, None)  # kept in time order: expiry reads from the front
            if result == TEMPORARILY_REJECTED:
                return  # it did nothing: nothing superseded, and its retry is evaluated afresh
            if cmd.command == MAV_CMD_CAMERA_STOP_TRACKING or (
                cmd.command in SELECTIONS and result == ACCEPTED
            ):
                sender = (cmd.source_system, cmd.source_component)
                for k in [k for k in self._results if k[:2] == sender and k[2] in SELECTIONS]:
                    self._results[k] = self._results[k]._replace(superseded=True)
            if cmd.command not in REPEAT_SENSITIVE:
                return
            self._results[key] = _Answered(now_s, result, False, reason=reason)
            while len(self._results) > self.max_entries:
                self._results.popitem(last=False)

    def settle(self, cmd: CommandIn, result: int, now_s: float) -> None:
        """The final result of a command remembered as ``IN_PROGRESS`` (a snapshot, queued; never
        superseded, as only selections are). Only its own entry changes."""
        with self._lock:
            key = self._key(cmd)
            if key not in self._results:
                return  # expired
            if result == TEMPORARILY_REJECTED:
                del self._results[key]
            else:
                self._results[key] = _Answered(now_s, result, False)
                self._results.move_to_end(key)

    def _expire_locked(self, now_s: float) -> None:
        while self._results:
            t_s = next(iter(self._results.values())).t_s
            if now_s - t_s <= self.ttl_s and t_s <= now_s:  # t_s > now_s: the clock went back
                break
            self._results.popitem(last=False)
