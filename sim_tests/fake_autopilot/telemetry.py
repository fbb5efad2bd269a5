"""Outgoing MAVLink messages built from the airframe and the flight logic."""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_tests.fake_autopilot.flight import FlightLogic
from sim_tests.fake_autopilot.vehicle import VehicleSnapshot

EARTH_RADIUS_M = 6_378_137.0
# MAV_MODE_FLAG
MODE_FLAG_CUSTOM, MODE_FLAG_AUTO, MODE_FLAG_GUIDED, MODE_FLAG_STABILIZE = 1, 4, 8, 16
MODE_FLAG_MANUAL_INPUT, MODE_FLAG_ARMED = 64, 128
PX4_AUTO_FLAGS = MODE_FLAG_AUTO | MODE_FLAG_STABILIZE | MODE_FLAG_GUIDED
PX4_MANUAL_FLAGS = {  # get_mavlink_navigation_mode() for a multicopter
    "MANUAL": MODE_FLAG_MANUAL_INPUT | MODE_FLAG_STABILIZE,
    "ACRO": MODE_FLAG_MANUAL_INPUT,
    "STABILIZED": MODE_FLAG_MANUAL_INPUT | MODE_FLAG_STABILIZE,
    "ALTCTL": MODE_FLAG_MANUAL_INPUT | MODE_FLAG_STABILIZE,
    "POSCTL": MODE_FLAG_MANUAL_INPUT | MODE_FLAG_STABILIZE | MODE_FLAG_GUIDED,
}
# ArduCopter modes whose horizontal position controller runs (base_mode GUIDED flag)
ARDUCOPTER_POSITION_CONTROLLED = frozenset(
    {"GUIDED", "LOITER", "POSHOLD", "RTL", "SMART_RTL", "AUTO", "CIRCLE", "BRAKE", "FOLLOW", "LAND"}
)
STATE_STANDBY, STATE_ACTIVE = 3, 4
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
SENSORS = 1 | 2 | 4 | 8 | 32 | 1024 | 2048 | 4096 | 8192 | 16384 | 32768 | 2097152
SENSOR_GPS = 32
CAP_BASE = (
    1 | 2 | 4 | 8 | 128 | 256 | 8192
)  # mission/param float+int, COMMAND_INT, local+global setpoints, MAVLink 2
# MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST / _BYTEWISE (4096 would be COMPASS_CALIBRATION)
CAP_PARAM_C_CAST, CAP_PARAM_BYTEWISE = 131072, 16
RANGEFINDER_MIN_CM, RANGEFINDER_MAX_CM, ORIENTATION_DOWN = 20, 4000, 25
# EKF_STATUS_FLAGS / ESTIMATOR_STATUS_FLAGS: a GPS-aided estimate (attitude, both velocities, relative
# and absolute horizontal position, vertical position, the predicted positions: ArduPilot's usual
# 831), + above-ground height with a rangefinder; without a position, attitude and the vertical
# estimate only, in constant-position mode
ESTIMATE_GOOD_FLAGS = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512
ESTIMATE_AGL_FLAG = 64
ESTIMATE_LOST_FLAGS = 1 | 4 | 32 | 128


@dataclass(frozen=True)
class GeoPoint:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


def ned_to_geo(home: GeoPoint, north_m: float, east_m: float, down_m: float) -> GeoPoint:
    """Flat-earth offset from ``home`` (fine over the few hundred metres a test flies)."""
    lat = home.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    return GeoPoint(lat, lon, home.alt_amsl_m - down_m)


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles to a (w, x, y, z) quaternion."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


class TelemetryBuilder:
    """Builds each streamable message by name; ``build(name)`` returns None for unknown names and for
    a known one the vehicle has nothing to send for (DISTANCE_SENSOR without a rangefinder)."""

    def __init__(self, mav: mavlink.MAVLink, logic: FlightLogic, home: GeoPoint) -> None:
        self.mav = mav
        self.logic = logic
        self.home = home
        self._builders = {
            "HEARTBEAT": self.heartbeat,
            "SYS_STATUS": self.sys_status,
            "GPS_RAW_INT": self.gps_raw_int,
            "ATTITUDE": self.attitude,
            "ATTITUDE_QUATERNION": self.attitude_quaternion,
            "LOCAL_POSITION_NED": self.local_position_ned,
            "GLOBAL_POSITION_INT": self.global_position_int,
            "VFR_HUD": self.vfr_hud,
            "EXTENDED_SYS_STATE": self.extended_sys_state,
            "HOME_POSITION": self.home_position,
            "AUTOPILOT_VERSION": self.autopilot_version,
            "DISTANCE_SENSOR": self.distance_sensor,
        }
        # each autopilot's own estimator report: it refuses to stream the other one
        if logic.is_arducopter:
            self._builders["EKF_STATUS_REPORT"] = self.ekf_status_report
        else:
            self._builders["ESTIMATOR_STATUS"] = self.estimator_status

    @property
    def names(self) -> frozenset[str]:
        return frozenset(self._builders)

    def build(self, name: str, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message | None:
        builder = self._builders.get(name)
        return builder(s, boot_ms) if builder else None

    def base_mode(self, s: VehicleSnapshot) -> int:
        """ArduCopter: STABILIZE | MANUAL_INPUT | CUSTOM, + GUIDED while the horizontal position
        controller runs (GCS_MAVLINK_Copter::base_mode); PX4: get_mavlink_navigation_mode()."""
        lg = self.logic
        flags = MODE_FLAG_CUSTOM | (MODE_FLAG_ARMED if lg.armed else 0)
        if lg.is_arducopter:
            flags |= MODE_FLAG_STABILIZE | MODE_FLAG_MANUAL_INPUT
            flying_on_position = lg.armed and not s.on_ground and lg.position_ok
            if flying_on_position and lg.mode in ARDUCOPTER_POSITION_CONTROLLED:
                flags |= MODE_FLAG_GUIDED
            return flags
        return flags | PX4_MANUAL_FLAGS.get(lg.mode, PX4_AUTO_FLAGS)

    def heartbeat(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message:
        lg = self.logic
        return self.mav.heartbeat_encode(
            lg.p.mav_type,
            lg.p.autopilot_type,
            self.base_mode(s),
            lg.p.custom_mode(lg.mode),
            STATE_ACTIVE if lg.armed else STATE_STANDBY,
        )

    def sys_status(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message:
        health = SENSORS if self.logic.position_ok else SENSORS & ~SENSOR_GPS
        return self.mav.sys_status_encode(SENSORS, SENSORS, health, 200, 16_000, 1_000, 80, 0, 0, 0, 0, 0, 0)

    def gps_raw_int(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message:
        g = ned_to_geo(self.home, *s.position_ned_m)
        ok = self.logic.position_ok
        cog = round(math.degrees(math.atan2(s.velocity_ned_m_s[1], s.velocity_ned_m_s[0])) % 360 * 100)
        return self.mav.gps_raw_int_encode(
            boot_ms * 1000,
            3 if ok else 1,
            round(g.lat_deg * 1e7),
            round(g.lon_deg * 1e7),
            round(g.alt_amsl_m * 1000),
            80 if ok else 9999,
            120 if ok else 9999,
            round(s.ground_speed_m_s * 100),
            cog % 36000 if s.ground_speed_m_s > 0.2 else 65535,
            12 if ok else 0,
        )

    def attitude(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message:
        return self.mav.attitude_encode(
            boot_ms,
            s.roll_rad,
            s.pitch_rad,
            s.yaw_rad,
            *s.body_rates_rad_s,  # rollspeed, pitchspeed, yawspeed are body rates, not Euler rates
        )

    def attitude_quaternion(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message:
        q = euler_to_quaternion(s.roll_rad, s.pitch_rad, s.yaw_rad)
        return self.mav.attitude_quaternion_encode(boot_ms, *q, *s.body_rates_rad_s)

    def local_position_ned(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message:
        n, e, d = s.position_ned_m
        return self.mav.local_position_ned_encode(
            boot_ms, n, e, d + self.logic.p.home_down_m, *s.velocity_ned_m_s
        )

    def global_position_int(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message | None:
        """None (never sent, though asked for) for a personality without it in ``streams_hz``: a
        vehicle without GPS (PX4 sends no GLOBAL_POSITION_INT then)."""
        if "GLOBAL_POSITION_INT" not in self.logic.p.streams_hz:
            return None
        g = ned_to_geo(self.home, *s.position_ned_m)
        v = s.velocity_ned_m_s
        return self.mav.global_position_int_encode(
            boot_ms,
            round(g.lat_deg * 1e7),
            round(g.lon_deg * 1e7),
            round(g.alt_amsl_m * 1000),
            round(s.height_m * 1000),
            round(v[0] * 100),
            round(v[1] * 100),
            round(v[2] * 100),
            round(math.degrees(s.yaw_rad) % 360 * 100) % 36000,
        )

    def vfr_hud(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message:
        g = ned_to_geo(self.home, *s.position_ned_m)
        throttle = 0 if s.on_ground else 50
        return self.mav.vfr_hud_encode(
            s.ground_speed_m_s,
            s.ground_speed_m_s,
            round(math.degrees(s.yaw_rad) % 360) % 360,
            throttle,
            g.alt_amsl_m,
            -s.velocity_ned_m_s[2],
        )

    def landed_state(self, s: VehicleSnapshot) -> int:
        if s.on_ground:
            return LANDED_ON_GROUND
        if self.logic.task == "takeoff":
            return LANDED_TAKEOFF
        if self.logic.task == "land":
            return LANDED_LANDING
        return LANDED_IN_AIR

    def extended_sys_state(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message:
        return self.mav.extended_sys_state_encode(0, self.landed_state(s))

    def home_position(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message:
        h = self.logic.home_ned_m
        g = ned_to_geo(self.home, h[0], h[1], h[2])
        return self.mav.home_position_encode(
            round(g.lat_deg * 1e7),
            round(g.lon_deg * 1e7),
            round(g.alt_amsl_m * 1000),
            h[0],
            h[1],
            h[2] + self.logic.p.home_down_m,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            boot_ms * 1000,
        )

    def distance_sensor(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message | None:
        """A downward rangefinder (0.2-40 m) reading the slant range along the tilted body z axis;
        None without a rangefinder."""
        if not self.logic.p.rangefinder:
            return None
        tilt = math.cos(s.roll_rad) * math.cos(s.pitch_rad)
        slant_cm = round(100 * s.height_m / max(tilt, 0.1))
        reading = min(max(slant_cm, RANGEFINDER_MIN_CM), RANGEFINDER_MAX_CM + 1)  # max+1 = out of range
        return self.mav.distance_sensor_encode(
            boot_ms, RANGEFINDER_MIN_CM, RANGEFINDER_MAX_CM, reading, 0, 0, ORIENTATION_DOWN, 0
        )

    def estimate_flags(self) -> int:
        if not self.logic.position_ok:
            return ESTIMATE_LOST_FLAGS
        return ESTIMATE_GOOD_FLAGS | (ESTIMATE_AGL_FLAG if self.logic.p.rangefinder else 0)

    def reports_estimate(self, name: str) -> bool:
        """A personality without its report in ``streams_hz`` stands for a link that never carries
        it (a router forwarding only some messages): asked for, accepted, never sent."""
        return name in self.logic.p.streams_hz

    def ekf_status_report(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message | None:
        """ArduPilot's: variances as test ratios, over 1 where the estimate is lost."""
        if not self.reports_estimate("EKF_STATUS_REPORT"):
            return None
        var = 0.05 if self.logic.position_ok else 1.5
        return self.mav.ekf_status_report_encode(self.estimate_flags(), var, var, 0.05, 0.05, 0.0, 0.0)

    def estimator_status(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message | None:
        """PX4's: innovation test ratios, and accuracies in metres."""
        if not self.reports_estimate("ESTIMATOR_STATUS"):
            return None
        ok = self.logic.position_ok
        ratio, accuracy = (0.1, 0.5) if ok else (1.5, 100.0)
        return self.mav.estimator_status_encode(
            boot_ms * 1000, self.estimate_flags(), ratio, ratio, 0.1, 0.1, 0.0, 0.0, accuracy, 0.8
        )

    def autopilot_version(self, s: VehicleSnapshot, boot_ms: int) -> mavlink.MAVLink_message:
        ap = self.logic.is_arducopter
        caps = CAP_BASE | (CAP_PARAM_C_CAST if ap else CAP_PARAM_BYTEWISE)
        zeros = [0] * 8
        return self.mav.autopilot_version_encode(
            caps, self.logic.p.version, 0, 0, 0, zeros, zeros, zeros, 0, 0, 0x5EED_F00D
        )
