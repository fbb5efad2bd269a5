"""pymavlink backend: heartbeats as an onboard computer, telemetry, mode requests, body-frame setpoints."""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from pymavlink import mavutil

import companion.link  # noqa: F401  (selects MAVLink 2 in mavutil)
from companion.clock import Clock, MonotonicClock
from companion.link.base import AttitudeHistory, AttitudeSample, LinkError, Telemetry
from companion.security import SigningSetup
from companion.tlog import TlogWriter

log = logging.getLogger(__name__)
mavlink = mavutil.mavlink

FRAME_BODY_NED = 8
MASK_VELOCITY_YAW_RATE = 1479
COMPANION_HEARTBEAT_S = 1.0
# A requested stream silent this long (or 3 of its periods, if longer) since its last message and
# since the last request is asked for again: the request may have been lost, or the vehicle
# rebooted and forgot it (rates are not persisted).
STREAM_SILENT_S = 2.0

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


def open_connection(url: str, baud: int, sysid: int, compid: int) -> Any:
    try:
        return mavutil.mavlink_connection(
            url, baud=baud, source_system=sysid, source_component=compid, autoreconnect=url.startswith("tcp")
        )
    except Exception as exc:
        raise LinkError(f"cannot open MAVLink connection {url!r}: {exc}") from exc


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
        # ATTITUDE fast for frame-time alignment, LOCAL_POSITION_NED for velocity, GLOBAL_POSITION_INT
        # for height above home, HOME_POSITION (slow) for home's local z
        self.stream_rates_hz = (
            stream_rates_hz if stream_rates_hz is not None else {30: 50.0, 32: 20.0, 33: 10.0, 242: 0.2}
        )
        self._home_down_m = 0.0  # home's local z; 0 (the local origin) until HOME_POSITION comes
        self._boot_offset_s: float | None = None  # our clock minus the vehicle's time_boot
        self._offset_outliers = 0
        # per requested message id: last received from the vehicle (or asked for), last asked for,
        # re-requests since it was last seen
        self._stream_seen_s: dict[int, float] = {}
        self._stream_asked_s: dict[int, float] = {}
        self._stream_retries: dict[int, int] = {}
        self._vehicle_rebooted = False  # set by vehicle_time_s: re-request every stream

    # -- setup -------------------------------------------------------------------------------------
    def start(self) -> None:
        self._conn = open_connection(self.url, self.baud, self.sysid, self.compid)
        if self.signing is not None:
            self.signing.apply_to_connection(self._conn)
        self.sender = self.make_sender(self.compid)
        hb_thread = threading.Thread(target=self._heartbeat_loop, name="mav-heartbeat", daemon=True)
        hb_thread.start()
        self._threads.append(hb_thread)
        self._wait_vehicle()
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

    def _wait_vehicle(self) -> None:
        deadline = self.clock.now_s() + self.wait_heartbeat_s
        while self.clock.now_s() < deadline and not self._stop.is_set():
            msg = self._conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if msg is None:
                continue
            if self.tlog is not None:
                self.tlog.write(msg)
            if self._conn.probably_vehicle_heartbeat(msg):
                self.target_system = msg.get_srcSystem()
                self.target_component = msg.get_srcComponent()
                self._on_heartbeat(msg)
                return
        raise LinkError(f"no vehicle heartbeat on {self.url} within {self.wait_heartbeat_s:.1f} s")

    def _request_streams(self) -> None:
        now = self.clock.now_s()
        for msg_id, hz in self.stream_rates_hz.items():
            self._request_stream(msg_id, hz, now)
            self._stream_seen_s.setdefault(msg_id, now)  # the first silence is counted from the request
            self._stream_retries.setdefault(msg_id, 0)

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

    def _check_streams(self, now: float) -> None:
        """Re-request every stream after a reboot, and any requested stream that went silent.

        No COMMAND_ACK is awaited: it names no message id, and an accepted request proves nothing
        once the vehicle reboots; the stream itself arriving is what counts.
        """
        if self._vehicle_rebooted:
            self._vehicle_rebooted = False
            log.warning("vehicle restarted: requesting the telemetry streams again")
            self._request_streams()
            return
        for msg_id, hz in self.stream_rates_hz.items():
            silent_s = now - self._stream_seen_s[msg_id]
            since_asked_s = now - self._stream_asked_s[msg_id]
            if min(silent_s, since_asked_s) < max(STREAM_SILENT_S, 3.0 / hz):
                continue
            retries = self._stream_retries[msg_id] = self._stream_retries[msg_id] + 1
            # warn once per outage; a message the vehicle cannot send yet (HOME_POSITION before a
            # home is set) must not flood the log
            log.log(
                logging.WARNING if retries == 1 else logging.DEBUG,
                "no %s from the vehicle for %.1f s: requesting it again at %g Hz (try %d)",
                mavlink.mavlink_map[msg_id].msgname,
                silent_s,
                hz,
                retries,
            )
            self._request_stream(msg_id, hz, now)

    def _on_stream_message(self, msg_id: int, now: float) -> None:
        if self._stream_retries[msg_id]:
            log.info(
                "%s arriving after %d re-request(s)",
                mavlink.mavlink_map[msg_id].msgname,
                self._stream_retries[msg_id],
            )
            self._stream_retries[msg_id] = 0
        self._stream_seen_s[msg_id] = now

    def vehicle_time_s(self, time_boot_ms: int, now_s: float) -> float:
        """Our clock at the vehicle's ``time_boot_ms``: receive time minus the smallest delay seen.

        The offset is the running minimum of (receive time - vehicle time), which removes link and
        scheduling delay; a vehicle reboot (time going back by seconds) restarts it.
        """
        diff = now_s - time_boot_ms / 1000.0
        if self._boot_offset_s is None or diff < self._boot_offset_s:
            self._boot_offset_s = diff
            self._offset_outliers = 0
        elif diff - self._boot_offset_s > 1.0:
            self._offset_outliers += 1
            if self._offset_outliers >= 5:
                log.warning("vehicle clock jumped (reboot?): re-syncing")
                self._boot_offset_s = diff
                self._offset_outliers = 0
                self._vehicle_rebooted = True  # a rebooted vehicle is back at its default rates
        return min(now_s, time_boot_ms / 1000.0 + self._boot_offset_s)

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
            self._stop.wait(COMPANION_HEARTBEAT_S / getattr(self.clock, "speed", 1.0))

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.1)
            except OSError as exc:
                log.warning("receive failed: %s", exc)
                self._stop.wait(0.1)
                continue
            if msg is not None and msg.get_type() != "BAD_DATA":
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

    def _dispatch(self, msg: Any) -> None:
        kind = msg.get_type()
        from_vehicle = msg.get_srcSystem() == self.target_system and (
            msg.get_srcComponent() == self.target_component
        )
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
                self._home_down_m = msg.z
        assert self.sender is not None
        for handler in self.handlers:
            handler(msg, self.sender)

    # -- telemetry ---------------------------------------------------------------------------------
    def _on_heartbeat(self, hb: Any) -> None:
        autopilot = decode_autopilot(hb) if self.forced_autopilot == "auto" else self.forced_autopilot
        now = self.clock.now_s()
        mode = mavutil.mode_string_v10(hb)
        armed = bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        with self._state_lock:
            if self._telemetry is None:
                self._telemetry = Telemetry(heartbeat_t_s=now, autopilot=autopilot, mode=mode, armed=armed)
            else:
                self._telemetry = replace(
                    self._telemetry, heartbeat_t_s=now, autopilot=autopilot, mode=mode, armed=armed
                )

    def _update(self, **values: Any) -> None:
        with self._state_lock:
            if self._telemetry is not None:
                self._telemetry = replace(self._telemetry, **values)

    def _on_attitude(self, msg: Any) -> None:
        now = self.vehicle_time_s(msg.time_boot_ms, self.clock.now_s())
        self.attitude.add(AttitudeSample(now, msg.roll, msg.pitch, msg.yaw))
        self._update(
            roll_rad=msg.roll,
            pitch_rad=msg.pitch,
            yaw_rad=msg.yaw,
            yaw_rate_rad_s=msg.yawspeed,
            attitude_t_s=now,
        )

    def _on_local_position(self, msg: Any) -> None:
        self._update(
            north_m=msg.x,
            east_m=msg.y,
            down_m=msg.z,
            vn_m_s=msg.vx,
            ve_m_s=msg.vy,
            vd_m_s=msg.vz,
            position_t_s=self.vehicle_time_s(msg.time_boot_ms, self.clock.now_s()),
            local_height_m=self._home_down_m - msg.z,
            local_height_t_s=self.clock.now_s(),
        )

    def _on_distance_sensor(self, msg: Any) -> None:
        if msg.orientation != mavlink.MAV_SENSOR_ROTATION_PITCH_270:
            return  # forward or sideways obstacle sensors say nothing about the height
        now = self.clock.now_s()
        d = msg.current_distance
        with self._state_lock:
            tel = self._telemetry
            if tel is None:
                return
            if d > 0 and msg.min_distance <= d <= msg.max_distance:
                # the slant range along the tilted body z axis, made vertical
                height = d / 100.0 * math.cos(tel.roll_rad) * math.cos(tel.pitch_rad)
            else:
                height = math.nan  # out of range: the next source is used, not the last reading
            self._telemetry = replace(tel, rangefinder_height_m=height, rangefinder_t_s=now)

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
        t_ms = int(self.clock.now_s() * 1000) & 0xFFFFFFFF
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
        # custom mode flag, then PX4 main mode OFFBOARD (6) or ArduCopter GUIDED (4)
        params = (1.0, 6.0, 0.0) if autopilot == "px4" else (1.0, 4.0, 0.0)
        self.sender.send(
            "command_long_send",
            self.target_system,
            self.target_component,
            mavlink.MAV_CMD_DO_SET_MODE,
            0,
            *params,
            0.0,
            0.0,
            0.0,
            0.0,
        )

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        if self._conn is not None:
            self._conn.close()
