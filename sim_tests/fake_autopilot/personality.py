"""What differs between the ArduCopter-like and the PX4-like fake: mode numbers, rules, parameters.

Numbers follow ``mavlink-followme-notes.md`` §1.5: ArduCopter puts its mode number in
``custom_mode``; PX4 packs ``(main << 16) | (sub << 24)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from sim_tests.fake_autopilot.vehicle import VehicleParams

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2  # the heartbeat's default vehicle type (see Personality.mav_type)
# MAV_PARAM_TYPE
PARAM_TYPE_INT8, PARAM_TYPE_INT16, PARAM_TYPE_INT32, PARAM_TYPE_REAL32 = 2, 4, 6, 9

ARDUCOPTER_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "DRIFT": 11,
    "SPORT": 13,
    "POSHOLD": 16,
    "BRAKE": 17,
    "SMART_RTL": 21,
    "FOLLOW": 23,
}

PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6, "FOLLOW_TARGET": 8}

PX4_MODES: dict[str, int] = {name: main << 16 for name, main in PX4_MAIN.items() if name != "AUTO"}
PX4_MODES.update({f"AUTO.{sub}": (4 << 16) | (num << 24) for sub, num in PX4_AUTO_SUB.items()})


@dataclass(frozen=True)
class Personality:
    """One autopilot flavour.

    ``follow_mode`` is the mode that flies SET_POSITION_TARGET_LOCAL_NED (GUIDED / OFFBOARD);
    ``hold_mode`` is where the vehicle goes after takeoff or when it gives up on a stream;
    ``takeoff_mode`` is None where takeoff happens inside the current mode (ArduCopter GUIDED).
    ``params`` are the defaults of the parameters the fake reads; ``param_types`` gives the
    MAV_PARAM_TYPE of those that are not REAL32 (PX4 sends INT32 ones bytewise, ArduPilot C-cast).
    ``streams_hz`` are the default telemetry rates (0 = only on request); a DISTANCE_SENSOR rate
    above 0 is a downward rangefinder streamed without being asked (see :func:`with_rangefinder`).
    ``home_down_m`` is home's z in the local frame the vehicle reports (LOCAL_POSITION_NED,
    HOME_POSITION, LOCAL_NED setpoints): 0 = the local origin is at home; -5 = the origin (where the
    estimator started) is 5 m below home. :attr:`FakeAutopilot.vehicle` stays relative to home.
    ``rangefinder`` False is a vehicle without one (see :func:`without_rangefinder`): DISTANCE_SENSOR
    is never sent, though requests for it are answered as by a real autopilot that knows the message.
    ``mav_type`` is the MAV_TYPE its heartbeat reports (see :func:`with_mav_type`); only the heartbeat
    changes, the flight model stays a multicopter's.
    """

    name: str
    autopilot_type: int
    modes: dict[str, int]
    follow_mode: str
    hold_mode: str
    land_mode: str
    rtl_mode: str
    takeoff_mode: str | None
    boot_mode: str
    not_armable: frozenset[str]
    params: dict[str, float]
    streams_hz: dict[str, float]
    home_lat_lon_alt: tuple[float, float, float]
    version: int
    aliases: dict[str, str] = field(default_factory=dict)
    param_types: dict[str, int] = field(default_factory=dict)
    home_down_m: float = 0.0
    signing_key: bytes | None = field(default=None, repr=False)  # MAVLink 2 signing key; None = off
    signing_link_id: int = 0
    rangefinder: bool = True
    mav_type: int = MAV_TYPE_QUADROTOR
    manual_control: bool = False  # a pilot's RC is connected (PX4's offboard-loss fallback needs it)

    def custom_mode(self, mode: str) -> int:
        return self.modes[mode]

    def mode_name(self, custom_mode: int) -> str | None:
        for name, number in self.modes.items():
            if number == custom_mode:
                return name
        return None

    def canonical(self, mode: str) -> str:
        """Mode name from a user-facing spelling (``"hold"``, ``"guided"``, ``"AUTO.LOITER"``)."""
        key = mode.upper()
        key = self.aliases.get(key, key)
        if key not in self.modes:
            raise ValueError(f"{self.name} has no mode {mode!r}; known: {sorted(self.modes)}")
        return key

    def decode_set_mode(self, base_mode: float, main: float, sub: float) -> str | None:
        """Mode asked for by DO_SET_MODE params 1-3 (NaN accepted as 0), None if not a known mode."""

        def as_int(x: float) -> int:
            return int(x) if math.isfinite(x) else 0

        if not as_int(base_mode) & 1:  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            return None
        if self.autopilot_type == MAV_AUTOPILOT_ARDUPILOTMEGA:
            return self.mode_name(as_int(main))
        main_i, sub_i = as_int(main), as_int(sub)
        if main_i == PX4_MAIN["AUTO"] and sub_i == 0:
            sub_i = PX4_AUTO_SUB["MISSION"]  # PX4: bare AUTO means mission
        elif main_i != PX4_MAIN["AUTO"]:
            sub_i = 0
        return self.mode_name((main_i << 16) | (sub_i << 24))


ARDUCOPTER = Personality(
    name="arducopter",
    autopilot_type=MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes=ARDUCOPTER_MODES,
    follow_mode="GUIDED",
    hold_mode="LOITER",
    land_mode="LAND",
    rtl_mode="RTL",
    takeoff_mode=None,
    boot_mode="STABILIZE",
    not_armable=frozenset({"AUTO", "RTL", "SMART_RTL", "LAND", "BRAKE", "CIRCLE", "FOLLOW"}),
    params={
        "GUID_TIMEOUT": 3.0,
        "WPNAV_SPEED": 1000.0,  # cm/s
        "WPNAV_SPEED_UP": 250.0,
        "WPNAV_SPEED_DN": 150.0,
        "LAND_SPEED": 50.0,  # cm/s
        "RTL_ALT": 1500.0,  # cm
        "DISARM_DELAY": 10.0,
        "WP_YAW_BEHAVIOR": 2.0,  # face direction of travel
        "SYSID_THISMAV": 1.0,
        "FS_EKF_ACTION": 1.0,  # EKF failsafe: 1 Land, 2 AltHold, 3 Land even in Stabilize
        # the airframe limits GUIDED flies velocity targets with (see airframe_params)
        "WPNAV_ACCEL": 250.0,  # cm/s/s
        "WPNAV_ACCEL_Z": 100.0,  # cm/s/s
        "PSC_JERK_XY": 5.0,  # m/s/s/s
        "ANGLE_MAX": 3000.0,  # cdeg
        "ATC_SLEW_YAW": 6000.0,  # cdeg/s
        "ATC_ACCEL_Y_MAX": 27000.0,  # cdeg/s/s
    },
    streams_hz={
        "HEARTBEAT": 1.0,
        "SYS_STATUS": 1.0,
        "GPS_RAW_INT": 2.0,
        "ATTITUDE": 10.0,
        "LOCAL_POSITION_NED": 10.0,
        "GLOBAL_POSITION_INT": 10.0,
        "VFR_HUD": 4.0,
        "EXTENDED_SYS_STATE": 0.0,
        "HOME_POSITION": 0.0,
        "ATTITUDE_QUATERNION": 0.0,
        "DISTANCE_SENSOR": 0.0,
        "EKF_STATUS_REPORT": 0.0,  # SRn_EXTRA3, as DISTANCE_SENSOR
    },
    home_lat_lon_alt=(-35.363261, 149.165230, 584.0),  # ArduPilot SITL's default home
    version=(4 << 24) | (6 << 16) | (0 << 8) | 255,
    aliases={"HOLD": "LOITER"},
    param_types={
        "LAND_SPEED": PARAM_TYPE_INT16,
        "RTL_ALT": PARAM_TYPE_INT32,
        "DISARM_DELAY": PARAM_TYPE_INT8,
        "WP_YAW_BEHAVIOR": PARAM_TYPE_INT8,
        "SYSID_THISMAV": PARAM_TYPE_INT16,
        "FS_EKF_ACTION": PARAM_TYPE_INT8,
        "ANGLE_MAX": PARAM_TYPE_INT16,
        "ATC_SLEW_YAW": PARAM_TYPE_INT16,
    },
)

PX4 = Personality(
    name="px4",
    autopilot_type=MAV_AUTOPILOT_PX4,
    modes=PX4_MODES,
    follow_mode="OFFBOARD",
    hold_mode="AUTO.LOITER",
    land_mode="AUTO.LAND",
    rtl_mode="AUTO.RTL",
    takeoff_mode="AUTO.TAKEOFF",
    boot_mode="AUTO.LOITER",
    not_armable=frozenset({"AUTO.RTL", "AUTO.LAND", "AUTO.FOLLOW_TARGET", "AUTO.READY"}),
    params={
        "COM_OF_LOSS_T": 1.0,
        # PX4's default, 0 (Position): without RC (manual_control) NAV_RCL_ACT's action instead,
        # by default 2 (Return)
        "COM_OBL_RC_ACT": 0.0,
        "NAV_RCL_ACT": 2.0,
        "MPC_XY_VEL_MAX": 12.0,
        "MPC_Z_VEL_MAX_UP": 3.0,
        "MPC_Z_VEL_MAX_DN": 1.5,
        "MPC_TKO_SPEED": 1.5,
        "MPC_LAND_SPEED": 0.7,
        "MIS_TAKEOFF_ALT": 2.5,
        "RTL_RETURN_ALT": 30.0,
        "COM_DISARM_PRFLT": 10.0,
        "COM_DISARM_LAND": 2.0,  # after a flight: seconds on the ground before disarming
        "MAV_SYS_ID": 1.0,
        "MPC_TILTMAX_AIR": 45.0,  # deg
        "MC_YAWRATE_MAX": 200.0,  # deg/s
    },
    streams_hz={
        "HEARTBEAT": 1.0,
        "SYS_STATUS": 1.0,
        "GPS_RAW_INT": 1.0,
        "ATTITUDE": 20.0,
        "ATTITUDE_QUATERNION": 10.0,
        "LOCAL_POSITION_NED": 10.0,
        "GLOBAL_POSITION_INT": 5.0,
        "VFR_HUD": 4.0,
        "EXTENDED_SYS_STATE": 1.0,
        "HOME_POSITION": 0.5,
        "DISTANCE_SENSOR": 0.0,
        "ESTIMATOR_STATUS": 0.5,
    },
    home_lat_lon_alt=(47.397742, 8.545594, 488.0),  # PX4 SITL's default home
    version=(1 << 24) | (17 << 16) | (0 << 8) | 255,  # the failsafe modelled is 1.17's
    aliases={
        "HOLD": "AUTO.LOITER",
        "LOITER": "AUTO.LOITER",
        "TAKEOFF": "AUTO.TAKEOFF",
        "LAND": "AUTO.LAND",
        "RTL": "AUTO.RTL",
        "MISSION": "AUTO.MISSION",
        "POSITION": "POSCTL",
        "ALTITUDE": "ALTCTL",
    },
    param_types={
        "COM_OBL_RC_ACT": PARAM_TYPE_INT32,
        "NAV_RCL_ACT": PARAM_TYPE_INT32,
        "MAV_SYS_ID": PARAM_TYPE_INT32,
    },
)

PERSONALITIES = {"arducopter": ARDUCOPTER, "px4": PX4}
ESTIMATOR_REPORTS = frozenset({"EKF_STATUS_REPORT", "ESTIMATOR_STATUS"})


def get_personality(name: str) -> Personality:
    try:
        return PERSONALITIES[name.lower()]
    except KeyError:
        raise ValueError(f"unknown personality {name!r}; choose one of {sorted(PERSONALITIES)}") from None


def with_rangefinder(
    personality: Personality, hz: float = 10.0, home_down_m: float | None = None
) -> Personality:
    """``personality`` with a downward rangefinder streaming DISTANCE_SENSOR at ``hz`` unasked (as
    real vehicles with one do), and optionally home at ``home_down_m`` in the local frame."""
    return dataclasses.replace(
        personality,
        streams_hz={**personality.streams_hz, "DISTANCE_SENSOR": float(hz)},
        home_down_m=personality.home_down_m if home_down_m is None else float(home_down_m),
        rangefinder=True,
    )


def without_rangefinder(personality: Personality) -> Personality:
    """``personality`` without a rangefinder: DISTANCE_SENSOR is never sent. As on the real
    autopilots, which know the message whatever the hardware: SET_MESSAGE_INTERVAL for it is ACCEPTED
    (both); REQUEST_MESSAGE for it is ACCEPTED by ArduCopter (it queues the message, then has no
    sensor to report) and DENIED by PX4 (its stream has no data to send); no STATUSTEXT."""
    return dataclasses.replace(
        personality, streams_hz={**personality.streams_hz, "DISTANCE_SENSOR": 0.0}, rangefinder=False
    )


def without_estimator_report(personality: Personality) -> Personality:
    """``personality`` whose estimator report (EKF_STATUS_REPORT / ESTIMATOR_STATUS) never arrives,
    as through a router that forwards only some messages: requests for it are accepted."""
    streams = {name: hz for name, hz in personality.streams_hz.items() if name not in ESTIMATOR_REPORTS}
    return dataclasses.replace(personality, streams_hz=streams)


def without_gps(personality: Personality) -> Personality:
    """``personality`` with no GPS: no GLOBAL_POSITION_INT, even when asked for (requests accepted)."""
    streams = {name: hz for name, hz in personality.streams_hz.items() if name != "GLOBAL_POSITION_INT"}
    return dataclasses.replace(personality, streams_hz=streams)


def with_silent_streams(personality: Personality) -> Personality:
    """``personality`` on a port whose stream rates are 0 (ArduCopter's SRn_* defaults for
    Copter): only HEARTBEAT goes out unasked; every other stream only once a client asks for it
    (SET_MESSAGE_INTERVAL)."""
    return dataclasses.replace(
        personality,
        streams_hz={
            name: (hz if name == "HEARTBEAT" else 0.0) for name, hz in personality.streams_hz.items()
        },
    )


def with_mav_type(personality: Personality, mav_type: int) -> Personality:
    """``personality`` whose heartbeat reports ``mav_type`` (MAV_TYPE, e.g. 1 fixed wing, 10 ground
    rover, 4 helicopter) instead of a quadrotor. Only the heartbeat changes: modes, rules and the
    airframe stay the multicopter's, which is enough to test what a client does with the type."""
    if not 0 <= int(mav_type) <= 255:
        raise ValueError(f"MAV_TYPE is a uint8, got {mav_type}")
    return dataclasses.replace(personality, mav_type=int(mav_type))


def with_signing(personality: Personality, key: bytes, link_id: int = 0) -> Personality:
    """``personality`` with a MAVLink 2 signing key set: it signs everything it sends and drops
    unsigned or badly signed packets except RADIO_STATUS / RADIO (see ``FakeAutopilot``)."""
    # its length is checked by FakeAutopilot, which takes a key from here or as an argument
    return dataclasses.replace(personality, signing_key=bytes(key), signing_link_id=int(link_id))


def airframe_params(personality: Personality, params: dict[str, float]) -> VehicleParams:
    """The airframe response its autopilot's parameters give (the defaults, unless set).

    ArduCopter GUIDED flies a velocity target through its position controller with the waypoint
    navigation limits (acceleration WPNAV_ACCEL, vertical WPNAV_ACCEL_Z, jerk PSC_JERK_XY), leaning
    at most ANGLE_MAX and yawing at most ATC_SLEW_YAW (ATC_ACCEL_Y_MAX). PX4 OFFBOARD feeds the
    velocity to its velocity loop, bounded by MPC_TILTMAX_AIR and MC_YAWRATE_MAX.
    """
    if personality.autopilot_type == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return VehicleParams(
            max_accel_xy_m_s2=params["WPNAV_ACCEL"] / 100.0,
            max_accel_z_m_s2=params["WPNAV_ACCEL_Z"] / 100.0,
            max_jerk_xy_m_s3=params["PSC_JERK_XY"],
            max_tilt_rad=math.radians(params["ANGLE_MAX"] / 100.0),
            max_yaw_rate_rad_s=math.radians(params["ATC_SLEW_YAW"] / 100.0),
            max_yaw_accel_rad_s2=math.radians(params["ATC_ACCEL_Y_MAX"] / 100.0),
        )
    return VehicleParams(
        max_tilt_rad=math.radians(params["MPC_TILTMAX_AIR"]),
        max_yaw_rate_rad_s=math.radians(params["MC_YAWRATE_MAX"]),
    )
