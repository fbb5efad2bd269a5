"""The pymavlink link against the fake autopilot over loopback UDP: identity, telemetry, modes, setpoints."""

from __future__ import annotations

import math
import time

import pytest

from companion.link.base import LinkError
from companion.link.pymavlink_link import FRAME_BODY_NED, MASK_VELOCITY_YAW_RATE, PymavlinkLink
from sim_tests.fake_autopilot import FakeAutopilot


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_link_identity_telemetry_mode_and_setpoint(personality: str) -> None:
    with FakeAutopilot(personality) as ap:
        link = PymavlinkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=5.0)
        link.start()
        try:
            hb = ap.wait_received("HEARTBEAT", where=lambda m: m.src_component == 191)[0]
            assert hb.fields["type"] == 18  # MAV_TYPE_ONBOARD_CONTROLLER
            assert hb.fields["autopilot"] == 8  # MAV_AUTOPILOT_INVALID
            assert ap.wait_until(
                lambda: (t := link.telemetry()) is not None and math.isfinite(t.attitude_t_s)
            )
            tel = link.telemetry()
            assert tel.autopilot == ("px4" if personality == "px4" else "ardupilot")
            assert not tel.armed and not tel.in_follow_mode
            assert ap.arm() and ap.takeoff(10.0, teleport=True)
            assert ap.wait_until(
                lambda: link.telemetry().armed and abs(link.telemetry().height_agl_m - 10) < 0.5
            )
            if personality == "px4":  # PX4 needs a live stream before OFFBOARD
                for _ in range(10):
                    link.send_velocity_body(0.0, 0.0, 0.0, 0.0)
                    time.sleep(0.05)
            link.request_follow_mode()
            assert ap.wait_until(lambda: link.telemetry().in_follow_mode), ap.events
            link.send_velocity_body(1.5, -0.5, 0.0, 0.2)
            sp = ap.wait_received("SET_POSITION_TARGET_LOCAL_NED", where=lambda m: m.fields["vx"] > 1.0)[-1]
            assert sp.fields["coordinate_frame"] == FRAME_BODY_NED
            assert sp.fields["type_mask"] == MASK_VELOCITY_YAW_RATE
            got = (sp.fields["vx"], sp.fields["vy"], sp.fields["yaw_rate"])
            assert got == pytest.approx((1.5, -0.5, 0.2))
            assert sp.src_component == 191
            with pytest.raises(ValueError):
                link.send_velocity_body(math.nan, 0.0, 0.0, 0.0)
            assert link.attitude.since(-math.inf)  # attitude history for frame-time alignment
        finally:
            link.close()


def test_no_vehicle_is_a_clear_error() -> None:
    link = PymavlinkLink("udpout:127.0.0.1:9", wait_heartbeat_s=0.5)
    with pytest.raises(LinkError, match="no vehicle heartbeat"):
        link.start()
    link.close()
