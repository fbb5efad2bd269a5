"""The MAVSDK 4.x backend against the fake autopilot: the same link contract as pymavlink."""

from __future__ import annotations

import math
import time

import pytest

from companion.link.mavsdk_link import MavsdkLink, mavsdk_url
from sim_tests.fake_autopilot import FakeAutopilot

pytest.importorskip("mavsdk", reason="MAVSDK 4.x is not installed (pip install mavsdk)")


def test_url_conversion() -> None:
    assert mavsdk_url("udpin:0.0.0.0:14550") == "udpin://0.0.0.0:14550"
    assert mavsdk_url("udpout:127.0.0.1:14555") == "udpout://127.0.0.1:14555"
    assert mavsdk_url("tcp:127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    assert mavsdk_url("udpin://0.0.0.0:14540") == "udpin://0.0.0.0:14540"


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_mavsdk_link_telemetry_offboard_and_setpoints(personality: str) -> None:
    with FakeAutopilot(personality) as ap:
        link = MavsdkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=10.0)
        link.start()
        try:
            tel = link.telemetry()
            assert tel is not None and tel.autopilot == ("px4" if personality == "px4" else "ardupilot")
            assert ap.arm() and ap.takeoff(10.0, teleport=True)
            assert ap.wait_until(
                lambda: link.telemetry().armed and math.isfinite(link.telemetry().attitude_t_s)
            )
            for _ in range(10):  # set a setpoint before offboard.start(), as MAVSDK requires
                link.send_velocity_body(0.0, 0.0, 0.0, 0.0)
                time.sleep(0.05)
            link.request_follow_mode()
            assert ap.wait_until(lambda: link.telemetry().in_follow_mode, timeout_s=8.0), ap.events[-5:]
            link.send_velocity_body(1.5, 0.0, 0.0, 0.2)
            sp = ap.wait_received("SET_POSITION_TARGET_LOCAL_NED", where=lambda m: m.fields["vx"] > 1.0)[-1]
            assert sp.fields["coordinate_frame"] == 8 and sp.fields["type_mask"] == 1479
            assert sp.fields["yaw_rate"] == pytest.approx(0.2, abs=1e-3)
            assert sp.src_component == 191
            with pytest.raises(ValueError):
                link.send_velocity_body(math.inf, 0.0, 0.0, 0.0)
        finally:
            link.close()


@pytest.mark.parametrize("silence", ["vehicle", "heartbeat"])
def test_mavsdk_link_loss_shows_within_the_heartbeat_timeout(silence: str) -> None:
    ap = FakeAutopilot("arducopter").start()
    link = MavsdkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=10.0)
    link.start()
    try:
        time.sleep(1.5)
        assert link.clock.now_s() - link.telemetry().heartbeat_t_s < 1.2  # 1 Hz heartbeats seen
        if silence == "vehicle":
            ap.stop()
        else:
            ap.pause_heartbeat()  # the telemetry streams on
        t_silent = time.monotonic()
        # the daemon's default heartbeat_timeout_s is 2 s; the last heartbeat came up to 1 s before
        while link.clock.now_s() - link.telemetry().heartbeat_t_s <= 2.0:
            assert time.monotonic() - t_silent < 3.0, "link loss not visible in time"
            time.sleep(0.02)
    finally:
        link.close()
        ap.stop()
