"""The camera component's command handling against the MAVLink command and camera protocols:
retransmissions after a STOP, COMMAND_INT copies, refused commands, camera ids, parameter checks,
streamed messages."""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.camera_component import CameraComponent, TrackingStatus
from companion.operator import (
    ACCEPTED,
    DENIED,
    MAV_CMD_CAMERA_STOP_TRACKING,
    MAV_CMD_CAMERA_TRACK_POINT,
    MAV_CMD_CAMERA_TRACK_RECTANGLE,
    MAV_CMD_IMAGE_START_CAPTURE,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MSG_CAMERA_INFORMATION,
    MSG_CAMERA_TRACKING_IMAGE_STATUS,
    Action,
    ActionKind,
    OperatorContext,
)
from companion.security import CommandPolicy
from tests.security.mavlink_fuzz import ManualClock

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
RECT = (0.45, 0.30, 0.55, 0.70)


class Wire:
    """A sender that keeps what the component sent."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, tuple[Any, ...]]] = []

    def send(self, method: str, *args: Any, **kwargs: Any) -> None:
        self.sent.append((method, args))

    def acks(self) -> list[tuple[int, int]]:
        return [(a[0], a[1]) for m, a in self.sent if m == "command_ack_send"]

    def of(self, method: str) -> list[tuple[Any, ...]]:
        return [a for m, a in self.sent if m == method]


def _parsed(msg: Any, signed: bool = False) -> Any:
    (out,) = mavlink.MAVLink(None).parse_buffer(bytes(msg.pack(GCS)))
    out._signed = signed  # what MAVLink 2 signing verification sets on a good signature
    return out


def long(command: int, *params: float, confirmation: int = 0, target: int = 100, signed: bool = False) -> Any:
    p = [*params, *([0.0] * (7 - len(params)))]
    return _parsed(mavlink.MAVLink_command_long_message(1, target, command, confirmation, *p), signed)


def command_int(
    command: int, p1: float, p2: float, p3: float, p4: float, target: int = 100, x: int = 0
) -> Any:
    return _parsed(
        mavlink.MAVLink_command_int_message(1, target, 0, command, 0, 0, p1, p2, p3, p4, x, 0, 0.0)
    )


def component(require_signed: bool = False) -> tuple[CameraComponent, list[Action], Wire, ManualClock]:
    actions: list[Action] = []

    def apply(action: Action) -> tuple[int, str]:
        actions.append(action)
        return ACCEPTED, ""

    clock = ManualClock()
    cam = CameraComponent(
        OperatorContext(camera_compid=100, image_width_px=640, image_height_px=360),
        apply,
        TrackingStatus,
        sysid=1,
        hfov_deg=90.0,
        clock=clock,
        policy=CommandPolicy.of([255], require_signed=require_signed),
    )
    wire = Wire()
    cam.attach(wire)  # type: ignore[arg-type]
    return cam, actions, wire, clock


def kinds(actions: list[Action]) -> list[ActionKind]:
    return [a.kind for a in actions]


def test_a_selection_resent_after_the_operators_stop_is_denied_not_carried_out() -> None:
    """TRACK (its ACK lost), STOP, then the GCS's retransmission of the TRACK: the STOP had wiped
    the record of the selection, so the copy was taken for a new one and the vehicle followed again
    after an acknowledged STOP. QGroundControl resends with confirmation 0, 3-3.5 s on: the same.
    A new click, past QGC's resends, still selects."""
    for qgc in (False, True):
        cam, actions, wire, clock = component()
        cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT), wire)
        clock.t_s += 1.0
        cam.on_message(long(MAV_CMD_CAMERA_STOP_TRACKING), wire)
        clock.t_s += 2.2
        cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT, confirmation=0 if qgc else 1), wire)
        assert wire.acks()[-1] == (MAV_CMD_CAMERA_TRACK_RECTANGLE, DENIED)
        assert kinds(actions) == [ActionKind.SELECT, ActionKind.STOP]
        clock.t_s += 4.5
        cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT), wire)
        assert kinds(actions) == [ActionKind.SELECT, ActionKind.STOP, ActionKind.SELECT]


def test_a_copy_of_a_command_int_selection_is_acked_not_carried_out_again() -> None:
    """COMMAND_INT has no retransmission counter, so every copy re-selected (tracker and
    controller reset at a stale box) and a copy late after a STOP re-engaged."""
    cam, actions, wire, clock = component()
    cam.on_message(command_int(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT), wire)
    clock.t_s += 1.0
    cam.on_message(command_int(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT), wire)
    assert wire.acks() == [(MAV_CMD_CAMERA_TRACK_RECTANGLE, ACCEPTED)] * 2
    assert kinds(actions) == [ActionKind.SELECT]
    cam.on_message(long(MAV_CMD_CAMERA_STOP_TRACKING), wire)
    clock.t_s += 0.5
    cam.on_message(command_int(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT), wire)
    assert wire.acks()[-1] == (MAV_CMD_CAMERA_TRACK_RECTANGLE, DENIED)
    assert kinds(actions) == [ActionKind.SELECT, ActionKind.STOP]
    clock.t_s += 4.5  # long after: the operator selecting the same box again
    cam.on_message(command_int(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT), wire)
    assert kinds(actions) == [ActionKind.SELECT, ActionKind.STOP, ActionKind.SELECT]


def test_refused_unsigned_commands_leave_the_retransmission_record_alone() -> None:
    """With signing required, an unsigned replay of the operator's TRACK (DENIED) overwrote the
    ACCEPTED its real retransmission should get; an unsigned STOP wiped the record, so the signed
    retransmission selected again."""
    cam, actions, wire, clock = component(require_signed=True)
    cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT, signed=True), wire)
    clock.t_s += 0.2
    cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT), wire)  # the replay, unsigned
    cam.on_message(long(MAV_CMD_CAMERA_STOP_TRACKING), wire)  # spoofed, unsigned
    clock.t_s += 0.8
    cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT, confirmation=1, signed=True), wire)
    results = [r for _, r in wire.acks()]
    assert results == [ACCEPTED, DENIED, DENIED, ACCEPTED]
    assert kinds(actions) == [ActionKind.SELECT]


def test_camera_id_1_in_a_broadcast_is_the_autopilots_camera_not_ours() -> None:
    """Ids 1-6 name cameras attached to the autopilot: a broadcast TRACK for camera 1 started
    follow-me here. Addressed to our component, 1 (the first camera) is still ours."""
    cam, actions, wire, _ = component()
    cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT, 1.0, target=0), wire)
    assert actions == [] and wire.acks() == []  # a broadcast not for us: no answer
    cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT, 0.0, target=0), wire)
    cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.1, 0.1, 0.3, 0.3, 1.0, target=100), wire)
    assert kinds(actions) == [ActionKind.SELECT] * 2


def test_set_message_interval_refuses_nan_and_intervals_below_minus_one() -> None:
    cam, _, wire, _ = component()
    status = MSG_CAMERA_TRACKING_IMAGE_STATUS
    for interval in (math.nan, -7.0):
        cam.on_message(long(MAV_CMD_SET_MESSAGE_INTERVAL, status, interval), wire)
    cam.on_message(long(MAV_CMD_SET_MESSAGE_INTERVAL, status, -1.0), wire)
    assert [r for _, r in wire.acks()] == [DENIED, DENIED, ACCEPTED]


def test_a_small_point_radius_gives_the_smallest_box_not_a_refusal() -> None:
    """The protocol says a radius of 0 is one pixel: radius 0 gave the 4 % default, 0.001-0.003 a
    box under the 4 px minimum (DENIED), 0.004 a 5 px box."""
    cam, actions, wire, _ = component()
    for radius in (0.001, 0.003, 0.004):
        cam.on_message(long(MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, radius), wire)
    assert [r for _, r in wire.acks()] == [ACCEPTED] * 3
    widths = [(a.box.x1 - a.box.x0) * 640 for a in actions if a.box is not None]
    assert min(widths) >= 4.0 - 1e-9 and widths == sorted(widths)


def test_idle_status_says_it_carries_no_target() -> None:
    cam, _, wire, _ = component()
    cam.on_message(long(MAV_CMD_REQUEST_MESSAGE, MSG_CAMERA_TRACKING_IMAGE_STATUS), wire)
    (status,) = wire.of("camera_tracking_image_status_send")
    assert status[2] == 0 and all(math.isnan(v) for v in status[3:])


def test_camera_information_can_be_asked_for_as_a_stream() -> None:
    """Mission Planner asks for CAMERA_INFORMATION with SET_MESSAGE_INTERVAL (30 s) and checks its
    tracking flags before it offers tracking: it got UNSUPPORTED and nothing."""
    cam, _, wire, clock = component()
    info = MSG_CAMERA_INFORMATION
    cam.on_message(long(MAV_CMD_SET_MESSAGE_INTERVAL, info, 30_000_000), wire)
    assert wire.acks() == [(MAV_CMD_SET_MESSAGE_INTERVAL, ACCEPTED)]
    cam.tick()
    assert len(wire.of("camera_information_send")) == 1  # at once
    clock.t_s += 29.0
    cam.tick()
    assert len(wire.of("camera_information_send")) == 1
    clock.t_s += 1.5
    cam.tick()
    assert len(wire.of("camera_information_send")) == 2
    cam.on_message(long(MAV_CMD_SET_MESSAGE_INTERVAL, info, 500_000), wire)  # faster than 1 s
    cam.on_message(long(MAV_CMD_SET_MESSAGE_INTERVAL, info, -1), wire)
    assert [r for _, r in wire.acks()[1:]] == [DENIED, ACCEPTED]
    clock.t_s += 60.0
    cam.tick()
    assert len(wire.of("camera_information_send")) == 2


def test_a_snapshot_or_a_refused_selection_supersedes_nothing() -> None:
    """Any command with a final result superseded the sender's selection: after a snapshot, or a
    refused TRACK, the first TRACK's retransmission was answered DENIED while the daemon went on
    following it (the ground station showing "denied")."""
    cam, actions, wire, _ = component()
    cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT), wire)  # its ACK lost
    cam.on_message(long(MAV_CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0), wire)  # one image
    cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.6, 0.6, 0.5, 0.5), wire)  # inverted: DENIED
    cam.on_message(long(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT, confirmation=1), wire)
    assert [r for _, r in wire.acks()] == [ACCEPTED, ACCEPTED, DENIED, ACCEPTED]
    assert kinds(actions) == [ActionKind.SELECT, ActionKind.SNAPSHOT]


def test_a_command_int_rectangle_with_its_camera_id_unset_is_carried_out() -> None:
    """COMMAND_INT's "unset" is INT32_MAX (COMMAND_LONG's is NaN): it was taken for camera id
    2147483647 and DENIED."""
    cam, actions, wire, _ = component()
    cam.on_message(command_int(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT, x=2**31 - 1), wire)
    assert wire.acks() == [(MAV_CMD_CAMERA_TRACK_RECTANGLE, ACCEPTED)] and kinds(actions) == [
        ActionKind.SELECT
    ]
    cam.on_message(command_int(MAV_CMD_CAMERA_TRACK_RECTANGLE, *RECT, x=7), wire)  # another camera's
    assert wire.acks()[-1] == (MAV_CMD_CAMERA_TRACK_RECTANGLE, DENIED)
