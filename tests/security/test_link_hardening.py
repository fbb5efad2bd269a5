"""Link hardening against hostile senders on the vehicle's UDP port and against clock skew.

* udpin (the documented ``udpin:0.0.0.0:14550``): pymavlink writes every packet to every address
  that ever sent a datagram, garbage included, under the link lock. Ours writes to the bound
  vehicle and a few recent peers that sent a valid packet for us, and a partial packet from one
  address never swallows another's datagram.
* pymavlink's per-sender stores (NAMED_VALUE_* / DEBUG_VECT names, PARAM_VALUE ids) stay bounded.
* Signing: our timestamp follows the newest one accepted (an autopilot clock ahead by minutes
  must not make it drop everything we send); that clock is shared by the connections of one
  signing setup, replay state is per connection (two signers with the same ids never collide).
"""

from __future__ import annotations

import select
import socket
import struct
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from companion.link.pymavlink_link import (
    UDP_PEER_TIMEOUT_S,
    UDP_PEERS_MAX,
    UNSIGNED_PEER_TIMEOUT_S,
    PymavlinkLink,
    UdpInConnection,
    mavlink,
    open_connection,
)
from companion.security import SigningSetup, signing_timestamp_now
from companion.sim import free_udp_port
from companion.tlog import TlogWriter
from sim_tests.fake_autopilot import FakeAutopilot

KEY = bytes(range(1, 33))
SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"


def packet(msg: Any, sysid: int, compid: int, signing: SigningSetup | None = None) -> bytes:
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if signing is not None:
        signing.apply_to_encoder(enc)
    return bytes(msg.pack(enc))


def gcs_heartbeat(sysid: int = 255, signing: SigningSetup | None = None) -> bytes:
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    return packet(hb, sysid, 190, signing)


def vehicle_heartbeat() -> bytes:
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
    )
    return packet(hb, 1, 1)


def received(sock: socket.socket, within_s: float) -> list[Any]:
    """What ``sock`` received within ``within_s``, decoded."""
    data = bytearray()
    deadline = time.monotonic() + within_s
    while (left := deadline - time.monotonic()) > 0:
        if select.select([sock], [], [], left)[0]:
            data += sock.recv(65535)
    return [m for m in mavlink.MAVLink(None).parse_buffer(bytes(data)) or [] if m.get_type() != "BAD_DATA"]


def drain(conn: Any) -> list[Any]:
    """Everything the connection has to read now, as the receive thread reads it."""
    out = []
    while True:
        while (msg := conn.recv_msg()) is not None:
            out.append(msg)
        if not select.select([conn.port], [], [], 0.05)[0]:
            return out


@contextmanager
def udpin_link() -> Iterator[tuple[PymavlinkLink, FakeAutopilot, int]]:
    port = free_udp_port()
    ap = FakeAutopilot("arducopter", targets=[("127.0.0.1", port)]).start()
    link = PymavlinkLink(f"udpin:127.0.0.1:{port}", sysid=1, wait_heartbeat_s=5.0)
    try:
        link.start()
        yield link, ap, port
    finally:
        link.close()
        ap.stop()


# -- item 2: udpin fan-out ---------------------------------------------------------------------------
def test_udpin_garbage_sender_hears_nothing_a_gcs_on_the_same_port_does() -> None:
    with udpin_link() as (link, ap, port):
        assert isinstance(link._conn, UdpInConnection)
        assert link._conn.vehicle_address == ap.address
        with (
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as outsider,
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs,
        ):
            outsider.sendto(b"\x00garbage, not MAVLink", ("127.0.0.1", port))
            outsider.sendto(vehicle_heartbeat()[:7], ("127.0.0.1", port))  # a truncated packet
            # another vehicle's heartbeat is valid MAVLink, but not for us: no peer either
            outsider.sendto(
                packet(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3), 7, 1), ("127.0.0.1", port)
            )
            gcs.sendto(gcs_heartbeat(), ("127.0.0.1", port))  # a GCS behind the same router port
            time.sleep(0.3)
            link.send_velocity_body(0.0, 0.0, 0.0, 0.0)
            assert received(outsider, 1.5) == []  # was: our heartbeats and setpoints, forever
            heard = received(gcs, 1.5)
            assert any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191 for m in heard), heard
        assert ap.wait_received(SETPOINT)  # the vehicle still gets everything


def spoof_sources(port: int, count: int, payloads: list[bytes], first: int = 0) -> None:
    """``count`` distinct source addresses (127.x.y.z on loopback), each sending one datagram."""
    for i in range(first, first + count):
        ip = f"127.{1 + i // 62500}.{(i // 250) % 250 + 1}.{i % 250 + 1}"
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((ip, 0))
            s.sendto(payloads[i % len(payloads)], ("127.0.0.1", port))


def test_udpin_many_spoofed_sources_do_not_multiply_each_send() -> None:
    port = free_udp_port()
    conn = UdpInConnection(f"127.0.0.1:{port}", 1, 191)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
        vehicle.bind(("127.0.0.1", 0))
        vehicle.sendto(vehicle_heartbeat(), ("127.0.0.1", port))
        assert [m.get_type() for m in drain(conn)] == ["HEARTBEAT"]
        conn.bind_vehicle(vehicle.getsockname())
        # garbage and valid GCS heartbeats (the worst case: they qualify as peers), read as they come
        for first in range(0, 2000, 250):
            spoof_sources(port, 250, [b"\xfe junk", gcs_heartbeat()], first)
            drain(conn)
        assert conn.peers()[0] == vehicle.getsockname()
        assert len(conn.peers()) == 1 + UDP_PEERS_MAX  # pymavlink: every one of the 2000 addresses
        sender = mavlink.MAVLink(conn, srcSystem=1, srcComponent=191)
        t0 = time.perf_counter()
        for _ in range(20):
            sender.set_position_target_local_ned_send(0, 1, 1, 8, 1479, *([0.0] * 11))
        per_send_ms = (time.perf_counter() - t0) / 20 * 1000
        assert per_send_ms < 5.0, per_send_ms  # pymavlink: ~5 ms per 1000 addresses
        assert len(received(vehicle, 0.3)) == 20
    conn.close()


def test_udpin_signed_peer_is_not_displaced_by_unsigned_ones() -> None:
    setup = SigningSetup(KEY)
    port = free_udp_port()
    conn = UdpInConnection(f"127.0.0.1:{port}", 1, 191)
    setup.apply_to_connection(conn)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.bind(("127.0.0.1", 0))
        gcs.sendto(gcs_heartbeat(signing=SigningSetup(KEY)), ("127.0.0.1", port))
        drain(conn)
        spoof_sources(port, 50, [gcs_heartbeat()])  # unsigned: refused by the parser, still MAVLink
        drain(conn)
        peers = conn.peers()
        assert gcs.getsockname() in peers and len(peers) == UDP_PEERS_MAX
        spoof_sources(port, 20, [b"\xfd\x09 junk"])
        drain(conn)
        assert gcs.getsockname() in conn.peers()
    conn.close()


def test_udpin_a_partial_packet_from_another_address_does_not_swallow_the_vehicles() -> None:
    port = free_udp_port()
    conn = UdpInConnection(f"127.0.0.1:{port}", 1, 191)
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker,
    ):
        vehicle.bind(("127.0.0.1", 0))
        got = []
        for _ in range(5):
            attacker.sendto(b"\xfd\x40", ("127.0.0.1", port))  # a v2 header start: "64 bytes follow"
            time.sleep(0.01)
            vehicle.sendto(vehicle_heartbeat(), ("127.0.0.1", port))
            time.sleep(0.01)
            got += [m for m in drain(conn) if m.get_type() == "HEARTBEAT"]
        assert len(got) == 5
        assert {m.__dict__["_source_address"] for m in got} == {vehicle.getsockname()}
    conn.close()


# -- item 3: pymavlink's per-sender stores -----------------------------------------------------------
@pytest.mark.parametrize("url", ["udpin:127.0.0.1:0", "udpout:127.0.0.1:9"])
def test_named_values_and_params_from_senders_do_not_accumulate(url: str) -> None:
    conn = open_connection(url, 57600, 1, 191)
    parser = mavlink.MAVLink(None)
    try:
        for i in range(20_000):
            name = f"n{i:08d}".encode()
            if i % 2:
                msg: Any = mavlink.MAVLink_named_value_float_message(0, name, 1.0)
            else:
                msg = mavlink.MAVLink_param_value_message(name, 1.0, 9, 1, 0)
            conn.post_message(parser.parse_char(bytearray(msg.pack(mavlink.MAVLink(None, 1 + i % 200, 1)))))
        stored = sum(len(st.messages) for st in conn.sysid_state.values())
        params = sum(len(p.params) for p in conn.param_state.values())
        assert len(conn.sysid_state) <= 256
        assert stored <= 2 * len(conn.sysid_state)  # pymavlink's two entries per system only
        assert params == 0  # pymavlink: 10 000 (and 10 000 named values)
    finally:
        conn.close()


def test_recv_match_still_returns_every_message_over_udp() -> None:
    port = free_udp_port()
    conn = open_connection(f"udpin:127.0.0.1:{port}", 57600, 1, 191)
    got = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i in range(300):
            msg = mavlink.MAVLink_named_value_int_message(0, f"v{i}".encode(), i)
            s.sendto(packet(msg, 1 + i % 250, 1), ("127.0.0.1", port))
            while (m := conn.recv_match(blocking=True, timeout=0.5)) is not None:
                got.append(m.value)
                if m.value == i:
                    break
    conn.close()
    assert got == list(range(300))


# -- item 4: signing timestamps ------------------------------------------------------------------------
def test_setpoints_reach_a_signing_autopilot_whose_clock_is_minutes_ahead() -> None:
    ahead = signing_timestamp_now() + 120 * 100_000  # 2 min: beyond the 1 min a new stream may lag
    with FakeAutopilot("arducopter", signing_key=KEY, signing_timestamp=ahead) as ap:
        link = PymavlinkLink(f"udpout:127.0.0.1:{ap.port}", signing=SigningSetup(KEY), wait_heartbeat_s=5.0)
        link.start()
        try:
            for _ in range(20):
                link.send_velocity_body(1.0, 0.0, 0.0, 0.0)
                time.sleep(0.02)
            assert ap.wait_until(lambda: len(ap.received_of(SETPOINT)) == 20), ap.signing_rejected_by_type
            assert all(m.signed for m in ap.received_of(SETPOINT))
            assert link.sender is not None
            # only what went out before the vehicle's first packet came in may have been dropped
            assert ap.signing_rejected_by_type.get(SETPOINT, 0) == 0
            assert link.sender.mav.signing.timestamp >= link._conn.mav.signing.timestamp >= ahead
        finally:
            link.close()


def signature_timestamp(pkt: bytes) -> int:
    low, high = mavlink.MAVLink(None).mav_sign_unpacker.unpack(pkt[-12:-6])
    return int(low + (high << 32))


def test_an_encoder_never_signs_older_than_the_newest_accepted_timestamp() -> None:
    setup = SigningSetup(KEY)
    parser = mavlink.MAVLink(None)
    setup.apply_to_encoder(parser)
    encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    setup.apply_to_encoder(encoder)
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    SigningSetup(KEY).apply_to_encoder(vehicle)
    vehicle.signing.timestamp = signing_timestamp_now() + 3600 * 100_000  # its clock an hour ahead
    theirs = vehicle.signing.timestamp
    hb = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
    assert parser.parse_char(bytearray(hb.pack(vehicle))) is not None  # a new stream, newer: accepted
    ours = [signature_timestamp(bytes(hb.pack(encoder))) for _ in range(3)]
    assert ours[0] >= theirs  # was: our wall clock, an hour older
    assert ours == sorted(set(ours))  # and never repeated or going back


def daemon_parsers() -> tuple[mavlink.MAVLink, mavlink.MAVLink]:
    """The parsers of one daemon's vehicle link and operator endpoint: one signing setup."""
    setup = SigningSetup(KEY)
    parsers = mavlink.MAVLink(None), mavlink.MAVLink(None)
    for p in parsers:
        p.robust_parsing = True
        setup.apply_to_encoder(p)
    return parsers


def signer(sysid: int, compid: int) -> mavlink.MAVLink:
    """An encoder signing with the key from a setup of its own (another process)."""
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    SigningSetup(KEY).apply_to_encoder(enc)
    return enc


def test_same_ids_on_two_connections_with_different_clocks_are_both_accepted() -> None:
    """The operator CLI signs as 255/190 link id 1 from its own setup; a GCS forwarded over the
    vehicle link commonly uses the same ids, its clock following an autopilot 2 min ahead. Replay
    state is per connection: neither rejects the other (was: the CLI's STOP dropped, no ACK)."""
    link_parser, endpoint_parser = daemon_parsers()
    gcs = signer(255, 190)
    ahead = signing_timestamp_now() + 120 * 100_000
    gcs.signing.timestamp = ahead
    cli = signer(255, 190)
    assert gcs.signing.link_id == cli.signing.link_id == 1
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 4, 3)
    stop = mavlink.MAVLink_command_long_message(1, 100, 2010, 0, 0, 0, 0, 0, 0, 0, 0)
    assert [m.get_type() for m in link_parser.parse_buffer(bytes(hb.pack(gcs)))] == ["HEARTBEAT"]
    assert [m.get_type() for m in endpoint_parser.parse_buffer(bytes(stop.pack(cli)))] == ["COMMAND_LONG"]
    # and the other order: the CLI's older stream on the endpoint does not make the GCS a replay
    assert [m.get_type() for m in link_parser.parse_buffer(bytes(hb.pack(gcs)))] == ["HEARTBEAT"]
    assert [m.get_type() for m in endpoint_parser.parse_buffer(bytes(stop.pack(cli)))] == ["COMMAND_LONG"]
    # the shared outgoing clock still follows the newest accepted on any connection
    assert signature_timestamp(bytes(hb.pack(link_parser))) >= ahead
    assert signature_timestamp(bytes(hb.pack(endpoint_parser))) >= ahead


def test_a_command_accepted_on_one_connection_is_refused_when_played_back_on_another() -> None:
    """The operator endpoint accepted a signed TRACK; the same bytes sent up the telemetry radio
    reach the vehicle link, which never saw that stream and took it for a new one: the daemon
    re-selected a target the operator had stopped. Now refused; the genuine next command passes."""
    link_parser, endpoint_parser = daemon_parsers()
    gcs = signer(255, 190)
    rectangle = mavlink.MAVLink_command_long_message(1, 100, 2005, 0, 0.4, 0.4, 0.6, 0.6, 0, 0, 0)
    track = bytes(rectangle.pack(gcs))
    assert [m.get_type() for m in endpoint_parser.parse_buffer(track)] == ["COMMAND_LONG"]
    assert [m.get_type() for m in link_parser.parse_buffer(track)] == ["BAD_DATA"]
    stop = bytes(mavlink.MAVLink_command_long_message(1, 100, 2010, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs))
    assert [m.get_type() for m in link_parser.parse_buffer(stop)] == ["COMMAND_LONG"]


def test_with_signing_an_unsigned_sender_is_a_peer_for_seconds_not_half_a_minute(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # one spoofed 21-byte datagram must not point our streams at its victim for 30 s
    port = free_udp_port()
    conn = UdpInConnection(f"127.0.0.1:{port}", 1, 191)
    SigningSetup(KEY).apply_to_connection(conn)
    now = [1000.0]
    monkeypatch.setattr(time, "monotonic", lambda: now[0])
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as unsigned,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as signed,
    ):
        unsigned.bind(("127.0.0.1", 0))
        signed.bind(("127.0.0.1", 0))
        unsigned.sendto(gcs_heartbeat(), ("127.0.0.1", port))
        signed.sendto(gcs_heartbeat(signing=SigningSetup(KEY)), ("127.0.0.1", port))
        drain(conn)
        assert set(conn.peers()) == {unsigned.getsockname(), signed.getsockname()}
        now[0] += UNSIGNED_PEER_TIMEOUT_S - 0.5  # still there to hear the refusal of its command
        assert unsigned.getsockname() in conn.peers()
        now[0] += 1.0
        assert conn.peers() == [signed.getsockname()]
        now[0] += UDP_PEER_TIMEOUT_S
        assert conn.peers() == []
    conn.close()
    plain = UdpInConnection(f"127.0.0.1:{free_udp_port()}", 1, 191)  # signing off: 30 s for all
    plain._peers[("127.0.0.1", 9)] = (now[0], False)
    now[0] += UNSIGNED_PEER_TIMEOUT_S + 1.0
    assert plain.peers() == [("127.0.0.1", 9)]
    plain.close()


def unknown_id_packet(seq: int) -> bytes:
    """A MAVLink 2 frame of a message id no dialect knows (pymavlink returns it before any
    signature or CRC check)."""
    payload = bytes(range(40))
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 255, 42, 42, 0xBCDE, 0x0A)
    return header + payload + b"\x00\x00"


def test_with_signing_messages_of_unknown_ids_reach_neither_handlers_nor_the_tlog(tmp_path: Path) -> None:
    port = free_udp_port()
    ap = FakeAutopilot("arducopter", targets=[("127.0.0.1", port)], signing_key=KEY).start()
    tlog = TlogWriter(tmp_path / "telemetry.tlog")
    link = PymavlinkLink(
        f"udpin:127.0.0.1:{port}", sysid=1, wait_heartbeat_s=5.0, tlog=tlog, signing=SigningSetup(KEY)
    )
    seen: list[str] = []
    try:
        link.start()
        link.handlers.append(lambda m, _s: seen.append(m.get_type()))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
            for i in range(200):
                attacker.sendto(unknown_id_packet(i), ("127.0.0.1", port))
        time.sleep(1.0)
    finally:
        link.close()
        ap.stop()
        tlog.close()
    assert "HEARTBEAT" in seen  # the signed vehicle is heard
    assert not [t for t in seen if t.startswith("UNKNOWN")]
    logged = mavutil.mavlink_connection(str(tmp_path / "telemetry.tlog"))
    types = set()
    while (m := logged.recv_msg()) is not None:
        types.add(m.get_type())
    assert "HEARTBEAT" in types and not [t for t in types if t.startswith("UNKNOWN")]
