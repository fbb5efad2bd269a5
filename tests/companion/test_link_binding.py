"""Which vehicle the links bind to, which vehicles get mode requests, which streams are asked for.

* The link binds only to the autopilot (compid 1, ArduPilot or PX4) of the configured system:
  another vehicle's heartbeat arriving first must not make our setpoints target it.
* Only multirotors and helicopters get GUIDED/OFFBOARD requests (custom mode 4 is ACRO on
  ArduPlane, HOLD on Rover) and count as being in a follow mode.
* DISTANCE_SENSOR is requested (ArduPilot sends it only in SRn_EXTRA3); a stream the vehicle never
  sends (no rangefinder) is re-requested less and less often, not every 2 s forever.
"""

from __future__ import annotations

import itertools
import logging
import math
import socket
import threading
import time
from typing import Any

import pytest

from companion.link.base import Telemetry
from companion.link.pymavlink_link import (
    DEFAULT_STREAM_RATES_HZ,
    STREAM_RETRY_MAX_S,
    PymavlinkLink,
    Sender,
    mavlink,
)
from companion.sim import free_udp_port
from sim_tests.fake_autopilot import FakeAutopilot, SteppedClock, get_personality, with_mav_type

ARMED_GUIDED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED


class Impostors:
    """Vehicle-like heartbeats that are not our vehicle (system 1's autopilot), from one socket:
    system 7's autopilot "GUIDED, armed", system 1's compid 2, and system 1/1 with a GENERIC autopilot."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = port
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.received = bytearray()

    def _packets(self) -> list[bytes]:
        out = []
        for sysid, compid, autopilot in (
            (7, 1, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA),
            (1, 2, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA),
            (1, 1, mavlink.MAV_AUTOPILOT_GENERIC),
        ):
            enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            quad = mavlink.MAV_TYPE_QUADROTOR
            hb = mavlink.MAVLink_heartbeat_message(quad, autopilot, ARMED_GUIDED, 4, 4, 3)
            out.append(bytes(hb.pack(enc)))
        return out

    def _run(self) -> None:
        packets = self._packets()
        while not self._stop.is_set():
            for p in packets:
                self.sock.sendto(p, ("127.0.0.1", self.port))
            try:
                while True:
                    self.received += self.sock.recv(65535)
            except OSError:
                pass

    def __enter__(self) -> Impostors:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


def test_link_binds_only_to_the_configured_vehicle_autopilot(caplog: pytest.LogCaptureFixture) -> None:
    port = free_udp_port()
    with Impostors(port) as impostors:
        link = PymavlinkLink(f"udpin:127.0.0.1:{port}", sysid=1, wait_heartbeat_s=5.0)
        starter = threading.Thread(target=link.start)
        starter.start()
        time.sleep(0.3)  # the impostors' heartbeats arrive first
        ap = FakeAutopilot("arducopter", targets=[("127.0.0.1", port)]).start()
        try:
            starter.join()
            assert (link.target_system, link.target_component) == (1, 1)
            assert ap.wait_until(lambda: ap.received_of("HEARTBEAT"))
            time.sleep(0.5)  # impostor heartbeats keep coming: none may overwrite the vehicle's state
            tel = link.telemetry()
            assert tel is not None and (tel.mode, tel.armed) == ("STABILIZE", False)
            link.send_velocity_body(1.0, 0.0, 0.0, 0.0)
            sp = ap.wait_received("SET_POSITION_TARGET_LOCAL_NED")
            assert [m.fields["target_system"] for m in sp] == [1]
            # loudly, once per sender
            logged = [r.getMessage() for r in caplog.records]
            warned = [m for m in logged if "IGNORING vehicle heartbeat" in m]
            assert sum("from 7/1" in w for w in warned) == 1, warned
            assert sum("from 1/2" in w for w in warned) == 1, warned
            assert any("IGNORING HEARTBEAT claiming to be vehicle 1/1" in m for m in logged)
        finally:
            link.close()
            ap.stop()
        # another vehicle's heartbeats do not make it a peer: it hears nothing from us
        assert not (mavlink.MAVLink(None).parse_buffer(bytes(impostors.received)) or [])


def test_link_follows_the_vehicle_to_a_new_address() -> None:
    """A restarted router or bridge sends from a new port: after the old one is quiet, the vehicle's
    own heartbeat from the new address moves the binding (no permanent lock-out)."""
    port = free_udp_port()
    first = FakeAutopilot("arducopter", targets=[("127.0.0.1", port)]).start()
    link = PymavlinkLink(f"udpin:127.0.0.1:{port}", sysid=1, wait_heartbeat_s=5.0)
    second: FakeAutopilot | None = None
    try:
        link.start()
        first.stop()
        second = FakeAutopilot("arducopter", targets=[("127.0.0.1", port)]).start()
        assert second.set_mode("LOITER")

        def moved() -> bool:
            tel = link.telemetry()
            return tel is not None and tel.mode == "LOITER"

        assert second.wait_until(moved, timeout_s=8.0)
        link.send_velocity_body(0.5, 0.0, 0.0, 0.0)
        assert second.wait_received("SET_POSITION_TARGET_LOCAL_NED", where=lambda m: m.fields["vx"] > 0.4)
    finally:
        link.close()
        if second is not None:
            second.stop()


def test_mavsdk_binds_only_to_the_configured_vehicle(caplog: pytest.LogCaptureFixture) -> None:
    pytest.importorskip("mavsdk", reason="MAVSDK 4.x is not installed")
    from companion.link.mavsdk_link import MavsdkLink

    port = free_udp_port()
    with Impostors(port):
        link = MavsdkLink(f"udpin:127.0.0.1:{port}", sysid=1, wait_heartbeat_s=10.0)
        starter = threading.Thread(target=link.start)
        starter.start()
        time.sleep(1.0)  # MAVSDK has discovered system 7's autopilot by now
        ap = FakeAutopilot("arducopter", targets=[("127.0.0.1", port)]).start()
        try:
            starter.join()
            assert link._system.get_system_id() == 1
            tel = link.telemetry()
            assert tel is not None and tel.autopilot == "ardupilot" and tel.multirotor
            assert any("IGNORING vehicle 7" in r.getMessage() for r in caplog.records)
        finally:
            link.close()
            ap.stop()


# -- mode requests only for multirotors --------------------------------------------------------------
def test_in_follow_mode_needs_a_multirotor() -> None:
    copter = Telemetry(heartbeat_t_s=0.0, autopilot="ardupilot", mode="GUIDED", armed=True)
    assert copter.in_follow_mode
    rover = Telemetry(heartbeat_t_s=0.0, autopilot="ardupilot", mode="GUIDED", armed=True, multirotor=False)
    assert not rover.in_follow_mode


@pytest.mark.parametrize(
    ("mav_type", "personality"),
    [
        (mavlink.MAV_TYPE_FIXED_WING, "arducopter"),  # custom mode 4 = ACRO on ArduPlane
        (mavlink.MAV_TYPE_GROUND_ROVER, "arducopter"),  # custom mode 4 = HOLD on Rover
        (mavlink.MAV_TYPE_VTOL_TILTROTOR, "px4"),
    ],
)
def test_no_mode_request_for_a_vehicle_that_is_no_multirotor(
    mav_type: int, personality: str, caplog: pytest.LogCaptureFixture
) -> None:
    with FakeAutopilot(with_mav_type(get_personality(personality), mav_type)) as ap:
        link = PymavlinkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=5.0)
        link.start()
        try:
            assert ap.arm()
            assert ap.wait_until(lambda: link.telemetry().armed)
            for _ in range(3):
                link.request_follow_mode()
            time.sleep(0.3)
            assert not [m for m in ap.received_of("COMMAND_LONG") if m.fields["command"] == 176]
            tel = link.telemetry()
            assert not tel.multirotor and not tel.in_follow_mode
            refusals = [r for r in caplog.records if "NOT requesting a follow mode" in r.getMessage()]
            assert len(refusals) == 1 and refusals[0].levelno == logging.ERROR  # once, loudly
            assert f"MAV_TYPE {mav_type}" in refusals[0].getMessage()
        finally:
            link.close()


@pytest.mark.parametrize("mav_type", [mavlink.MAV_TYPE_GENERIC_MULTIROTOR, mavlink.MAV_TYPE_DECAROTOR])
def test_an_ardupilot_multirotor_of_any_type_is_seen_in_guided(mav_type: int) -> None:
    """ArduCopter's mode numbers whatever its MAV_TYPE: a GENERIC_MULTIROTOR in GUIDED read
    "Mode(4)" (pymavlink's table), so the daemon switched it to GUIDED and never followed."""
    with FakeAutopilot(with_mav_type(get_personality("arducopter"), mav_type)) as ap:
        link = PymavlinkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=5.0)
        link.start()
        try:
            assert ap.arm() and ap.takeoff(10.0, teleport=True)
            link.request_follow_mode()
            assert ap.wait_until(lambda: link.telemetry().in_follow_mode, timeout_s=3.0), link.telemetry()
            assert link.telemetry().mode == "GUIDED"
        finally:
            link.close()


def test_mode_request_for_a_helicopter() -> None:
    feed = Feed(mav_type=mavlink.MAV_TYPE_HELICOPTER)
    feed.link.request_follow_mode()
    assert [c[3:7] for c in feed.sent if c[0] == "command_long_send"] == [
        (mavlink.MAV_CMD_DO_SET_MODE, 0, 1.0, 4.0)
    ]


# -- DISTANCE_SENSOR and the back-off for streams that never come ------------------------------------
class RecordingSender(Sender):
    def __init__(self, clock: SteppedClock) -> None:
        super().__init__(None, threading.Lock(), 1, 191, None)
        self.clock = clock
        self.calls: list[tuple[Any, ...]] = []

    def send(self, method: str, *args: Any, **kwargs: Any) -> None:
        self.calls.append((method, *args))


class Feed:
    """A link that is not started: vehicle messages by hand, requests recorded, a stepped clock."""

    def __init__(self, mav_type: int = mavlink.MAV_TYPE_QUADROTOR) -> None:
        self.clock = SteppedClock(100.0)
        self.link = PymavlinkLink("udpout:127.0.0.1:9", clock=self.clock)
        self.sender = RecordingSender(self.clock)
        self.link.sender = self.sender
        self.dispatch(
            mavlink.MAVLink_heartbeat_message(
                mav_type, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, ARMED_GUIDED, 5, 4, 3
            )
        )

    @property
    def sent(self) -> list[tuple[Any, ...]]:
        return self.sender.calls

    def dispatch(self, msg: Any) -> None:
        data = bytearray(msg.pack(mavlink.MAVLink(None, 1, 1)))
        self.link._dispatch(mavlink.MAVLink(None).parse_char(data))

    def requests_of(self, msg_id: int) -> list[float]:
        return [c[6] for c in self.sent if c[0] == "command_long_send" and c[3] == 511 and c[5] == msg_id]


def test_distance_sensor_is_requested_at_10_hz() -> None:
    assert DEFAULT_STREAM_RATES_HZ[132] == 10.0
    feed = Feed()
    feed.link._request_streams()
    assert feed.requests_of(132) == [pytest.approx(100_000.0)]


def test_a_stream_the_vehicle_never_sends_is_asked_less_and_less(caplog: pytest.LogCaptureFixture) -> None:
    """A vehicle without a rangefinder accepts SET_MESSAGE_INTERVAL(DISTANCE_SENSOR) and never sends
    it (ArduPilot and PX4 know the message; the fake's `without_rangefinder` does the same), so each
    needless re-request is traffic on the link. Streams that flow are not asked again."""
    caplog.set_level(logging.INFO)
    feed = Feed()
    link = feed.link
    # ATTITUDE asked for at the 10 Hz fed (at 50 it would be a slow stream, asked for again)
    link.stream_rates_hz = {30: 10.0, 32: 20.0, 33: 10.0, 132: 10.0, 242: 0.2}
    link._request_streams()
    t_start = feed.clock.now_s()
    times: list[float] = []
    for _ in range(6000):  # 10 minutes in 0.1 s steps
        feed.clock.advance(0.1)
        boot_ms = int((feed.clock.now_s() - t_start) * 1000)
        feed.dispatch(mavlink.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        for msg_id in (32, 33, 242):
            link._on_stream_message(msg_id, feed.clock.now_s())
        n = len(feed.requests_of(132))
        link._check_streams(feed.clock.now_s())
        if len(feed.requests_of(132)) > n:
            times.append(feed.clock.now_s() - t_start)
    assert len(feed.requests_of(30)) == 1  # ATTITUDE flowed: asked once
    assert times[0] == pytest.approx(2.0, abs=0.15)  # the first re-request as quickly as before
    assert times[1] - times[0] == pytest.approx(2.0, abs=0.15)
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert max(gaps) <= STREAM_RETRY_MAX_S + 0.15
    assert gaps[-1] == pytest.approx(STREAM_RETRY_MAX_S, abs=0.15)
    assert len(times) <= 30, times  # instead of ~300 (every 2 s)
    assert sum("no DISTANCE_SENSOR from the vehicle" in r.getMessage() for r in caplog.records) == 1
    # a state stream never backs off: after an outage it is asked for every 2 s until it returns
    link._stream_seen_s[30] = feed.clock.now_s()
    attitude_asked = []
    for _ in range(600):  # a minute without ATTITUDE
        feed.clock.advance(0.1)
        n_att = len(feed.requests_of(30))
        link._check_streams(feed.clock.now_s())
        if len(feed.requests_of(30)) > n_att:
            attitude_asked.append(feed.clock.now_s())
    assert len(attitude_asked) >= 25
    assert max(b - a for a, b in itertools.pairwise(attitude_asked)) <= 2.0 + 0.15
    assert any("still no DISTANCE_SENSOR after 3 requests" in r.getMessage() for r in caplog.records)
    # the sensor comes up: the stream counts as seen and the next silence is asked about quickly
    distance = mavlink.MAVLink_distance_sensor_message(0, 20, 4000, 800, 0, 0, 25, 0)
    feed.dispatch(distance)
    tel = link.telemetry()
    assert tel is not None and tel.rangefinder_height_m == pytest.approx(8.0)
    n = len(feed.requests_of(132))
    for _ in range(25):
        feed.clock.advance(0.1)
        link._check_streams(feed.clock.now_s())
    assert len(feed.requests_of(132)) == n + 1
    assert not math.isnan(tel.rangefinder_t_s)


def test_a_garbage_attitude_does_not_break_the_rangefinder_height() -> None:
    """Now that DISTANCE_SENSOR is always asked for: a non-finite ATTITUDE (hostile or broken)
    must not make each rangefinder reading raise (math.cos(inf)) in the receive thread."""
    feed = Feed()
    feed.dispatch(mavlink.MAVLink_attitude_message(0, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0))
    feed.dispatch(mavlink.MAVLink_distance_sensor_message(0, 20, 4000, 800, 0, 0, 25, 0))
    tel = feed.link.telemetry()
    assert tel is not None and math.isnan(tel.rangefinder_height_m)


def test_a_stream_the_link_cannot_carry_is_asked_for_less_and_less_often() -> None:
    """A radio that carries only 5 of the 50 ATTITUDE a second: asked again with a doubling wait, not
    every few seconds for ever; a stream at over a quarter of its rate is left alone."""
    feed = Feed()
    link, clock = feed.link, feed.clock
    link.stream_rates_hz = {30: 50.0, 33: 10.0}
    link._request_streams()
    t0 = clock.now_s()
    asked = [t0]
    for i in range(2400):  # 120 s at 20 steps a second
        clock.advance(0.05)
        boot_ms = int((clock.now_s() - t0) * 1000)
        if i % 4 == 0:  # ATTITUDE at 5 Hz
            feed.dispatch(mavlink.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        if i % 7 == 0:  # GLOBAL_POSITION_INT at 2.9 Hz: over a quarter of the 10 Hz asked for
            feed.dispatch(mavlink.MAVLink_global_position_int_message(boot_ms, 0, 0, 0, 10_000, 0, 0, 0, 0))
        n = len(feed.requests_of(30))
        link._check_streams(clock.now_s())
        if len(feed.requests_of(30)) > n:
            asked.append(clock.now_s())
    gaps = [b - a for a, b in itertools.pairwise(asked)]
    assert 4 <= len(gaps) <= 7, [round(t - t0, 1) for t in asked]
    assert gaps[0] == pytest.approx(5.0, abs=0.2)
    assert all(b >= a - 0.2 for a, b in itertools.pairwise(gaps)) and max(gaps) <= 35.2, gaps
    assert len(feed.requests_of(33)) == 1
