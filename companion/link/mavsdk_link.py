"""MAVSDK 4.x backend (``pip install mavsdk``): velocity-body setpoints and telemetry callbacks.

MAVSDK speaks to the vehicle itself, so this backend carries no camera component on the vehicle link;
the camera component still runs on ``mavlink.operator_url``. ``url`` is a MAVSDK connection URL
(``udpin://127.0.0.1:14550``); pymavlink-style ``udpin:HOST:PORT`` is converted.

Setpoints and mode requests go out as raw messages (MAVSDK's MavlinkDirect plugin), the same
SET_POSITION_TARGET_LOCAL_NED and DO_SET_MODE as the pymavlink backend sends. Not through its
Offboard plugin: that re-sends the last setpoint at 20 Hz on its own, so when the daemon stops
commanding (operator STOP, give-up, a hung streamer) the autopilot's setpoint timeout and offboard
failsafe never fire, and its ``start()`` refuses unless a setpoint was set first.

The mode, arming and liveness come from the autopilot's HEARTBEAT itself, decoded as the pymavlink
backend does: MAVSDK's flight-mode names fold several ArduCopter modes into one (LOITER and BRAKE
both "HOLD", CIRCLE and SPORT "UNKNOWN"), so a pilot's switch between two of them while the daemon
engaged went unseen and the daemon took the vehicle from the pilot. The telemetry streams are asked
for (SET_MESSAGE_INTERVAL, as the pymavlink backend does, again when one falls silent): an ArduCopter
port with its SRn rates at 0, the stock setting, sends none unasked.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from dataclasses import replace
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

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
from companion.link.pymavlink_link import (
    DEFAULT_STREAM_RATES_HZ,
    ESTIMATE_RATE_HZ,
    STREAM_SILENT_S,
    heartbeat_mode,
    refuse_port_in_use,
    stream_retry_wait_s,
)

log = logging.getLogger(__name__)

AUTOPILOT_COMPID = 1  # MAV_COMP_ID_AUTOPILOT1
SYSTEM_POLL_S = 0.1
AUTOPILOT_IDENTIFY_S = 3.0  # MAVSDK reports a new system's autopilot as GENERIC until it knows it
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_MODE_FLAG_SAFETY_ARMED = 128
# The streams read, at the pymavlink backend's rates: ATTITUDE, LOCAL_POSITION_NED,
# GLOBAL_POSITION_INT, HOME_POSITION
STREAM_RATES_HZ = {msg_id: DEFAULT_STREAM_RATES_HZ[msg_id] for msg_id in (30, 32, 33, 242)}


def mavsdk_url(url: str, baud: int = 921600) -> str:
    """``udpin:127.0.0.1:14550`` -> ``udpin://127.0.0.1:14550``; a serial device (any path, as
    pymavlink takes: only ``/dev/...`` had been given its baud, and MAVSDK refused the rest) ->
    ``serial://DEVICE:baud``. MAVSDK's URL parser refuses a ``:`` in the device
    (``/dev/serial/by-path/...-usb-0:1:1.0``): such a link is named by the device it links to."""
    if "://" in url:
        return url
    scheme, sep, rest = url.partition(":")
    if sep and scheme in ("udpin", "udpout", "tcp", "tcpin", "tcpout", "udp"):
        scheme = {"udp": "udpin", "tcp": "tcpout"}.get(scheme, scheme)
        return f"{scheme}://{rest}"
    device = os.path.realpath(url) if ":" in url else url
    if ":" in device:
        raise LinkError(f"mavlink.url: MAVSDK cannot open a serial device with ':' in its name: {url!r}")
    return f"serial://{device}:{baud}"


def _json_float(value: Any) -> float:
    """A MavlinkDirect JSON number: its NaN comes as null. One NaN velocity had dropped the whole
    LOCAL_POSITION_NED (its position too); each field is now taken for what it is, as pymavlink
    gives it, and the telemetry's checks refuse the non-finite ones."""
    return math.nan if value is None else float(value)


class MavsdkLink:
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
    ) -> None:
        self.url = mavsdk_url(url, baud)
        self.sysid = sysid
        self.compid = compid
        self.forced_autopilot = autopilot
        self.wait_heartbeat_s = wait_heartbeat_s
        self.clock = clock or MonotonicClock()
        self.attitude = AttitudeHistory()
        self._lock = threading.Lock()
        self._telemetry: Telemetry | None = None
        self._mavsdk: Any = None
        self._system: Any = None
        self._direct: Any = None  # MavlinkDirect: raw messages to the vehicle
        self._message_cls: Any = None
        # the vehicle's time_boot_ms on our clock, and the newest of each timed message taken
        self._vehicle_clock = VehicleClock()
        self._sample_order = SampleOrder()
        self._estimate_copies = EstimateReportCopies()
        self._unreadable: set[str] = set()  # message kinds already warned of
        self.setpoints_sent = 0
        self.vehicle_type: Any = None  # mavsdk.Vehicle of the bound system
        self._mode_refusals = 0
        self._streams_asked_s = -math.inf
        self._stream_retries = 0  # requests of the streams since they last all flowed
        self._silent_streams: set[str] = set()  # of the ones checked, silent at the last heartbeat
        self._estimate_asked_s = -math.inf  # the estimator report's last request, and retries since
        self._estimate_retries = 0
        self._home_down_m = 0.0  # home's local z; 0 (the local origin) until HOME_POSITION comes

    def start(self) -> None:
        try:
            from mavsdk import Autopilot, ComponentType, Configuration, ConnectionResult, Mavsdk, Vehicle
            from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage
        except ImportError as exc:
            raise LinkError(
                "mavlink.backend 'mavsdk' needs the mavsdk 4.x package (pip install mavsdk)"
            ) from exc
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        cfg.system_id = self.sysid
        cfg.component_id = self.compid  # MAVSDK 4.x would otherwise use 195
        if self.url.startswith("serial://"):  # serial://DEVICE[:BAUD]
            device = self.url[len("serial://") :].rsplit(":", 1)[0]
            wait_for_device(device, self.wait_heartbeat_s, self.clock)
        if self.url.startswith(("udpin://", "udp://")):
            # MAVSDK binds with port sharing: a second daemon took the vehicle's packets silently
            refuse_port_in_use(self.url.partition("://")[2])
        self._mavsdk = Mavsdk(cfg)
        result = self._mavsdk.add_any_connection(self.url)
        if result != ConnectionResult.SUCCESS:
            # a bad URL or a missing serial device: said now, not as "no heartbeat" 30 s later
            self._mavsdk.destroy()
            self._mavsdk = None
            raise LinkError(f"MAVSDK cannot open {self.url!r}: {getattr(result, 'name', result)}")
        log.info("mavsdk connection %s: %s", self.url, result)
        system = self._wait_system(Autopilot)
        self._system = system
        if self.forced_autopilot != "auto":
            autopilot = self.forced_autopilot
        else:
            kind = system.autopilot_type()
            autopilot = {Autopilot.PX4: "px4", Autopilot.ARDUPILOT: "ardupilot"}.get(kind, "unknown")
        self.vehicle_type = system.vehicle_type()
        multirotor = self.vehicle_type == Vehicle.MULTICOPTER
        now = self.clock.now_s()
        self._telemetry = Telemetry(
            heartbeat_t_s=now, autopilot=autopilot, mode="UNKNOWN", armed=False, multirotor=multirotor
        )
        self._message_cls = MavlinkMessage
        self._direct = MavlinkDirect(system)
        # The heartbeat itself stamps liveness (MAVSDK's is_connected() stays true for its own ~3 s
        # timeout: too late for heartbeat_timeout_s).
        self._direct.subscribe_message("HEARTBEAT", lambda msg, _ud: self._on_heartbeat(msg))
        # the answer to our mode request and the vehicle's STATUSTEXT (its reason); and attitude and
        # positions as raw messages: MAVSDK's telemetry plugin takes them from any component of the
        # system (a gimbal's attitude, a second one's altitude flipping the height 10 / 50 m), keeps
        # late copies over newer samples, stamps them on receipt, and its local height is not above home
        for name in (
            "ATTITUDE",
            "COMMAND_ACK",
            "STATUSTEXT",
            "LOCAL_POSITION_NED",
            "GLOBAL_POSITION_INT",
            "HOME_POSITION",
            "EKF_STATUS_REPORT",
            "ESTIMATOR_STATUS",
        ):
            self._direct.subscribe_message(name, lambda msg, _ud: self._on_vehicle_message(msg))
        self._request_streams()

    def _wait_system(self, autopilot_enum: Any) -> Any:
        """The configured vehicle: system ``sysid`` with an ArduPilot or PX4 autopilot at compid 1.

        ``first_autopilot`` takes whichever autopilot MAVSDK discovers first, whatever its system
        id: another drone on the network would get our setpoints. Every other system is warned
        about once and released.
        """
        supported = (autopilot_enum.PX4, autopilot_enum.ARDUPILOT)
        warned: set[int] = set()
        started = time.monotonic()
        deadline = started + self.wait_heartbeat_s
        while True:
            chosen = None
            for system in self._mavsdk.get_systems():
                sysid = system.get_system_id()
                ours = (
                    sysid == self.sysid
                    and system.has_autopilot()
                    and AUTOPILOT_COMPID in system.component_ids()
                    and system.autopilot_type() in supported
                )
                if ours and chosen is None:
                    chosen = system
                    continue
                # our system id, its autopilot not yet identified (GENERIC until its heartbeat is
                # read): not a stranger for the first seconds; one that stays so is warned about
                undecided = (
                    sysid == self.sysid
                    and system.autopilot_type() in (autopilot_enum.UNKNOWN, autopilot_enum.GENERIC)
                    and time.monotonic() - started < AUTOPILOT_IDENTIFY_S
                )
                if sysid not in warned and system.has_autopilot() and not undecided:
                    warned.add(sysid)
                    log.warning(
                        "IGNORING vehicle %d (%s): not our vehicle %d/%d (ArduPilot or PX4). "
                        "Another vehicle on this link, or mavlink.sysid is wrong?",
                        sysid,
                        system.autopilot_type().name,
                        self.sysid,
                        AUTOPILOT_COMPID,
                    )
                system.destroy()  # each get_systems() hands out new handles: release the others
            if chosen is not None:
                return chosen
            if time.monotonic() >= deadline:
                raise LinkError(
                    f"no vehicle heartbeat from system {self.sysid} (autopilot component {AUTOPILOT_COMPID}, "
                    f"ArduPilot or PX4) on {self.url} within {self.wait_heartbeat_s:.1f} s"
                )
            time.sleep(SYSTEM_POLL_S)

    def _update(self, **values: Any) -> None:
        with self._lock:
            if self._telemetry is not None:
                self._telemetry = replace(self._telemetry, **values)

    def _on_heartbeat(self, msg: Any) -> None:
        """Mode, arming and liveness from our autopilot's HEARTBEAT (MavlinkDirect's JSON fields)."""
        if (msg.system_id, msg.component_id) != (self.sysid, AUTOPILOT_COMPID):
            return  # a GCS, a camera, another vehicle
        try:
            f = json.loads(msg.fields_json)
            hb = mavlink.MAVLink_heartbeat_message(
                f["type"],
                f["autopilot"],
                f["base_mode"],
                f["custom_mode"],
                f["system_status"],
                f["mavlink_version"],
            )
            mode = heartbeat_mode(hb)
            armed = bool(hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        except (ValueError, TypeError, KeyError) as exc:
            log.warning("unreadable HEARTBEAT from the autopilot: %r", exc)
            return
        now = self.clock.now_s()
        self._update(mode=mode, armed=armed, heartbeat_t_s=now)
        tel = self.telemetry()
        silent = (
            []
            if tel is None
            else [
                name
                for name, t in (
                    ("ATTITUDE", tel.attitude_t_s),
                    ("LOCAL_POSITION_NED", tel.position_t_s),
                    ("GLOBAL_POSITION_INT", tel.relative_alt_t_s),
                )
                if not now - t < STREAM_SILENT_S  # never heard: NaN
            ]
        )
        if not silent or not set(silent) <= self._silent_streams:
            # a stream newly silent is asked for at once and quickly, whatever another one's back-off
            # (a PX4 without GPS had left a later ATTITUDE outage to the 30 s retry)
            self._stream_retries = 0
            if silent:
                self._streams_asked_s = -math.inf
        self._silent_streams = set(silent)
        if self._vehicle_clock.take_reboot():
            self._stream_retries = 0
            self._request_streams()
        elif silent and now - self._streams_asked_s >= stream_retry_wait_s(
            min(STREAM_RATES_HZ[i] for i in (30, 32, 33)), self._stream_retries
        ):
            # never asked yet, a reboot forgot them, or a request was lost; backing off, and said:
            # a vehicle that never sends one (PX4 without GPS: no GLOBAL_POSITION_INT) had been
            # asked for all of them every second or two, silently, for the whole flight
            self._stream_retries += 1
            if self._stream_retries > 1:
                log.log(
                    logging.WARNING if self._stream_retries == 2 else logging.DEBUG,
                    "no %s from the vehicle: requesting its streams again (try %d)",
                    ", ".join(silent),
                    self._stream_retries - 1,
                )
            self._request_streams()
        elif tel is not None:
            self._check_estimate_stream(tel, now)

    def _check_estimate_stream(self, tel: Telemetry, now: float) -> None:
        """Ask again for a silent estimator report, backing off as the pymavlink backend does for
        its optional streams: a router may never forward it, and one lost request at start would
        have left the check off for the whole flight."""
        estimate_id = ESTIMATE_MESSAGES.get(tel.autopilot)
        if estimate_id is None:
            return
        if now - tel.estimate_t_s < STREAM_SILENT_S:
            self._estimate_retries = 0
            return
        if now - self._estimate_asked_s < stream_retry_wait_s(ESTIMATE_RATE_HZ, self._estimate_retries):
            return
        self._estimate_retries += 1
        self._estimate_asked_s = now
        log.log(
            logging.WARNING if self._estimate_retries == 1 else logging.DEBUG,
            "no estimator report (message %d) from the vehicle: requesting it again (try %d)",
            estimate_id,
            self._estimate_retries,
        )
        try:
            self._send_command(MAV_CMD_SET_MESSAGE_INTERVAL, float(estimate_id), 1e6 / ESTIMATE_RATE_HZ)
        except OSError as exc:
            log.warning("cannot ask for telemetry stream %d: %s", estimate_id, exc)

    def _on_vehicle_message(self, msg: Any) -> None:
        """ATTITUDE, COMMAND_ACK, STATUSTEXT, LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
        HOME_POSITION and the estimator report of our autopilot (MavlinkDirect's JSON fields), read
        as the pymavlink backend reads them: timed samples on the vehicle's clock, a late copy of
        one dropped."""
        if (msg.system_id, msg.component_id) != (self.sysid, AUTOPILOT_COMPID):
            return  # a GCS's, a gimbal's, a companion's or another vehicle's
        try:
            f = json.loads(msg.fields_json)
            now = self.clock.now_s()
            name = msg.message_name
            t_ms = f.get("time_boot_ms")
            if isinstance(t_ms, int) and self._sample_order.superseded(name, t_ms):
                return  # an older copy (another route, reordered): not the vehicle now
            if name == "ATTITUDE":
                t_s = self._vehicle_clock.to_local_s(int(f["time_boot_ms"]), now)
                roll, pitch, yaw = (_json_float(f[k]) for k in ("roll", "pitch", "yaw"))
                self.attitude.add(AttitudeSample(t_s, roll, pitch, yaw))
                self._update(roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, attitude_t_s=t_s)
            elif name == "STATUSTEXT":
                if is_reason_text(int(f["severity"])):
                    self._update(vehicle_text=statustext(f["text"]), vehicle_text_t_s=now)
            elif name == "COMMAND_ACK":
                if f["command"] == MAV_CMD_DO_SET_MODE and addressed_to(
                    f.get("target_system", 0), f.get("target_component", 0), self.sysid, self.compid
                ):
                    self._update(mode_ack_result=int(f["result"]), mode_ack_t_s=now)
            elif name == "HOME_POSITION":
                self._home_down_m = float(f["z"])
            elif name == "GLOBAL_POSITION_INT":
                self._update(relative_alt_m=f["relative_alt"] / 1000.0, relative_alt_t_s=now)
            elif name in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
                flags = int(f["flags"])
                stamped = name == "ESTIMATOR_STATUS"  # MavlinkDirect gives no sequence number
                stamp = int(f["time_usec"]) if stamped else None
                msg_id = ESTIMATE_MESSAGES["px4" if stamped else "ardupilot"]
                copy = self._estimate_copies.copy(msg_id, stamp, flags, now, stamped=stamped)
                with self._lock:
                    tel = self._telemetry
                    if tel is not None:
                        self._telemetry = tel.with_estimate_report(flags, now, copy)
            else:
                x, y, z, vx, vy, vz = (_json_float(f[k]) for k in ("x", "y", "z", "vx", "vy", "vz"))
                t_s = self._vehicle_clock.to_local_s(int(f["time_boot_ms"]), now)
                self._update(**local_position_fields(x, y, z, vx, vy, vz, t_s, self._home_down_m, now))
        except (ValueError, TypeError, KeyError) as exc:
            # once per kind at WARNING: at the stream's rate it had filled the log
            first = msg.message_name not in self._unreadable
            self._unreadable.add(msg.message_name)
            log.log(
                logging.WARNING if first else logging.DEBUG,
                "unreadable %s from the autopilot: %r",
                msg.message_name,
                exc,
            )

    def _request_streams(self) -> None:
        self._streams_asked_s = self._estimate_asked_s = self.clock.now_s()
        rates = dict(STREAM_RATES_HZ)
        tel = self.telemetry()
        estimate_id = ESTIMATE_MESSAGES.get(tel.autopilot if tel is not None else "")
        if estimate_id is not None:
            rates[estimate_id] = ESTIMATE_RATE_HZ
        for msg_id, hz in rates.items():
            try:
                self._send_command(MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / hz)
            except OSError as exc:
                log.warning("cannot ask for telemetry stream %d: %s", msg_id, exc)

    def telemetry(self) -> Telemetry | None:
        with self._lock:
            return self._telemetry

    def _send(self, name: str, **fields: float) -> None:
        """One raw MAVLink message to the vehicle's autopilot component (sent once: no re-sending)."""
        target = {"target_system": self.sysid, "target_component": AUTOPILOT_COMPID}
        msg = self._message_cls(
            name, self.sysid, self.compid, self.sysid, AUTOPILOT_COMPID, json.dumps({**target, **fields})
        )
        try:
            self._direct.send_message(msg)
        except Exception as exc:  # MavlinkDirectError: the caller's error path, as a socket's
            raise OSError(f"MAVSDK could not send {name}: {exc}") from exc

    def _send_command(self, command: int, *params: float) -> None:
        """A COMMAND_LONG to the autopilot, unset params 0 (confirmation 0: sent once)."""
        values = [*params, *([0.0] * (7 - len(params)))]
        self._send(
            "COMMAND_LONG",
            command=command,
            confirmation=0,
            **{f"param{i}": v for i, v in enumerate(values, start=1)},
        )

    def send_velocity_body(
        self, forward_m_s: float, right_m_s: float, down_m_s: float, yaw_rate_rad_s: float
    ) -> None:
        values = (forward_m_s, right_m_s, down_m_s, yaw_rate_rad_s)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"non-finite setpoint {values}")
        self._send(
            "SET_POSITION_TARGET_LOCAL_NED",
            time_boot_ms=time_boot_ms(self.clock),
            coordinate_frame=FRAME_BODY_NED,
            type_mask=MASK_VELOCITY_YAW_RATE,
            **dict.fromkeys(("x", "y", "z", "afx", "afy", "afz", "yaw"), 0.0),
            vx=forward_m_s,
            vy=right_m_s,
            vz=down_m_s,
            yaw_rate=yaw_rate_rad_s,
        )
        self.setpoints_sent += 1

    def request_follow_mode(self) -> None:
        tel = self.telemetry()
        if tel is not None and not tel.multirotor:
            # custom mode 4 is ACRO on ArduPlane and HOLD on Rover. in_follow_mode stays False, so
            # the daemon sends no velocity setpoints either.
            self._mode_refusals += 1
            log.log(
                logging.ERROR if self._mode_refusals == 1 else logging.DEBUG,
                "NOT requesting a follow mode: the vehicle is %s, not a multicopter; no velocity "
                "setpoints will be flown",
                getattr(self.vehicle_type, "name", self.vehicle_type),
            )
            return
        autopilot = tel.autopilot if tel is not None else self.forced_autopilot
        # sent once: the daemon watches the mode and asks again (MAVSDK would block on the ACK here)
        self._send_command(MAV_CMD_DO_SET_MODE, *follow_mode_params(autopilot))

    def request_px4_hold(self) -> None:
        self._send_command(MAV_CMD_DO_SET_MODE, *PX4_HOLD_MODE_PARAMS)

    def close(self) -> None:
        if self._mavsdk is not None:
            self._mavsdk.destroy()
