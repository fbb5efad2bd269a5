"""Camera component under hostile or heavy request loads: read-only replies are rate-limited per
sender and addressed; on the vehicle link a status request gets only what it asked for; snapshots
run off the receive thread, rate-limited, with a bounded number of files; an action that raises is
answered FAILED; commands to the daemon's own component (191) are answered UNSUPPORTED."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.camera_component import (
    CameraComponent,
    OwnComponentResponder,
    TrackingStatus,
)
from companion.operator import (
    ACCEPTED,
    DENIED,
    FAILED,
    IN_PROGRESS,
    MAV_CMD_CAMERA_TRACK_RECTANGLE,
    MAV_CMD_IMAGE_START_CAPTURE,
    MAV_CMD_REQUEST_MESSAGE,
    MSG_CAMERA_INFORMATION,
    MSG_CAMERA_TRACKING_IMAGE_STATUS,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
    Action,
    ActionKind,
    OperatorContext,
)
from companion.security import CommandPolicy
from tests.security.mavlink_fuzz import ManualClock


class RecordingSender:
    """Stands in for ``Sender``: records the encoder calls (method name, arguments)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self._lock = threading.Lock()

    def send(self, method: str, *args: Any, **_kw: Any) -> None:
        with self._lock:
            self.calls.append((method, args))

    def names(self) -> list[str]:
        with self._lock:
            return [m for m, _ in self.calls]

    def acks(self) -> list[tuple[Any, ...]]:
        with self._lock:
            return [a for m, a in self.calls if m == "command_ack_send"]


def command(
    target_component: int,
    cmd: int,
    *params: float,
    src: tuple[int, int] = (255, 190),
    target_system: int = 1,
    confirmation: int = 0,
) -> Any:
    """A COMMAND_LONG as the link's parser hands it over (source ids from the header)."""
    enc = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    p = [*params, *([0.0] * (7 - len(params)))]
    buf = enc.command_long_encode(target_system, target_component, cmd, confirmation, *p).pack(enc)
    parser = mavlink.MAVLink(None)
    (msg,) = parser.parse_buffer(buf)
    return msg


STATUS = TrackingStatus(values={"conf": 0.9, "range_m": 10.0, "brg_deg": 3.0}, text="following / tracking")


def make_camera(
    apply: Any = None, clock: ManualClock | None = None, **kw: Any
) -> tuple[CameraComponent, list[Action]]:
    actions: list[Action] = []

    def record(action: Action) -> tuple[int, str]:
        actions.append(action)
        return ACCEPTED, "ok"

    ctx = OperatorContext(camera_compid=100, image_width_px=640, image_height_px=360)
    cam = CameraComponent(
        ctx,
        apply or record,
        lambda: STATUS,
        sysid=1,
        hfov_deg=90.0,
        clock=clock or ManualClock(),
        policy=CommandPolicy.of([255]),
        **kw,
    )
    return cam, actions


def test_status_on_the_vehicle_link_sends_only_the_status_message() -> None:
    """REQUEST_MESSAGE(275) used to get 11 messages, 10 of them untargeted (NAMED_VALUE_FLOATs, a
    STATUSTEXT) that ArduPilot forwards to every link; on the routed link only the asked-for one."""
    cam, _ = make_camera()
    routed, direct = RecordingSender(), RecordingSender()
    cam.attach(routed, routed=True)
    cam.attach(direct)
    request = command(100, MAV_CMD_REQUEST_MESSAGE, MSG_CAMERA_TRACKING_IMAGE_STATUS, src=(42, 1))
    cam.on_message(request, routed)
    assert routed.names() == ["camera_tracking_image_status_send", "command_ack_send"]
    ack = routed.acks()[0]
    assert (ack[0], ack[1], ack[4], ack[5]) == (MAV_CMD_REQUEST_MESSAGE, ACCEPTED, 42, 1)  # to the asker
    cam.on_message(request, direct)  # the CLI's own endpoint: the values it prints too
    names = direct.names()
    assert names.count("named_value_float_send") == 3 and "statustext_send" in names


def test_read_only_replies_are_rate_limited_per_sender_and_in_total() -> None:
    clock = ManualClock()
    cam, _ = make_camera(clock=clock, reply_rate_hz=5.0, reply_burst=10)
    out = RecordingSender()
    cam.attach(out)
    info = (MAV_CMD_REQUEST_MESSAGE, MSG_CAMERA_INFORMATION)
    for _ in range(100):  # a flood from one sender, all at once
        cam.on_message(command(100, *info, src=(42, 1)), out)
    assert len(out.acks()) == 10 and out.names().count("camera_information_send") == 10
    cam.on_message(command(100, *info, src=(43, 1)), out)  # someone else is still answered
    assert len(out.acks()) == 11
    clock.t_s += 1.0  # 5 more for the flooding sender after a second
    for _ in range(20):
        cam.on_message(command(100, *info, src=(42, 1)), out)
    assert len(out.acks()) == 16
    # made-up sender ids do not get around it: 50/s (bursts of 100) in all
    clock.t_s += 60.0
    before = len(out.acks())
    for i in range(1000):
        cam.on_message(command(100, *info, src=(1 + i % 250, i // 250)), out)
    assert len(out.acks()) - before == 100
    assert cam.replies.limited > 900


def test_control_commands_are_not_rate_limited() -> None:
    cam, actions = make_camera(reply_rate_hz=1.0, reply_burst=1)
    out = RecordingSender()
    cam.attach(out)
    for i in range(30):  # 30 selections (30 boxes: identical ones would be taken for QGC's resends)
        cam.on_message(command(100, MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.2, 0.2, 0.4 + i / 100, 0.4), out)
    assert len(actions) == 30 and [a[1] for a in out.acks()] == [ACCEPTED] * 30


def test_refusals_are_rate_limited_as_replies_are() -> None:
    # 65,000 forged sender ids gave 65,000 DENIED: a reflection of anything sent to the port
    clock = ManualClock()
    cam, actions = make_camera(clock=clock, reply_rate_hz=5.0, reply_burst=10)
    out = RecordingSender()
    cam.attach(out)
    track = (MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.2, 0.2, 0.4, 0.4)
    cam.on_message(command(100, *track, src=(7, 1)), out)  # one refused sender still learns why
    assert [a[1] for a in out.acks()] == [DENIED]
    for i in range(1000):
        cam.on_message(command(100, *track, src=(1 + i % 250, i // 250)), out)
    assert len(out.acks()) == 100 and not actions  # the total burst, none acted on
    assert cam.commands_refused == 1001
    for i in range(10):  # GCS 255 is obeyed, not rate-limited (ten boxes: not copies of one)
        cam.on_message(command(100, *track[:-1], 0.4 + i / 100), out)
    assert len(actions) == 10
    before = len(out.acks())
    cam.on_message(command(100, MAV_CMD_REQUEST_MESSAGE, MSG_CAMERA_INFORMATION, src=(255, 190)), out)
    assert len(out.acks()) == before + 1  # the refusals did not use up the replies' budget


def test_an_action_that_raises_is_answered_failed() -> None:
    def broken(_action: Action) -> tuple[int, str]:
        raise RuntimeError("daemon bug")

    cam, _ = make_camera(apply=broken)
    out = RecordingSender()
    cam.attach(out)
    cam.on_message(command(100, MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.2, 0.2, 0.4, 0.4), out)
    assert [(a[0], a[1], a[4]) for a in out.acks()] == [(MAV_CMD_CAMERA_TRACK_RECTANGLE, FAILED, 255)]


def _wait(predicate: Any, timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not predicate():
        time.sleep(0.005)
    return bool(predicate())


def test_snapshots_run_off_the_receive_thread_rate_limited_with_bounded_files(tmp_path: Path) -> None:
    clock = ManualClock()
    saved: list[str] = []
    threads: set[str] = set()

    def save(action: Action) -> tuple[int, str]:
        assert action.kind == ActionKind.SNAPSHOT
        threads.add(threading.current_thread().name)
        time.sleep(0.1)  # a 1280x720 JPEG encode and write takes ~14 ms; here longer, to see it
        path = tmp_path / f"snapshot-{len(saved):06d}.jpg"
        path.write_bytes(b"\xff\xd8 jpeg")
        saved.append(str(path))
        return ACCEPTED, str(path)

    cam, _ = make_camera(apply=save, clock=clock, snapshot_rate_hz=2.0, snapshots_kept=3)
    out = RecordingSender()
    cam.attach(out)
    cam.start()
    try:
        snap = (MAV_CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0)
        t0 = time.perf_counter()
        cam.on_message(command(100, *snap), out)
        assert time.perf_counter() - t0 < 0.05  # the receive thread does not wait for the file
        assert _wait(lambda: len(out.acks()) == 1)
        assert threads == {"camera-snapshots"}
        assert out.acks()[0][1] == ACCEPTED and "camera_image_captured_send" in out.names()

        for _ in range(10):  # a burst: 2/s, so one more now (the bucket holds 2), the rest refused
            cam.on_message(command(100, *snap), out)
        assert _wait(lambda: len(out.acks()) == 11)
        results = [a[1] for a in out.acks()[1:]]
        assert results.count(ACCEPTED) == 1 and results.count(TEMPORARILY_REJECTED) == 9
        assert len(saved) == 2

        for k in range(1, 6):  # spaced out: every one saved, but only the newest 3 files stay
            clock.t_s += 1.0
            cam.on_message(command(100, *snap), out)
            assert _wait(lambda k=k: len(out.acks()) == 11 + k)
        assert len(saved) == 7
        assert sorted(p.name for p in tmp_path.glob("snapshot-*.jpg")) == [Path(p).name for p in saved[-3:]]
    finally:
        cam.close()


def test_a_snapshot_retransmitted_while_it_is_saved_is_answered_in_progress_not_saved_twice() -> None:
    """A ground station that misses no ACK in time sends the capture again (confirmation 1): it is
    answered IN_PROGRESS while the first is being saved, then ACCEPTED again, and saved once."""
    release = threading.Event()
    saved: list[Action] = []

    def slow_save(action: Action) -> tuple[int, str]:
        release.wait(5.0)
        saved.append(action)
        return ACCEPTED, "ok"

    cam, _ = make_camera(apply=slow_save)
    out = RecordingSender()
    cam.attach(out)
    cam.start()
    try:
        snap = (MAV_CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0)
        cam.on_message(command(100, *snap), out)
        cam.on_message(command(100, *snap, confirmation=1), out)
        assert [a[1] for a in out.acks()] == [IN_PROGRESS]  # before: queued and saved a second time
        release.set()
        assert _wait(lambda: len(out.acks()) == 2)
        cam.on_message(command(100, *snap, confirmation=2), out)
        assert _wait(lambda: len(out.acks()) == 3)
        assert [a[1] for a in out.acks()] == [IN_PROGRESS, ACCEPTED, ACCEPTED]
        time.sleep(0.05)
        assert len(saved) == 1
        cam.on_message(command(100, *snap), out)  # a new click (confirmation 0) is a new snapshot
        assert _wait(lambda: len(saved) == 2)
    finally:
        release.set()
        cam.close()


def test_a_snapshot_that_raises_is_answered_failed() -> None:
    def broken(_action: Action) -> tuple[int, str]:
        raise OSError("disk full")

    cam, _ = make_camera(apply=broken)
    out = RecordingSender()
    cam.attach(out)
    cam.start()
    try:
        cam.on_message(command(100, MAV_CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0), out)
        assert _wait(lambda: len(out.acks()) == 1)
        assert out.acks()[0][1] == FAILED and "camera_image_captured_send" not in out.names()
    finally:
        cam.close()


@pytest.mark.parametrize(
    ("target", "answered"),
    [((1, 191), True), ((0, 191), True), ((1, 0), False), ((1, 100), False), ((2, 191), False)],
)
def test_commands_to_the_onboard_computer_are_answered_unsupported(
    target: tuple[int, int], answered: bool
) -> None:
    responder = OwnComponentResponder(sysid=1, compid=191, clock=ManualClock())
    out = RecordingSender()
    responder.on_message(command(target[1], 400, 1.0, src=(255, 190), target_system=target[0]), out)
    expected = [(400, UNSUPPORTED, 0, 0, 255, 190)] if answered else []
    assert out.acks() == expected


def test_unsupported_answers_are_rate_limited() -> None:
    responder = OwnComponentResponder(sysid=1, compid=191, clock=ManualClock())
    out = RecordingSender()
    for _ in range(100):
        responder.on_message(command(191, 400, 1.0, src=(7, 1)), out)
    assert len(out.acks()) == 5


def test_camera_information_advertises_the_frames_real_size() -> None:
    """A ground station turns its pixel boxes into the normalised ones of CAMERA_TRACK_RECTANGLE by
    the advertised resolution: with a 640x480 camera under a 1280x720 config, a box at (300, 200)
    was selected at (150, 133)."""
    size = [(0, 0)]
    cam, actions = make_camera(frame_size=lambda: size[0])
    out = RecordingSender()
    cam.attach(out)

    def advertised() -> tuple[int, int]:
        cam.on_message(command(100, MAV_CMD_REQUEST_MESSAGE, float(MSG_CAMERA_INFORMATION)), out)
        (args,) = [a for m, a in out.calls if m == "camera_information_send"][-1:]
        return args[7], args[8]

    assert advertised() == (640, 360)  # the configured size until a frame came
    size[0] = (640, 480)
    assert advertised() == (640, 480)
    # a box selected in those pixels maps back onto them (the daemon scales by the frame it has)
    cam.on_message(
        command(100, MAV_CMD_CAMERA_TRACK_RECTANGLE, 300 / 640, 200 / 480, 340 / 640, 280 / 480), out
    )
    assert actions and actions[-1].kind == ActionKind.SELECT
