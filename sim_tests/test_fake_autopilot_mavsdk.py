"""MAVSDK 4.x (native binding, no mavsdk_server) connects to the fake and flies offboard velocity-body."""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass

import pytest

from sim_tests.fake_autopilot import FakeAutopilot, VehicleSnapshot

sdk = pytest.importorskip("mavsdk.asyncio", reason="MAVSDK 4.x is not installed")
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed  # noqa: E402

FOLLOW_MODE = {"arducopter": "GUIDED", "px4": "OFFBOARD"}
AFTER_STOP = {"arducopter": "BRAKE", "px4": "AUTO.LOITER"}  # what MAVSDK 4.1 asks for on stop()


@dataclass(frozen=True)
class FlightLog:
    height_after_takeoff_m: float
    mode_in_offboard: str
    setpoint_rate_hz: float
    vehicle_in_offboard: VehicleSnapshot
    mode_after_stop: str


async def _fly(ap: FakeAutopilot) -> FlightLog:
    cfg = sdk.Configuration.create_with_component_type(sdk.ComponentType.COMPANION_COMPUTER)
    cfg.component_id = 191  # MAVSDK 4.x would otherwise use 195
    async with sdk.Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(f"udpout://127.0.0.1:{ap.port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK found no autopilot"
        action, offboard = ActionAsync(system), OffboardAsync(system)
        await action.set_takeoff_altitude(2.5)
        await action.arm()
        await action.takeoff()
        for _ in range(100):
            if ap.vehicle.height_m > 2.3:
                break
            await asyncio.sleep(0.1)
        height = ap.vehicle.height_m
        await offboard.set_velocity_body(VelocityBodyYawspeed(2.0, 0.0, 0.0, 30.0))
        await asyncio.sleep(0.4)  # MAVSDK streams at 20 Hz from the first set_*: PX4 wants a live stream
        await offboard.start()
        mode_in = ap.mode
        n0, t0 = len(ap.received_of("SET_POSITION_TARGET_LOCAL_NED")), time.monotonic()
        await asyncio.sleep(2.0)
        rate = (len(ap.received_of("SET_POSITION_TARGET_LOCAL_NED")) - n0) / (time.monotonic() - t0)
        vehicle = ap.vehicle
        await offboard.stop()
        return FlightLog(height, mode_in, rate, vehicle, ap.mode)


@pytest.mark.slow
@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_mavsdk_flies_offboard_velocity_body(personality: str) -> None:
    with FakeAutopilot(personality) as ap:
        log = asyncio.run(asyncio.wait_for(_fly(ap), timeout=40.0))
        assert log.height_after_takeoff_m > 2.3
        assert log.mode_in_offboard == FOLLOW_MODE[personality]
        assert log.mode_after_stop == AFTER_STOP[personality]
        assert 15.0 <= log.setpoint_rate_hz <= 25.0  # MAVSDK re-sends at 20 Hz
        sp = ap.received_of("SET_POSITION_TARGET_LOCAL_NED")[-1]
        assert (sp.src_system, sp.src_component) == (1, 191)
        assert sp.fields["coordinate_frame"] == 8 and sp.fields["type_mask"] == 1479
        assert sp.fields["yaw_rate"] == pytest.approx(math.radians(30.0), rel=1e-5)
        v = log.vehicle_in_offboard
        assert v.yaw_rate_rad_s == pytest.approx(math.radians(30.0), abs=0.02)
        heading = math.atan2(v.velocity_ned_m_s[1], v.velocity_ned_m_s[0])
        # body-forward velocity follows the turning nose, lagging by the velocity response (~12 deg)
        assert abs(math.remainder(v.yaw_rad - heading, math.tau)) < math.radians(25)
        assert v.ground_speed_m_s > 1.5
        assert ap.wait_until(lambda: ap.vehicle.ground_speed_m_s < 0.1, timeout_s=5.0)
        commands = {int(r.fields["command"]) for r in ap.received_of("COMMAND_LONG")}
        assert {512, 511, 400, 22, 176} <= commands  # incl. the connect-time requests of notes §1.6
