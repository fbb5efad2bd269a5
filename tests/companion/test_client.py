"""The operator client believes only the camera it addresses: replies from other nodes on the link
(another component, or ACKs meant for another requester) are ignored, and ``companion snapshot``
copies only a plain local JPEG/PNG, whatever path a CAMERA_IMAGE_CAPTURED names."""

from __future__ import annotations

import itertools
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pymavlink import mavutil

import companion.link  # noqa: F401  (MAVLink 2)
from companion.cli import main
from companion.client import ClientError, OperatorClient, copy_snapshot
from companion.operator import ACCEPTED, DENIED, MAV_CMD_IMAGE_START_CAPTURE
from companion.sim import free_udp_port

mavlink = mavutil.mavlink
Responder = Callable[[Any, mavlink.MAVLink, mavlink.MAVLink], None]


@contextmanager
def camera(respond: Responder) -> Iterator[str]:
    """A camera (1/100) on loopback UDP; ``respond(command, camera, rogue)`` answers each COMMAND_LONG,
    ``rogue`` (7/250) being another node whose packets reach the client the same way (a router)."""
    port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=100)
    cam = mavlink.MAVLink(conn, srcSystem=1, srcComponent=100)
    rogue = mavlink.MAVLink(conn, srcSystem=7, srcComponent=250)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            msg = conn.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT":
                cam.heartbeat_send(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
            elif msg.get_type() == "COMMAND_LONG":
                respond(msg, cam, rogue)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield f"udpout:127.0.0.1:{port}"
    finally:
        stop.set()
        thread.join(timeout=2.0)
        conn.close()


def ack(enc: mavlink.MAVLink, cmd: Any, result: int, target: tuple[int, int] | None = None) -> None:
    ts, tc = target if target is not None else (cmd.get_srcSystem(), cmd.get_srcComponent())
    enc.command_ack_send(cmd.command, result, 0, 0, ts, tc)


def captured(enc: mavlink.MAVLink, url: str) -> None:
    enc.camera_image_captured_send(0, 0, 0, 0, 0, 0, 0, [1.0, 0.0, 0.0, 0.0], 0, 1, url.encode())


@contextmanager
def client(url: str) -> Iterator[OperatorClient]:
    c = OperatorClient(url, timeout_s=1.5)
    try:
        c.connect()
        yield c
    finally:
        c.close()


def test_acks_from_another_component_are_ignored(caplog: pytest.LogCaptureFixture) -> None:
    def respond(cmd: Any, cam: mavlink.MAVLink, rogue: mavlink.MAVLink) -> None:
        ack(rogue, cmd, ACCEPTED)  # first, and addressed to us: but not from the camera
        ack(cam, cmd, DENIED)

    with camera(respond) as url, client(url) as c:
        assert c.stop() == DENIED
    assert "ignored COMMAND_ACK from 7/250" in caplog.text


def test_acks_for_another_requester_are_ignored_unset_targets_accepted() -> None:
    def respond(cmd: Any, cam: mavlink.MAVLink, rogue: mavlink.MAVLink) -> None:
        ack(cam, cmd, ACCEPTED, target=(42, 190))  # the camera answering another GCS
        ack(cam, cmd, ACCEPTED, target=(255, 191))
        ack(cam, cmd, DENIED if cmd.param1 == 0.0 else ACCEPTED, target=(0, 0))  # MAVLink 1 style: unset

    with camera(respond) as url, client(url) as c:
        assert c.stop() == DENIED
        assert c.command(2010, 1.0)[0] == ACCEPTED


@pytest.mark.parametrize(
    ("severity", "text", "printed"),
    [
        (
            mavlink.MAV_SEVERITY_INFO,
            b"vehicle disarmed: arm and fly first",
            "DENIED: vehicle disarmed: arm and fly first",
        ),
        # the daemon's notices to every endpoint ("stopped: ..."): no answer to this command
        (mavlink.MAV_SEVERITY_WARNING, b"stopped: vehicle heartbeat lost", "DENIED"),
    ],
)
def test_a_refusal_is_printed_with_the_reason_the_daemon_sent(
    severity: int, text: bytes, printed: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """The daemon follows a refusal's ACK with a STATUSTEXT saying why; ``companion track`` prints
    it (before: a bare DENIED, and the operator had to guess). A STATUSTEXT before the ACK (a
    status stream) is not taken for the reason, nor a notice after it."""

    def respond(cmd: Any, cam: mavlink.MAVLink, rogue: mavlink.MAVLink) -> None:
        cam.statustext_send(mavlink.MAV_SEVERITY_INFO, b"idle -")  # the periodic status line
        ack(cam, cmd, DENIED)
        cam.statustext_send(severity, text)

    with camera(respond) as url:
        code = main(["track", "--url", url, "--box", "0.2,0.2,0.1,0.1", "--norm", "--timeout", "2"])
    assert (code, capsys.readouterr().out.strip()) == (1, printed)


def test_no_ack_from_the_camera_is_an_error_naming_who_answered() -> None:
    def respond(cmd: Any, cam: mavlink.MAVLink, rogue: mavlink.MAVLink) -> None:
        ack(rogue, cmd, ACCEPTED)

    with camera(respond) as url, client(url) as c, pytest.raises(ClientError) as err:
        c.stop()
    assert "from the camera 1/100 after 3 tries (ignored replies from 7/250)" in str(err.value)


def jpeg(path: Path) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((8, 8, 3), 128, np.uint8))
    assert ok
    path.write_bytes(buf.tobytes())
    return buf.tobytes()


def test_snapshot_only_from_the_camera_and_never_a_non_image(tmp_path: Path, capsys) -> None:
    secret = tmp_path / "id_rsa"
    secret.write_text("-----BEGIN OPENSSH PRIVATE KEY-----\n")
    image = tmp_path / "snapshot-000001.jpg"
    content = jpeg(image)
    out = tmp_path / "frame.jpg"
    camera_url = [f"file://{image}"]

    def respond(cmd: Any, cam: mavlink.MAVLink, rogue: mavlink.MAVLink) -> None:
        ack(rogue, cmd, ACCEPTED)
        captured(rogue, f"file://{secret}")
        ack(cam, cmd, ACCEPTED)
        captured(cam, camera_url[0])

    with camera(respond) as url:
        assert main(["snapshot", "--url", url, "--out", str(out), "--timeout", "2"]) == 0
        assert out.read_bytes() == content
        out.unlink()
        camera_url[0] = f"file://{secret}"  # the camera itself names a key file: refused
        assert main(["snapshot", "--url", url, "--out", str(out), "--timeout", "2"]) == 1
        assert "not a JPEG or PNG image" in capsys.readouterr().err
        assert not out.exists()


def test_snapshot_refused_when_the_camera_refuses_whatever_a_rogue_says(tmp_path: Path, capsys) -> None:
    secret = tmp_path / "id_rsa"
    secret.write_text("key")

    def respond(cmd: Any, cam: mavlink.MAVLink, rogue: mavlink.MAVLink) -> None:
        assert cmd.command == MAV_CMD_IMAGE_START_CAPTURE
        ack(rogue, cmd, ACCEPTED)
        captured(rogue, f"file://{secret}")
        ack(cam, cmd, DENIED)

    out = tmp_path / "frame.jpg"
    with camera(respond) as url:
        assert main(["snapshot", "--url", url, "--out", str(out), "--timeout", "2"]) == 1
    assert "snapshot failed (DENIED, '')" in capsys.readouterr().err
    assert not out.exists()


def test_copy_snapshot_copies_jpeg_and_png(tmp_path: Path) -> None:
    content = jpeg(tmp_path / "a.jpg")
    copy_snapshot(f"file://{tmp_path / 'a.jpg'}", tmp_path / "out.jpg")
    assert (tmp_path / "out.jpg").read_bytes() == content
    _, png = cv2.imencode(".png", np.zeros((4, 4), np.uint8))
    (tmp_path / "b.png").write_bytes(png.tobytes())
    copy_snapshot(f"file://{tmp_path / 'b.png'}", tmp_path / "out.png")
    assert (tmp_path / "out.png").read_bytes() == png.tobytes()


def test_copy_snapshot_refuses_links_non_files_and_non_images(tmp_path: Path) -> None:
    jpeg(tmp_path / "real.jpg")
    (tmp_path / "link.jpg").symlink_to(tmp_path / "real.jpg")
    (tmp_path / "dir").mkdir()
    (tmp_path / "dirlink").symlink_to(tmp_path / "dir")
    jpeg(tmp_path / "dir" / "x.jpg")
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "text.jpg").write_text("not an image")
    out = tmp_path / "out.jpg"
    cases = {
        f"file://{tmp_path / 'link.jpg'}": "without symlinks",
        f"file://{tmp_path / 'dirlink' / 'x.jpg'}": "without symlinks",
        "file://relative/x.jpg": "not an absolute path",
        f"file://{tmp_path / 'dir'}": "not a regular file",
        f"file://{tmp_path / 'fifo'}": "not a regular file",  # and no hang waiting for a writer
        f"file://{tmp_path / 'text.jpg'}": "not a JPEG or PNG image",
        f"file://{tmp_path / 'missing.jpg'}": "cannot open",
        "http://example.com/x.jpg": "not a file:// URL",
    }
    for url, why in cases.items():
        with pytest.raises(ClientError, match=why):
            copy_snapshot(url, out)
        assert not out.exists(), url


def test_a_long_wait_resends_within_the_daemons_repeat_window() -> None:
    """``--timeout 18`` resent every 6 s: the daemon, which takes a copy for a repeat only within 5 s
    of the last, ran the selection a second time."""
    times: list[float] = []

    def respond(cmd: Any, cam: mavlink.MAVLink, rogue: mavlink.MAVLink) -> None:
        times.append(time.monotonic())  # never answered

    with camera(respond) as url:
        c = OperatorClient(url, timeout_s=6.0)
        try:
            c.connect()
            with pytest.raises(ClientError, match="after 4 tries"):
                c.stop()
        finally:
            c.close()
    assert len(times) == 4 and max(b - a for a, b in itertools.pairwise(times)) <= 1.6


def test_status_without_its_status_message_is_an_error_not_idle() -> None:
    """The ACK came, the CAMERA_TRACKING_IMAGE_STATUS was lost: ``companion status`` printed
    "idle" and exited 0 for a drone that may be following."""

    def respond(cmd: Any, cam: mavlink.MAVLink, rogue: mavlink.MAVLink) -> None:
        ack(cam, cmd, ACCEPTED)

    with camera(respond) as url, client(url) as c, pytest.raises(ClientError, match="no CAMERA_TRACKING"):
        c.status()


@pytest.mark.parametrize(
    "args",
    [
        ["track", "--box", "0.2,0.2,0,0.1", "--norm"],
        ["track", "--box", "nan,0.2,0.1,0.1", "--norm"],
        ["track", "--box", "0.95,0.2,0.1,0.1", "--norm"],
        ["point", "--xy", "1.5,0.5", "--norm"],
        ["point", "--radius", "1.5", "--xy", "0.5,0.5", "--norm"],
    ],
)
def test_bad_boxes_and_points_are_refused_with_a_reason_before_sending(args: list[str]) -> None:
    """They went out and came back a bare DENIED (1e40 crashed the encoder)."""
    sent: list[Any] = []

    def respond(cmd: Any, cam: mavlink.MAVLink, rogue: mavlink.MAVLink) -> None:
        sent.append(cmd)
        ack(cam, cmd, DENIED)

    with camera(respond) as url, pytest.raises(SystemExit) as exc:
        main([*args, "--url", url, "--timeout", "2"])
    assert isinstance(exc.value.code, str) and args[1] in exc.value.code
    assert sent == []


@pytest.mark.parametrize("args", [["--timeout", "0"], ["--timeout", "nan"], ["--radius", "-5"]])
def test_bad_waits_and_radii_are_usage_errors(args: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["point", "--xy", "0.5,0.5", "--norm", "--url", "udpout:127.0.0.1:9", *args])
    assert exc.value.code == 2
