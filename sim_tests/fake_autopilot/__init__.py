"""Fake ArduCopter-like / PX4-like autopilot on UDP for closed-loop tests and the demo.

Typical use::

    from sim_tests.fake_autopilot import FakeAutopilot

    with FakeAutopilot("px4", clock="stepped") as ap:   # or clock="realtime" (default)
        # client: pymavlink "udpout:127.0.0.1:%d" % ap.port  (or MAVSDK "udpout://127.0.0.1:<port>")
        ap.arm(); ap.takeoff(10.0, teleport=True)
        ap.advance(1.0)                                   # stepped clock only
        ap.vehicle.position_ned_m, ap.mode, ap.received_of("SET_POSITION_TARGET_LOCAL_NED")

Run standalone with ``python -m sim_tests.fake_autopilot --help``.
"""

from sim_tests.fake_autopilot.autopilot import AutopilotEvent, FakeAutopilot, ReceivedMessage, SentMessage
from sim_tests.fake_autopilot.clock import RealTimeClock, SteppedClock
from sim_tests.fake_autopilot.personality import (
    ARDUCOPTER,
    PX4,
    Personality,
    get_personality,
    with_mav_type,
    with_rangefinder,
    with_signing,
    with_silent_streams,
    without_estimator_report,
    without_gps,
    without_rangefinder,
)
from sim_tests.fake_autopilot.vehicle import VehicleParams, VehicleSnapshot

__all__ = [
    "ARDUCOPTER",
    "PX4",
    "AutopilotEvent",
    "FakeAutopilot",
    "Personality",
    "RealTimeClock",
    "ReceivedMessage",
    "SentMessage",
    "SteppedClock",
    "VehicleParams",
    "VehicleSnapshot",
    "get_personality",
    "with_mav_type",
    "with_rangefinder",
    "with_signing",
    "with_silent_streams",
    "without_estimator_report",
    "without_gps",
    "without_rangefinder",
]
