"""The whole daemon with signing on (fake autopilot over loopback UDP, stepped clock): the signed CLI
selects the target, an unsigned or wrongly keyed client changes nothing, and every setpoint the
daemon sent is signed with the key (checked in its own telemetry log)."""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from pymavlink import mavutil

import companion.link  # noqa: F401  (MAVLink 2)
from companion.client import ClientError, OperatorClient
from companion.daemon import DaemonState
from companion.operator import ACCEPTED
from companion.security import SigningSetup, write_signing_key
from companion.sim import SimOptions, SimSession
from companion.sim_scene import BoxScene

mavlink = mavutil.mavlink
KEY = bytes(range(7, 39))


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def time_running(session: SimSession) -> Iterator[None]:
    """Keep the stepped simulation moving while a client talks to the daemon in wall time."""
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            session.run_for(0.2)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join(15.0)


def test_daemon_with_signing(tmp_path) -> None:
    key_file = tmp_path / "signing.key"
    write_signing_key(key_file, KEY)
    port = free_port()
    opts = SimOptions(
        out_dir=tmp_path / "run",
        auto_select=False,
        operator_url=f"udpin:127.0.0.1:{port}",
        overrides=[
            f"security.signing_key_file={key_file}",
            "security.unsigned_vehicle_telemetry=true",  # the fake autopilot does not sign
        ],
    )
    scene = BoxScene(path=lambda t: (12.0, 0.0))  # stands still: wall-time waits move the sim on
    with SimSession(scene, opts) as s, time_running(s):
        for key in (None, bytes(range(50, 82))):
            intruder = OperatorClient(
                f"udpout:127.0.0.1:{port}",
                timeout_s=1.5,
                signing=SigningSetup(key) if key is not None else None,
            )
            try:
                try:
                    intruder.command(2005, 0.4, 0.3, 0.6, 0.7, 0.0)
                    raise AssertionError("an unsigned/wrongly signed command was answered")
                except ClientError:
                    pass
            finally:
                intruder.close()
        assert s.daemon.state == DaemonState.IDLE
        client = OperatorClient(f"udpout:127.0.0.1:{port}", timeout_s=5.0, signing=SigningSetup(KEY))
        try:
            client.connect()
            w, h = client.camera_resolution()
            assert (w, h) == (scene.width_px, scene.height_px)
            box = scene.truth(s.clock.now_s(), s.autopilot.vehicle)
            assert box is not None
            result = client.track_rectangle(box.x / w, box.y / h, (box.x + box.w) / w, (box.y + box.h) / h)
            assert result == ACCEPTED
            assert s.autopilot.wait_until(lambda: s.daemon.state == DaemonState.FOLLOWING, 20.0)
            assert s.autopilot.wait_until(lambda: s.daemon.setpoints_sent >= 30, 20.0)
        finally:
            client.close()
    # every setpoint the daemon sent carries a valid signature with our key
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = False
    SigningSetup(KEY).apply_to_encoder(parser)
    log = mavutil.mavlink_connection(str(tmp_path / "run" / "telemetry.tlog"))
    signed = unsigned = 0
    while (m := log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        if m.get_srcComponent() != 191:
            continue
        decoded = parser.decode(bytearray(m.get_msgbuf()))
        signed += int(decoded.get_signed())
        unsigned += int(not decoded.get_signed())
    assert signed >= 30 and unsigned == 0
