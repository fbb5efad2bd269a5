"""Fake autopilot over real UDP with a pymavlink client, on a stepped clock (fast, deterministic)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from sim_tests.fake_autopilot import PX4, FakeAutopilot, RealTimeClock, VehicleParams
from sim_tests.fake_autopilot.personality import ARDUCOPTER, Personality

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
CMD_SET_MODE, CMD_ARM, CMD_TAKEOFF = 176, 400, 22
CMD_SET_INTERVAL, CMD_REQUEST_MESSAGE = 511, 512
BODY_NED, LOCAL_NED, LOCAL_OFFSET_NED = 8, 1, 7
MASK_VEL_YAWRATE, MASK_VEL_ONLY = 1479, 3527
PX4_OFFBOARD = 6 << 16
PX4_HOLD = (4 << 16) | (3 << 24)


class Client:
    """A companion computer (sysid 1, compid 191) talking to the fake over UDP.

    Everything it receives goes to ``inbox`` as the simulation runs (so a stepped burst cannot
    overflow the socket buffer); ``drain()`` hands the inbox over.
    """

    def __init__(self, ap: FakeAutopilot, compid: int = 191) -> None:
        self.ap = ap
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{ap.port}", source_system=1 if compid == 191 else 255, source_component=compid
        )
        self.compid = compid
        self.conn.mav.heartbeat_send(18, 8, 0, 0, 4)
        self.ap.wait_received("HEARTBEAT")
        self.inbox: list = []

    def close(self) -> None:
        self.conn.close()

    def _pull(self) -> None:
        while (m := self.conn.recv_match(blocking=False)) is not None:
            self.inbox.append(m)

    def drain(self) -> list:
        self._pull()
        out, self.inbox = self.inbox, []
        return out

    def run(self, seconds: float) -> None:
        """Advance the stepped simulation, collecting what arrives."""
        for _ in range(round(seconds / 0.25)):
            self.ap.advance(0.25)
            self._pull()

    def command(self, command: int, *params: float) -> int:
        """COMMAND_LONG; returns the ACK result after checking it is addressed to us."""
        result = self.command_to(1, command, *params)
        if result is None:
            raise AssertionError(f"no COMMAND_ACK for {command}")
        return result

    def command_to(self, target_system: int, command: int, *params: float, wait_s: float = 3.0) -> int | None:
        """COMMAND_LONG to ``target_system``; the ACK result, or None when none came in ``wait_s``."""
        self._pull()
        p = [*params] + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(target_system, 1, command, 0, *p)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            ack = self.conn.recv_match(blocking=True, timeout=0.5)
            if ack is not None and ack.get_type() != "COMMAND_ACK":
                self.inbox.append(ack)
            elif ack is not None and ack.command == command:
                assert (ack.target_system, ack.target_component) == (self.conn.source_system, self.compid)
                return int(ack.result)
        return None

    def setpoint(
        self,
        vx: float = 0.0,
        vy: float = 0.0,
        vz: float = 0.0,
        yaw_rate: float = 0.0,
        frame: int = BODY_NED,
        mask: int = MASK_VEL_YAWRATE,
        xyz: tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw: float = 0.0,
        stamp_ms: int = 0,
    ) -> None:
        """Send one SET_POSITION_TARGET_LOCAL_NED and wait until the fake has it."""
        n = len(self.ap.received_of("SET_POSITION_TARGET_LOCAL_NED"))
        self.conn.mav.set_position_target_local_ned_send(
            stamp_ms, 1, 1, frame, mask, *xyz, vx, vy, vz, 0, 0, 0, yaw, yaw_rate
        )
        self.ap.wait_received("SET_POSITION_TARGET_LOCAL_NED", count=n + 1, timeout_s=2.0)

    def stream(self, seconds: float, rate_hz: float = 10.0, **kw: float) -> None:
        for _ in range(round(seconds * rate_hz)):
            self.setpoint(**kw)
            self.ap.advance(1.0 / rate_hz)
            self._pull()


@pytest.fixture
def arducopter() -> Iterator[FakeAutopilot]:
    with FakeAutopilot("arducopter", clock="stepped") as ap:
        yield ap


@pytest.fixture
def quick_arducopter() -> Iterator[FakeAutopilot]:
    """ArduCopter rules on the quick generic airframe (5 m/s², no jerk limit): hard manoeuvres."""
    with FakeAutopilot("arducopter", clock="stepped", vehicle_params=VehicleParams()) as ap:
        yield ap


@pytest.fixture
def px4() -> Iterator[FakeAutopilot]:
    with FakeAutopilot("px4", clock="stepped") as ap:
        yield ap


def _client(ap: FakeAutopilot) -> Client:
    return Client(ap)


def _hover(ap: FakeAutopilot, c: Client, alt_m: float = 10.0) -> None:
    """Armed and hovering at ``alt_m`` in the follow mode (PX4: hold; OFFBOARD needs a stream)."""
    if ap.personality.name == "arducopter":
        assert c.command(CMD_SET_MODE, 1, 4) == ACCEPTED
    assert c.command(CMD_ARM, 1) == ACCEPTED
    assert ap.takeoff(alt_m, teleport=True)
    ap.advance(0.2)


def _speed(ap: FakeAutopilot) -> float:
    return ap.vehicle.ground_speed_m_s


def test_arducopter_guided_arm_takeoff_and_acks(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    assert c.command(CMD_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == FAILED  # not armed
    assert c.command(CMD_SET_MODE, 1, 99) == FAILED  # no such mode (ArduPilot: FAILED + "No such mode")
    assert c.command(CMD_SET_MODE, 1, 4) == ACCEPTED
    c.run(1.25)
    hb = [m for m in c.drain() if m.get_type() == "HEARTBEAT"][-1]
    assert hb.custom_mode == 4 and hb.autopilot == 3 and hb.type == 2
    assert c.command(CMD_ARM, 1) == ACCEPTED
    assert c.command(CMD_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == ACCEPTED
    ap.advance(6.0)
    v = ap.vehicle
    assert v.height_m == pytest.approx(5.0, abs=0.3)
    assert v.ground_speed_m_s < 0.1
    c.drain()
    c.run(1.25)
    hb = [m for m in c.drain() if m.get_type() == "HEARTBEAT"][-1]
    assert hb.base_mode & 128  # armed flag
    assert c.command(CMD_SET_MODE, 1, 9) == ACCEPTED  # LAND
    ap.advance(15.0)
    assert ap.vehicle.on_ground and not ap.armed and ap.mode == "LAND"
    c.close()


def test_arducopter_refuses_arm_in_rtl_and_takeoff_outside_guided(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    assert c.command(CMD_SET_MODE, 1, 6) == ACCEPTED  # RTL
    assert c.command(CMD_ARM, 1) == FAILED
    assert any("PreArm" in e.detail for e in ap.events if e.kind == "text")
    assert c.command(CMD_SET_MODE, 1, 5) == ACCEPTED  # LOITER
    assert c.command(CMD_ARM, 1) == ACCEPTED
    assert c.command(CMD_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == FAILED
    c.close()


def test_arducopter_keeps_last_velocity_until_guid_timeout(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    _hover(ap, c)
    c.stream(2.0, vx=2.0)
    stop_pos = ap.vehicle.position_ned_m
    ap.advance(2.8)  # still inside GUID_TIMEOUT (3 s): keeps flying 2 m/s north
    assert _speed(ap) == pytest.approx(2.0, abs=0.05)
    ap.advance(3.0)
    assert _speed(ap) < 0.05
    travelled = ap.vehicle.position_ned_m[0] - stop_pos[0]
    assert 6.0 < travelled < 8.0  # ~3 s at 2 m/s plus the braking distance
    assert not any("timed out" in e.detail for e in ap.events)  # silently: ArduCopter sends no text
    c.close()


def test_guid_timeout_parameter_over_the_wire(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    c.conn.mav.param_set_send(1, 1, b"GUID_TIMEOUT", 0.5, 9)
    echo = c.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
    assert echo.param_id == "GUID_TIMEOUT" and echo.param_value == pytest.approx(0.5)
    _hover(ap, c)
    c.stream(1.0, vx=2.0)
    ap.advance(2.0)  # 0.5 s, then braking from 2 m/s within WPNAV_ACCEL and PSC_JERK_XY
    assert _speed(ap) < 0.3
    c.close()


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_setpoints_ignored_outside_follow_mode(personality: str) -> None:
    with FakeAutopilot(personality, clock="stepped") as ap:
        c = _client(ap)
        assert c.command(CMD_ARM, 1) == ACCEPTED  # boot mode: STABILIZE / Hold
        assert ap.takeoff(8.0, teleport=True)
        c.stream(2.0, vx=3.0)
        assert _speed(ap) < 0.01
        assert all(e.detail.startswith("ignored: mode") for e in ap.events if e.kind == "setpoint")
        c.close()


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_body_ned_is_rotated_by_heading_only(personality: str) -> None:
    with FakeAutopilot(personality, clock="stepped", start_yaw_rad=math.pi / 2) as ap:
        c = _client(ap)
        if personality == "arducopter":
            _hover(ap, c)
        else:
            assert c.command(CMD_ARM, 1) == ACCEPTED
            assert ap.takeoff(10.0, teleport=True)
            c.stream(0.5, vx=2.0, vy=1.0)
            assert c.command(CMD_SET_MODE, 1, 6, 0) == ACCEPTED
        c.stream(3.0, vx=2.0, vy=1.0)  # forward 2, right 1, heading east: north -1, east 2
        v = ap.vehicle
        assert abs(v.pitch_rad) + abs(v.roll_rad) < 0.05  # steady: level
        assert v.velocity_ned_m_s[0] == pytest.approx(-1.0, abs=0.05)
        assert v.velocity_ned_m_s[1] == pytest.approx(2.0, abs=0.05)
        c.close()


def test_body_ned_rotation_ignores_tilt_while_accelerating(quick_arducopter: FakeAutopilot) -> None:
    ap, c = quick_arducopter, _client(quick_arducopter)
    _hover(ap, c)
    c.stream(0.3, vy=5.0)  # hard sideways acceleration: the vehicle rolls
    assert abs(ap.vehicle.roll_rad) > 0.2
    c.stream(0.1, vx=2.0)  # body forward must still map to pure north (heading 0)
    first = ap.events[-1]
    assert first.detail == "flown"
    c.stream(4.0, vx=2.0)
    v = ap.vehicle
    assert v.velocity_ned_m_s[0] == pytest.approx(2.0, abs=0.05)
    assert abs(v.velocity_ned_m_s[1]) < 0.05
    c.close()


def test_arducopter_faces_travel_when_yaw_and_rate_ignored(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    _hover(ap, c)
    c.stream(4.0, vx=0.0, vy=3.0, frame=LOCAL_NED, mask=MASK_VEL_ONLY)  # NED east, no yaw fields
    assert ap.vehicle.yaw_rad == pytest.approx(math.pi / 2, abs=0.1)
    c.close()


def test_arducopter_stops_on_unsupported_frame_and_nan(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    _hover(ap, c)
    c.stream(2.0, vx=3.0)
    c.setpoint(vx=3.0, frame=12)  # BODY_FRD: not accepted -> stop and hold
    ap.advance(3.0)
    assert _speed(ap) < 0.05
    assert any("unsupported frame" in e.detail for e in ap.events)
    c.stream(2.0, vx=3.0)
    c.setpoint(vx=math.nan)
    ap.advance(3.0)
    assert _speed(ap) < 0.05
    assert any("non-finite" in e.detail for e in ap.events)
    c.close()


def test_px4_rejects_offset_frames(px4: FakeAutopilot) -> None:
    c = _client(px4)
    c.stream(1.0, vx=1.0, frame=LOCAL_OFFSET_NED)
    assert c.command(CMD_SET_MODE, 1, 6, 0) == TEMP_REJECTED  # frame 7 is no proof of life
    c.close()


def _offboard_then_lost(ap: FakeAutopilot, c: Client) -> None:
    """Armed at 10 m in OFFBOARD on a 10 Hz stream, which then stops for COM_OF_LOSS_T and more."""
    assert c.command(CMD_ARM, 1) == ACCEPTED
    assert ap.takeoff(10.0, teleport=True)
    c.stream(1.0, rate_hz=10.0, vx=2.0)
    assert c.command(CMD_SET_MODE, 1, 6, 0) == ACCEPTED
    c.stream(1.0, vx=2.0)
    c.run(1.5)


@pytest.mark.parametrize(
    ("manual_control", "action", "rc_loss", "mode"),
    [
        (False, 0, 2, "AUTO.RTL"),
        (False, 1, 2, "AUTO.RTL"),
        (False, 0, 1, "AUTO.LOITER"),
        (False, 2, 3, "AUTO.LAND"),
        (False, 0, 7, "AUTO.LOITER"),
        (True, 0, 2, "POSCTL"),
        (True, 1, 2, "ALTCTL"),
        (False, 3, 1, "AUTO.RTL"),
        (False, 4, 2, "AUTO.LAND"),
        (False, 5, 2, "AUTO.LOITER"),
    ],
)
def test_px4_offboard_loss_without_rc_takes_the_rc_loss_action(
    manual_control: bool, action: int, rc_loss: int, mode: str
) -> None:
    """COM_OBL_RC_ACT 0 (PX4's default, Position), 1 and 2 fly on the pilot's sticks: without RC
    PX4 (1.17 on, Failsafe::checkModeFallback) carries out NAV_RCL_ACT's action instead, by
    default Return. The fake had held (a fall-through in FailsafeBase that the manual modes never
    reach: modeCanRun leaves manual control out)."""
    params = {**PX4.params, "COM_OBL_RC_ACT": float(action), "NAV_RCL_ACT": float(rc_loss)}
    personality = dataclasses.replace(PX4, params=params, manual_control=manual_control)
    with FakeAutopilot(personality, clock="stepped") as ap:
        c = _client(ap)
        _offboard_then_lost(ap, c)
        assert ap.mode == mode
        c.close()


def test_px4_offboard_needs_stream_and_falls_back_to_hold() -> None:
    hold_on_loss = dataclasses.replace(PX4, params={**PX4.params, "COM_OBL_RC_ACT": 5.0})
    with FakeAutopilot(hold_on_loss, clock="stepped") as ap:
        _stream_rule_and_hold_fallback(ap, _client(ap))


def test_px4_explains_a_refused_mode_to_qgc_only(px4: FakeAutopilot) -> None:
    """Commander's printRejectMode answers QGC (component 190); a companion gets a bare
    TEMPORARILY_REJECTED (the fake told everyone, so the daemon's "reason" tests read a text a
    real PX4 never sends it)."""
    companion, qgc = _client(px4), Client(px4, compid=190)
    assert companion.command(CMD_ARM, 1) == ACCEPTED
    assert px4.takeoff(10.0, teleport=True)
    companion.drain()
    assert companion.command(CMD_SET_MODE, 1, 6, 0) == TEMP_REJECTED  # no stream
    assert not [m for m in companion.drain() if m.get_type() == "STATUSTEXT"]
    assert qgc.command(CMD_SET_MODE, 1, 6, 0) == TEMP_REJECTED
    texts = [(m.severity, m.text) for m in qgc.drain() if m.get_type() == "STATUSTEXT"]
    assert (2, "Switching to OFFBOARD is currently not possible") in texts, texts
    companion.close()
    qgc.close()


def _stream_rule_and_hold_fallback(ap: FakeAutopilot, c: Client) -> None:
    assert c.command(CMD_ARM, 1) == ACCEPTED
    assert ap.takeoff(10.0, teleport=True)
    assert c.command(CMD_SET_MODE, 1, 6, math.nan) == TEMP_REJECTED  # no stream yet
    c.stream(1.0, rate_hz=2.0, vx=2.0)  # exactly 2 Hz is not > 2 Hz
    assert c.command(CMD_SET_MODE, 1, 6, 0) == TEMP_REJECTED
    c.stream(1.0, rate_hz=10.0, vx=2.0)
    assert c.command(CMD_SET_MODE, 1, 6, 0) == ACCEPTED
    c.stream(2.0, vx=2.0)
    assert ap.mode == "OFFBOARD" and _speed(ap) == pytest.approx(2.0, abs=0.05)
    c.run(0.75)  # the last setpoint is now 0.85 s old
    assert ap.mode == "OFFBOARD"
    c.run(0.25)  # COM_OF_LOSS_T = 1 s after the last setpoint
    assert ap.mode == "AUTO.LOITER"
    c.run(2.5)
    assert _speed(ap) < 0.05
    modes = [m.custom_mode for m in c.drain() if m.get_type() == "HEARTBEAT"]
    assert modes[-1] == PX4_HOLD and PX4_OFFBOARD in modes
    c.stream(1.0, vx=2.0)  # a stream alone does not re-engage OFFBOARD
    assert ap.mode == "AUTO.LOITER" and _speed(ap) < 0.05
    c.close()


def test_px4_takeoff_to_hold_and_mode_numbers(px4: FakeAutopilot) -> None:
    ap, c = px4, _client(px4)
    assert c.command(CMD_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan, math.nan) == TEMP_REJECTED
    assert c.command(CMD_ARM, 1) == ACCEPTED
    amsl = ap.home.alt_amsl_m + 4.0
    assert c.command(CMD_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan, amsl) == ACCEPTED
    assert ap.mode == "AUTO.TAKEOFF"
    ap.advance(5.0)
    assert ap.mode == "AUTO.LOITER" and ap.vehicle.height_m == pytest.approx(4.0, abs=0.3)
    assert c.command(CMD_SET_MODE, 129, 4, 6) == ACCEPTED  # MAVSDK-style base mode 129, AUTO.LAND
    assert ap.mode == "AUTO.LAND"
    assert c.command(CMD_SET_MODE, 1, 9, 0) == UNSUPPORTED
    c.close()


def test_request_message_and_message_interval(px4: FakeAutopilot) -> None:
    c = _client(px4)
    assert c.command(CMD_REQUEST_MESSAGE, 148) == ACCEPTED
    ver = c.conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=2)
    assert ver is not None and ver.capabilities & 8192  # MAVLink 2
    assert c.command(CMD_REQUEST_MESSAGE, 242) == ACCEPTED
    assert c.conn.recv_match(type="HOME_POSITION", blocking=True, timeout=2) is not None
    assert c.command(CMD_REQUEST_MESSAGE, 9999) == UNSUPPORTED
    assert c.command(CMD_SET_INTERVAL, 30, 40_000) == ACCEPTED  # ATTITUDE at 25 Hz
    assert c.command(CMD_SET_INTERVAL, 33, -1) == ACCEPTED  # GLOBAL_POSITION_INT off
    assert c.command(CMD_SET_INTERVAL, 132, 100_000) == ACCEPTED  # DISTANCE_SENSOR (off by default) at 10 Hz
    c.drain()
    c.run(2.0)
    got = [m.get_type() for m in c.drain()]
    assert 49 <= got.count("ATTITUDE") <= 51
    assert got.count("GLOBAL_POSITION_INT") == 0
    assert 19 <= got.count("LOCAL_POSITION_NED") <= 21
    assert 2 <= got.count("HEARTBEAT") <= 3
    assert 19 <= got.count("DISTANCE_SENSOR") <= 21
    c.close()


def test_lost_command_is_not_received_nor_acknowledged(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    ap.inject_command_loss(CMD_SET_INTERVAL, count=1)
    c.conn.mav.command_long_send(1, 1, CMD_SET_INTERVAL, 0, 30, 20_000, 0, 0, 0, 0, 0)
    time.sleep(0.3)
    assert ap.received_of("COMMAND_LONG") == []
    assert not any(m.get_type() == "COMMAND_ACK" for m in c.drain())
    assert c.command(CMD_SET_INTERVAL, 30, 20_000) == ACCEPTED  # only the next one was lost
    c.drain()
    c.run(1.0)
    assert 49 <= [m.get_type() for m in c.drain()].count("ATTITUDE") <= 51
    c.close()


def test_reboot_restarts_boot_time_and_forgets_intervals(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    assert c.command(CMD_SET_INTERVAL, 30, 20_000) == ACCEPTED  # ATTITUDE at 50 Hz
    c.run(5.0)
    c.drain()
    ap.reboot()
    c.run(2.0)
    att = [m for m in c.drain() if m.get_type() == "ATTITUDE"]
    assert 19 <= len(att) <= 21  # back at the 10 Hz default
    assert att[0].time_boot_ms < 100 and att[-1].time_boot_ms < 2100
    c.close()


def test_default_rates_and_telemetry_content(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    _hover(ap, c, alt_m=12.0)
    assert c.command(CMD_SET_INTERVAL, 132, 200_000) == ACCEPTED  # rangefinder on
    c.stream(3.0, vx=3.0, yaw_rate=0.2)
    msgs = c.drain()
    rangefinder = [m for m in msgs if m.get_type() == "DISTANCE_SENSOR"][-1]
    assert rangefinder.current_distance == pytest.approx(1200, abs=5) and rangefinder.orientation == 25
    lpn = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
    gpi = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    att = [m for m in msgs if m.get_type() == "ATTITUDE"][-1]
    assert lpn.z == pytest.approx(-12.0, abs=0.1)
    assert math.hypot(lpn.vx, lpn.vy) == pytest.approx(3.0, abs=0.1)
    assert gpi.relative_alt == pytest.approx(12_000, abs=100)
    assert math.hypot(gpi.vx, gpi.vy) == pytest.approx(300, abs=10)
    assert att.yawspeed == pytest.approx(0.2, abs=0.01)
    assert gpi.hdg == pytest.approx(math.degrees(att.yaw) % 360 * 100, abs=100)
    c.run(5.0)
    msgs = c.drain()
    counts = {
        t: sum(m.get_type() == t for m in msgs) for t in ("HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT")
    }
    assert 5 <= counts["HEARTBEAT"] <= 6
    assert 49 <= counts["ATTITUDE"] <= 51 and 49 <= counts["GLOBAL_POSITION_INT"] <= 51
    c.close()


def test_attitude_rates_are_body_rates_within_the_tilt_rate_limit(quick_arducopter: FakeAutopilot) -> None:
    ap, c = quick_arducopter, _client(quick_arducopter)
    _hover(ap, c)
    for msg_id in (30, 31):  # ATTITUDE, ATTITUDE_QUATERNION at every 50 Hz tick
        assert c.command(CMD_SET_INTERVAL, msg_id, 20_000) == ACCEPTED
    c.drain()
    c.stream(1.5, vx=5.0, vy=-2.0, yaw_rate=0.5)  # a velocity step while turning
    msgs = c.drain()
    att = [m for m in msgs if m.get_type() == "ATTITUDE"]
    quat = {m.time_boot_ms: m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION"}
    limit = ap.model.params.max_tilt_rate_rad_s
    assert len(att) >= 70 and min(m.pitch for m in att) < -0.3  # it tilted hard
    assert abs(att[0].pitch) + abs(att[0].roll) < 2 * limit * 0.02  # ... but not at once
    for a, b in itertools.pairwise(att):
        assert abs(b.pitch - a.pitch) <= limit * (b.time_boot_ms - a.time_boot_ms) / 1000 + 1e-3
    assert max(math.hypot(m.rollspeed, m.pitchspeed) for m in att) <= limit * 1.001  # no spikes
    for m in att:
        q = quat[m.time_boot_ms]
        assert (q.rollspeed, q.pitchspeed, q.yawspeed) == pytest.approx(
            (m.rollspeed, m.pitchspeed, m.yawspeed)
        )
    c.close()


def test_records_every_received_message(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    c.setpoint(vx=1.5, yaw_rate=0.25, stamp_ms=1234)
    rec = ap.received_of("SET_POSITION_TARGET_LOCAL_NED")[-1]
    assert (rec.src_system, rec.src_component) == (1, 191)
    assert rec.msg_id == 84 and rec.fields["type_mask"] == MASK_VEL_YAWRATE
    assert rec.fields["coordinate_frame"] == BODY_NED and rec.fields["vx"] == pytest.approx(1.5)
    assert rec.fields["time_boot_ms"] == 1234 and rec.time_s == ap.time_s
    assert ap.received[0].msg_type == "HEARTBEAT"
    c.close()


def test_rx_loss_and_reorder_injection(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    ap.inject_loss(1.0, "rx")
    c.conn.mav.set_position_target_local_ned_send(1, 1, 1, 8, 1479, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
    time.sleep(0.2)
    assert ap.received_of("SET_POSITION_TARGET_LOCAL_NED") == []
    ap.clear_faults()
    ap.inject_reorder(0.5, delay_s=0.05, direction="rx")
    for i in range(40):
        c.conn.mav.set_position_target_local_ned_send(i, 1, 1, 8, 1479, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
    for _ in range(50):  # held-back packets are released by the simulation tick
        ap.advance(0.1)
        if len(ap.received_of("SET_POSITION_TARGET_LOCAL_NED")) == 40:
            break
        time.sleep(0.05)
    stamps = [r.fields["time_boot_ms"] for r in ap.received_of("SET_POSITION_TARGET_LOCAL_NED")]
    assert sorted(stamps) == list(range(40))
    assert stamps != sorted(stamps)
    c.close()


def test_tx_loss_and_heartbeat_pause(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    ap.pause_heartbeat()
    c.drain()
    c.run(3.0)
    got = [m.get_type() for m in c.drain()]
    assert "HEARTBEAT" not in got and 29 <= got.count("ATTITUDE") <= 31
    ap.resume_heartbeat()
    ap.inject_loss(0.5, "tx")
    c.run(10.0)
    n = [m.get_type() for m in c.drain()].count("ATTITUDE")
    assert 30 < n < 70  # about half of 100
    c.close()


def test_position_estimate_loss_refuses_guided(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    ap.set_position_estimate(False)
    # disarmed, ArduCopter checks no mode's needs (set_mode's ignore_checks): the arming checks do
    assert c.command(CMD_SET_MODE, 1, 4) == ACCEPTED
    assert c.command(CMD_SET_MODE, 1, 5) == ACCEPTED  # back to LOITER
    ap.set_position_estimate(True)
    assert ap.arm() and ap.takeoff(10.0, teleport=True)
    assert c.command(CMD_SET_MODE, 1, 5) == ACCEPTED
    ap.set_position_estimate(False)
    c.drain()
    assert c.command(CMD_SET_MODE, 1, 4) == FAILED
    texts = [(m.severity, m.text) for m in c.drain() if m.get_type() == "STATUSTEXT"]  # just before the ACK
    assert (4, "Mode change to GUIDED failed: requires position") in texts, texts  # a WARNING
    ap.set_position_estimate(True)
    assert c.command(CMD_SET_MODE, 1, 4) == ACCEPTED
    c.close()


def test_pilot_mode_change_zeroes_velocity(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    _hover(ap, c)
    c.stream(2.0, vx=4.0)
    assert ap.set_mode("brake")
    ap.advance(3.0)
    assert _speed(ap) < 0.05
    c.stream(1.0, vx=4.0)
    assert _speed(ap) < 0.05
    c.close()


def test_realtime_clock_moves_by_itself() -> None:
    with FakeAutopilot("arducopter") as ap:
        c = _client(ap)
        assert c.command(CMD_SET_MODE, 1, 4) == ACCEPTED
        assert c.command(CMD_ARM, 1) == ACCEPTED
        assert c.command(CMD_TAKEOFF, 0, 0, 0, 0, 0, 0, 2) == ACCEPTED
        assert ap.wait_until(lambda: ap.vehicle.height_m > 1.9, timeout_s=5.0)
        with pytest.raises(RuntimeError):
            ap.advance(0.1)
        c.close()


def test_module_runs_standalone_and_sends_to_out_address() -> None:
    listener = mavutil.mavlink_connection("udpin:127.0.0.1:0")
    port = listener.port.getsockname()[1]
    args = ["--personality", "px4", "--port", "0", "--out", f"127.0.0.1:{port}"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_tests.fake_autopilot", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        hb = listener.recv_match(type="HEARTBEAT", blocking=True, timeout=15)
        assert hb is not None and hb.autopilot == 12 and hb.custom_mode == PX4_HOLD
    finally:
        proc.terminate()
        proc.wait(timeout=5)
        listener.close()


def test_arducopter_routes_between_gcs_and_camera() -> None:
    """A GCS (255/190) addresses the companion's camera (1/100) through the autopilot (notes §1.7)."""
    with FakeAutopilot("arducopter", clock="stepped") as ap:
        cam = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=1, source_component=100)
        gcs = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{ap.port}", source_system=255, source_component=190
        )
        cam.mav.heartbeat_send(30, 8, 0, 0, 4)  # MAV_TYPE_CAMERA
        gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
        ap.wait_received("HEARTBEAT", count=2)
        gcs.mav.command_long_send(1, 100, 2005, 0, 0.4, 0.4, 0.6, 0.6, 0, 0, 0)  # TRACK_RECTANGLE
        ap.wait_received("COMMAND_LONG")
        got = cam.recv_match(type="COMMAND_LONG", blocking=True, timeout=2)
        assert got is not None and got.command == 2005 and got.get_srcSystem() == 255
        cam.mav.heartbeat_send(30, 8, 0, 0, 4)  # next 1 Hz heartbeat: now the GCS link is known
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2, condition="HEARTBEAT.type == 30")
        assert hb is not None and hb.get_srcComponent() == 100
        assert not [m for m in ap.sent if m.msg_type == "COMMAND_ACK"]  # not for the autopilot: no ACK
        cam.close()
        gcs.close()


def test_scaled_clock_runs_faster_than_real_time() -> None:
    with FakeAutopilot("px4", clock=RealTimeClock(speed=4.0)) as ap:
        wall0, sim0 = time.monotonic(), ap.time_s
        assert ap.arm() and ap.takeoff(5.0)
        assert ap.wait_until(lambda: ap.mode == "AUTO.LOITER", timeout_s=5.0)
        assert ap.time_s - sim0 > 3.0 * (time.monotonic() - wall0)
        assert ap.vehicle.height_m == pytest.approx(5.0, abs=0.3)


def test_setpoint_problems_reports_bad_setpoints(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    c.setpoint(vx=2.0, yaw_rate=0.3)
    c.setpoint(vx=math.nan, mask=MASK_VEL_ONLY | 1024 | 2048)  # NaN in a used field
    c.setpoint(xyz=(math.nan, 0.0, 0.0))  # NaN in an ignored field: fine
    c.setpoint(vx=9.0, vy=9.0)
    problems = ap.setpoint_problems(max_horizontal_m_s=10.0, max_vertical_m_s=3.0, max_yaw_rate_rad_s=1.0)
    assert len(problems) == 2
    assert "non-finite ['vx']" in problems[0] and "over limit" in problems[1]
    c.close()


def test_garbage_packets_do_not_break_the_link(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for n in (1, 7, 300):
        junk.sendto(os.urandom(n), ap.address)
    junk.sendto(b"\xfd\x09\x00\x00" + os.urandom(20), ap.address)  # a MAVLink 2 start, bad CRC
    junk.close()
    time.sleep(0.1)
    assert c.command(CMD_SET_MODE, 1, 4) == ACCEPTED
    c.close()


def test_latency_injection_delays_in_simulated_time(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    ap.inject_latency(0.3, "rx")
    c.conn.mav.set_position_target_local_ned_send(7, 1, 1, 8, 1479, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
    time.sleep(0.2)
    assert ap.received_of("SET_POSITION_TARGET_LOCAL_NED") == []
    ap.advance(0.2)
    assert ap.received_of("SET_POSITION_TARGET_LOCAL_NED") == []
    ap.advance(0.12)
    rec = ap.wait_received("SET_POSITION_TARGET_LOCAL_NED", timeout_s=1.0)[0]
    assert rec.time_s == pytest.approx(0.3, abs=0.021)
    c.close()


# ---------------------------------------------------------------- fidelity to ArduCopter 4.5 / PX4 1.14
def _texts(msgs: list) -> list[str]:
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


def test_arducopter_ack_codes_for_unknown_modes_and_messages(arducopter: FakeAutopilot) -> None:
    c = _client(arducopter)
    assert c.command(CMD_SET_MODE, 1, 99) == FAILED
    assert "No such mode 99" in _texts(c.drain())
    assert c.command(CMD_SET_MODE, 0, 4) == DENIED  # no custom-mode flag in param1
    assert c.command(CMD_SET_INTERVAL, 999, 100_000) == FAILED
    assert "No ap_message for mavlink id (999)" in _texts(c.drain())
    assert c.command(CMD_REQUEST_MESSAGE, 999) == FAILED
    assert "No ap_message for mavlink id (999)" in _texts(c.drain())
    assert arducopter.mode == "STABILIZE"
    c.close()


def test_px4_ack_codes_unchanged(px4: FakeAutopilot) -> None:
    c = _client(px4)
    assert c.command(CMD_REQUEST_MESSAGE, 999) == UNSUPPORTED
    assert c.command(CMD_SET_INTERVAL, 999, 100_000) == UNSUPPORTED
    c.close()


def _last_heartbeat(c: Client):
    c.drain()
    c.run(1.25)
    return [m for m in c.drain() if m.get_type() == "HEARTBEAT"][-1]


def test_heartbeat_base_mode_per_personality(arducopter: FakeAutopilot, px4: FakeAutopilot) -> None:
    c = _client(arducopter)
    assert _last_heartbeat(c).base_mode == 1 | 16 | 64  # STABILIZE | MANUAL_INPUT | CUSTOM, disarmed
    _hover(arducopter, c)
    assert _last_heartbeat(c).base_mode == 217  # + ARMED + GUIDED (position controller running)
    assert arducopter.set_mode("ALT_HOLD")
    assert _last_heartbeat(c).base_mode == 1 | 16 | 64 | 128
    c.close()
    c = _client(px4)
    assert _last_heartbeat(c).base_mode == 1 | 4 | 8 | 16  # AUTO.LOITER: auto flags, disarmed
    _hover(px4, c)
    c.stream(0.5)
    assert c.command(CMD_SET_MODE, 1, 6) == ACCEPTED
    assert _last_heartbeat(c).base_mode == 157  # OFFBOARD armed: CUSTOM | AUTO | GUIDED | STABILIZE | ARMED
    assert px4.set_mode("POSCTL")
    assert _last_heartbeat(c).base_mode == 1 | 8 | 16 | 64 | 128
    c.close()


def test_capabilities_and_param_encoding(arducopter: FakeAutopilot, px4: FakeAutopilot) -> None:
    from pymavlink.dialects.v20 import common

    for ap, param_flag in (
        (arducopter, common.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST),
        (px4, common.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE),
    ):
        c = _client(ap)
        assert c.command(CMD_REQUEST_MESSAGE, 148) == ACCEPTED
        ver = c.conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=2)
        assert ver.capabilities & param_flag
        assert not ver.capabilities & common.MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION
        c.close()
    c = _client(px4)
    c.conn.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
    pv = c.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
    assert pv.param_type == 6  # INT32, bytewise
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 0  # PX4's default
    c.conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 4))[0], 6)
    pv = c.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
    assert (
        px4.params["COM_OBL_RC_ACT"] == 4.0 and struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4
    )
    c.close()
    c = _client(arducopter)
    c.conn.mav.param_request_read_send(1, 1, b"RTL_ALT", -1)
    pv = c.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
    assert pv.param_type == 6 and pv.param_value == 1500.0  # C-cast: the value as a float
    c.close()


def test_px4_body_ned_velocity_with_one_ignored_axis_is_refused_over_the_wire(px4: FakeAutopilot) -> None:
    c = _client(px4)
    _hover(px4, c)
    c.stream(0.5, vx=3.0, mask=MASK_VEL_YAWRATE | 32)  # vz ignored: no velocity at all in BODY_NED
    assert c.command(CMD_SET_MODE, 1, 6) == TEMP_REJECTED
    assert "SET_POSITION_TARGET_LOCAL_NED invalid" in _texts(c.drain())
    c.close()


def test_position_loss_in_flight_fails_safe_with_statustext(arducopter: FakeAutopilot) -> None:
    ap, c = arducopter, _client(arducopter)
    _hover(ap, c)
    c.stream(1.0, vx=3.0)
    ap.set_position_estimate(False)
    c.stream(0.5, vx=3.0)
    assert ap.mode == "GUIDED"
    c.stream(1.0, vx=3.0)
    assert ap.mode == "LAND" and "EKF variance" in _texts(c.drain())
    c.close()


def test_rangefinder_vehicle_streams_distance_sensor_and_home_off_the_origin() -> None:
    from sim_tests.fake_autopilot.personality import ARDUCOPTER, with_rangefinder

    vehicle = with_rangefinder(ARDUCOPTER, hz=10.0, home_down_m=-5.0)  # origin 5 m below home
    with FakeAutopilot(vehicle, clock="stepped") as ap:
        c = _client(ap)
        _hover(ap, c, alt_m=8.0)
        assert c.command(CMD_REQUEST_MESSAGE, 242) == ACCEPTED
        before = c.drain()
        c.run(2.0)  # nothing asked for DISTANCE_SENSOR
        msgs = before + c.drain()
        ranges = [m for m in msgs[len(before) :] if m.get_type() == "DISTANCE_SENSOR"]
        assert 19 <= len(ranges) <= 21 and ranges[-1].current_distance == pytest.approx(800, abs=3)
        home = next(m for m in msgs if m.get_type() == "HOME_POSITION")
        lpn = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
        gpi = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"][-1]
        assert home.z == pytest.approx(-5.0) and lpn.z == pytest.approx(-13.0, abs=0.05)
        assert gpi.relative_alt == pytest.approx(8000, abs=50) and ap.vehicle.height_m == pytest.approx(
            8.0, abs=0.05
        )
        # a LOCAL_NED position target is in the reported frame: z = -15 is 10 m above home
        c.stream(8.0, frame=LOCAL_NED, mask=0b110111111000, xyz=(0.0, 0.0, -15.0))
        assert ap.vehicle.height_m == pytest.approx(10.0, abs=0.2)
        c.close()


class _JumpingClock:
    """A real-time clock the test can jump forward (a host that stalled for seconds)."""

    def __init__(self) -> None:
        self.t = 0.0
        self.lock = threading.Lock()

    def now_s(self) -> float:
        with self.lock:
            return self.t

    def sleep(self, _seconds: float) -> None:
        time.sleep(0.001)

    def run(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            with self.lock:
                self.t += 0.002
            time.sleep(0.002)


def test_after_a_stall_the_airframe_time_skips_with_the_clock() -> None:
    # frames are stamped with the airframe's time and ATTITUDE with the clock: after a 3 s stall
    # the frames were 3 s "older" than the attitude for the rest of the run
    clock = _JumpingClock()
    ap = FakeAutopilot("arducopter", clock=clock).start()
    try:
        clock.run(0.5)
        with clock.lock:
            clock.t += 3.0
        clock.run(0.5)
        assert abs(clock.now_s() - ap.vehicle.t_s) < 0.1
    finally:
        ap.stop()


@pytest.mark.parametrize("personality", [PX4, ARDUCOPTER], ids=["px4", "arducopter"])
def test_px4_drops_commands_broadcast_to_system_0_arducopter_takes_them(personality: Personality) -> None:
    """PX4 takes a command only for its own system id (but the capability and protocol-version
    requests): the fake obeyed a mode change sent to system 0, where a real PX4 stays silent."""
    with FakeAutopilot(personality, clock="stepped") as ap:
        c = _client(ap)
        hold = (1, 4, 3) if personality is PX4 else (1, 4)  # PX4 AUTO.LOITER, ArduCopter GUIDED
        broadcast = c.command_to(0, CMD_SET_MODE, *hold, wait_s=1.0)
        assert broadcast == (None if personality is PX4 else ACCEPTED)
        assert c.command_to(0, 520, 1.0) is not None  # REQUEST_AUTOPILOT_CAPABILITIES: both answer
        assert c.command(CMD_SET_MODE, *hold) == ACCEPTED  # to its own id: both obey
        c.close()
