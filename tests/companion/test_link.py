"""The pymavlink link against the fake autopilot over loopback UDP: identity, telemetry, modes, setpoints."""

from __future__ import annotations

import dataclasses
import itertools
import math
import random
import re
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from companion.link.base import LinkError, Telemetry
from companion.link.pymavlink_link import (
    FRAME_BODY_NED,
    MASK_VELOCITY_YAW_RATE,
    PymavlinkLink,
    Sender,
    mavlink,
)
from sim_tests.fake_autopilot import ARDUCOPTER, FakeAutopilot, SteppedClock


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
                lambda: (
                    link.telemetry().armed
                    and abs((link.telemetry().height_agl(link.clock.now_s()) or 0.0) - 10) < 0.5
                )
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


def test_height_tracks_local_position_alone_and_expires() -> None:
    # a vehicle that streams only ATTITUDE and LOCAL_POSITION_NED: height comes from local z
    quiet = dataclasses.replace(ARDUCOPTER, streams_hz={**ARDUCOPTER.streams_hz, "GLOBAL_POSITION_INT": 0.0})
    ap = FakeAutopilot(quiet).start()
    link = PymavlinkLink(
        f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=5.0, stream_rates_hz={30: 50.0, 32: 20.0}
    )
    link.start()
    try:

        def height() -> float | None:
            tel = link.telemetry()
            return None if tel is None else tel.height_agl(link.clock.now_s())

        assert ap.wait_until(lambda: height() is not None)
        assert height() == pytest.approx(0.0, abs=0.1)
        assert ap.arm() and ap.takeoff(10.0, teleport=True)
        assert ap.wait_until(lambda: abs((height() or 0.0) - 10.0) < 0.2), height()
        ap.stop()  # the stream stops: the last height must not stay "known"
        time.sleep(1.3)
        assert height() is None
    finally:
        link.close()
        ap.stop()


def set_interval_requests(ap: FakeAutopilot, msg_id: int, since_s: float = -math.inf) -> list[float]:
    """When the fake received SET_MESSAGE_INTERVAL for ``msg_id``."""
    return [
        m.time_s
        for m in ap.received_of("COMMAND_LONG")
        if m.fields["command"] == 511 and m.fields["param1"] == msg_id and m.time_s >= since_s
    ]


def attitude_sent(ap: FakeAutopilot, t0_s: float, t1_s: float) -> int:
    return sum(1 for m in ap.sent if m.msg_type == "ATTITUDE" and t0_s <= m.time_s < t1_s)


def test_a_lost_stream_request_is_sent_again(caplog: pytest.LogCaptureFixture) -> None:
    # ArduPilot with SRn_EXTRA1=0: no ATTITUDE until asked; the first request is lost on the radio
    sr0 = dataclasses.replace(ARDUCOPTER, streams_hz={**ARDUCOPTER.streams_hz, "ATTITUDE": 0.0})
    with FakeAutopilot(sr0) as ap:
        ap.inject_command_loss(511, count=1)  # the first request sent is ATTITUDE's
        link = PymavlinkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=5.0)
        link.start()
        try:
            t0 = ap.time_s
            assert ap.wait_until(
                lambda: (t := link.telemetry()) is not None and math.isfinite(t.attitude_t_s), timeout_s=6.0
            ), ap.events
            assert any(e.detail == "lost command 511 30.0" for e in ap.events)
            asked = set_interval_requests(ap, 30)
            assert len(asked) == 1 and 2.0 <= asked[0] - t0 <= 3.5  # after 2 s of silence
            assert "no ATTITUDE from the vehicle" in caplog.text
            time.sleep(3.5)  # streaming now: no more requests, also none for the streams that flowed
            assert len(set_interval_requests(ap, 30)) == 1 and len(set_interval_requests(ap, 32)) == 1
            assert attitude_sent(ap, ap.time_s - 1.0, ap.time_s) >= 40  # the 50 Hz asked for
        finally:
            link.close()


def test_streams_are_requested_again_after_a_vehicle_reboot(caplog: pytest.LogCaptureFixture) -> None:
    with FakeAutopilot("arducopter") as ap:
        link = PymavlinkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=5.0)
        link.start()
        try:
            assert ap.wait_until(lambda: attitude_sent(ap, ap.time_s - 1.0, ap.time_s) >= 40)
            time.sleep(max(0.0, 2.0 - ap.time_s))  # up long enough for the restart to show as a clock jump
            t_reboot = ap.time_s
            ap.reboot()  # back at the 10 Hz default, time_boot_ms from 0
            # the three requests leave one after another: on a loaded machine 32 and 33 land later
            assert ap.wait_until(
                lambda: all(set_interval_requests(ap, msg_id, t_reboot) for msg_id in (30, 32, 33)),
                timeout_s=3.0,
            )
            assert "vehicle restarted: requesting the telemetry streams again" in caplog.text
            time.sleep(1.2)
            assert attitude_sent(ap, ap.time_s - 1.0, ap.time_s) >= 40
        finally:
            link.close()


def vehicle_msg(msg: Any) -> Any:
    """``msg`` as the link receives it from the vehicle (1/1): encoded and decoded as MAVLink 2."""
    return mavlink.MAVLink(None).parse_char(bytearray(msg.pack(mavlink.MAVLink(None, 1, 1))))


class Feed:
    """A link that is not started, fed vehicle messages by hand on a stepped clock."""

    def __init__(self) -> None:
        self.clock = SteppedClock(100.0)
        self.link = PymavlinkLink("udpout:127.0.0.1:9", clock=self.clock)
        self.link.sender = Sender(None, threading.Lock(), 1, 191, None)  # nothing is sent
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        self(
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR,
                mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                base,
                4,
                mavlink.MAV_STATE_ACTIVE,
                3,
            )
        )

    def __call__(self, msg: Any) -> float | None:
        """Height above ground after ``msg``."""
        self.link._dispatch(vehicle_msg(msg))
        tel = self.link.telemetry()
        assert tel is not None
        return tel.height_agl(self.clock.now_s())


_BOOT_MS = itertools.count(1000, 20)  # each sample newer than the last: older copies are dropped


def local(z: float) -> Any:
    return mavlink.MAVLink_local_position_ned_message(next(_BOOT_MS), 0.0, 0.0, z, 0.0, 0.0, 0.0)


def relative_alt(m: float) -> Any:
    return mavlink.MAVLink_global_position_int_message(
        next(_BOOT_MS), 0, 0, 30000, round(m * 1000), 0, 0, 0, 0
    )


def distance(
    cm: int, orientation: int = mavlink.MAV_SENSOR_ROTATION_PITCH_270, sensor: int = 0, quality: int = 0
) -> Any:
    return mavlink.MAVLink_distance_sensor_message(
        next(_BOOT_MS),
        20,
        4000,
        cm,
        mavlink.MAV_DISTANCE_SENSOR_LASER,
        sensor,
        orientation,
        0,
        signal_quality=quality,
    )


def attitude(roll: float = 0.3, t_ms: int | None = None) -> Any:  # rolled 0.3 rad
    return mavlink.MAVLink_attitude_message(
        next(_BOOT_MS) if t_ms is None else t_ms, roll, 0.0, 0.0, 0.0, 0.0, 0.0
    )


def test_height_from_local_position_every_sample_above_home_and_fresh_only() -> None:
    feed = Feed()
    assert feed(attitude()) is None
    assert feed(local(-0.1)) == pytest.approx(0.1)
    assert feed(local(-12.0)) == pytest.approx(12.0)  # every sample, not only the first
    feed(mavlink.MAVLink_home_position_message(0, 0, 0, 0.0, 0.0, -2.0, [1.0, 0.0, 0.0, 0.0], 0, 0, 0))
    assert feed(local(-12.0)) == pytest.approx(10.0)  # above home, not above the local origin
    feed.clock.advance(1.1)
    assert feed(attitude()) is None  # the stream stopped: unknown, not the last value


def test_height_from_a_downward_rangefinder_in_range_first_then_relative_altitude() -> None:
    feed = Feed()
    assert feed(relative_alt(9.5)) == pytest.approx(9.5)
    assert feed(local(-12.0)) == pytest.approx(9.5)  # relative altitude before local z
    assert feed(distance(150, mavlink.MAV_SENSOR_ROTATION_NONE)) == pytest.approx(9.5)  # a wall ahead
    assert feed(distance(700)) == pytest.approx(7.0)  # downward rangefinder first
    assert feed(relative_alt(9.5)) == pytest.approx(7.0)  # the sources do not overwrite each other
    feed(attitude())
    assert feed(distance(700)) == pytest.approx(7.0 * math.cos(0.3))  # slant range made vertical
    # out of range: no reading, not the last one; relative altitude with the terrain offset seen
    # with the last reading (9.5 m above home over ground 9.5 - 7 cos 0.3 m above it)
    assert feed(distance(4001)) == pytest.approx(7.0 * math.cos(0.3))
    assert feed(relative_alt(10.5)) == pytest.approx(1.0 + 7.0 * math.cos(0.3))
    assert feed(distance(10)) == pytest.approx(1.0 + 7.0 * math.cos(0.3))  # below min_distance
    assert feed(distance(700)) == pytest.approx(7.0 * math.cos(0.3))
    feed.clock.advance(0.6)
    assert feed(local(-12.0)) == pytest.approx(7.0 * math.cos(0.3))
    feed.clock.advance(0.6)  # rangefinder and relative altitude 1.2 s old: local z takes over
    assert feed(attitude()) == pytest.approx(12.0 + 7.0 * math.cos(0.3) - 10.5)  # with the offset


def test_a_second_listener_on_a_port_in_use_is_refused() -> None:
    """pymavlink binds with SO_REUSEADDR: a second daemon on the running one's udpin port started
    without a word and took the vehicle's packets (the first went LINK_LOST, its operator's status
    and stop reached the second)."""
    from companion.link.base import LinkError
    from companion.link.pymavlink_link import open_connection
    from companion.sim import free_udp_port

    port = free_udp_port()
    first = open_connection(f"udpin:127.0.0.1:{port}", 57600, 1, 191)
    try:
        with pytest.raises(LinkError, match="already in use"):
            open_connection(f"udpin:127.0.0.1:{port}", 57600, 1, 191)
    finally:
        first.close()
    open_connection(f"udpin:127.0.0.1:{port}", 57600, 1, 191).close()  # free again once closed


class SerialBridge:
    """A flight controller on a serial device: a pty whose master end is bridged to the fake
    autopilot's UDP port, named through a symlink so that "re-enumerating" (a USB reboot) is a
    new pty behind the same name."""

    def __init__(self, device: Any, udp_port: int) -> None:
        import os
        import socket

        self.device = device
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.connect(("127.0.0.1", udp_port))
        self.master = -1
        self._os = os
        self.plug()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._pump, daemon=True)
        self.thread.start()

    def plug(self) -> None:
        import tty

        master, slave = self._os.openpty()
        tty.setraw(slave)
        self.slave = slave
        if self.device.is_symlink():
            self.device.unlink()
        self.device.symlink_to(self._os.ttyname(slave))
        self.master = master

    def unplug(self) -> None:
        master, self.master = self.master, -1
        self._os.close(master)
        self._os.close(self.slave)  # the device node goes away with its last holder

    def _pump(self) -> None:
        import select

        while not self._stop.is_set():
            master = self.master
            fds = [self.udp] + ([master] if master >= 0 else [])
            try:
                ready, _, _ = select.select(fds, [], [], 0.05)
                for fd in ready:
                    if fd is self.udp:
                        data = self.udp.recv(65536)
                        if self.master >= 0:
                            self._os.write(self.master, data)
                    else:
                        self.udp.send(self._os.read(master, 65536))
            except OSError:
                continue

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2.0)
        if self.master >= 0:
            self.unplug()
        self.udp.close()


def test_a_serial_flight_controller_that_re_enumerates_is_reopened(tmp_path: Any) -> None:
    """A flight controller rebooting over USB drops its serial device and brings up a new one by
    the same name; the link opens it again and hears the vehicle (before: receive errors ten times
    a second until the daemon was restarted)."""
    with FakeAutopilot("arducopter") as ap:
        bridge = SerialBridge(tmp_path / "ttyACM0", ap.port)
        link = PymavlinkLink(str(tmp_path / "ttyACM0"), baud=115200, wait_heartbeat_s=5.0)
        try:
            # the fake answers the address it last heard from: the bridge's socket
            link.start()
            assert ap.wait_until(lambda: link.telemetry() is not None)
            bridge.unplug()
            time.sleep(0.5)
            bridge.plug()
            t_back = time.monotonic()
            assert ap.wait_until(
                lambda: (
                    link.telemetry().heartbeat_t_s > link.clock.now_s() - 0.5
                    and time.monotonic() - t_back > 1.5
                ),
                timeout_s=6.0,
            )
            n = len(ap.received_of("HEARTBEAT"))
            assert ap.wait_until(lambda: len(ap.received_of("HEARTBEAT")) > n, timeout_s=3.0)  # and is heard
        finally:
            link.close()
            bridge.close()


def test_a_serial_device_that_appears_after_the_start_is_waited_for(tmp_path: Any) -> None:
    """A USB flight controller still powering up: the start failed at once ("No such file"), and a
    service restarting every few seconds hit systemd's start limit and stayed down."""
    with FakeAutopilot("arducopter") as ap:
        device = tmp_path / "ttyACM0"
        link = PymavlinkLink(str(device), baud=115200, wait_heartbeat_s=8.0)
        plugged: list[SerialBridge] = []
        later = threading.Timer(1.5, lambda: plugged.append(SerialBridge(device, ap.port)))
        later.start()
        try:
            started = time.monotonic()
            link.start()
            assert time.monotonic() - started >= 1.4 and link.telemetry() is not None
        finally:
            later.join()
            link.close()
            for bridge in plugged:
                bridge.close()
    missing = PymavlinkLink(str(tmp_path / "ttyNOPE"), wait_heartbeat_s=0.6)
    started = time.monotonic()
    with pytest.raises(LinkError, match="cannot open MAVLink connection"):
        missing.start()
    assert time.monotonic() - started >= 0.5  # waited for it, then said so


@pytest.mark.parametrize("drift_ppm", [-50.0, 0.0, 50.0, 100.0])
def test_the_vehicle_clock_mapping_follows_a_drifting_vehicle_clock(drift_ppm: float) -> None:
    """Vehicle timestamps at 50 Hz over two hours, each received 5-40 ms late, from a vehicle
    whose clock runs ``drift_ppm`` slow: the mapped time stays within 20 ms of the truth (the
    running minimum lagged 50 ppm × the uptime: 150 ms after 51 min, frames then rejected)."""
    link = PymavlinkLink("udpout:127.0.0.1:9", wait_heartbeat_s=1.0)
    rng = np.random.default_rng(0)
    worst = 0.0
    for k in range(0, 2 * 3600 * 50, 7):  # every 7th sample of a 50 Hz stream
        t_true = 100.0 + k / 50.0  # our clock when the vehicle stamped it
        boot_ms = round(1000.0 * (t_true - 100.0) * (1.0 - drift_ppm * 1e-6))
        mapped = link.vehicle_time_s(boot_ms, t_true + rng.uniform(0.005, 0.040))
        if k > 50 * 60:  # after the first minute
            worst = max(worst, abs(mapped - t_true))
    assert worst < 0.020, worst


def test_an_older_copy_of_a_sample_does_not_overwrite_the_newer_one() -> None:
    """Serial and a router both carry the vehicle, one route 300 ms slower: its copies of the
    samples overwrote the newer attitude, velocity and height, stamped as fresh."""
    feed = Feed()
    feed(attitude(0.0, t_ms=1000))
    feed(mavlink.MAVLink_global_position_int_message(1000, 0, 0, 30000, 10_000, 0, 0, 0, 0))
    feed.clock.advance(0.3)
    feed(attitude(0.5, t_ms=1300))
    assert feed(mavlink.MAVLink_global_position_int_message(1300, 0, 0, 30000, 13_000, 0, 0, 0, 0)) == 13.0
    feed.clock.advance(0.01)  # the slow route's copies of the 1.00 s samples
    feed(attitude(0.0, t_ms=1000))
    assert feed(mavlink.MAVLink_global_position_int_message(1000, 0, 0, 30000, 10_000, 0, 0, 0, 0)) == 13.0
    tel = feed.link.telemetry()
    assert tel is not None and tel.roll_rad == pytest.approx(0.5)
    assert [round(a.t_s - 100.0, 2) for a in feed.link.attitude.since(0.0)] == [0.0, 0.3]
    # the vehicle's clock restarting (a reboot: seconds back) is taken, not dropped as a copy
    feed.clock.advance(5.0)
    feed(attitude(0.2, t_ms=200))
    tel = feed.link.telemetry()
    assert tel is not None and tel.roll_rad == pytest.approx(0.2)


def test_invalid_rangefinder_readings_and_a_second_sensor_are_not_flown_on() -> None:
    feed = Feed()
    feed(attitude(0.0))
    assert feed(relative_alt(10.0)) == pytest.approx(10.0)
    assert feed(distance(1200)) == pytest.approx(12.0)
    # signal quality 1 is "invalid" (PX4's and ArduPilot's no-signal readings): 1.5 m would have
    # made the floor climb, or refused a selection (relative altitude instead: the ground here is
    # below home, which is not carried over)
    assert feed(distance(150, quality=1)) == pytest.approx(10.0)
    assert feed(distance(1200, quality=80)) == pytest.approx(12.0)
    # a second downward sensor over a roof: the height alternated 12 / 8 m with each message
    assert [feed(distance(800, sensor=1)) for _ in range(3)] == [pytest.approx(12.0)] * 3
    feed.clock.advance(1.2)  # the first one went quiet: the other is read
    assert feed(distance(800, sensor=1)) == pytest.approx(8.0)


def test_messages_only_late_are_not_taken_for_a_vehicle_reboot(caplog: pytest.LogCaptureFixture) -> None:
    """Our receive thread stalled 1.5 s, then read the queued burst: taken for a clock jump, the
    re-sync mapped those samples up to 1.3 s too new."""
    link = PymavlinkLink("udpout:127.0.0.1:9", wait_heartbeat_s=1.0)
    for k in range(100):  # 50 Hz, each received 10 ms after it was stamped
        link.vehicle_time_s(1000 + 20 * k, 100.01 + 0.02 * k)
    t_stall = 100.01 + 0.02 * 100 + 1.5
    for k in range(100, 170):  # the 1.4 s of samples queued meanwhile, read at once
        mapped = link.vehicle_time_s(1000 + 20 * k, t_stall + 0.0001 * (k - 100))
        assert mapped == pytest.approx(100.01 + 0.02 * k, abs=0.001)
    assert "reboot" not in caplog.text


def test_out_of_the_rangefinders_range_the_height_keeps_the_terrain_it_saw() -> None:
    """Over ground 5 m above home the rangefinder reads 5 m and relative altitude 10 m: when the
    rangefinder went out of range the height jumped to 10 m, and the height hold descended to 3 m
    above the ground."""
    feed = Feed()
    feed(attitude(0.0))
    assert feed(relative_alt(10.0)) == pytest.approx(10.0)
    assert feed(distance(500)) == pytest.approx(5.0)
    assert feed(distance(4001)) == pytest.approx(5.0)  # out of range: 10 m above home, 5 m less
    assert feed(relative_alt(11.0)) == pytest.approx(6.0)  # and it follows the climb
    assert feed(distance(700)) == pytest.approx(7.0)  # back in range: the rangefinder again


def test_ground_below_home_is_not_carried_over_and_a_new_home_drops_the_offset() -> None:
    """Over a 5 m gully the offset was +5: ten minutes later over home-level ground the height
    read 15 m at 10 m, and the height hold descended."""
    feed = Feed()
    feed(attitude(0.0))
    feed(relative_alt(10.0))
    assert feed(distance(1500)) == pytest.approx(15.0)  # the gully
    assert feed(distance(4001)) == pytest.approx(10.0)  # out of range: above home, nothing added
    feed(relative_alt(10.0))
    assert feed(distance(500)) == pytest.approx(5.0)  # a hill: carried over while out of range
    assert feed(distance(4001)) == pytest.approx(5.0)
    home = mavlink.MAVLink_home_position_message(0, 0, 0, 0.0, 0.0, -2.0, [1.0, 0.0, 0.0, 0.0], 0, 0, 0)
    feed(home)
    assert feed(relative_alt(10.0)) == pytest.approx(10.0)  # another home: the offset is gone
    assert feed(distance(500)) == pytest.approx(5.0)
    assert feed(distance(4001)) == pytest.approx(5.0)
    feed(home)  # the same home again (it streams at 0.2 Hz): the offset stays
    assert feed(relative_alt(10.0)) == pytest.approx(5.0)


def test_an_invalid_reading_does_not_hold_the_first_rangefinder() -> None:
    feed = Feed()
    feed(attitude(0.0))
    feed(relative_alt(20.0))
    assert feed(distance(4001, sensor=0)) == pytest.approx(20.0)  # out of range
    assert feed(distance(1500, sensor=1)) == pytest.approx(15.0)  # the other one reads: taken


def test_a_vehicle_clock_slower_than_the_drift_allowance_is_re_synced() -> None:
    """A simulator at 0.9 x real time: mapped times lagged 6 s after a minute, frames then found
    no attitude young enough."""
    link = PymavlinkLink("udpout:127.0.0.1:9", wait_heartbeat_s=1.0)
    worst = 0.0
    for k in range(60 * 50):
        now = 100.0 + k / 50.0
        mapped = link.vehicle_time_s(round(900.0 * (now - 100.0)), now + 0.01)
        worst = max(worst, now - mapped)
    assert worst < 1.3, worst


def test_a_draining_backlog_is_not_re_synced_and_a_slow_clock_is_no_reboot() -> None:
    """A radio backlog taking 1.5 s to drain re-synced once (telemetry 2 s old stamped as new);
    a slow vehicle clock's re-syncs each re-requested every stream as after a reboot."""
    link = PymavlinkLink("udpout:127.0.0.1:9", wait_heartbeat_s=1.0)
    for k in range(100):
        link.vehicle_time_s(1000 + 20 * k, 100.01 + 0.02 * k)
    # 2 s of samples arrive over 1.5 s: each later than the last, the lag shrinking from 2 s
    worst = 0.0
    for j, k in enumerate(range(100, 200)):
        now = 104.0 + 0.015 * j
        mapped = link.vehicle_time_s(1000 + 20 * k, now)
        worst = max(worst, mapped - (100.01 + 0.02 * k))
    assert worst < 0.05, worst
    slow = PymavlinkLink("udpout:127.0.0.1:9", wait_heartbeat_s=1.0)
    for k in range(30 * 50):
        now = 100.0 + k / 50.0
        slow.vehicle_time_s(round(900.0 * (now - 100.0)), now)
    assert not slow._vehicle_clock.rebooted


@pytest.mark.parametrize(("personality", "asked", "other"), [("arducopter", 193, 230), ("px4", 230, 193)])
def test_the_autopilots_estimator_report_is_asked_for_and_read(
    personality: str, asked: int, other: int
) -> None:
    """ArduCopter sends EKF_STATUS_REPORT only when asked (SRn_EXTRA3), PX4 its ESTIMATOR_STATUS; each
    is asked for its own, and a lost estimate shows in the telemetry at once, long before its
    failsafe changes the mode."""
    with FakeAutopilot(personality) as ap:
        link = PymavlinkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=5.0)
        link.start()
        try:
            # the request itself (PX4 also sends it unasked, slowly)
            assert ap.wait_until(lambda: set_interval_requests(ap, asked), timeout_s=4.0), ap.events
            assert ap.wait_until(lambda: link.telemetry().estimate_flags >= 0, timeout_s=4.0), ap.events
            assert link.telemetry().position_estimate_fault == ""
            assert not set_interval_requests(ap, other)
            assert ap.arm() and ap.takeoff(10.0, teleport=True)
            ap.set_position_estimate(False)
            t_lost = time.monotonic()
            assert ap.wait_until(lambda: link.telemetry().position_estimate_fault != "", timeout_s=2.0)
            assert time.monotonic() - t_lost < 0.5  # two reports at the 10 Hz asked for
            assert "constant-position mode" in link.telemetry().position_estimate_fault
            ap.set_position_estimate(True)
            assert ap.wait_until(lambda: link.telemetry().position_estimate_fault == "", timeout_s=2.0)
        finally:
            link.close()


def test_estimator_report_copies_are_told_by_their_stamp() -> None:
    """PX4's time_usec: a new time is a new report however soon, the same time and flags a copy;
    ArduPilot's sequence number marks a copy from the same port, else arrival time decides (None)."""
    from companion.link.base import EstimateReportCopies

    px4 = EstimateReportCopies()
    assert px4.copy(230, 1_000, 165, 10.00, stamped=True) is False
    assert px4.copy(230, 21_000, 165, 10.02, stamped=True) is False  # 50 Hz: new reports
    assert px4.copy(230, 21_000, 165, 10.03, stamped=True) is True  # the same one by another route
    ardupilot = EstimateReportCopies()
    assert ardupilot.copy(193, 7, 165, 10.00, stamped=False) is None
    assert ardupilot.copy(193, 7, 165, 10.01, stamped=False) is True
    assert ardupilot.copy(193, None, 165, 10.02, stamped=False) is None  # no sequence number known
    assert ardupilot.copy(193, None, 165, 10.03, stamped=False) is None


def test_an_estimate_is_lost_on_two_bad_reports_in_a_row_until_a_good_one() -> None:
    tel = Telemetry(heartbeat_t_s=0.0, autopilot="ardupilot", mode="GUIDED", armed=True)
    assert tel.position_estimate_fault == ""  # never reported: flown as before
    good = tel.with_estimate_report(831, 10.0)
    assert good.position_estimate_fault == ""  # an old good report says nothing either
    assert good.with_estimate_report(1 | 2 | 4 | 8 | 32, 10.1).position_estimate_fault == ""  # optical flow
    for flags, why in (
        (165, "constant-position mode"),
        (831 & ~2, "no horizontal velocity"),
        (831 & ~24, "no horizontal position"),
    ):
        once = good.with_estimate_report(flags, 10.1)
        assert once.position_estimate_fault == ""  # one flicker: not a loss
        assert once.with_estimate_report(flags, 10.11).position_estimate_fault == ""  # a copy
        assert (
            once.with_estimate_report(831, 10.2).with_estimate_report(flags, 10.3).position_estimate_fault
            == ""
        )
        twice = once.with_estimate_report(flags, 10.2)
        assert why in twice.position_estimate_fault, flags
        assert why in twice.position_estimate_fault  # the report stream stopping does not clear it
        assert len(twice.position_estimate_fault) <= 50  # fits a STATUSTEXT as a refusal reason
        assert twice.with_estimate_report(831, 10.3).position_estimate_fault == ""


def test_a_stream_another_client_slowed_is_asked_for_again(caplog: pytest.LogCaptureFixture) -> None:
    """A ground station on the same port set ATTITUDE to 1 Hz: frame-time alignment had one attitude
    a second for the rest of the flight (only a silent stream was asked for again)."""
    with FakeAutopilot("arducopter") as ap:
        link = PymavlinkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=5.0)
        link.start()
        try:
            assert ap.wait_until(lambda: attitude_sent(ap, ap.time_s - 1.0, ap.time_s) >= 40)
            t_slowed = ap.time_s
            ap.set_stream_rate("ATTITUDE", 1.0)
            assert ap.wait_until(lambda: set_interval_requests(ap, 30, t_slowed), timeout_s=12.0)
            asked = set_interval_requests(ap, 30, t_slowed)[0]
            assert asked - t_slowed <= 10.5  # within two rate windows
            # the window may have begun before the slow-down: its rate is not yet the 1 Hz
            assert re.search(r"ATTITUDE from the vehicle at \d+\.\d Hz, asked for 50 Hz", caplog.text)
            time.sleep(1.2)
            assert attitude_sent(ap, ap.time_s - 1.0, ap.time_s) >= 40
        finally:
            link.close()


def test_px4_auto_sub_modes_pymavlink_does_not_name_are_named() -> None:
    """PX4's precision landing decoded as UNKNOWN, so a selection during it was not refused as one
    during a landing (companion.daemon.RETURN_OR_LAND_MODES)."""
    from companion.daemon import RETURN_OR_LAND_MODES, TAKEOFF_MODES
    from companion.link.pymavlink_link import heartbeat_mode

    def px4(sub: int, main: int = 4) -> Any:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, (main << 16) | (sub << 24), 4, 3
        )

    names = {sub: heartbeat_mode(px4(sub)) for sub in (1, 2, 3, 5, 6, 9, 10)}
    assert names == {
        1: "READY",
        2: "TAKEOFF",
        3: "LOITER",
        5: "RTL",
        6: "LAND",
        9: "PRECLAND",
        10: "VTOL_TAKEOFF",
    }
    assert heartbeat_mode(px4(0, main=6)) == "OFFBOARD"
    assert {"PRECLAND", "RTL", "LAND"} <= RETURN_OR_LAND_MODES and "VTOL_TAKEOFF" in TAKEOFF_MODES


def test_bad_estimator_reports_faster_than_25_hz_are_a_lost_estimate_and_copies_are_not_counted() -> None:
    """Reports under 40 ms apart were each taken for a copy of the one before (by their arrival
    time): at 30 Hz or more, which another client on the channel may ask for, a lost estimate was
    never one. A copy by a second route has the report's own header (sequence number)."""
    clock = SteppedClock(100.0)
    link = PymavlinkLink("udpout:127.0.0.1:9", clock=clock)
    link.sender = Sender(None, threading.Lock(), 1, 191, None)
    encoder, parser = mavlink.MAVLink(None, 1, 1), mavlink.MAVLink(None)

    def from_vehicle(msg: Any) -> bytes:
        encoder.seq = (encoder.seq + 1) % 256  # as send() does: pack() alone keeps it
        return bytes(msg.pack(encoder))

    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    link._dispatch(
        parser.parse_char(from_vehicle(mavlink.MAVLink_heartbeat_message(2, 12, base, 6 << 16, 4, 3)))
    )
    constant_position = from_vehicle(mavlink.MAVLink_estimator_status_message(0, 129, *([1.0] * 8)))
    for _ in range(2):  # one report, twice (two routes): one bad report
        clock.advance(0.001)
        link._dispatch(parser.parse_char(constant_position))
    assert link.telemetry().estimate_bad_reports == 1 and link.telemetry().position_estimate_fault == ""
    clock.advance(0.001)  # and by a route from another autopilot port (its own sequence number)
    link._dispatch(
        parser.parse_char(from_vehicle(mavlink.MAVLink_estimator_status_message(0, 129, *([1.0] * 8))))
    )
    assert link.telemetry().estimate_bad_reports == 1  # the report's own time tells it is one
    for i in range(1, 4):  # new reports 20 ms apart
        clock.advance(0.02)
        report = mavlink.MAVLink_estimator_status_message(i * 20_000, 129, *([1.0] * 8))
        link._dispatch(parser.parse_char(from_vehicle(report)))
    assert link.telemetry().position_estimate_fault == "vehicle estimate: constant-position mode"


def _clock_errors(
    rate: float, seconds: float, delay_s: Callable[[float], float], seed: int = 0
) -> list[tuple[float, float]]:
    """(our time, mapping error) for 50 Hz samples of a vehicle clock running at ``rate`` times
    ours, received ``delay_s(t)`` after they were taken (plus 0-10 ms jitter); the error is the
    mapped time less the time the sample was taken, on our clock."""
    from companion.link.base import VehicleClock

    rng = random.Random(seed)
    clock = VehicleClock()
    out = []
    for i in range(int(seconds * 50)):
        taken_s = 100.0 + i * 0.02
        received_s = taken_s + delay_s(taken_s) + rng.uniform(0.0, 0.01)
        mapped = clock.to_local_s(round(taken_s * rate * 1000.0), received_s)
        out.append((taken_s - 100.0, mapped - taken_s))
    return out


@pytest.mark.parametrize("rate", [0.95, 0.999, 1.0 - 500e-6])
def test_a_vehicle_clock_slower_than_ours_is_followed(rate: float) -> None:
    """The offset could rise only at 200 ppm and re-synced on a lag over 1 s: a SITL at a
    real-time factor of 0.95 lagged up to a second (82 % of frames refused as "attitude too old"),
    1000 ppm up to a second, and NTP slewing ours at 500 ppm left a growing lag."""
    errors = [e for t, e in _clock_errors(rate, 120.0, lambda t: 0.005) if t > 25.0]
    assert max(abs(e) for e in errors) < 0.03, max(errors, key=abs)


def test_a_link_that_gets_slower_once_is_not_taken_for_a_slow_clock() -> None:
    """A delay that steps up by 40 ms and stays (a busier link): the samples keep their times, not
    40 ms later ones."""
    errors = _clock_errors(1.0, 60.0, lambda t: 0.005 if t < 120.0 else 0.045)
    after = [e for t, e in errors if t > 25.0]
    assert max(after) < 0.015, max(after)
