"""The fake autopilot: a UDP MAVLink endpoint on 127.0.0.1 around the flight logic and airframe.

It binds ``host:port`` (port 0 = any free port, see :attr:`FakeAutopilot.address`) and talks to every
address that has sent it a packet, plus fixed ``targets`` (like SITL's ``--out``). Clients connect
with e.g. pymavlink ``udpout:127.0.0.1:<port>`` or MAVSDK ``udpout://127.0.0.1:<port>``, or bind
``udpin:`` themselves and pass their address as a target.

Time: with ``clock="realtime"`` (or any object with ``now_s()``/``sleep()``) a tick thread follows
the clock; with ``clock="stepped"`` (or a :class:`SteppedClock`) nothing moves until
:meth:`FakeAutopilot.advance` is called, so tests run faster than real time and deterministically.
"""

from __future__ import annotations

import heapq
import logging
import math
import random
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_tests.fake_autopilot.clock import RealTimeClock, SteppedClock
from sim_tests.fake_autopilot.flight import (
    ACCEPTED,
    DENIED,
    FAILED,
    SEVERITY_INFO,
    SEVERITY_WARNING,
    UNSUPPORTED,
    FlightLogic,
)
from sim_tests.fake_autopilot.personality import (
    PARAM_TYPE_INT32,
    PARAM_TYPE_REAL32,
    Personality,
    airframe_params,
    get_personality,
)
from sim_tests.fake_autopilot.telemetry import GeoPoint, TelemetryBuilder
from sim_tests.fake_autopilot.vehicle import MulticopterModel, VehicleParams, VehicleSnapshot

log = logging.getLogger(__name__)

Address = tuple[str, int]
FORCE_MAGIC = 21196
QGC_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER: the ground station PX4 explains refusals to
MAX_CATCH_UP_S = 1.0
# the commands PX4 takes broadcast (target system 0): REQUEST_PROTOCOL_VERSION, _AUTOPILOT_CAPABILITIES
PX4_BROADCAST_COMMANDS = frozenset({519, 520})
# seconds from the UNIX epoch to the MAVLink signing epoch (2015-01-01); timestamps in 10 µs units
SIGNING_EPOCH_S = 1_420_070_400
# accepted unsigned (or badly signed) even with a key set: radio modems' own messages, as ArduPilot
# (and, simplified, PX4) let them through
UNSIGNED_ALLOWED_MSG_IDS = frozenset({109, 166})  # RADIO_STATUS, RADIO


def _interval_of(hz: float) -> float:
    """Seconds between messages of a stream at ``hz`` (0 = off)."""
    return 1.0 / hz if hz > 0 else 0.0


def signing_timestamp_now() -> int:
    """MAVLink signing timestamp of the wall clock: 10 µs units since 2015-01-01."""
    return int(max(time.time() - SIGNING_EPOCH_S, 0.0) * 100_000)


class ClockLike(Protocol):
    def now_s(self) -> float: ...


@dataclass(frozen=True)
class ReceivedMessage:
    """One message as the autopilot got it (after injected loss/reordering); ``time_s`` is the clock."""

    time_s: float
    msg_type: str
    msg_id: int
    fields: dict[str, Any]
    src_system: int
    src_component: int
    peer: Address
    signed: bool = False  # carried a valid signature (only checked when the fake has a key)


@dataclass(frozen=True)
class SentMessage:
    time_s: float
    msg_type: str


@dataclass(frozen=True)
class AutopilotEvent:
    """Something the autopilot did: ``kind`` is mode, command, setpoint, text, fault, peer or signing."""

    time_s: float
    kind: str
    detail: str


class _Writer:
    """The file object pymavlink writes packed bytes to."""

    def __init__(self, autopilot: FakeAutopilot) -> None:
        self._ap = autopilot

    def write(self, buf: bytes) -> None:
        self._ap._transmit(bytes(buf))


class FakeAutopilot:
    """An ArduCopter-like or PX4-like vehicle on UDP. See the module docstring for connecting."""

    def __init__(
        self,
        personality: str | Personality = "arducopter",
        port: int = 0,
        host: str = "127.0.0.1",
        targets: Iterable[Address] = (),
        clock: str | ClockLike = "realtime",
        sysid: int = 1,
        compid: int = 1,
        tick_hz: float = 50.0,
        seed: int = 0,
        home: tuple[float, float, float] | None = None,
        start_position_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        start_yaw_rad: float = 0.0,
        vehicle_params: VehicleParams | None = None,
        params: dict[str, float] | None = None,
        record_limit: int = 200_000,
        forwarding: bool | None = None,
        signing_key: bytes | None = None,
        signing_link_id: int | None = None,
        signing_timestamp: int | None = None,
    ) -> None:
        self.personality = get_personality(personality) if isinstance(personality, str) else personality
        # MAVLink 2 signing: the argument, else the personality's (see personality.with_signing)
        key = signing_key if signing_key is not None else self.personality.signing_key
        if key is not None and len(key) != 32:
            raise ValueError(f"a signing key has 32 bytes, got {len(key)}")
        self.signing_key: bytes | None = None if key is None else bytes(key)
        link_id = self.personality.signing_link_id if signing_link_id is None else signing_link_id
        if not 0 <= int(link_id) <= 255:
            raise ValueError(f"signing_link_id must be in [0, 255], got {link_id}")
        # incoming packets dropped for a missing or bad signature, per message type
        self.signing_rejected_by_type: dict[str, int] = {}
        if clock == "realtime":
            self.clock: ClockLike = RealTimeClock()
        elif clock == "stepped":
            self.clock = SteppedClock()
        elif isinstance(clock, str):
            raise ValueError(f"clock must be 'realtime', 'stepped' or a clock object, got {clock!r}")
        else:
            self.clock = clock
        self.stepped = isinstance(self.clock, SteppedClock)
        if not tick_hz > 0:
            raise ValueError(f"tick_hz must be > 0, got {tick_hz}")
        self.tick_s = 1.0 / tick_hz
        self.sysid, self.compid = int(sysid), int(compid)
        # ArduPilot routes between its links by default; PX4 only where MAV_x_FORWARD is set.
        self.forwarding = self.personality.name == "arducopter" if forwarding is None else forwarding
        self._routes: dict[tuple[int, int], Address] = {}
        self._lock = threading.RLock()
        self._rx_cond = threading.Condition(self._lock)
        self._rng = random.Random(seed)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.settimeout(0.1)
        self._targets: list[Address] = list(targets)
        self._peers: list[Address] = list(self._targets)
        self._parsers: dict[Address, mavlink.MAVLink] = {}
        self._mav = mavlink.MAVLink(_Writer(self), srcSystem=self.sysid, srcComponent=self.compid)
        if self.signing_key is not None:
            sg = self._mav.signing
            sg.secret_key = self.signing_key
            sg.link_id = int(link_id)
            sg.sign_outgoing = True
            sg.timestamp = signing_timestamp_now() if signing_timestamp is None else int(signing_timestamp)
        self.params: dict[str, float] = dict(self.personality.params)
        for name, value in (params or {}).items():
            if name not in self.params:
                raise ValueError(f"{self.personality.name} has no parameter {name!r}")
            self.params[name] = float(value)
        # the airframe its autopilot's parameters give, unless a test sets one
        airframe = vehicle_params or airframe_params(self.personality, self.params)
        self.model = MulticopterModel(airframe, start_position_ned_m, start_yaw_rad)
        self.logic = FlightLogic(self.personality, self.model, self.params, notify=self._on_notice)
        lat, lon, alt = home or self.personality.home_lat_lon_alt
        self.home = GeoPoint(lat, lon, alt)
        self._telemetry = TelemetryBuilder(self._mav, self.logic, self.home)
        self._default_hz = dict(self.personality.streams_hz)
        self._interval_s = self._default_intervals()
        self._boot_s = self.clock.now_s()
        self._t_phys = self._boot_s
        self._next_due = {name: self._t_phys for name in self._interval_s}
        self._record_limit = record_limit
        self._received: deque[ReceivedMessage] = deque(maxlen=record_limit)
        self._received_by_type: dict[str, deque[ReceivedMessage]] = {}  # O(1) lookups in long runs
        self._sent: deque[SentMessage] = deque(maxlen=record_limit)
        self._events: deque[AutopilotEvent] = deque(maxlen=record_limit)
        self._delayed: list[tuple[float, int, str, bytes, Address]] = []
        self._delay_seq = 0
        self._loss = {"rx": 0.0, "tx": 0.0}
        self._reorder = {"rx": (0.0, 0.0), "tx": (0.0, 0.0)}
        self._latency_s = {"rx": 0.0, "tx": 0.0}
        self._heartbeat_paused = False
        self._command_losses: dict[int, int] = {}  # command id -> how many more to drop
        self._advance_carry_s = 0.0
        self._running = threading.Event()
        self._threads: list[threading.Thread] = []
        self._handlers: dict[str, Callable[[Any, ReceivedMessage], None]] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
        }

    # ================================================================ lifecycle
    @property
    def address(self) -> Address:
        host, port = self._sock.getsockname()[:2]
        return (str(host), int(port))

    @property
    def port(self) -> int:
        return self.address[1]

    def start(self) -> FakeAutopilot:
        """Start the receive thread (and, on a real-time clock, the tick thread)."""
        if self._running.is_set():
            return self
        self._running.set()
        self._threads = [threading.Thread(target=self._rx_loop, name="fake-ap-rx", daemon=True)]
        if not self.stepped:
            self._threads.append(threading.Thread(target=self._tick_loop, name="fake-ap-tick", daemon=True))
        for t in self._threads:
            t.start()
        log.info("fake %s autopilot on udp %s:%d", self.personality.name, *self.address)
        return self

    def stop(self) -> None:
        self._running.clear()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        self._sock.close()

    def __enter__(self) -> FakeAutopilot:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ================================================================ state access
    @property
    def time_s(self) -> float:
        return self.clock.now_s()

    @property
    def vehicle(self) -> VehicleSnapshot:
        with self._lock:
            return self.model.snapshot()

    @property
    def mode(self) -> str:
        with self._lock:
            return self.logic.mode

    @property
    def armed(self) -> bool:
        with self._lock:
            return self.logic.armed

    @property
    def received(self) -> list[ReceivedMessage]:
        with self._lock:
            return list(self._received)

    def received_of(self, msg_type: str) -> list[ReceivedMessage]:
        with self._lock:
            return list(self._received_by_type.get(msg_type, ()))

    @property
    def sent(self) -> list[SentMessage]:
        with self._lock:
            return list(self._sent)

    @property
    def events(self) -> list[AutopilotEvent]:
        with self._lock:
            return list(self._events)

    def clear_records(self) -> None:
        with self._lock:
            self._received.clear()
            self._received_by_type.clear()
            self._sent.clear()
            self._events.clear()

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float = 5.0, poll_s: float = 0.01) -> bool:
        """Poll ``predicate`` for up to ``timeout_s`` wall seconds; True once it holds."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(poll_s)
        return predicate()

    def wait_received(
        self,
        msg_type: str,
        count: int = 1,
        timeout_s: float = 5.0,
        where: Callable[[ReceivedMessage], bool] | None = None,
    ) -> list[ReceivedMessage]:
        """Wait (wall time) until ``count`` matching messages have been received; returns them all.
        Raises TimeoutError with what did arrive otherwise."""

        def matching() -> list[ReceivedMessage]:
            return [m for m in self._received_by_type.get(msg_type, ()) if where is None or where(m)]

        deadline = time.monotonic() + timeout_s
        with self._rx_cond:  # woken by the receive thread on every message
            while len(found := matching()) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    seen = sorted({m.msg_type for m in self._received})
                    raise TimeoutError(
                        f"{len(found)}/{count} {msg_type} within {timeout_s} s; got types {seen}"
                    )
                self._rx_cond.wait(left)
            return found

    def setpoint_problems(
        self,
        max_horizontal_m_s: float = math.inf,
        max_vertical_m_s: float = math.inf,
        max_yaw_rate_rad_s: float = math.inf,
    ) -> list[str]:
        """Every received SET_POSITION_TARGET_LOCAL_NED with a non-finite value in a field its
        type_mask uses, or a velocity / yaw rate beyond the given limits (empty list = all good)."""
        problems = []
        for r in self.received_of("SET_POSITION_TARGET_LOCAL_NED"):
            f, mask = r.fields, int(r.fields["type_mask"])
            used = [
                n
                for bit, n in enumerate(("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz"))
                if not mask >> bit & 1
            ]
            used += [n for bit, n in ((10, "yaw"), (11, "yaw_rate")) if not mask >> bit & 1]
            bad = [n for n in used if not math.isfinite(float(f[n]))]
            if bad:
                problems.append(f"t={r.time_s:.2f} non-finite {bad}")
                continue
            vh = math.hypot(float(f["vx"]), float(f["vy"])) if "vx" in used and "vy" in used else 0.0
            vz = abs(float(f["vz"])) if "vz" in used else 0.0
            rate = abs(float(f["yaw_rate"])) if "yaw_rate" in used else 0.0
            if vh > max_horizontal_m_s or vz > max_vertical_m_s or rate > max_yaw_rate_rad_s:
                problems.append(
                    f"t={r.time_s:.2f} over limit: v_xy {vh:.2f} v_z {vz:.2f} yaw_rate {rate:.2f}"
                )
        return problems

    # ================================================================ test helpers
    def set_mode(self, mode: str) -> bool:
        """Switch mode as if commanded (same rules as DO_SET_MODE): e.g. a pilot taking over."""
        with self._lock:
            result, reason = self.logic.set_mode(self.personality.canonical(mode), self.time_s)
            self._event("mode", f"helper set_mode {mode}: result {result} {reason}".strip())
            return result == ACCEPTED

    def arm(self, force: bool = False) -> bool:
        with self._lock:
            return self.logic.arm(self.time_s, force)[0] == ACCEPTED

    def disarm(self, force: bool = False) -> bool:
        with self._lock:
            return self.logic.disarm(self.time_s, force)[0] == ACCEPTED

    def takeoff(self, altitude_m: float, teleport: bool = False) -> bool:
        """Take off to ``altitude_m`` above home (rules as MAV_CMD_NAV_TAKEOFF). ``teleport`` puts an
        armed vehicle at that height, hovering, at once (the hold mode's rules still apply)."""
        with self._lock:
            if teleport:
                if not self.logic.armed or not math.isfinite(altitude_m) or altitude_m <= 0:
                    return False
                x, y, _ = self.model.pos
                self.model.teleport((float(x), float(y), -altitude_m))
                if self.logic.mode == self.personality.takeoff_mode:
                    self.logic.enter_mode(self.personality.hold_mode, self.time_s)
                self.logic.hold_here()
                return True
            param7 = altitude_m if self.logic.is_arducopter else altitude_m + self.home.alt_amsl_m
            return self.logic.takeoff(param7, self.time_s, self.home.alt_amsl_m)[0] == ACCEPTED

    def teleport(self, position_ned_m: tuple[float, float, float], yaw_rad: float | None = None) -> None:
        with self._lock:
            self.model.teleport(position_ned_m, yaw_rad)
            if self.logic.task == "hold":
                self.logic.hold_here()

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            if name not in self.params:
                raise KeyError(f"{self.personality.name} has no parameter {name!r}")
            self.params[name] = float(value)

    def set_stream_rate(self, msg_type: str, hz: float) -> None:
        """Stream ``msg_type`` at ``hz`` (0 = off) as if configured on the vehicle (e.g. a sensor
        failing: ``set_stream_rate("DISTANCE_SENSOR", 0)``)."""
        with self._lock:
            if msg_type not in self._interval_s:
                raise KeyError(f"{msg_type} is not a stream of the fake")
            self._interval_s[msg_type] = max(1.0 / hz, self.tick_s) if hz > 0 else 0.0
            self._next_due[msg_type] = self.clock.now_s()
            self._event("fault", f"stream {msg_type} at {hz} Hz")

    def set_position_estimate(self, ok: bool) -> None:
        """Lose (False) or regain the position estimate: modes that need one are then refused, and
        about 1 s later an armed vehicle fails safe (ArduCopter: EKF failsafe, FS_EKF_ACTION = LAND;
        PX4: OFFBOARD falls back to COM_OBL_RC_ACT, other position modes descend)."""
        with self._lock:
            self.logic.set_position_ok(ok, self.time_s)
            self._event("fault", f"position estimate {'ok' if ok else 'lost'}")

    def inject_loss(self, probability: float, direction: str = "both") -> None:
        """Drop each packet with ``probability`` (``direction`` rx, tx or both; 1.0 = link down)."""
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"loss probability must be in [0, 1], got {probability}")
        with self._lock:
            for d in self._directions(direction):
                self._loss[d] = probability
            self._event("fault", f"loss {probability} {direction}")

    def inject_reorder(self, probability: float, delay_s: float = 0.2, direction: str = "both") -> None:
        """Hold each packet back by ``delay_s`` with ``probability`` so later packets overtake it."""
        if not 0.0 <= probability <= 1.0 or not delay_s >= 0:
            raise ValueError(f"bad reorder settings p={probability} delay={delay_s}")
        with self._lock:
            for d in self._directions(direction):
                self._reorder[d] = (probability, delay_s)
            self._event("fault", f"reorder p={probability} delay={delay_s} {direction}")

    def inject_latency(self, delay_s: float, direction: str = "both") -> None:
        """Delay every packet by ``delay_s`` (order kept)."""
        if not delay_s >= 0:
            raise ValueError(f"latency must be >= 0, got {delay_s}")
        with self._lock:
            for d in self._directions(direction):
                self._latency_s[d] = delay_s
            self._event("fault", f"latency {delay_s} {direction}")

    def inject_command_loss(self, command: int, count: int = 1) -> None:
        """Lose the next ``count`` received COMMAND_LONG/COMMAND_INT with this command id on the way in
        (a lost uplink packet: not recorded in ``received``, not acknowledged)."""
        if count < 0:
            raise ValueError(f"count must be >= 0, got {count}")
        with self._lock:
            self._command_losses[int(command)] = count
            self._event("fault", f"lose the next {count} command {command}")

    def reboot(self) -> None:
        """What a restarted autopilot shows on the link: ``time_boot_ms`` starts again at 0 and every
        stream is back at its default rate (intervals set by SET_MESSAGE_INTERVAL are not persisted).
        The vehicle's motion, mode and arming are kept."""
        with self._lock:
            now = self.clock.now_s()
            self._boot_s = now
            self._interval_s = self._default_intervals()
            self._next_due = {name: now for name in self._interval_s}
            self._event("fault", "reboot")

    def _default_intervals(self) -> dict[str, float]:
        """Seconds between messages of each stream at the personality's default rates (0 = off)."""
        return {name: _interval_of(hz) for name, hz in self._default_hz.items()}

    def clear_faults(self) -> None:
        with self._lock:
            self._command_losses = {}
            self._loss = {"rx": 0.0, "tx": 0.0}
            self._reorder = {"rx": (0.0, 0.0), "tx": (0.0, 0.0)}
            self._latency_s = {"rx": 0.0, "tx": 0.0}
            self._heartbeat_paused = False
            self._event("fault", "cleared")

    def pause_heartbeat(self) -> None:
        """Stop sending HEARTBEAT (other telemetry continues) until :meth:`resume_heartbeat`."""
        with self._lock:
            self._heartbeat_paused = True
            self._event("fault", "heartbeat paused")

    def resume_heartbeat(self) -> None:
        with self._lock:
            self._heartbeat_paused = False
            self._event("fault", "heartbeat resumed")

    def send_statustext(self, text: str, severity: int = 6) -> None:
        with self._lock:
            self._send(self._mav.statustext_encode(severity, text.encode()[:50]))

    def advance(self, duration_s: float) -> None:
        """Stepped clock only: run the simulation ``duration_s`` seconds, right now, in whole ticks
        (a remainder shorter than a tick is carried over to the next call)."""
        if not isinstance(self.clock, SteppedClock):
            raise RuntimeError("advance() needs clock='stepped'; a real-time clock moves by itself")
        if not duration_s >= 0:
            raise ValueError(f"cannot advance by {duration_s} s")
        self._advance_carry_s += duration_s
        n = math.floor(self._advance_carry_s / self.tick_s + 1e-9)
        self._advance_carry_s = max(0.0, self._advance_carry_s - n * self.tick_s)
        for _ in range(n):
            self.clock.advance(self.tick_s)
            with self._lock:
                self._step(self.tick_s)

    # ================================================================ simulation
    def _tick_loop(self) -> None:
        sleep = getattr(self.clock, "sleep", None)
        while self._running.is_set():
            now = self.clock.now_s()
            with self._lock:
                if now - self._t_phys > MAX_CATCH_UP_S:
                    log.warning("fake autopilot fell %.1f s behind; skipping ahead", now - self._t_phys)
                    skipped = now - self.tick_s - self._t_phys
                    self._t_phys += skipped
                    # the airframe's own time too: frames are stamped with it, ATTITUDE with the clock
                    self.model.t_s += skipped
                while self._t_phys + self.tick_s <= now:
                    self._step(self.tick_s)
            if sleep is not None:
                sleep(self.tick_s / 2)
            else:
                time.sleep(self.tick_s / 2)

    def _step(self, dt_s: float) -> None:
        t = self._t_phys + dt_s
        self._release_delayed(t)
        guidance = self.logic.tick(t)
        self.model.step(dt_s, guidance, self.logic.speed_limits(), motors_on=self.logic.armed)
        self._t_phys = t
        self._stream(t)

    def _stream(self, t: float) -> None:
        snap = self.model.snapshot()
        boot_ms = self._boot_ms(t)
        for name, interval in self._interval_s.items():
            if interval <= 0 or t + 1e-9 < self._next_due[name]:
                continue
            self._next_due[name] = max(self._next_due[name] + interval, t + interval / 2)
            if name == "HEARTBEAT" and self._heartbeat_paused:
                continue
            msg = self._telemetry.build(name, snap, boot_ms)
            if msg is not None:
                self._send(msg)

    def _boot_ms(self, t: float | None = None) -> int:
        t = self.clock.now_s() if t is None else t
        return max(0, int((t - self._boot_s) * 1000)) & 0xFFFFFFFF

    # ================================================================ transport
    @staticmethod
    def _directions(direction: str) -> tuple[str, ...]:
        if direction not in ("rx", "tx", "both"):
            raise ValueError(f"direction must be rx, tx or both, got {direction!r}")
        return ("rx", "tx") if direction == "both" else (direction,)

    def _delay_for(self, direction: str) -> float | None:
        """None = drop; otherwise seconds to hold the packet back (0 = send now)."""
        if self._loss[direction] and self._rng.random() < self._loss[direction]:
            return None
        delay = self._latency_s[direction]
        p, extra = self._reorder[direction]
        if p and self._rng.random() < p:
            delay += extra
        return delay

    def _hold_back(self, release_s: float, direction: str, data: bytes, addr: Address) -> None:
        self._delay_seq += 1
        heapq.heappush(self._delayed, (release_s, self._delay_seq, direction, data, addr))

    def _release_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, _, direction, data, addr = heapq.heappop(self._delayed)
            if direction == "tx":
                self._sendto(data, addr)
            else:
                self._process(data, addr, now)

    def _send(self, msg: mavlink.MAVLink_message) -> None:
        self._sent.append(SentMessage(self.clock.now_s(), msg.get_type()))
        self._mav.send(msg)

    def _transmit(self, data: bytes) -> None:
        for addr in self._peers:
            self._send_with_faults(data, addr)

    def _send_with_faults(self, data: bytes, addr: Address) -> None:
        delay = self._delay_for("tx")
        if delay is None:
            return
        if delay > 0:
            self._hold_back(self.clock.now_s() + delay, "tx", data, addr)
        else:
            self._sendto(data, addr)

    def _sendto(self, data: bytes, addr: Address) -> None:
        try:
            self._sock.sendto(data, addr)
        except OSError as exc:  # a peer that went away must not stop the vehicle
            log.debug("send to %s failed: %s", addr, exc)

    def _rx_loop(self) -> None:
        while self._running.is_set():
            try:
                data, addr = self._sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                if not self._running.is_set():
                    break
                continue
            with self._lock:
                now = self.clock.now_s()
                delay = self._delay_for("rx")
                if delay is None:
                    continue
                if delay > 0:
                    self._hold_back(now + delay, "rx", data, (addr[0], addr[1]))
                else:
                    self._process(data, (addr[0], addr[1]), now)

    def _process(self, data: bytes, addr: Address, now: float) -> None:
        if addr not in self._peers:
            self._peers.append(addr)
            self._event("peer", f"new peer {addr[0]}:{addr[1]}")
        parser = self._parsers.get(addr)
        if parser is None:
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            if self.signing_key is not None:
                sg = parser.signing
                sg.secret_key = self.signing_key
                sg.allow_unsigned_callback = self._allow_unsigned
                sg.timestamp = self._mav.signing.timestamp  # a new stream may lag ours by 1 minute
            self._parsers[addr] = parser
        try:
            messages = parser.parse_buffer(data) or []
        except mavlink.MAVError as exc:
            log.warning("bad MAVLink data from %s: %s", addr, exc)
            return
        for msg in messages:
            name = msg.get_type()
            if name == "BAD_DATA" or self._command_lost(msg):
                continue
            fields = msg.to_dict()
            fields.pop("mavpackettype", None)
            rec = ReceivedMessage(
                now,
                name,
                msg.get_msgId(),
                fields,
                msg.get_srcSystem(),
                msg.get_srcComponent(),
                addr,
                bool(msg.get_signed()),
            )
            self._received.append(rec)
            self._received_by_type.setdefault(name, deque(maxlen=self._record_limit)).append(rec)
            self._rx_cond.notify_all()
            self._routes[(rec.src_system, rec.src_component)] = addr
            if self.forwarding and len(self._peers) > 1:
                self._route(msg, rec)
            handler = self._handlers.get(name)
            if handler is not None:
                handler(msg, rec)

    @property
    def signing_rejected(self) -> int:
        """Incoming packets dropped for a missing or bad signature."""
        return sum(self.signing_rejected_by_type.values())

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        """pymavlink's callback for an unsigned or badly signed packet while a key is set: only radio
        status passes; anything else is dropped (a BAD_DATA for the parser) and counted."""
        if msg_id in UNSIGNED_ALLOWED_MSG_IDS:
            return True
        name = _message_name(msg_id) or f"#{msg_id}"
        self.signing_rejected_by_type[name] = self.signing_rejected_by_type.get(name, 0) + 1
        self._event("signing", f"rejected unsigned/badly signed {name}")
        return False

    def _command_lost(self, msg: Any) -> bool:
        if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
            return False
        left = self._command_losses.get(msg.command, 0)
        if left <= 0:
            return False
        self._command_losses[msg.command] = left - 1
        self._event("fault", f"lost command {msg.command} {msg.param1}")
        return True

    def _route(self, msg: Any, rec: ReceivedMessage) -> None:
        """Forward like ArduPilot's MAVLink routing (notes §1.7): targeted messages to the link where
        the target was seen, broadcasts to every other link."""
        ts = int(rec.fields.get("target_system", 0))
        tc = int(rec.fields.get("target_component", 0))
        if ts == self.sysid and tc == self.compid:
            return
        if ts == 0:
            links = set(self._peers)
        elif tc == 0:
            links = {a for (sys_id, _), a in self._routes.items() if sys_id == ts}
        else:
            link = self._routes.get((ts, tc))
            links = {link} if link is not None else set()
        buf = bytes(msg.get_msgbuf())
        for addr in links - {rec.peer}:
            self._send_with_faults(buf, addr)

    def _event(self, kind: str, detail: str) -> None:
        self._events.append(AutopilotEvent(self.clock.now_s(), kind, detail))

    def _on_notice(self, severity: int, text: str) -> None:
        self._event("text", text)
        self._send(self._mav.statustext_encode(severity, text.encode()[:50]))

    def _for_me(self, fields: dict[str, Any]) -> bool:
        return fields.get("target_system", 0) in (0, self.sysid) and fields.get("target_component", 0) in (
            0,
            self.compid,
        )

    # ================================================================ message handlers
    def _on_setpoint(self, msg: Any, rec: ReceivedMessage) -> None:
        if not self._for_me(rec.fields):
            self._event("setpoint", "ignored: addressed to another vehicle")
            return
        outcome = self.logic.on_setpoint(rec.fields, rec.time_s)
        self._event("setpoint", outcome)

    def _on_set_mode(self, msg: Any, rec: ReceivedMessage) -> None:
        if rec.fields["target_system"] not in (0, self.sysid):
            return
        cm = int(rec.fields["custom_mode"])
        base = float(rec.fields["base_mode"])
        if self.logic.is_arducopter:
            result, reason = self._do_set_mode(base, float(cm), 0.0, rec.time_s, rec.src_component)
        else:
            result, reason = self._do_set_mode(
                base, float((cm >> 16) & 0xFF), float((cm >> 24) & 0xFF), rec.time_s, rec.src_component
            )
        self._event("mode", f"SET_MODE {cm}: result {result} {reason}".strip())
        if self.logic.is_arducopter:  # ArduPilot acknowledges SET_MODE with command = 11
            self._ack(11, result, rec)

    def _command_for_me(self, fields: dict[str, Any]) -> bool:
        """PX4 takes a command only for its own system id (MavlinkReceiver::evaluate_target_ok):
        a broadcast one (target system 0) is dropped unanswered, but for the capability and
        protocol-version requests. ArduPilot takes broadcasts."""
        if not self.logic.is_arducopter and int(fields["command"]) not in PX4_BROADCAST_COMMANDS:
            return fields.get("target_system") == self.sysid and self._for_me(fields)
        return self._for_me(fields)

    def _on_command_long(self, msg: Any, rec: ReceivedMessage) -> None:
        f = rec.fields
        if not self._command_for_me(f):
            return
        params = [float(f[f"param{i}"]) for i in range(1, 8)]
        self._command(int(f["command"]), params, rec)

    def _on_command_int(self, msg: Any, rec: ReceivedMessage) -> None:
        f = rec.fields
        if not self._command_for_me(f):
            return
        params = [float(f[f"param{i}"]) for i in range(1, 5)] + [float(f["x"]), float(f["y"]), float(f["z"])]
        self._command(int(f["command"]), params, rec)

    def _ack(self, command: int, result: int, rec: ReceivedMessage) -> None:
        self._send(
            self._mav.command_ack_encode(
                command, result, 0, 0, target_system=rec.src_system, target_component=rec.src_component
            )
        )

    def _command(self, command: int, p: list[float], rec: ReceivedMessage) -> None:
        now = rec.time_s
        follow_up: mavlink.MAVLink_message | None = None
        lg = self.logic
        if command == 176:  # DO_SET_MODE
            result, reason = self._do_set_mode(p[0], p[1], p[2], now, rec.src_component)
        elif command == 400:  # COMPONENT_ARM_DISARM
            force = p[1] == FORCE_MAGIC
            if p[0] == 1.0:
                result, reason = lg.arm(now, force)
            elif p[0] == 0.0:
                result, reason = lg.disarm(now, force)
            else:
                result, reason = DENIED, f"bad arm param {p[0]}"
        elif command == 22:  # NAV_TAKEOFF
            result, reason = lg.takeoff(p[6], now, self.home.alt_amsl_m)
        elif command == 21:  # NAV_LAND
            result, reason = lg.set_mode(self.personality.land_mode, now)
        elif command == 20:  # NAV_RETURN_TO_LAUNCH
            result, reason = lg.set_mode(self.personality.rtl_mode, now)
        elif command in (512, 520, 410):  # REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION
            msg_id = int(p[0]) if command == 512 and math.isfinite(p[0]) else (148 if command == 520 else 242)
            name = _message_name(msg_id)
            follow_up = self._telemetry.build(name, self.model.snapshot(), self._boot_ms()) if name else None
            if follow_up is not None:
                result, reason = ACCEPTED, ""
            elif name in self._telemetry.names:  # a message it knows, with nothing to send (no sensor)
                # ArduPilot queues it (send_message) and sends nothing; PX4's stream has no data
                result, reason = (ACCEPTED, "") if lg.is_arducopter else (DENIED, f"no data for {msg_id}")
            elif lg.is_arducopter:  # GCS_MAVLINK::handle_command_request_message
                self._no_ap_message(msg_id)
                result, reason = FAILED, f"cannot send {msg_id}"
            else:
                result, reason = UNSUPPORTED, f"cannot send {msg_id}"
        elif command == 511:  # SET_MESSAGE_INTERVAL
            result, reason = self._set_interval(p[0], p[1], now)
        elif command == 510:  # GET_MESSAGE_INTERVAL
            name = _message_name(int(p[0])) if math.isfinite(p[0]) else None
            if name in self._interval_s:
                interval = self._interval_s[name]
                follow_up = self._mav.message_interval_encode(
                    int(p[0]), round(interval * 1e6) if interval else -1
                )
                result, reason = ACCEPTED, ""
            else:
                result, reason = UNSUPPORTED, "not streamed"
        else:
            result, reason = UNSUPPORTED, "command not modelled"
        self._event("command", f"{command} {p} -> {result} {reason}".strip())
        self._ack(command, result, rec)
        if follow_up is not None:
            self._send(follow_up)

    def _do_set_mode(
        self, base: float, main: float, sub: float, now: float, requester_compid: int
    ) -> tuple[int, str]:
        """DO_SET_MODE and SET_MODE. ArduPilot (_set_mode_common): without the custom-mode bit
        DENIED; an unknown mode number or a refused change FAILED (+ "No such mode"). PX4 says
        why it refused only to QGC (component 190)."""
        mode = self.personality.decode_set_mode(base, main, sub)
        if mode:
            return self.logic.set_mode(mode, now, tell=requester_compid == QGC_COMPID)
        if not self.logic.is_arducopter:
            return UNSUPPORTED, f"unknown mode {(base, main, sub)}"
        if not (int(base) if math.isfinite(base) else 0) & 1:
            return DENIED, f"base mode {base} without the custom-mode flag"
        number = int(main) if math.isfinite(main) else 0
        self._on_notice(SEVERITY_WARNING, f"No such mode {number}")
        return FAILED, f"unknown mode {number}"

    def _no_ap_message(self, msg_id: int) -> None:
        self._on_notice(SEVERITY_INFO, f"No ap_message for mavlink id ({msg_id})")

    def _set_interval(self, msg_id_f: float, interval_us: float, now: float) -> tuple[int, str]:
        name = _message_name(int(msg_id_f)) if math.isfinite(msg_id_f) else None
        if name is None or name not in self._telemetry.names:
            if not self.logic.is_arducopter:
                return UNSUPPORTED, f"cannot stream message {msg_id_f}"
            # GCS_MAVLINK::set_message_interval: FAILED, and a STATUSTEXT unless asking for the default
            if interval_us != 0 and math.isfinite(msg_id_f):
                self._no_ap_message(int(msg_id_f))
            return FAILED, f"cannot stream message {msg_id_f}"
        if not math.isfinite(interval_us) or interval_us < -1:
            return DENIED, f"bad interval {interval_us}"
        if interval_us == -1:
            interval = 0.0
        elif interval_us == 0:
            interval = _interval_of(self._default_hz.get(name, 0.0))
        else:
            interval = max(interval_us / 1e6, self.tick_s)
        self._interval_s[name] = interval
        self._next_due[name] = now
        return ACCEPTED, ""

    def _param_value_by_index(self, index: int) -> mavlink.MAVLink_message | None:
        names = list(self.params)
        if not 0 <= index < len(names):
            return None
        return self._param_value(names[index])

    def _param_type(self, name: str) -> int:
        return self.personality.param_types.get(name, PARAM_TYPE_REAL32)

    def _bytewise(self, name: str) -> bool:
        """PX4 puts INT32 parameters' bytes in the float field (PARAM_ENCODE_BYTEWISE); ArduPilot
        sends the value cast to float (C_CAST)."""
        return not self.logic.is_arducopter and self._param_type(name) == PARAM_TYPE_INT32

    def _param_value(self, name: str) -> mavlink.MAVLink_message:
        names = list(self.params)
        value = self.params[name]
        if self._bytewise(name):
            value = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return self._mav.param_value_encode(
            name.encode(), value, self._param_type(name), len(names), names.index(name)
        )

    def _on_param_request_list(self, msg: Any, rec: ReceivedMessage) -> None:
        if self._for_me(rec.fields):
            for name in self.params:
                self._send(self._param_value(name))

    def _on_param_request_read(self, msg: Any, rec: ReceivedMessage) -> None:
        if not self._for_me(rec.fields):
            return
        name = str(rec.fields["param_id"])
        index = int(rec.fields["param_index"])
        reply = (
            self._param_value(name)
            if name in self.params and index < 0
            else self._param_value_by_index(index)
        )
        if reply is not None:
            self._send(reply)

    def _on_param_set(self, msg: Any, rec: ReceivedMessage) -> None:
        if not self._for_me(rec.fields):
            return
        name, value = str(rec.fields["param_id"]), float(rec.fields["param_value"])
        if name in self.params and self._bytewise(name):
            value = float(struct.unpack("<i", struct.pack("<f", value))[0])
        if name in self.params and math.isfinite(value):
            self.params[name] = value
            self._event("param", f"{name} = {value}")
            self._send(self._param_value(name))

    def _on_timesync(self, msg: Any, rec: ReceivedMessage) -> None:
        if int(rec.fields["tc1"]) == 0:
            now_ns = int(self.clock.now_s() * 1e9)
            self._send(self._mav.timesync_encode(now_ns, int(rec.fields["ts1"])))

    def _on_ping(self, msg: Any, rec: ReceivedMessage) -> None:
        f = rec.fields
        if f["target_system"] == 0 and f["target_component"] == 0:  # a request, not someone's reply
            self._send(self._mav.ping_encode(f["time_usec"], f["seq"], rec.src_system, rec.src_component))


def _message_name(msg_id: int) -> str | None:
    cls = mavlink.mavlink_map.get(msg_id)
    return str(cls.msgname) if cls is not None else None
