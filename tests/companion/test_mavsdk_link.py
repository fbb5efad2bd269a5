"""The MAVSDK 4.x backend against the fake autopilot: the same link contract as pymavlink."""

from __future__ import annotations

import itertools
import math
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.link.mavsdk_link import MavsdkLink, mavsdk_url
from companion.sim import free_udp_port
from sim_tests.fake_autopilot import (
    ARDUCOPTER,
    PX4,
    FakeAutopilot,
    with_rangefinder,
    with_silent_streams,
    without_gps,
)

pytest.importorskip("mavsdk", reason="MAVSDK 4.x is not installed (pip install mavsdk)")


def test_url_conversion() -> None:
    assert mavsdk_url("udpin:0.0.0.0:14550") == "udpin://0.0.0.0:14550"
    assert mavsdk_url("udpout:127.0.0.1:14555") == "udpout://127.0.0.1:14555"
    assert mavsdk_url("tcp:127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    assert mavsdk_url("udpin://0.0.0.0:14540") == "udpin://0.0.0.0:14540"


def test_any_serial_path_gets_its_baud_and_a_colon_is_resolved(tmp_path) -> None:
    """Only /dev/... had been given mavlink.baud (MAVSDK refused "serial:///tmp/ttyV0"), and a
    /dev/serial/by-path name with ':' in it was refused by MAVSDK's URL parser."""
    from companion.link.base import LinkError

    assert mavsdk_url("/dev/ttyAMA0", 57600) == "serial:///dev/ttyAMA0:57600"
    assert mavsdk_url(str(tmp_path / "ttyV0"), 57600) == f"serial://{tmp_path / 'ttyV0'}:57600"
    device = tmp_path / "ttyACM0"
    device.touch()
    by_path = tmp_path / "pci-0000:00:14.0-usb-0:1:1.0"
    by_path.symlink_to(device)
    assert mavsdk_url(str(by_path), 115200) == f"serial://{device}:115200"
    with pytest.raises(LinkError, match="':' in its name"):
        mavsdk_url(str(tmp_path / "usb-0:1.0-missing"))


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_mavsdk_link_telemetry_offboard_and_setpoints(
    personality: str, caplog: pytest.LogCaptureFixture
) -> None:
    with FakeAutopilot(personality) as ap:
        link = MavsdkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=10.0)
        link.start()
        try:
            tel = link.telemetry()
            assert tel is not None and tel.autopilot == ("px4" if personality == "px4" else "ardupilot")
            # our own vehicle, seen before its autopilot type was known, is no stranger
            assert "IGNORING vehicle 1 " not in caplog.text
            assert ap.arm() and ap.takeoff(10.0, teleport=True)
            assert ap.wait_until(
                lambda: link.telemetry().armed and math.isfinite(link.telemetry().attitude_t_s)
            )
            if personality == "px4":  # PX4 enters OFFBOARD only on a live stream (the daemon's pre-stream)
                for _ in range(10):
                    link.send_velocity_body(0.0, 0.0, 0.0, 0.0)
                    time.sleep(0.05)
            # ArduCopter: GUIDED without any setpoint first (MAVSDK's Offboard plugin refused to ask)
            link.request_follow_mode()
            assert ap.wait_until(lambda: link.telemetry().in_follow_mode, timeout_s=8.0), ap.events[-5:]
            link.send_velocity_body(1.5, 0.0, 0.0, 0.2)
            sp = ap.wait_received("SET_POSITION_TARGET_LOCAL_NED", where=lambda m: m.fields["vx"] > 1.0)[-1]
            assert sp.fields["coordinate_frame"] == 8 and sp.fields["type_mask"] == 1479
            assert sp.fields["yaw_rate"] == pytest.approx(0.2, abs=1e-3)
            assert (sp.src_system, sp.src_component) == (1, 191)
            assert (sp.fields["target_system"], sp.fields["target_component"]) == (1, 1)
            # each call sends one message: when the daemon stops commanding, the stream stops, and
            # the autopilot's own timeout acts (MAVSDK's Offboard plugin re-sent the last for ever)
            time.sleep(0.2)
            sent = len(ap.received_of("SET_POSITION_TARGET_LOCAL_NED"))
            time.sleep(1.0)
            assert len(ap.received_of("SET_POSITION_TARGET_LOCAL_NED")) == sent
            with pytest.raises(ValueError):
                link.send_velocity_body(math.inf, 0.0, 0.0, 0.0)
        finally:
            link.close()


def test_mavsdk_link_asks_for_its_streams_and_reads_every_mode_apart() -> None:
    """A stock ArduCopter port (SRn rates 0) sends no telemetry unasked, and the MAVSDK backend
    asked for none: no attitude, no height, every selection refused. And MAVSDK's mode names fold
    LOITER and BRAKE into "HOLD", so a pilot's switch between them while the daemon engaged went
    unseen (the daemon then took the vehicle back into GUIDED)."""
    with FakeAutopilot(with_silent_streams(ARDUCOPTER)) as ap:
        link = MavsdkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=10.0)
        link.start()
        try:
            assert ap.wait_until(
                lambda: all(
                    math.isfinite(t)
                    for t in (
                        link.telemetry().attitude_t_s,
                        link.telemetry().position_t_s,
                        link.telemetry().relative_alt_t_s,
                    )
                ),
                timeout_s=8.0,
            )
            seen = []
            for mode in ("LOITER", "BRAKE", "CIRCLE", "SPORT"):
                assert ap.set_mode(mode)
                assert ap.wait_until(lambda m=mode: link.telemetry().mode == m, timeout_s=4.0), (
                    link.telemetry().mode
                )
                seen.append(link.telemetry().mode)
            assert seen == ["LOITER", "BRAKE", "CIRCLE", "SPORT"]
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


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_the_daemon_on_mavsdk_engages_and_its_stream_ends_with_a_stop(personality: str, tmp_path) -> None:
    """The daemon over the MAVSDK backend, closed loop in real time: a selection gets the vehicle
    into its follow mode (on ArduPilot the Offboard plugin refused to ask: no setpoint set before
    ``start()``), and after an operator STOP the setpoints end with the stop burst, so the
    autopilot's own timeout acts (the plugin re-sent the last setpoint at 20 Hz for ever)."""
    from companion.daemon import DaemonState
    from companion.operator import ACCEPTED, Action, ActionKind
    from companion.sim import SimOptions, SimSession
    from companion.sim_scene import BoxScene
    from tracker.types import Box

    opts = SimOptions(
        personality=personality,
        out_dir=tmp_path,
        overrides=["mavlink.backend=mavsdk"],
        stepped=False,
        auto_select=False,
    )
    with SimSession(BoxScene(path=lambda t: (12.0, 1.0 * t)), opts) as s:
        s.run_for(2.0)  # MAVSDK's armed state comes with the heartbeats
        x, y, w, h = s.records[-1]["truth_box"]
        assert s.select(Box(x, y, w, h), *s.scene.image_size) == ACCEPTED
        assert s.autopilot.wait_until(lambda: s.daemon.state == DaemonState.FOLLOWING, timeout_s=8.0)
        assert s.autopilot.mode == ("GUIDED" if personality == "arducopter" else "OFFBOARD")
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        t_stop = s.clock.now_s()
        s.run_for(2.5)
        late = [
            m for m in s.autopilot.received_of("SET_POSITION_TARGET_LOCAL_NED") if m.time_s > t_stop + 1.0
        ]
        assert late == []


def test_mavsdk_positions_are_the_autopilots_and_above_home() -> None:
    """MAVSDK's position plugins took a second component's LOCAL_POSITION_NED and
    GLOBAL_POSITION_INT (the height flipped 10 / 50 m) and gave local heights above the local
    origin, not home."""
    port = free_udp_port()
    with FakeAutopilot(with_rangefinder(ARDUCOPTER, home_down_m=3.0), targets=[("127.0.0.1", port)]) as ap:
        link = MavsdkLink(f"udpin://127.0.0.1:{port}", wait_heartbeat_s=10.0)
        link.start()
        stop = threading.Event()

        def second_component() -> None:  # a companion on the same system with its own ideas
            mav = mavlink.MAVLink(None, 1, 2)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                ms = 0
                while not stop.is_set():
                    ms += 50
                    for m in (
                        mavlink.MAVLink_global_position_int_message(ms, 0, 0, 0, 50_000, 0, 0, 0, 0),
                        mavlink.MAVLink_local_position_ned_message(ms, 0.0, 0.0, -50.0, 7.0, 0.0, 0.0),
                    ):
                        sock.sendto(m.pack(mav), ("127.0.0.1", port))
                    time.sleep(0.05)

        injector = threading.Thread(target=second_component, daemon=True)
        try:
            assert ap.arm() and ap.takeoff(10.0, teleport=True)
            assert ap.wait_until(
                lambda: (
                    abs(link.telemetry().relative_alt_m - 10.0) < 0.3
                    and abs(link.telemetry().local_height_m - 10.0) < 0.3
                ),  # HOME_POSITION read too
                timeout_s=5.0,
            )
            injector.start()
            seen = []
            for _ in range(30):
                time.sleep(0.05)
                tel = link.telemetry()
                seen.append((round(tel.relative_alt_m), round(tel.local_height_m), round(tel.vn_m_s)))
            assert set(seen) == {(10, 10, 0)}, sorted(set(seen))  # local height above home, not 7 m
        finally:
            stop.set()
            link.close()


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_mavsdk_link_reads_the_autopilots_estimator_report(personality: str) -> None:
    """The MAVSDK backend asks for and reads EKF_STATUS_REPORT (ArduCopter, sent only when asked) or
    ESTIMATOR_STATUS (PX4), as the pymavlink backend does, and asks again when it falls silent
    while the other streams flow (one lost request left the check off for the whole flight)."""
    name, msg_id = ("EKF_STATUS_REPORT", 193) if personality == "arducopter" else ("ESTIMATOR_STATUS", 230)

    def requests() -> int:
        return sum(
            1
            for m in ap.received_of("COMMAND_LONG")
            if m.fields["command"] == 511 and m.fields["param1"] == msg_id
        )

    with FakeAutopilot(personality) as ap:
        link = MavsdkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=10.0)
        link.start()
        try:
            assert ap.wait_until(lambda: requests() == 1, timeout_s=6.0)
            assert ap.wait_until(lambda: link.telemetry().estimate_flags >= 0, timeout_s=6.0)
            assert link.telemetry().position_estimate_fault == ""
            ap.set_stream_rate(name, 0.0)
            assert ap.wait_until(lambda: requests() == 2, timeout_s=6.0)
            assert ap.wait_until(
                lambda: link.clock.now_s() - link.telemetry().estimate_t_s < 0.5, timeout_s=3.0
            )
            ap.set_position_estimate(False)
            assert ap.wait_until(
                lambda: "constant-position" in link.telemetry().position_estimate_fault,
                timeout_s=2.0,
            )
        finally:
            link.close()


def test_mavsdk_link_tells_fast_px4_estimator_reports_from_copies() -> None:
    """Another client asking PX4 for ESTIMATOR_STATUS at 50 Hz: the MAVSDK backend had taken every
    report 20 ms after the last for a copy, the bad-report count stuck at one, and a lost estimate
    went unnoticed (2-5 s, only at a timing gap; the pymavlink backend reads PX4's time_usec)."""
    with FakeAutopilot("px4") as ap:
        link = MavsdkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=10.0)
        link.start()
        try:
            assert ap.wait_until(lambda: link.telemetry().estimate_flags >= 0, timeout_s=6.0)
            ap.set_stream_rate("ESTIMATOR_STATUS", 50.0)
            time.sleep(0.5)
            ap.set_position_estimate(False)
            t_lost = time.monotonic()
            assert ap.wait_until(lambda: link.telemetry().position_estimate_fault != "", timeout_s=3.0)
            assert time.monotonic() - t_lost < 0.5
        finally:
            link.close()


def test_mavsdk_link_says_which_stream_is_silent_and_backs_off(caplog: pytest.LogCaptureFixture) -> None:
    """A PX4 without GPS sends no GLOBAL_POSITION_INT: every stream had been asked for again every
    second or two for the whole flight, and nothing said why."""
    with FakeAutopilot(without_gps(PX4)) as ap:
        link = MavsdkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=10.0)
        link.start()
        try:
            assert ap.wait_until(
                lambda: any(
                    "no GLOBAL_POSITION_INT from the vehicle" in r.getMessage() for r in caplog.records
                ),
                timeout_s=8.0,
            )
            t0 = time.monotonic()
            asked = len(attitude_requests(ap))
            time.sleep(12.0)
            # three fast tries 2 s apart, then 4, 8, ... s: not a request per heartbeat or two
            assert len(attitude_requests(ap)) - asked <= 4, time.monotonic() - t0
            assert link.telemetry().attitude_t_s > link.clock.now_s() - 0.5  # the others flow
            # another stream falling silent is asked for at once, not after the back-off's wait
            asked = len(attitude_requests(ap))
            ap.set_stream_rate("ATTITUDE", 0.0)
            t_silent = time.monotonic()
            assert ap.wait_until(lambda: len(attitude_requests(ap)) > asked, timeout_s=10.0)
            # once seen silent (2 s), at the next heartbeat: the back-off would wait 8 s or more
            assert time.monotonic() - t_silent < 4.0
        finally:
            link.close()


def attitude_requests(ap: FakeAutopilot) -> list:
    return [
        m for m in ap.received_of("COMMAND_LONG") if m.fields["command"] == 511 and m.fields["param1"] == 30
    ]


def test_mavsdk_link_keeps_the_vehicles_warning_not_its_info_chatter() -> None:
    """A refusal's reason is a WARNING or worse; ArduPilot's INFO "No ap_message ..." answering a
    stream request, sent just after, had replaced it as the reason the operator was shown."""
    with FakeAutopilot(ARDUCOPTER) as ap:
        link = MavsdkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=10.0)
        link.start()
        try:
            ap.send_statustext("Mode change to GUIDED failed: requires position", severity=4)
            assert ap.wait_until(lambda: link.telemetry().vehicle_text.startswith("Mode change"))
            ap.send_statustext("No ap_message for mavlink id (230)", severity=6)
            ap.send_statustext("Arming motors", severity=6)
            time.sleep(0.5)
            assert link.telemetry().vehicle_text == "Mode change to GUIDED failed: requires position"
        finally:
            link.close()


def test_mavsdk_attitude_is_the_autopilots_on_its_clock_and_late_copies_are_dropped() -> None:
    """MAVSDK's telemetry plugin took ATTITUDE from any component of the system (a gimbal's 90°
    yaw, -45° pitch went into the frame-time attitude history), kept a late copy over a newer
    sample and stamped each on receipt."""
    port = free_udp_port()
    with FakeAutopilot(ARDUCOPTER, targets=[("127.0.0.1", port)]) as ap:
        link = MavsdkLink(f"udpin://127.0.0.1:{port}", wait_heartbeat_s=10.0)
        link.start()
        try:
            assert ap.wait_until(lambda: math.isfinite(link.telemetry().attitude_t_s), timeout_s=5.0)
            time.sleep(0.5)
            newest_ms = ap._boot_ms()  # the vehicle's clock now, 200 ms after its boot at least
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                for srccomp, t_ms in ((154, newest_ms + 5), (1, newest_ms - 200)):  # a gimbal; a late copy
                    mav = mavlink.MAVLink(None, 1, srccomp)
                    msg = mavlink.MAVLink_attitude_message(t_ms, 0.0, -0.785, 1.571, 0.0, 0.0, 0.0)
                    sock.sendto(msg.pack(mav), ("127.0.0.1", port))
            time.sleep(0.5)
            yaws = [s.yaw_rad for s in link.attitude.since(-math.inf)]
            assert yaws and max(abs(y) for y in yaws) < 0.1, yaws  # the fake flies yaw 0
            samples = link.attitude.since(-math.inf)
            assert all(a.t_s < b.t_s for a, b in itertools.pairwise(samples))
            assert link.telemetry().attitude_t_s <= link.clock.now_s()
        finally:
            link.close()


def test_mavsdk_a_nan_velocity_keeps_the_position_and_is_warned_of_once(caplog) -> None:
    """MavlinkDirect gives NaN as null: float(None) dropped the whole LOCAL_POSITION_NED (its
    position and height too) with a warning per message, at the stream's rate."""
    port = free_udp_port()
    with FakeAutopilot(ARDUCOPTER, targets=[("127.0.0.1", port)]) as ap:
        link = MavsdkLink(f"udpin://127.0.0.1:{port}", wait_heartbeat_s=10.0)
        link.start()
        try:
            assert ap.wait_until(lambda: math.isfinite(link.telemetry().attitude_t_s), timeout_s=5.0)
            ap.set_stream_rate("LOCAL_POSITION_NED", 0.0)  # only ours
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                mav = mavlink.MAVLink(None, 1, 1)
                for i in range(5):
                    msg = mavlink.MAVLink_local_position_ned_message(
                        ap._boot_ms() + i, 12.5, -3.0, -10.0, math.nan, 0.0, 0.0
                    )
                    sock.sendto(msg.pack(mav), ("127.0.0.1", port))
                    time.sleep(0.05)
            taken = []

            def ours_taken() -> bool:
                tel = link.telemetry()
                if tel.north_m == 12.5:
                    taken.append(tel)
                return bool(taken)

            assert ap.wait_until(ours_taken, timeout_s=2.0)
            assert taken[0].east_m == -3.0 and math.isnan(taken[0].vn_m_s)
            assert (
                sum("unreadable" in r.getMessage() and r.levelname == "WARNING" for r in caplog.records) <= 1
            )
        finally:
            link.close()


def test_mavsdk_refuses_a_bad_url_and_a_port_in_use_at_once(tmp_path) -> None:
    """Both waited 30 s for a heartbeat and then said "no vehicle heartbeat"; a second daemon on the
    port shared it (MAVSDK binds with port sharing) and took the vehicle's packets. (A serial device
    not there is waited for: the next test.)"""
    from companion.link.base import LinkError

    started = time.monotonic()
    with pytest.raises(LinkError, match="MAVSDK cannot open 'udpin://bad': CONNECTION_URL_INVALID"):
        MavsdkLink("udpin://bad", wait_heartbeat_s=30.0).start()
    assert time.monotonic() - started < 5.0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(LinkError, match="already in use"):
            MavsdkLink(f"udpin://127.0.0.1:{port}", wait_heartbeat_s=30.0).start()


def test_mavsdk_waits_for_a_serial_device_that_is_not_there_yet(tmp_path) -> None:
    """As the pymavlink backend does: it failed at once (CONNECTION_ERROR), a service restart loop."""
    from companion.link.base import LinkError

    link = MavsdkLink(str(tmp_path / "ttyACM0"), wait_heartbeat_s=0.6)
    link.url = f"serial://{tmp_path / 'ttyACM0'}:57600"  # a device path, as /dev/... is converted
    started = time.monotonic()
    with pytest.raises(LinkError, match="MAVSDK cannot open"):
        link.start()
    assert time.monotonic() - started >= 0.5
