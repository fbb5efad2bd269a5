"""The two halves together: a toy follower flies the fake autopilot over UDP from the world's truth.

This checks the harness (frames, signs and timing agree between the fake's vehicle, the camera and
the truth boxes), not the project's follow controller.
"""

from __future__ import annotations

import math
import os

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from sim_tests.scenarios import SCENARIOS, hovering_autopilot
from sim_tests.world import GroundSpec, TruthState
from sim_tests.world.source import VehicleCamera

GROUND = GroundSpec(extent_m=160.0, res_m_px=0.2, seed=2, bushes=30, stones=30)
RATE_HZ = 10.0


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_toy_follower_keeps_the_walker_in_view(personality: str) -> None:
    sc = SCENARIOS["walker"](GROUND).scaled(0.25)
    fx = sc.rig.intrinsics.fx_px
    with hovering_autopilot(sc, personality, clock="stepped") as ap:
        link = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{ap.port}", source_system=1, source_component=191
        )
        link.mav.heartbeat_send(18, 8, 0, 0, 4)
        ap.wait_received("HEARTBEAT")
        cam = VehicleCamera.on_autopilot(ap, sc.world, sc.rig, fps=RATE_HZ)
        cam.open()
        states, ranges = [], []
        for i in range(round(sc.duration_s * RATE_HZ)):
            truth = cam.render_now().truth
            states.append(truth.state)
            v = ap.vehicle
            rng = math.hypot(
                truth.position_ned_m[0] - v.position_ned_m[0], truth.position_ned_m[1] - v.position_ned_m[1]
            )
            ranges.append(rng)
            fwd, yaw_rate = 0.0, 0.0
            if truth.box is not None:
                bearing = math.atan2(truth.box.cx - sc.rig.intrinsics.cx_px, fx)
                yaw_rate = max(-1.0, min(1.0, 2.0 * bearing))
                fwd = max(-2.0, min(4.0, 1.0 * (rng - sc.follow_distance_m)))
            n = len(ap.received_of("SET_POSITION_TARGET_LOCAL_NED"))
            link.mav.set_position_target_local_ned_send(
                i, 1, 1, 8, 1479, 0, 0, 0, fwd, 0, 0, 0, 0, 0, 0, yaw_rate
            )
            ap.wait_received("SET_POSITION_TARGET_LOCAL_NED", count=n + 1)
            if i == 3:  # a few setpoints streamed: now the follow mode can be engaged
                link.mav.command_long_send(
                    1, 1, 176, 0, 1, *((4, 0) if personality == "arducopter" else (6, 0)), 0, 0, 0, 0
                )
                ap.wait_received("COMMAND_LONG")
                assert ap.mode == ap.personality.follow_mode
            ap.advance(1.0 / RATE_HZ)
        link.close()
        assert ap.setpoint_problems(4.0, 0.1, 1.0) == []
    assert states.count(TruthState.VISIBLE) >= 0.97 * len(states)
    late = ranges[len(ranges) // 3 :]
    assert max(late) < sc.follow_distance_m + 4.0 and min(late) > sc.follow_distance_m - 4.0
