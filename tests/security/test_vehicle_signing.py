"""Signing end to end between the daemon and a *signing* fake autopilot (loopback UDP): with the
same key and ``security.unsigned_vehicle_telemetry`` off the daemon follows and every setpoint
reaches the vehicle signed; with another key the vehicle drops the daemon's packets (counted) and
the daemon accepts none of the vehicle's telemetry."""

from __future__ import annotations

import threading

import pytest
from pymavlink import mavutil

import companion.link  # noqa: F401  (MAVLink 2)
from companion.daemon import DaemonState
from companion.link.base import LinkError
from companion.link.pymavlink_link import PymavlinkLink
from companion.security import SigningSetup, write_signing_key
from companion.sim import SimOptions, SimSession
from companion.sim_scene import BoxScene
from sim_tests.fake_autopilot import ARDUCOPTER, FakeAutopilot, with_signing

mavlink = mavutil.mavlink
KEY = bytes(range(7, 39))
WRONG_KEY = bytes(range(50, 82))
SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"


def _options(tmp_path, key: bytes) -> SimOptions:
    key_file = tmp_path / "signing.key"
    write_signing_key(key_file, key)
    return SimOptions(
        personality=with_signing(ARDUCOPTER, KEY),
        out_dir=tmp_path / "run",
        overrides=[f"security.signing_key_file={key_file}", "security.unsigned_vehicle_telemetry=false"],
    )


def test_daemon_follows_a_signing_autopilot(tmp_path) -> None:
    scene = BoxScene(path=lambda t: (12.0, 0.0))
    with SimSession(scene, _options(tmp_path, KEY)) as s:
        s.run_for(3.0)
        assert s.daemon.state == DaemonState.FOLLOWING
        ap = s.autopilot
        assert ap.signing_key == KEY
        setpoints = [r for r in ap.received_of(SETPOINT) if r.src_component == 191]
        assert len(setpoints) >= 30
        assert all(r.signed for r in setpoints)
        assert all(r.signed for r in ap.received if r.src_component == 191)  # heartbeats, commands too
        assert ap.signing_rejected == 0, ap.signing_rejected_by_type
        assert any(e.kind == "setpoint" and "ignored" not in e.detail for e in ap.events)
        telemetry = s.running.link.telemetry()  # type: ignore[union-attr]
        assert telemetry is not None and telemetry.armed


def test_daemon_with_the_wrong_key_is_rejected_both_ways(tmp_path) -> None:
    scene = BoxScene(path=lambda t: (12.0, 0.0))
    session = SimSession(scene, _options(tmp_path, WRONG_KEY))
    with pytest.raises(LinkError, match="no vehicle heartbeat"):
        session.__enter__()  # the daemon never accepts the vehicle's (signed with KEY) heartbeat
    assert session.autopilot.signing_rejected_by_type.get("HEARTBEAT", 0) >= 1
    assert not session.autopilot.received  # nothing of the daemon's got through

    # the daemon's link with the wrong key, its setpoints sent anyway: every one dropped and counted
    with FakeAutopilot(with_signing(ARDUCOPTER, KEY)) as ap:
        signing = SigningSetup(WRONG_KEY)
        link = PymavlinkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=1.5, signing=signing)
        errors: list[BaseException] = []

        def start() -> None:
            try:
                link.start()
            except BaseException as exc:
                errors.append(exc)

        t = threading.Thread(target=start, daemon=True)
        t.start()
        try:
            assert ap.wait_until(lambda: link.sender is not None, 5.0)
            for _ in range(10):
                link.send_velocity_body(1.0, 0.0, 0.0, 0.0)
            assert ap.wait_until(lambda: ap.signing_rejected_by_type.get(SETPOINT, 0) >= 10, 5.0)
            t.join(10.0)
            assert errors and isinstance(errors[0], LinkError)
            assert link.telemetry() is None
            assert signing.refused >= 1  # the vehicle's heartbeats, refused by the daemon's parser
            assert ap.received_of(SETPOINT) == []
            assert ap.signing_rejected >= 10
        finally:
            link.close()


def test_signing_autopilot_signs_and_filters(tmp_path) -> None:
    """Unit level: output signed with the key; unsigned and wrongly signed input dropped except
    RADIO_STATUS; a correctly signed client is answered."""
    with FakeAutopilot("px4", clock="stepped", signing_key=KEY, signing_link_id=3) as ap:
        good = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=255)
        SigningSetup(KEY).apply_to_connection(good)
        bad = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=254)
        try:
            bad.mav.heartbeat_send(6, 8, 0, 0, 0)  # unsigned
            bad.mav.radio_status_send(100, 90, 50, 10, 10, 0, 0)  # unsigned, but radio status
            bad.mav.ping_send(1, 1, 0, 0)
            SigningSetup(WRONG_KEY).apply_to_connection(bad)
            bad.mav.ping_send(2, 2, 0, 0)  # wrongly signed
            ap.wait_received("RADIO_STATUS", 1, 5.0)
            assert ap.wait_until(lambda: ap.signing_rejected >= 3, 5.0)
            assert ap.signing_rejected_by_type == {"HEARTBEAT": 1, "PING": 2}
            assert [r.signed for r in ap.received_of("RADIO_STATUS")] == [False]
            good.mav.ping_send(7, 7, 0, 0)
            (ping,) = ap.wait_received("PING", 1, 5.0)
            assert ping.signed and ping.src_system == 255
            ap.advance(1.0)
            reply = good.recv_match(type="PING", blocking=True, timeout=5.0)
            assert reply is not None and reply.get_signed()
            hb = good.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
            assert hb is not None and hb.get_signed()
            assert hb.get_msgbuf()[-13] == 3  # our link id
        finally:
            good.close()
            bad.close()


def test_no_key_accepts_both() -> None:
    with FakeAutopilot("arducopter", clock="stepped") as ap:
        assert ap.signing_key is None
        c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=255)
        signed = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=254)
        try:
            c.mav.ping_send(1, 1, 0, 0)
            SigningSetup(WRONG_KEY).apply_to_connection(signed)
            signed.mav.ping_send(2, 2, 0, 0)
            pings = ap.wait_received("PING", 2, 5.0)
            assert [p.signed for p in pings] == [False, False]  # no key: signatures not checked
            assert ap.signing_rejected == 0
            ap.advance(1.0)
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
            assert hb is not None and not hb.get_signed()
        finally:
            c.close()
            signed.close()


def test_every_message_the_link_reads_is_accepted_unsigned_with_unsigned_vehicle_telemetry() -> None:
    """With ``unsigned_vehicle_telemetry`` (an autopilot that does not sign), EKF_STATUS_REPORT and
    ESTIMATOR_STATUS were refused: the link asks for them, and the estimate-loss hold never came."""
    from companion.link.base import ESTIMATE_MESSAGES
    from companion.link.pymavlink_link import DEFAULT_STREAM_RATES_HZ
    from companion.security import TELEMETRY_MSG_IDS

    read = {0, 77, 242, 253, *DEFAULT_STREAM_RATES_HZ, *ESTIMATE_MESSAGES.values()}  # + HEARTBEAT, ACK, ...
    assert read <= TELEMETRY_MSG_IDS, sorted(read - TELEMETRY_MSG_IDS)
