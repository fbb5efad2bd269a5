"""pymavlink backend: heartbeats as an onboard computer, telemetry, mode requests, body-frame setpoints."""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import socket
import threading
import time
import types
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from pymavlink import mavutil

import companion.link  # noqa: F401  (selects MAVLink 2 in mavutil)
from companion.clock import Clock, MonotonicClock, time_boot_ms
from companion.link.base import (
    ESTIMATE_MESSAGES,
    FRAME_BODY_NED,
    MASK_VELOCITY_YAW_RATE,
    MAV_CMD_DO_SET_MODE,
    PX4_HOLD_MODE_PARAMS,
    AttitudeHistory,
    AttitudeSample,
    EstimateReportCopies,
    LinkError,
    SampleOrder,
    Telemetry,
    VehicleClock,
    addressed_to,
    follow_mode_params,
    is_reason_text,
    local_position_fields,
    statustext,
    wait_for_device,
)
from companion.security import SigningSetup
from companion.tlog import TlogWriter

log = logging.getLogger(__name__)
mavlink = mavutil.mavlink

COMPANION_HEARTBEAT_S = 1.0
# A requested stream silent this long (or 3 of its periods, if longer) since its last message and
# since the last request is asked for again: the request may have been lost, or the vehicle
# rebooted and forgot it (rates are not persisted).
STREAM_SILENT_S = 2.0
# After this many quick re-requests the wait doubles per request up to STREAM_RETRY_MAX_S: a vehicle
# without the sensor (no rangefinder: no DISTANCE_SENSOR) accepts the request and never sends it.
STREAM_FAST_RETRIES = 3
STREAM_RETRY_MAX_S = 30.0
# A stream arriving at under STREAM_SLOW_FRACTION of the rate asked for, over a window of
# STREAM_RATE_WINDOW_S, is asked for again: another client on the port lowered it (a ground
# station's REQUEST_DATA_STREAM), or the vehicle dropped our request. Each try waits twice as long
# as the last (to STREAM_RETRY_MAX_S): a radio that cannot carry the rate would otherwise be asked
# every few seconds for ever. Streams under STREAM_RATE_MIN_HZ give too few messages to judge.
STREAM_RATE_WINDOW_S = 5.0
STREAM_SLOW_FRACTION = 0.25
STREAM_RECOVERED_FRACTION = 0.5  # the back-off starts over only above this (hysteresis)
STREAM_RATE_MIN_HZ = 2.0
SLOW_STREAM_WARN_S = 60.0
# Only streams a healthy vehicle may lack back off (no rangefinder; no home before a GPS fix): the
# others carry the state the daemon flies on (and the boot time a reboot shows in), so after an
# outage they are asked for every STREAM_SILENT_S until they come back.
# The estimator reports (ESTIMATE_MESSAGES) are optional too: a vehicle without them flies as before.
OPTIONAL_STREAMS = frozenset({132, 242, *ESTIMATE_MESSAGES.values()})  # DISTANCE_SENSOR, HOME_POSITION
# ATTITUDE fast for frame-time alignment, LOCAL_POSITION_NED for velocity, GLOBAL_POSITION_INT for
# height above home, DISTANCE_SENSOR for height above the ground below (ArduPilot sends it only in
# SRn_EXTRA3, PX4 only when asked), HOME_POSITION (slow) for home's local z
DEFAULT_STREAM_RATES_HZ: dict[int, float] = {30: 50.0, 32: 20.0, 33: 10.0, 132: 10.0, 242: 0.2}
# The autopilot's estimator report (EKF_STATUS_REPORT or ESTIMATOR_STATUS, whichever it sends), fast
# enough that a lost estimate (two bad reports in a row) stops the setpoints well before the
# autopilot's own failsafe (about 1 s)
ESTIMATE_RATE_HZ = 10.0

# Vehicle types whose GUIDED (ArduCopter custom mode 4) / OFFBOARD flies our body-frame velocity
# setpoints. Mode 4 is ACRO on ArduPlane and HOLD on Rover, so nothing else gets a mode request.
MULTIROTOR_TYPES = frozenset(
    {
        mavlink.MAV_TYPE_QUADROTOR,
        mavlink.MAV_TYPE_COAXIAL,
        mavlink.MAV_TYPE_HELICOPTER,
        mavlink.MAV_TYPE_HEXAROTOR,
        mavlink.MAV_TYPE_OCTOROTOR,
        mavlink.MAV_TYPE_TRICOPTER,
        mavlink.MAV_TYPE_DODECAROTOR,
        mavlink.MAV_TYPE_DECAROTOR,
        mavlink.MAV_TYPE_GENERIC_MULTIROTOR,
    }
)


# PX4 AUTO sub-modes pymavlink decodes as UNKNOWN (a precision landing must read as a landing)
PX4_MAIN_AUTO = 4
PX4_AUTO_SUB_MODES_UNNAMED = {1: "READY", 9: "PRECLAND", 10: "VTOL_TAKEOFF"}


def heartbeat_mode(hb: Any) -> str:
    """The mode name a heartbeat reports. An ArduPilot multirotor's custom mode is ArduCopter's
    whatever its MAV_TYPE: pymavlink knows Copter's table only for some types (a
    GENERIC_MULTIROTOR in GUIDED read "Mode(4)", never the follow mode)."""
    custom = bool(hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type in MULTIROTOR_TYPES and custom:
        name = mavutil.mode_mapping_acm.get(hb.custom_mode)
        if name is not None:
            return str(name)
    main_mode, sub_mode = (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF
    if hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and custom and main_mode == PX4_MAIN_AUTO:
        name = PX4_AUTO_SUB_MODES_UNNAMED.get(sub_mode)
        if name is not None:
            return name
    return str(mavutil.mode_string_v10(hb))


SUPPORTED_AUTOPILOTS = frozenset({mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_AUTOPILOT_PX4})
OTHER_HEARTBEATS_LOGGED_MAX = 64  # senders warned about once each; more are not remembered

# udpin: besides the bound vehicle, at most this many addresses get what we send (the newest that
# sent a valid packet for us), and each only while it keeps sending (a GCS beats at 1 Hz).
UDP_PEERS_MAX = 4
UDP_PEER_TIMEOUT_S = 30.0
UNSIGNED_PEER_TIMEOUT_S = 2.0  # with signing on (UdpInConnection.peers)
# a vehicle heartbeat from a new address moves the binding only once the old address is this quiet
# (a restarted router or bridge sends from a new port)
VEHICLE_ADDRESS_MOVE_S = 3.0

Address = tuple[str, int]
Handler = Callable[[Any, "Sender"], None]


class Sender:
    """A MAVLink encoder for one of our components, writing through a shared connection under a lock."""

    def __init__(
        self, conn: Any, lock: threading.Lock, sysid: int, compid: int, tlog: TlogWriter | None
    ) -> None:
        self.mav = mavlink.MAVLink(conn, srcSystem=sysid, srcComponent=compid)
        if tlog is not None:
            self.mav.set_send_callback(tlog.write)
        self.lock = lock
        self.compid = compid

    def send(self, method: str, *args: Any, **kwargs: Any) -> None:
        """``send("heartbeat_send", ...)``: calls the encoder's ``*_send`` under the connection lock."""
        with self.lock:
            getattr(self.mav, method)(*args, **kwargs)


def post_message_bounded(conn: Any, msg: Any) -> None:
    """``mavfile.post_message`` without its stores that grow with what senders choose.

    pymavlink keeps a copy per (sender, NAMED_VALUE_*/DEBUG_VECT name), per (sender, PARAM_VALUE id)
    and per message type (``UNKNOWN_<id>`` for each of 2^24 ids); the daemon reads none of them. Only
    a state per sender system stays (at most 256), as ``recv_match`` skips messages of systems
    without one.
    """
    if "_posted" in msg.__dict__:
        return
    msg._posted = True
    msg._timestamp = time.time()
    conn.timestamp = msg._timestamp
    src_system = msg.get_srcSystem()
    if src_system not in conn.sysid_state:
        conn.sysid_state[src_system] = mavutil.mavfile_state()
    for hook in conn.message_hooks:
        hook(conn, msg)


class UdpInConnection(mavutil.mavudp):
    """A ``udpin`` socket that sends to the bound vehicle and a few known peers, not to every sender.

    pymavlink's ``mavudp`` adds every source address that ever sent a datagram (garbage included)
    to its client set, forever, and sends each packet to all of them under the link lock. Here an
    address gets our packets only as the vehicle (:meth:`bind_vehicle`) or as one of the
    ``UDP_PEERS_MAX`` newest peers that sent a valid packet for us, e.g. a GCS on the same port of a
    mavlink-router. With signing, a validly signed peer is never displaced by an unsigned one (an
    unsigned sender still hears our signed packets while there is room, so a CLI without the key
    learns that its commands are refused). Bytes of one sender never complete a packet of another,
    and each message carries its sender address (:func:`source_address`).
    """

    def __init__(self, device: str, source_system: int, source_component: int) -> None:
        super().__init__(device, input=True, source_system=source_system, source_component=source_component)
        self.vehicle_address: Address | None = None
        self.vehicle_heard_s = -math.inf  # monotonic time of the vehicle address's last valid packet
        # address -> (monotonic time of its last valid packet, whether one was validly signed)
        self._peers: OrderedDict[Address, tuple[float, bool]] = OrderedDict()
        self._peers_lock = threading.Lock()
        self._rx_address: Address | None = None  # sender of the datagram read last
        self._buffer_address: Address | None = None  # sender of the bytes in the parser's buffer
        self._no_signing_parser = mavlink.MAVLink(None)  # reads what signing refused, to judge it

    # pymavlink's post_message grows without bound: see post_message_bounded
    post_message = post_message_bounded

    def bind_vehicle(self, address: Address) -> None:
        with self._peers_lock:
            self.vehicle_address = address
            self.vehicle_heard_s = time.monotonic()
            self._peers.pop(address, None)

    def peers(self) -> list[Address]:
        """Where a packet goes now: the vehicle, then the fresh peers. With signing on, a sender
        never validly signed stays a peer only :data:`UNSIGNED_PEER_TIMEOUT_S`: long enough to
        hear the refusal of its command, too short to turn one spoofed datagram into a stream of
        ours towards the address it names."""
        now = time.monotonic()
        unsigned_timeout = UNSIGNED_PEER_TIMEOUT_S if self._signing_on() else UDP_PEER_TIMEOUT_S
        with self._peers_lock:
            stale = [
                a
                for a, (t, signed) in self._peers.items()
                if now - t > (UDP_PEER_TIMEOUT_S if signed else unsigned_timeout)
            ]
            for address in stale:
                del self._peers[address]
            out = [] if self.vehicle_address is None else [self.vehicle_address]
            return out + list(self._peers)

    def recv(self, n: int | None = None) -> bytes:
        try:
            data, address = self.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return b""
            raise
        self._rx_address = (str(address[0]), int(address[1]))
        return bytes(data)

    def recv_msg(self) -> Any:
        self.pre_message()
        # messages left in the parser from the last datagram first, so each is its sender's
        msg = self.mav.parse_char(b"") if self.mav.buf_len() > 0 else None
        if msg is None:
            data = self.recv()
            if not data:
                return None
            if self._rx_address != self._buffer_address and self.mav.buf_len() > 0:
                # a partial packet from another sender: this datagram cannot continue it
                self.mav.buf = bytearray()
                self.mav.buf_index = 0
                self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
            self._buffer_address = self._rx_address
            if self.first_byte:
                self.auto_mavlink_version(data)
            msg = self.mav.parse_char(data)
            if msg is None:
                return None
        address = self._buffer_address
        msg._source_address = address
        if address is not None:
            if isinstance(msg, mavlink.MAVLink_unknown) and self._signing_on():
                pass  # unverified (see readable): neither the vehicle's nor a peer's sign of life
            elif msg.get_type() != "BAD_DATA":
                self._heard(address, msg, bool(msg.get_signed()))
            elif msg.reason == "Invalid signature":  # a well-formed frame (CRC passed), not garbage
                refused = self._decode_refused(msg)
                if refused is not None and address != self.vehicle_address:
                    self._heard(address, refused, False)
        self.post_message(msg)
        return msg

    def _signing_on(self) -> bool:
        return getattr(self.mav.signing, "secret_key", None) is not None

    def _decode_refused(self, bad: Any) -> Any:
        try:
            return self._no_signing_parser.decode(bytearray(bad.data))
        except Exception:  # anything pymavlink cannot read is no peer
            return None

    def _heard(self, address: Address, msg: Any, signed: bool) -> None:
        now = time.monotonic()
        with self._peers_lock:
            if address == self.vehicle_address:
                self.vehicle_heard_s = now
                return
            if not self._is_peer_packet(msg):
                return
            signed = signed or self._peers.get(address, (0.0, False))[1]
            self._peers[address] = (now, signed)
            self._peers.move_to_end(address)
            if len(self._peers) <= UDP_PEERS_MAX:
                return
            # full: the oldest unsigned peer goes (the newcomer itself if all others are signed)
            unsigned = [a for a, (_, s) in self._peers.items() if not s]
            del self._peers[unsigned[0] if unsigned else next(iter(self._peers))]

    def _is_peer_packet(self, msg: Any) -> bool:
        """A packet that makes its sender a peer: one addressed to our system, or a GCS heartbeat
        (a GCS that talks to our camera component). Garbage, other vehicles' chatter and the
        vehicle's own broadcasts do not: the vehicle is reached through :meth:`bind_vehicle`."""
        if getattr(msg, "target_system", None) == self.source_system:
            return True
        return bool(msg.get_type() == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS)

    def write(self, buf: bytes) -> None:
        for address in self.peers():
            with contextlib.suppress(OSError):  # a peer that went away must not stop the others
                self.port.sendto(buf, address)


def readable(msg: Any, signing: SigningSetup | None) -> bool:
    """A received message the daemon may log and act on: not garbage, and with signing on not
    one of an id this dialect does not know. pymavlink hands those on before it checks the
    signature (it cannot find their CRC seed), so they would pass unsigned into the tlog and the
    handlers: a flood of them filled the log at 4 MB/s past signing."""
    if msg is None or msg.get_type() == "BAD_DATA":
        return False
    return signing is None or not isinstance(msg, mavlink.MAVLink_unknown)


def source_address(msg: Any) -> Address | None:
    """The UDP address a message came from (``UdpInConnection`` only), else None."""
    address: Address | None = msg.__dict__.get("_source_address")
    return address


def refuse_port_in_use(address: str) -> None:
    """LinkError when another socket already listens on UDP ``host:port``. pymavlink binds with
    SO_REUSEADDR, so a second daemon on the same port silently took over the vehicle's (or the
    operator's) packets from the running one; a probe socket without it is refused instead."""
    host, _, port = address.rpartition(":")
    try:
        target = (host or "0.0.0.0", int(port))
    except ValueError:
        return  # pymavlink names the malformed address
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind(target)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise LinkError(f"UDP {address} is already in use (another companion daemon running?)") from exc
    finally:
        probe.close()


def open_connection(url: str, baud: int, sysid: int, compid: int) -> Any:
    if url.startswith(("udpin:", "udp:")):
        refuse_port_in_use(url.partition(":")[2])
    try:
        if url.startswith(("udpin:", "udp:")):  # pymavlink's "udp:" listens too
            return UdpInConnection(url.partition(":")[2], sysid, compid)
        conn = mavutil.mavlink_connection(
            url, baud=baud, source_system=sysid, source_component=compid, autoreconnect=url.startswith("tcp")
        )
    except Exception as exc:
        raise LinkError(f"cannot open MAVLink connection {url!r}: {exc}") from exc
    conn.post_message = types.MethodType(post_message_bounded, conn)
    return conn


def vehicle_like(hb: Any) -> bool:
    """pymavlink's ``probably_vehicle_heartbeat``: not a GCS, gimbal, ADS-B or onboard computer."""
    if hb.get_srcComponent() == mavlink.MAV_COMP_ID_GIMBAL:
        return False
    if hb.type in (
        mavlink.MAV_TYPE_GCS,
        mavlink.MAV_TYPE_GIMBAL,
        mavlink.MAV_TYPE_ADSB,
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
    ):
        return False
    return bool(hb.autopilot != mavlink.MAV_AUTOPILOT_INVALID)


def stream_retry_wait_s(hz: float, retries: int) -> float:
    """Silence before the next request of a stream asked for ``retries`` times since last seen."""
    base = max(STREAM_SILENT_S, 3.0 / hz)
    if retries < STREAM_FAST_RETRIES:
        return base
    return min(STREAM_RETRY_MAX_S, base * 2.0 ** (retries - STREAM_FAST_RETRIES + 1))


def slow_stream_retry_wait_s(retries: int) -> float:
    """Time since the last request before a slow stream is asked for again, after ``retries``
    tries: one rate window, then doubling to ``STREAM_RETRY_MAX_S``."""
    return min(STREAM_RETRY_MAX_S, STREAM_RATE_WINDOW_S * 2.0**retries)


def decode_autopilot(hb: Any) -> str:
    if hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    if hb.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return "px4"
    return "unknown"


class PymavlinkLink:
    """One connection to the vehicle; a receive thread keeps ``telemetry()`` current."""

    def __init__(
        self,
        url: str,
        *,
        baud: int = 921600,
        sysid: int = 1,
        compid: int = 191,
        autopilot: str = "auto",
        wait_heartbeat_s: float = 30.0,
        clock: Clock | None = None,
        tlog: TlogWriter | None = None,
        stream_rates_hz: dict[int, float] | None = None,
        signing: SigningSetup | None = None,
    ) -> None:
        self.url = url
        self.signing = signing
        self.baud = baud
        self.sysid = sysid
        self.compid = compid
        self.forced_autopilot = autopilot
        self.wait_heartbeat_s = wait_heartbeat_s
        self.clock = clock or MonotonicClock()
        self.tlog = tlog
        self.attitude = AttitudeHistory()
        self.target_system = 1
        self.target_component = 1
        self.handlers: list[Handler] = []
        self._conn: Any = None
        self._lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._telemetry: Telemetry | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.sender: Sender | None = None
        self.setpoints_sent = 0
        self.stream_rates_hz = dict(DEFAULT_STREAM_RATES_HZ if stream_rates_hz is None else stream_rates_hz)
        self._estimate_copies = EstimateReportCopies()
        self._default_streams = stream_rates_hz is None  # then the autopilot's estimator report too
        self._home_down_m = 0.0  # home's local z; 0 (the local origin) until HOME_POSITION comes
        self._vehicle_clock = VehicleClock()
        self._sample_order = SampleOrder()  # per (message id, sensor id)
        self._rangefinder: tuple[int, float] | None = None  # (sensor id, our time) of the one read
        # per requested message id: last received from the vehicle (or asked for), last asked for,
        # re-requests since it was last seen
        self._stream_seen_s: dict[int, float] = {}
        self._stream_asked_s: dict[int, float] = {}
        self._stream_retries: dict[int, int] = {}
        # per requested message id: messages since, and start of, the current rate window; and
        # re-requests for a slow stream since it was last at its rate
        self._stream_counts: dict[int, int] = {}
        self._stream_window_s: dict[int, float] = {}
        self._slow_retries: dict[int, int] = {}
        self._slow_warned_s: dict[int, float] = {}
        self.vehicle_type: int | None = None  # MAV_TYPE from the vehicle's heartbeat
        self._other_heartbeats: set[tuple[int, int]] = set()  # senders already warned about
        self._foreign_addresses: set[Address] = set()  # vehicle ids from a wrong address, warned
        self._mode_refusals = 0

    # -- setup -------------------------------------------------------------------------------------
    def start(self) -> None:
        self._wait_serial_device()
        self._conn = open_connection(self.url, self.baud, self.sysid, self.compid)
        if self.signing is not None:
            self.signing.apply_to_connection(self._conn)
        self.sender = self.make_sender(self.compid)
        hb_thread = threading.Thread(target=self._heartbeat_loop, name="mav-heartbeat", daemon=True)
        hb_thread.start()
        self._threads.append(hb_thread)
        self._wait_vehicle()
        estimate_id = ESTIMATE_MESSAGES.get(self._telemetry.autopilot if self._telemetry else "")
        if self._default_streams and estimate_id is not None:
            self.stream_rates_hz[estimate_id] = ESTIMATE_RATE_HZ
        self._request_streams()
        rx = threading.Thread(target=self._rx_loop, name="mav-rx", daemon=True)
        rx.start()
        self._threads.append(rx)
        log.info(
            "vehicle %d/%d (%s) in %s",
            self.target_system,
            self.target_component,
            self._telemetry.autopilot if self._telemetry else "?",
            self._telemetry.mode if self._telemetry else "?",
        )

    def make_sender(self, compid: int) -> Sender:
        if self._conn is None:
            raise LinkError("link not started")
        sender = Sender(self._conn, self._lock, self.sysid, compid, self.tlog)
        if self.signing is not None:
            self.signing.apply_to_encoder(sender.mav)
        return sender

    def _wait_serial_device(self) -> None:
        if ":" not in self.url.split("/", 1)[0]:  # udpin:..., tcp:...; a device is a path
            wait_for_device(self.url, self.wait_heartbeat_s, self.clock, self._stop)

    def _wait_vehicle(self) -> None:
        deadline = self.clock.now_s() + self.wait_heartbeat_s
        while self.clock.now_s() < deadline and not self._stop.is_set():
            msg = self._conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if msg is None:
                continue
            if self.tlog is not None:
                self.tlog.write(msg)
            if self.is_our_vehicle(msg):
                self.target_system = msg.get_srcSystem()
                self.target_component = msg.get_srcComponent()
                address = source_address(msg)
                if isinstance(self._conn, UdpInConnection) and address is not None:
                    self._conn.bind_vehicle(address)  # from now on we send only there (+ peers)
                self._on_heartbeat(msg)
                return
            self._warn_other_heartbeat(msg)
        raise LinkError(
            f"no vehicle heartbeat from system {self.sysid} (autopilot component "
            f"{mavlink.MAV_COMP_ID_AUTOPILOT1}, ArduPilot or PX4) on {self.url} within "
            f"{self.wait_heartbeat_s:.1f} s"
        )

    def is_our_vehicle(self, hb: Any) -> bool:
        """The autopilot of the configured system: mavlink.sysid is the vehicle's (docs/deployment.md).

        Any other vehicle-like heartbeat (another drone on the network, a second flight stack, a
        simulator) must not become the target of our setpoints.
        """
        return bool(
            hb.get_srcSystem() == self.sysid
            and hb.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
            and hb.autopilot in SUPPORTED_AUTOPILOTS
            and vehicle_like(hb)
        )

    def _warn_other_heartbeat(self, hb: Any) -> None:
        """Once per sender, loudly: a vehicle-like heartbeat that is not our vehicle."""
        key = (hb.get_srcSystem(), hb.get_srcComponent())
        if key in self._other_heartbeats or not vehicle_like(hb):
            return
        if len(self._other_heartbeats) >= OTHER_HEARTBEATS_LOGGED_MAX:
            return
        self._other_heartbeats.add(key)
        log.warning(
            "IGNORING vehicle heartbeat from %d/%d (type %d, autopilot %d): not our vehicle "
            "%d/%d (ArduPilot or PX4). Another vehicle on this link, or mavlink.sysid is wrong?",
            key[0],
            key[1],
            hb.type,
            hb.autopilot,
            self.sysid,
            mavlink.MAV_COMP_ID_AUTOPILOT1,
        )

    def _request_streams(self) -> None:
        now = self.clock.now_s()
        for msg_id, hz in self.stream_rates_hz.items():
            self._request_stream(msg_id, hz, now)
            self._stream_seen_s.setdefault(msg_id, now)  # the first silence is counted from the request
            self._stream_retries.setdefault(msg_id, 0)
            self._slow_retries[msg_id] = 0  # a rebooted vehicle starts from its defaults

    def _request_stream(self, msg_id: int, hz: float, now: float) -> None:
        assert self.sender is not None
        self.sender.send(
            "command_long_send",
            self.target_system,
            self.target_component,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
            0,
            float(msg_id),
            1e6 / hz,
            0,
            0,
            0,
            0,
            0,
        )
        self._stream_asked_s[msg_id] = now
        self._stream_window_s[msg_id] = now  # the rate is judged afresh once the vehicle has it
        self._stream_counts[msg_id] = 0

    def _check_streams(self, now: float) -> None:
        """Re-request every stream after a reboot, and any requested stream that went silent.

        No COMMAND_ACK is awaited: it names no message id, and an accepted request proves nothing
        once the vehicle reboots; the stream itself arriving is what counts. After
        ``STREAM_FAST_RETRIES`` the wait of an optional stream doubles (to ``STREAM_RETRY_MAX_S``): a
        vehicle without the sensor (DISTANCE_SENSOR without a rangefinder) accepts every request and
        never sends it. The state streams are asked for every ``STREAM_SILENT_S`` until they come.
        A stream that flows too slowly is asked for again by :meth:`_check_stream_rate`.
        """
        if self._vehicle_clock.take_reboot():
            self._request_streams()
            return
        for msg_id, hz in self.stream_rates_hz.items():
            silent_s = now - self._stream_seen_s[msg_id]
            since_asked_s = now - self._stream_asked_s[msg_id]
            backoff = self._stream_retries[msg_id] if msg_id in OPTIONAL_STREAMS else 0
            flowing = silent_s < stream_retry_wait_s(hz, 0)
            if not flowing:  # a rate is judged over flowing time only (one message after a silence)
                self._stream_window_s[msg_id], self._stream_counts[msg_id] = now, 0
            if min(silent_s, since_asked_s) < stream_retry_wait_s(hz, backoff):
                if flowing:
                    self._check_stream_rate(msg_id, hz, now)
                continue
            retries = self._stream_retries[msg_id] = self._stream_retries[msg_id] + 1
            name = mavlink.mavlink_map[msg_id].msgname
            # warn once per outage; a message the vehicle cannot send yet (HOME_POSITION before a
            # home is set) or at all (no rangefinder) must not flood the log
            log.log(
                logging.WARNING if retries == 1 else logging.DEBUG,
                "no %s from the vehicle for %.1f s: requesting it again at %g Hz (try %d)",
                name,
                silent_s,
                hz,
                retries,
            )
            if retries == STREAM_FAST_RETRIES and msg_id in OPTIONAL_STREAMS:
                log.info(
                    "still no %s after %d requests: asking less often (at most every %.0f s); a "
                    "vehicle without that sensor never sends it",
                    name,
                    retries,
                    STREAM_RETRY_MAX_S,
                )
            self._request_stream(msg_id, hz, now)

    def _check_stream_rate(self, msg_id: int, hz: float, now: float) -> None:
        """Ask again for a stream that came at under ``STREAM_SLOW_FRACTION`` of ``hz`` over the
        last window, backing off per try (``slow_stream_retry_wait_s``)."""
        elapsed = now - self._stream_window_s.get(msg_id, now)
        if 0.0 <= elapsed < STREAM_RATE_WINDOW_S:
            return
        count = self._stream_counts.get(msg_id, 0)
        self._stream_window_s[msg_id], self._stream_counts[msg_id] = now, 0
        if elapsed < 0.0 or hz < STREAM_RATE_MIN_HZ:
            return  # our clock went back (a new window from now), or too few messages to judge
        rate = count / elapsed
        name = mavlink.mavlink_map[msg_id].msgname
        tries = self._slow_retries[msg_id]
        if rate >= hz * STREAM_RECOVERED_FRACTION and tries:
            log.info("%s at %.1f Hz again (asked for %g Hz)", name, rate, hz)
            self._slow_retries[msg_id] = 0
        if rate >= hz * STREAM_SLOW_FRACTION:
            return
        if now - self._stream_asked_s[msg_id] < slow_stream_retry_wait_s(tries):
            return
        self._slow_retries[msg_id] = tries + 1
        # a ground station that keeps lowering the rate restarts the back-off each time: one
        # warning a minute per stream
        warn = tries == 0 and now - self._slow_warned_s.get(msg_id, -math.inf) >= SLOW_STREAM_WARN_S
        if warn:
            self._slow_warned_s[msg_id] = now
        log.log(
            logging.WARNING if warn else logging.DEBUG,
            "%s from the vehicle at %.1f Hz, asked for %g Hz: requesting it again (try %d; another "
            "client on the port may have lowered it, or the link cannot carry it)",
            name,
            rate,
            hz,
            tries + 1,
        )
        self._request_stream(msg_id, hz, now)

    def _on_stream_message(self, msg_id: int, now: float) -> None:
        self._stream_counts[msg_id] = self._stream_counts.get(msg_id, 0) + 1
        if self._stream_retries[msg_id]:
            log.info(
                "%s arriving after %d re-request(s)",
                mavlink.mavlink_map[msg_id].msgname,
                self._stream_retries[msg_id],
            )
            self._stream_retries[msg_id] = 0
        self._stream_seen_s[msg_id] = now

    def _from_vehicle_address(self, msg: Any) -> bool:
        """udpin: the vehicle's ids from another address are not the vehicle, unless the vehicle
        moved (its heartbeat from a new address while the old one is quiet: a restarted router)."""
        conn = self._conn
        address = source_address(msg)
        if not isinstance(conn, UdpInConnection) or address is None or conn.vehicle_address is None:
            return True
        if address == conn.vehicle_address:
            return True
        quiet_s = time.monotonic() - conn.vehicle_heard_s
        if msg.get_type() == "HEARTBEAT" and self.is_our_vehicle(msg) and quiet_s > VEHICLE_ADDRESS_MOVE_S:
            log.warning(
                "vehicle %d/%d now at %s:%d (%s:%d quiet for %.1f s): sending there",
                self.target_system,
                self.target_component,
                *address,
                *conn.vehicle_address,
                quiet_s,
            )
            conn.bind_vehicle(address)
            return True
        seen = self._foreign_addresses
        if address not in seen and len(seen) < OTHER_HEARTBEATS_LOGGED_MAX:
            seen.add(address)
            log.warning(
                "IGNORING %s claiming to be vehicle %d/%d from %s:%d: the vehicle is at %s:%d",
                msg.get_type(),
                self.target_system,
                self.target_component,
                *address,
                *conn.vehicle_address,
            )
        return False

    def vehicle_time_s(self, time_boot_ms: int, now_s: float) -> float:
        """Our clock at the vehicle's ``time_boot_ms`` (:class:`VehicleClock`)."""
        return self._vehicle_clock.to_local_s(time_boot_ms, now_s)

    # -- threads -----------------------------------------------------------------------------------
    def _heartbeat_loop(self) -> None:
        while not self._stop.is_set():
            try:
                assert self.sender is not None
                self.sender.send(
                    "heartbeat_send",
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                    mavlink.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    mavlink.MAV_STATE_ACTIVE,
                )
            except OSError as exc:
                log.warning("heartbeat send failed: %s", exc)
            except Exception:  # the vehicle must keep hearing us: never let this thread die
                log.exception("heartbeat send failed")
            self._stop.wait(COMPANION_HEARTBEAT_S / getattr(self.clock, "speed", 1.0))

    def _rx_loop(self) -> None:
        failing = False
        while not self._stop.is_set():
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.1)
            except OSError as exc:
                # once per outage, not ten times a second
                log.log(logging.DEBUG if failing else logging.WARNING, "receive failed: %s", exc)
                failing = True
                self._reopen_serial()
                self._stop.wait(0.1)
                continue
            if failing:
                log.info("receiving again on %s", self.url)
                failing = False
            if readable(msg, self.signing):
                if self.tlog is not None:
                    self.tlog.write(msg)
                try:
                    self._dispatch(msg)
                except Exception:
                    log.exception("error handling %s", msg.get_type())
            try:
                self._check_streams(self.clock.now_s())
            except Exception:  # the receive thread must outlive any failed request
                log.exception("stream request failed")

    def _reopen_serial(self) -> None:
        """A serial port that fails (a flight controller rebooting over USB re-enumerates its
        device) is opened again by name, else it stays dead until the daemon restarts."""
        if not isinstance(self._conn, mavutil.mavserial):
            return
        with self._lock:  # the senders write through the port being replaced
            # the dead port first: while it is held the kernel keeps its device number, and the
            # re-enumerated device comes back under another name (ttyACM1)
            with contextlib.suppress(Exception):
                self._conn.port.close()
            if self._conn.reset():
                log.warning("serial port %s reopened", self._conn.device)

    def _dispatch(self, msg: Any) -> None:
        kind = msg.get_type()
        from_vehicle = (
            msg.get_srcSystem() == self.target_system
            and msg.get_srcComponent() == self.target_component
            and self._from_vehicle_address(msg)
        )
        ids = (msg.get_srcSystem(), msg.get_srcComponent())
        if not from_vehicle and kind == "HEARTBEAT" and ids != (self.target_system, self.target_component):
            self._warn_other_heartbeat(msg)
        if from_vehicle and self._superseded(msg):
            from_vehicle = False  # an older copy (another route, reordered): not the vehicle now
        if from_vehicle:
            if msg.get_msgId() in self._stream_seen_s:
                self._on_stream_message(msg.get_msgId(), self.clock.now_s())
            if kind == "HEARTBEAT":
                self._on_heartbeat(msg)
            elif kind == "ATTITUDE":
                self._on_attitude(msg)
            elif kind == "LOCAL_POSITION_NED":
                self._on_local_position(msg)
            elif kind == "GLOBAL_POSITION_INT":
                self._update(relative_alt_m=msg.relative_alt / 1000.0, relative_alt_t_s=self.clock.now_s())
            elif kind == "DISTANCE_SENSOR":
                self._on_distance_sensor(msg)
            elif kind == "HOME_POSITION":
                if msg.z != self._home_down_m:
                    self._update(terrain_offset_m=math.nan)  # heights above another home now
                self._home_down_m = msg.z
            elif (
                kind == "COMMAND_ACK"
                and msg.command == MAV_CMD_DO_SET_MODE
                and addressed_to(
                    getattr(msg, "target_system", 0),
                    getattr(msg, "target_component", 0),
                    self.sysid,
                    self.compid,
                )
            ):
                self._update(mode_ack_result=int(msg.result), mode_ack_t_s=self.clock.now_s())
            elif kind == "STATUSTEXT" and is_reason_text(int(msg.severity)):
                self._update(vehicle_text=statustext(msg.text), vehicle_text_t_s=self.clock.now_s())
            elif kind in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
                self._on_estimate_report(msg)
        assert self.sender is not None
        for handler in self.handlers:
            handler(msg, self.sender)

    def _superseded(self, msg: Any) -> bool:
        """A timed sample no newer than one already taken of its kind (:class:`SampleOrder`)."""
        t_ms = getattr(msg, "time_boot_ms", None)
        if not isinstance(t_ms, int):
            return False
        key = (msg.get_msgId(), int(getattr(msg, "id", 0)) if msg.get_type() == "DISTANCE_SENSOR" else 0)
        return self._sample_order.superseded(key, t_ms)

    # -- telemetry ---------------------------------------------------------------------------------
    def _on_heartbeat(self, hb: Any) -> None:
        autopilot = decode_autopilot(hb) if self.forced_autopilot == "auto" else self.forced_autopilot
        now = self.clock.now_s()
        mode = heartbeat_mode(hb)
        armed = bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.vehicle_type = hb.type
        multirotor = hb.type in MULTIROTOR_TYPES
        with self._state_lock:
            if self._telemetry is None:
                self._telemetry = Telemetry(
                    heartbeat_t_s=now, autopilot=autopilot, mode=mode, armed=armed, multirotor=multirotor
                )
            else:
                self._telemetry = replace(
                    self._telemetry,
                    heartbeat_t_s=now,
                    autopilot=autopilot,
                    mode=mode,
                    armed=armed,
                    multirotor=multirotor,
                )

    def _update(self, **values: Any) -> None:
        with self._state_lock:
            if self._telemetry is not None:
                self._telemetry = replace(self._telemetry, **values)

    def _on_estimate_report(self, msg: Any) -> None:
        now = self.clock.now_s()
        flags = int(msg.flags)
        stamped = msg.get_type() == "ESTIMATOR_STATUS"
        stamp = int(msg.time_usec) if stamped else msg.get_seq()
        copy = self._estimate_copies.copy(msg.get_msgId(), stamp, flags, now, stamped=stamped)
        with self._state_lock:
            tel = self._telemetry
            if tel is not None:
                self._telemetry = tel.with_estimate_report(flags, now, copy)

    def _on_attitude(self, msg: Any) -> None:
        now = self.vehicle_time_s(msg.time_boot_ms, self.clock.now_s())
        self.attitude.add(AttitudeSample(now, msg.roll, msg.pitch, msg.yaw))
        self._update(
            roll_rad=msg.roll,
            pitch_rad=msg.pitch,
            yaw_rad=msg.yaw,
            attitude_t_s=now,
        )

    def _on_local_position(self, msg: Any) -> None:
        now = self.clock.now_s()
        t_s = self.vehicle_time_s(msg.time_boot_ms, now)
        self._update(
            **local_position_fields(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, t_s, self._home_down_m, now)
        )

    def _on_distance_sensor(self, msg: Any) -> None:
        if msg.orientation != mavlink.MAV_SENSOR_ROTATION_PITCH_270:
            return  # forward or sideways obstacle sensors say nothing about the height
        now = self.clock.now_s()
        held = self._rangefinder
        if held is not None and held[0] != msg.id and now - held[1] < 1.0:
            return  # one downward sensor at a time: two of them made the height alternate
        d = msg.current_distance
        with self._state_lock:
            tel = self._telemetry
            if tel is None:
                return
            tilt_known = math.isfinite(tel.roll_rad) and math.isfinite(tel.pitch_rad)
            # signal quality 1 is "invalid" (PX4's and ArduPilot's no-signal readings); 0 unknown
            valid = d > 0 and msg.min_distance <= d <= msg.max_distance and msg.signal_quality != 1
            offset = tel.terrain_offset_m
            if valid:
                self._rangefinder = (msg.id, now)  # held while it reads: an invalid one is no hold
            if valid and tilt_known:
                # the slant range along the tilted body z axis, made vertical
                height = d / 100.0 * math.cos(tel.roll_rad) * math.cos(tel.pitch_rad)
                above_home = tel.above_home_m(now)
                if above_home is not None:
                    # only ground above home is carried over: it makes the height read lower and
                    # the hold climb. Ground below home (a gully) would make it read higher for the
                    # rest of the flight, wherever the vehicle goes, and the hold descend.
                    offset = min(height - above_home, 0.0)
            else:
                height = math.nan  # out of range (or a garbage tilt): the next source is used
            self._telemetry = replace(
                tel, rangefinder_height_m=height, rangefinder_t_s=now, terrain_offset_m=offset
            )

    def telemetry(self) -> Telemetry | None:
        with self._state_lock:
            return self._telemetry

    # -- commands ----------------------------------------------------------------------------------
    def send_velocity_body(
        self, forward_m_s: float, right_m_s: float, down_m_s: float, yaw_rate_rad_s: float
    ) -> None:
        values = (forward_m_s, right_m_s, down_m_s, yaw_rate_rad_s)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"non-finite setpoint {values}")  # the caller's guard already zeroed these
        assert self.sender is not None
        t_ms = time_boot_ms(self.clock)
        self.sender.send(
            "set_position_target_local_ned_send",
            t_ms,
            self.target_system,
            self.target_component,
            FRAME_BODY_NED,
            MASK_VELOCITY_YAW_RATE,
            0.0,
            0.0,
            0.0,
            forward_m_s,
            right_m_s,
            down_m_s,
            0.0,
            0.0,
            0.0,
            0.0,
            yaw_rate_rad_s,
        )
        self.setpoints_sent += 1

    def request_follow_mode(self) -> None:
        tel = self.telemetry()
        autopilot = tel.autopilot if tel else self.forced_autopilot
        assert self.sender is not None
        if self.vehicle_type not in MULTIROTOR_TYPES:
            # custom mode 4 is ACRO on ArduPlane and HOLD on Rover; PX4 OFFBOARD velocity setpoints
            # are multicopter ones. Telemetry.in_follow_mode is False too, so the daemon never
            # starts following: it sends no velocity setpoints to this vehicle (PX4: only its zero
            # pre-stream), and gives up after its mode-request limit.
            self._mode_refusals += 1
            log.log(
                logging.ERROR if self._mode_refusals == 1 else logging.DEBUG,
                "NOT requesting a follow mode: vehicle %d/%d is MAV_TYPE %s, not a multirotor or "
                "helicopter; no velocity setpoints will be flown",
                self.target_system,
                self.target_component,
                self.vehicle_type,
            )
            return
        self._send_set_mode(*follow_mode_params(autopilot))

    def request_px4_hold(self) -> None:
        self._send_set_mode(*PX4_HOLD_MODE_PARAMS)

    def _send_set_mode(self, *params: float) -> None:
        """MAV_CMD_DO_SET_MODE with the mode's ``params`` (``follow_mode_params``,
        ``PX4_HOLD_MODE_PARAMS``), the rest 0."""
        assert self.sender is not None
        padded = (*params, *(0.0,) * (7 - len(params)))
        self.sender.send(
            "command_long_send",
            self.target_system,
            self.target_component,
            mavlink.MAV_CMD_DO_SET_MODE,
            0,
            *padded,
        )

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        if self._conn is not None:
            self._conn.close()
