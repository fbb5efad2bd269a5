"""Camera component on an operator endpoint, driven by the CLI's client over loopback UDP."""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from companion.camera_component import STATUS_ACTIVE, STATUS_COASTING, CameraComponent, TrackingStatus
from companion.client import OperatorClient
from companion.endpoint import OperatorEndpoint
from companion.operator import ACCEPTED, DENIED, UNSUPPORTED, Action, ActionKind, OperatorContext


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def serving(cam: CameraComponent, signing: Any = None) -> Iterator[int]:
    """``cam`` on an operator endpoint on a free loopback port, ticked every 20 ms; yields the port."""
    port = free_port()
    endpoint = OperatorEndpoint(f"udpin:127.0.0.1:{port}", 1, 100, cam.on_message, signing=signing)
    cam.attach(endpoint.sender)
    endpoint.start()
    stop = threading.Event()

    def ticker() -> None:
        while not stop.is_set():
            cam.tick()
            time.sleep(0.02)

    t = threading.Thread(target=ticker, daemon=True)
    t.start()
    try:
        yield port
    finally:
        stop.set()
        t.join()
        endpoint.close()


@pytest.fixture()
def camera():
    actions: list[Action] = []
    status = {"value": TrackingStatus()}

    def apply(action: Action) -> tuple[int, str]:
        actions.append(action)
        return ACCEPTED, "ok"

    ctx = OperatorContext(camera_compid=100, image_width_px=640, image_height_px=360)
    cam = CameraComponent(ctx, apply, lambda: status["value"], sysid=1, hfov_deg=90.0)
    with serving(cam) as port:
        client = OperatorClient(f"udpout:127.0.0.1:{port}", timeout_s=3.0)
        client.connect()
        yield client, actions, status
        client.close()


def test_information_rectangle_point_stop(camera) -> None:
    client, actions, _ = camera
    assert (client.camera_system, client.camera_component) == (1, 100)
    assert client.camera_resolution() == (640, 360)
    assert client.track_rectangle(0.25, 0.25, 0.5, 0.75) == ACCEPTED
    assert client.track_rectangle(0.5, 0.25, 0.25, 0.75) == DENIED  # inverted: DENIED, no action
    assert client.track_point(0.5, 0.5, 0.1) == ACCEPTED
    assert client.stop() == ACCEPTED
    kinds = [a.kind for a in actions]
    assert kinds == [ActionKind.SELECT, ActionKind.SELECT, ActionKind.STOP]
    assert actions[0].box.x0 == 0.25 and actions[0].tracking_mode == 2
    assert actions[1].tracking_mode == 1


def test_the_same_selection_run_again_is_carried_out_again(camera) -> None:
    """Every client run's first copy has confirmation 0, which the daemon takes for a GCS resend
    when it matches a selection of the last 4 s: the same ``track`` after a STOP (or a pilot's
    take-over) had been answered from memory, DENIED or ACCEPTED, and not carried out. Each
    selection carries a token of its own; a refusal says why."""
    client, actions, _ = camera
    for _ in range(2):
        assert client.track_rectangle(0.25, 0.25, 0.5, 0.75) == ACCEPTED
        assert client.stop() == ACCEPTED
        assert client.track_point(0.5, 0.5, 0.1) == ACCEPTED
    kinds = [a.kind for a in actions]
    assert kinds == [ActionKind.SELECT, ActionKind.STOP, ActionKind.SELECT] * 2
    assert client.track_rectangle(0.25, 0.25, 0.252, 0.75) == DENIED  # 1.3 px wide
    assert client.last_reason == "box under 4 px a side"
    assert client.track_point(1.5, 0.5) == DENIED
    assert client.last_reason == "point or radius not in 0..1"


def test_capability_flags_and_status_stream(camera) -> None:
    client, _, status = camera
    from companion.operator import MAV_CMD_REQUEST_MESSAGE, MAV_CMD_SET_MESSAGE_INTERVAL

    _, msgs = client.command(MAV_CMD_REQUEST_MESSAGE, 259, collect=("CAMERA_INFORMATION",))
    info = msgs[0]
    assert info.flags & 512 and info.flags & 1024  # point, rectangle
    # no video_uri: no stream announced (QGC made the empty RTSP stream its video source, and the
    # operator's own video, UDP 5600 say, went dark)
    assert not info.flags & 256
    assert client.command(MAV_CMD_REQUEST_MESSAGE, 269)[0] == UNSUPPORTED
    status["value"] = TrackingStatus(STATUS_ACTIVE | STATUS_COASTING, 2, (0.1, 0.2, 0.3, 0.4))
    assert client.command(MAV_CMD_SET_MESSAGE_INTERVAL, 275, 100_000)[0] == ACCEPTED  # 10 Hz
    t0 = time.monotonic()
    got = []
    while time.monotonic() - t0 < 1.0:
        m = client.conn.recv_match(type="CAMERA_TRACKING_IMAGE_STATUS", blocking=True, timeout=0.1)
        if m is not None:
            got.append(m)
    assert 6 <= len(got) <= 14, len(got)
    assert got[-1].tracking_status == STATUS_ACTIVE | STATUS_COASTING
    assert (got[-1].rec_top_x, got[-1].rec_bottom_y) == pytest.approx((0.1, 0.4))
    assert math.isnan(got[-1].radius)
    assert client.command(MAV_CMD_SET_MESSAGE_INTERVAL, 275, -1)[0] == ACCEPTED
    time.sleep(0.2)
    while client.conn.recv_match(type="CAMERA_TRACKING_IMAGE_STATUS", blocking=False) is not None:
        pass
    time.sleep(0.5)
    assert client.conn.recv_match(type="CAMERA_TRACKING_IMAGE_STATUS", blocking=True, timeout=0.3) is None


def test_a_slow_snapshot_is_waited_for_not_reported_in_progress(tmp_path) -> None:
    """A retransmission during a save is answered IN_PROGRESS; the client took that for the
    final answer ("snapshot failed (IN_PROGRESS, ...)", exit 1) though the file was being saved."""
    shot = tmp_path / "snapshot-1.jpg"

    def apply(action: Action) -> tuple[int, str]:
        time.sleep(1.6)  # longer than one try of the client (its timeout / 3)
        shot.write_bytes(b"jpeg")
        return ACCEPTED, str(shot)

    ctx = OperatorContext(camera_compid=100, image_width_px=640, image_height_px=360)
    cam = CameraComponent(ctx, apply, TrackingStatus, sysid=1, hfov_deg=90.0)
    cam.start()  # snapshots on their worker thread
    with serving(cam) as port:
        client = OperatorClient(f"udpout:127.0.0.1:{port}", timeout_s=3.0)
        try:
            client.connect()
            assert client.snapshot() == (ACCEPTED, f"file://{shot}")
        finally:
            client.close()
            cam.close()


def test_a_configured_video_uri_is_announced_as_the_stream() -> None:
    from companion.operator import MAV_CMD_REQUEST_MESSAGE

    ctx = OperatorContext(camera_compid=100, image_width_px=640, image_height_px=360)
    uri = "rtsp://192.168.1.10:8554/cam"
    cam = CameraComponent(
        ctx, lambda a: (ACCEPTED, ""), TrackingStatus, sysid=1, hfov_deg=90.0, video_uri=uri
    )
    with serving(cam) as port:
        client = OperatorClient(f"udpout:127.0.0.1:{port}", timeout_s=3.0)
        client.connect()
        try:
            _, msgs = client.command(MAV_CMD_REQUEST_MESSAGE, 259, collect=("CAMERA_INFORMATION",))
            assert msgs[0].flags & 256  # has a video stream
            result, msgs = client.command(MAV_CMD_REQUEST_MESSAGE, 269, collect=("VIDEO_STREAM_INFORMATION",))
            assert result == ACCEPTED and msgs[0].uri == uri and msgs[0].flags & 1  # running
        finally:
            client.close()
