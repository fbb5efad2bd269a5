"""Airframe model and flight rules without the network."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_tests.fake_autopilot import FakeAutopilot
from sim_tests.fake_autopilot.flight import ACCEPTED, TEMPORARILY_REJECTED, FlightLogic
from sim_tests.fake_autopilot.personality import ARDUCOPTER, PX4
from sim_tests.fake_autopilot.setpoints import decode_setpoint
from sim_tests.fake_autopilot.vehicle import (
    GRAVITY_M_S2,
    Guidance,
    MulticopterModel,
    SpeedLimits,
    VehicleParams,
    accel_from_tilt,
    thrust_axis,
    tilt_from_accel,
)

DT = 0.02
FAST = SpeedLimits(20.0, 5.0, 5.0)


def _airborne(params: VehicleParams | None = None, yaw: float = 0.0) -> MulticopterModel:
    return MulticopterModel(params, (0.0, 0.0, -20.0), yaw)


def _run(m: MulticopterModel, g: Guidance, seconds: float, limits: SpeedLimits = FAST) -> None:
    for _ in range(round(seconds / DT)):
        m.step(DT, g, limits, motors_on=True)


def test_first_order_velocity_response() -> None:
    # the velocity loop alone: attitude reached at once (the lag is tested below)
    p = VehicleParams(
        velocity_time_constant_s=0.5,
        max_accel_xy_m_s2=100.0,
        attitude_time_constant_s=0.0,
        max_tilt_rate_rad_s=math.inf,
    )
    m = _airborne(p)
    _run(m, Guidance(velocity_ned_m_s=(2.0, 0.0, 0.0)), 0.5)
    assert m.vel[0] == pytest.approx(2.0 * (1 - math.exp(-1.0)), rel=0.03)  # 63 % after one tau
    _run(m, Guidance(velocity_ned_m_s=(2.0, 0.0, 0.0)), 3.0)
    assert m.vel[0] == pytest.approx(2.0, abs=0.01)


def test_acceleration_speed_and_yaw_rate_limits() -> None:
    m = _airborne(VehicleParams(max_accel_xy_m_s2=2.0))
    _run(m, Guidance(velocity_ned_m_s=(30.0, 0.0, 0.0), yaw_rate_rad_s=5.0), 1.0, SpeedLimits(6.0, 2.0, 1.0))
    # accel-limited ramp; the achieved acceleration follows the tilt, one attitude time constant late
    assert m.vel[0] == pytest.approx(2.0 * (1.0 - m.params.attitude_time_constant_s), abs=0.05)
    assert m.yaw_rate == pytest.approx(math.radians(90.0), abs=0.01)  # yaw-rate limit
    _run(m, Guidance(velocity_ned_m_s=(30.0, 0.0, -9.0)), 5.0, SpeedLimits(6.0, 2.0, 1.0))
    assert m.vel[0] == pytest.approx(6.0, abs=0.01) and m.vel[2] == pytest.approx(-2.0, abs=0.01)


def test_attitude_from_acceleration_signs() -> None:
    roll, pitch = tilt_from_accel(np.array([3.0, 0.0, 0.0]), 0.0, 1.0)
    assert pitch == pytest.approx(-math.atan2(3.0, GRAVITY_M_S2)) and roll == pytest.approx(0.0)  # nose down
    m = _airborne(yaw=math.pi / 2)  # facing east
    m.step(DT, Guidance(velocity_ned_m_s=(0.0, 3.0, 0.0)), FAST, motors_on=True)
    assert m.pitch < -0.05 and abs(m.roll) < 1e-6  # east is forward: pitch, no roll
    m = _airborne(yaw=0.0)
    m.step(DT, Guidance(velocity_ned_m_s=(0.0, 3.0, 0.0)), FAST, motors_on=True)
    assert m.roll > 0.05 and abs(m.pitch) < 1e-6  # east is right: roll right


@settings(max_examples=40, deadline=None)
@given(
    vx=st.floats(-15, 15),
    vy=st.floats(-15, 15),
    vz=st.floats(-5, 5),
    yaw=st.floats(-math.pi, math.pi),
)
def test_model_stays_finite_and_within_tilt(vx: float, vy: float, vz: float, yaw: float) -> None:
    m = _airborne(yaw=yaw)
    _run(m, Guidance(velocity_ned_m_s=(vx, vy, vz), yaw_rate_rad_s=1.0), 0.6)
    s = m.snapshot()
    assert all(math.isfinite(v) for v in (*s.position_ned_m, *s.velocity_ned_m_s, s.roll_rad, s.pitch_rad))
    assert _lean(s.roll_rad, s.pitch_rad) <= m.params.max_tilt_rad + 1e-9
    assert s.position_ned_m[2] <= 0.0


def _lean(roll_rad: float, pitch_rad: float) -> float:
    """Angle between the thrust axis and vertical."""
    return math.acos(-thrust_axis(roll_rad, pitch_rad, 0.0)[2])


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_the_tilt_limit_is_a_cone_as_angle_max(yaw: float) -> None:
    """A diagonal demand beyond the limit leans exactly to it, in the demanded direction (roll and
    pitch each at the limit leaned 45° for a 35° ANGLE_MAX)."""
    limit = math.radians(35.0)
    demand = np.array([20.0, 20.0, 0.0])
    roll, pitch = tilt_from_accel(demand, yaw, limit)
    assert _lean(roll, pitch) == pytest.approx(limit, abs=1e-9)
    accel = accel_from_tilt(roll, pitch, yaw, 0.0)
    assert math.atan2(accel[1], accel[0]) == pytest.approx(math.pi / 4, abs=1e-9)
    inside = np.array([2.0, -1.0, 0.0])  # within the cone: untouched
    assert accel_from_tilt(*tilt_from_accel(inside, yaw, limit), yaw, 0.0) == pytest.approx(inside)


def test_ground_stops_descent_and_motors_off_falls() -> None:
    m = MulticopterModel(None, (0.0, 0.0, -1.0))
    for _ in range(200):
        m.step(DT, Guidance(velocity_ned_m_s=(0.0, 0.0, 1.0)), FAST, motors_on=True)
    assert m.on_ground and m.pos[2] == 0.0 and m.vel[2] == 0.0
    m = _airborne()
    for _ in range(50):
        m.step(DT, Guidance(velocity_ned_m_s=(5.0, 0.0, 0.0)), FAST, motors_on=False)
    assert m.vel[2] > 0.0 and m.roll == 0.0 and m.pitch == 0.0


# ---------------------------------------------------------------- attitude loop and body rates
def _rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body FRD -> NED for ZYX Euler angles."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def _angular_velocity(before: tuple[float, float, float], after: tuple[float, float, float]) -> np.ndarray:
    """Body angular velocity that turns attitude ``before`` into ``after`` in one step (independent
    of any Euler-rate formula)."""
    d = _rotation(*before).T @ _rotation(*after)
    return np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]]) / (2.0 * DT)


def _attitude(m: MulticopterModel) -> tuple[float, float, float]:
    return (m.roll, m.pitch, m.yaw)


def _tilt(roll: float, pitch: float) -> float:
    """Angle between the thrust axis and the vertical."""
    return math.acos(math.cos(roll) * math.cos(pitch))


@pytest.mark.parametrize(
    ("yaw", "step"), [(0.0, (3.0, 0.0, 0.0)), (0.7, (-2.0, 3.0, 0.0)), (-2.0, (4.0, 1.0, -2.0))]
)
def test_velocity_step_tilts_over_the_attitude_time_constant_within_the_rate_limit(
    yaw: float, step: tuple[float, float, float]
) -> None:
    m = _airborne(yaw=yaw)
    p = m.params
    g = Guidance(velocity_ned_m_s=step)
    m.step(DT, g, FAST, motors_on=True)
    demand = tilt_from_accel(m.acc_cmd, m.yaw, p.max_tilt_rad)
    peak = _tilt(*demand)
    tilt = [_tilt(m.roll, m.pitch)]
    rates = [m.body_rates]
    for _ in range(round(1.5 / DT)):
        before = _attitude(m)
        m.step(DT, g, FAST, motors_on=True)
        tilt.append(_tilt(m.roll, m.pitch))
        rates.append(m.body_rates)
        # the thrust axis turns no faster than the limit (body rates about x and y)
        assert math.hypot(*_angular_velocity(before, _attitude(m))[:2]) <= p.max_tilt_rate_rad_s * 1.001
    assert tilt[0] <= p.max_tilt_rate_rad_s * DT + 1e-9  # not at once
    t63 = DT * (1 + next(i for i, v in enumerate(tilt) if v >= 0.63 * peak))
    assert 0.7 * p.attitude_time_constant_s <= t63 <= 1.6 * p.attitude_time_constant_s
    # reported body rates: within the limit, no finite-difference spikes
    assert max(math.hypot(r[0], r[1]) for r in rates) <= p.max_tilt_rate_rad_s * 1.001
    assert max(abs(r[2]) for r in rates) <= p.max_tilt_rate_rad_s
    assert max(math.hypot(r[0], r[1]) for r in rates) > 0.5 * p.max_tilt_rate_rad_s  # it did tilt fast


def test_achieved_acceleration_follows_the_tilt_and_lags_the_command() -> None:
    m = _airborne()
    g = Guidance(velocity_ned_m_s=(3.0, 0.0, 0.0))
    achieved, commanded = [], []
    for _ in range(round(1.0 / DT)):
        m.step(DT, g, FAST, motors_on=True)
        achieved.append(m.acc[0])
        commanded.append(m.acc_cmd[0])
        # the acceleration is the thrust axis's, at this heading and vertical acceleration
        assert accel_from_tilt(m.roll, m.pitch, m.yaw, m.acc[2]) == pytest.approx(m.acc, abs=1e-9)
        assert tilt_from_accel(m.acc, m.yaw, 1.5) == pytest.approx((m.roll, m.pitch), abs=1e-9)
    assert commanded[0] == pytest.approx(m.params.max_accel_xy_m_s2)
    assert achieved[0] < 0.2 * commanded[0]  # one step in, the airframe has barely tilted
    t_half = DT * (1 + next(i for i, a in enumerate(achieved) if a >= 0.5 * commanded[i]))
    assert 0.04 <= t_half <= 0.15
    # the velocity ramps later than a point mass would (at 0.4 s: 1.79 m/s with instant tilt)
    assert m.vel[0] > 2.7
    m2 = _airborne()
    _run(m2, g, 0.4)
    assert 1.2 < m2.vel[0] < 1.6
    # a steady ramp: achieved = commanded
    m3 = _airborne(VehicleParams(max_accel_xy_m_s2=2.0))
    _run(m3, Guidance(velocity_ned_m_s=(30.0, 0.0, 0.0)), 1.0)
    assert m3.acc[0] == pytest.approx(m3.acc_cmd[0], rel=1e-3)


def test_level_pirouette_yaws_about_the_vertical_and_a_tilted_one_about_the_thrust_axis() -> None:
    m = _airborne(yaw=3.0)  # through +-pi
    g = Guidance(velocity_ned_m_s=(0.0, 0.0, 0.0), yaw_rate_rad_s=0.5)
    for _ in range(round(3.0 / DT)):
        m.step(DT, g, FAST, motors_on=True)
        p, q, r = m.body_rates
        assert abs(p) < 1e-9 and abs(q) < 1e-9 and r == pytest.approx(m.yaw_rate, abs=1e-12)
    assert m.yaw_rate == pytest.approx(0.5, abs=1e-3) and m.roll == m.pitch == 0.0
    # a constant world acceleration while yawing: the thrust axis (and the acceleration) stays put
    # in the world and the body turns about it, so p, q ~ 0 though roll and pitch trade places
    m = _airborne()
    g = Guidance(
        velocity_ned_m_s=(math.nan, math.nan, 0.0), acceleration_ned_m_s2=(2.0, 0.0, 0.0), yaw_rate_rad_s=0.8
    )
    _run(m, g, 1.0)
    for _ in range(round(2.0 / DT)):
        before = _attitude(m)
        m.step(DT, g, FAST, motors_on=True)
        p, q, r = m.body_rates
        assert abs(p) < 5e-3 and abs(q) < 5e-3, m.body_rates
        assert r == pytest.approx(m.yaw_rate * math.cos(m.pitch) / math.cos(m.roll), rel=5e-3)
        assert m.body_rates == pytest.approx(tuple(_angular_velocity(before, _attitude(m))), abs=5e-3)
        assert m.acc[:2] == pytest.approx((2.0, 0.0), abs=1e-3)
    assert abs(m.roll) > 0.1 and abs(m.pitch) > 0.1  # tilted, neither pure roll nor pure pitch


def test_body_rates_at_constant_tilt_and_yaw_rate_follow_the_euler_formula() -> None:
    # an acceleration fixed in the body (1.5 forward, 1 right) while yawing: constant roll and pitch
    m = _airborne(yaw=-1.0)
    rate = 0.6

    def body_fixed_accel() -> Guidance:
        c, s = math.cos(m.yaw), math.sin(m.yaw)
        acc = (1.5 * c - 1.0 * s, 1.5 * s + 1.0 * c, 0.0)
        return Guidance(
            velocity_ned_m_s=(math.nan, math.nan, 0.0), acceleration_ned_m_s2=acc, yaw_rate_rad_s=rate
        )

    for _ in range(round(3.0 / DT)):
        m.step(DT, body_fixed_accel(), FAST, motors_on=True)
    for _ in range(round(1.0 / DT)):
        before = _attitude(m)
        m.step(DT, body_fixed_accel(), FAST, motors_on=True)
        assert (m.roll, m.pitch) == pytest.approx(before[:2], abs=1e-6)  # steady tilt
        roll, pitch, psi_dot = m.roll, m.pitch, m.yaw_rate
        expected = (
            -psi_dot * math.sin(pitch),
            psi_dot * math.cos(pitch) * math.sin(roll),
            psi_dot * math.cos(pitch) * math.cos(roll),
        )
        assert m.body_rates == pytest.approx(expected, abs=1e-6)
        assert m.body_rates == pytest.approx(tuple(_angular_velocity(before, _attitude(m))), abs=2e-3)
    assert m.roll > 0.05 and m.pitch < -0.1 and m.yaw_rate == pytest.approx(rate, abs=1e-6)
    s = m.snapshot()
    assert s.body_rates_rad_s == m.body_rates and s.yaw_rate_rad_s == m.yaw_rate
    assert (
        abs(s.body_rates_rad_s[0]) > 0.05
    )  # the formula's -yaw_rate * sin(pitch), not the Euler roll rate (0)


def test_ground_and_teleport_are_level_and_at_rest() -> None:
    m = MulticopterModel(None, (0.0, 0.0, 0.0))
    for _ in range(50):  # armed on the ground, asked to fly sideways without climbing: no sliding
        m.step(DT, Guidance(velocity_ned_m_s=(4.0, 2.0, 0.0)), FAST, motors_on=True)
    assert m.on_ground and m.roll == m.pitch == 0.0 and float(np.linalg.norm(m.vel)) == 0.0
    assert m.body_rates == (0.0, 0.0, 0.0)
    m = _airborne()
    _run(m, Guidance(velocity_ned_m_s=(5.0, 0.0, 0.0)), 0.3)
    assert m.pitch < -0.2
    m.teleport((0.0, 0.0, -10.0))
    assert m.roll == m.pitch == 0.0 and m.body_rates == (0.0, 0.0, 0.0)


def _sp(frame: int, mask: int, **kw: float) -> dict[str, float]:
    fields = dict.fromkeys(("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate"), 0.0)
    fields.update(kw)
    return {"coordinate_frame": frame, "type_mask": mask, **fields}


def test_decoding_rules_per_personality() -> None:
    here = (5.0, 5.0, -10.0)
    # ArduCopter: BODY_NED yaw is relative, position offset rotated by heading
    d = decode_setpoint(ARDUCOPTER, _sp(8, 0b000111111000, x=2.0, yaw=0.5), here, math.pi / 2, True)
    assert d.guidance is not None and d.guidance.yaw_rad == pytest.approx(math.pi / 2 + 0.5)
    assert d.guidance.position_ned_m == pytest.approx((5.0, 7.0, -10.0))
    # PX4: BODY_NED positions ignored, yaw absolute
    d = decode_setpoint(PX4, _sp(8, 0b100111000000, x=2.0, vx=1.0, yaw=0.5), here, math.pi / 2, False)
    assert d.guidance is not None and d.guidance.yaw_rad == pytest.approx(0.5)
    assert all(math.isnan(v) for v in d.guidance.position_ned_m)
    assert d.guidance.velocity_ned_m_s == pytest.approx((0.0, 1.0, 0.0))
    # ArduCopter group semantics: one vel bit ignores all velocity; FORCE rejected only with an
    # acceleration used (GCS_Mavlink.cpp: force_set && !acc_ignore), and then the vehicle stops
    d = decode_setpoint(ARDUCOPTER, _sp(1, 0b110111001111, vx=3.0), here, 0.0, True)
    assert d.stop and d.guidance is None
    assert decode_setpoint(ARDUCOPTER, _sp(8, 1479 | 512, vx=1.0), here, 0.0, True).guidance is not None
    d = decode_setpoint(ARDUCOPTER, _sp(8, 0b010000000111 | 512, vx=1.0), here, 0.0, True)
    assert d.stop and d.reason.startswith("FORCE")
    assert decode_setpoint(PX4, _sp(9, 1479, vx=1.0), here, 0.0, False).guidance is None


def test_px4_stream_check_needs_more_than_two_hertz() -> None:
    m = _airborne()
    logic = FlightLogic(PX4, m, dict(PX4.params))
    sp = _sp(8, 1479, vx=1.0)
    for i in range(5):
        logic.on_setpoint(sp, i * 0.5)  # exactly 2 Hz
    assert logic.set_mode("OFFBOARD", 2.1)[0] == TEMPORARILY_REJECTED
    for i in range(4):
        logic.on_setpoint(sp, 3.0 + i * 0.3)  # 3.3 Hz
    assert logic.set_mode("OFFBOARD", 4.0)[0] == ACCEPTED


def test_stepped_advance_carries_partial_ticks() -> None:
    ap = FakeAutopilot("arducopter", clock="stepped")
    try:
        for _ in range(8):
            ap.advance(0.25)  # 12.5 ticks each
        assert ap.time_s == pytest.approx(2.0, abs=1e-9)
        with pytest.raises(ValueError):
            ap.advance(-1.0)
    finally:
        ap.stop()


wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e6, 1e6))


@settings(max_examples=60, deadline=None)
@given(
    personality=st.sampled_from([ARDUCOPTER, PX4]),
    frame=st.sampled_from([1, 7, 8, 9, 12, 0]),
    mask=st.integers(0, 4095),
    values=st.lists(wild, min_size=11, max_size=11),
)
def test_any_setpoint_leaves_the_vehicle_finite_and_within_limits(personality, frame, mask, values) -> None:
    m = _airborne()
    logic = FlightLogic(personality, m, dict(personality.params))
    logic.enter_mode(personality.follow_mode, 0.0)
    logic.armed = True
    names = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate")
    sp = {"coordinate_frame": frame, "type_mask": mask, **dict(zip(names, values))}
    for i in range(50):
        if i % 5 == 0:
            logic.on_setpoint(sp, i * DT)
        m.step(DT, logic.tick(i * DT), logic.speed_limits(), motors_on=True)
    s = m.snapshot()
    limits = logic.speed_limits()
    assert all(
        math.isfinite(v) for v in (*s.position_ned_m, *s.velocity_ned_m_s, s.yaw_rad, s.yaw_rate_rad_s)
    )
    assert s.ground_speed_m_s <= limits.max_xy_m_s + 1e-6
    assert -limits.max_up_m_s - 1e-6 <= s.velocity_ned_m_s[2] <= limits.max_down_m_s + 1e-6


def test_absurd_finite_targets_are_clamped() -> None:
    m = _airborne()
    m.step(
        DT,
        Guidance(velocity_ned_m_s=(1e308, 1e308, 0.0), position_ned_m=(1e308, 1e308, math.nan)),
        FAST,
        True,
    )
    assert all(math.isfinite(v) for v in m.vel) and math.hypot(m.vel[0], m.vel[1]) > 0.0


# ---------------------------------------------------------------- fidelity to ArduCopter 4.5 / PX4 1.14
def _logic(personality, mode: str | None = None, height_m: float = 10.0) -> FlightLogic:
    m = MulticopterModel(None, (0.0, 0.0, -height_m), 0.0)
    logic = FlightLogic(personality, m, dict(personality.params))
    logic.armed = True
    logic.enter_mode(mode or personality.follow_mode, 0.0)
    return logic


def _fly(
    logic: FlightLogic, t0: float, seconds: float, sp: dict | None = None, rate_hz: float = 20.0
) -> float:
    """Step the logic and airframe for ``seconds`` from ``t0`` (sending ``sp`` at ``rate_hz``)."""
    n = round(seconds / DT)
    every = max(1, round(1.0 / (rate_hz * DT)))
    t = t0
    for i in range(n):
        t = t0 + (i + 1) * DT
        if sp is not None and i % every == 0:
            logic.on_setpoint(sp, t)
        logic.model.step(DT, logic.tick(t), logic.speed_limits(), motors_on=logic.armed)
    return t


def test_px4_body_ned_any_velocity_ignore_bit_means_no_velocity() -> None:
    # mavlink_receiver.cpp: in BODY_NED any of VX|VY|VZ ignore drops the whole velocity; with the
    # position NaN in body frame nothing is left: invalid, no proof of life
    here = (0.0, 0.0, -10.0)
    d = decode_setpoint(PX4, _sp(8, 1479 | 32, vx=3.0), here, 0.0, False)
    assert d.guidance is None and not d.proof_of_life and d.notice == "SET_POSITION_TARGET_LOCAL_NED invalid"
    texts: list[str] = []
    logic = FlightLogic(PX4, _airborne(), dict(PX4.params), notify=lambda sev, text: texts.append(text))
    for i in range(10):
        logic.on_setpoint(_sp(8, 1479 | 32, vx=3.0), i * 0.05)
    assert not logic.stream_alive(0.5)
    assert logic.set_mode("OFFBOARD", 0.5)[0] == TEMPORARILY_REJECTED
    assert "SET_POSITION_TARGET_LOCAL_NED invalid" in texts
    # in LOCAL_NED the bits stay per axis: vx, vy flown with z held by position
    d = decode_setpoint(PX4, _sp(1, 0b110111100011, vx=3.0, vy=1.0, z=-10.0), here, 0.0, False)
    assert d.proof_of_life and d.guidance is not None
    assert d.guidance.velocity_ned_m_s == pytest.approx((3.0, 1.0, 0.0))
    assert d.guidance.position_ned_m[2] == -10.0


def test_px4_force_with_acceleration_is_dropped_and_acceleration_alone_is_proof_of_life() -> None:
    here = (0.0, 0.0, -10.0)
    accel_only = 0b110000111111  # 3135: afx, afy, afz used
    d = decode_setpoint(PX4, _sp(1, accel_only | 512, afx=1.0), here, 0.0, False)
    assert d.guidance is None and not d.proof_of_life and "force not supported" in d.notice
    d = decode_setpoint(PX4, _sp(8, 1479 | 512, vx=1.0), here, 0.0, False)  # FORCE, acceleration ignored
    assert d.guidance is not None and d.proof_of_life
    logic = _logic(PX4, "AUTO.LOITER")
    for i in range(4):
        logic.on_setpoint(_sp(1, accel_only, afx=1.0), 0.1 * i)
    assert logic.stream_alive(0.35) and logic.set_mode("OFFBOARD", 0.35)[0] == ACCEPTED
    _fly(logic, 0.35, 2.0, _sp(1, accel_only, afx=1.0))
    assert logic.mode == "OFFBOARD" and logic.model.vel[0] == pytest.approx(2.0, abs=0.3)  # 1 m/s² for 2 s
    assert abs(logic.model.vel[1]) < 0.05 and abs(logic.model.vel[2]) < 0.05


def test_px4_incomplete_setpoint_makes_the_position_controller_stop() -> None:
    # vx, vy used but neither z nor vz nor az: PositionControl::_inputValid() fails -> stop and wait
    logic = _logic(PX4, "AUTO.LOITER")
    sp = _sp(1, 0b100111100111, vx=4.0)
    for i in range(4):
        logic.on_setpoint(sp, 0.1 * i)
    assert logic.set_mode("OFFBOARD", 0.35)[0] == ACCEPTED  # still proof of life
    _fly(logic, 0.35, 2.0, sp)
    assert logic.mode == "OFFBOARD" and float(np.linalg.norm(logic.model.vel)) < 0.05


def test_arducopter_ekf_failsafe_lands_about_one_second_after_position_loss() -> None:
    texts: list[str] = []
    logic = _logic(ARDUCOPTER)
    logic._notify = lambda sev, text: texts.append(text)
    t = _fly(logic, 0.0, 1.0, _sp(8, 1479, vx=3.0))
    logic.set_position_ok(False, t)
    t = _fly(logic, t, 0.8, _sp(8, 1479, vx=3.0))
    assert logic.mode == "GUIDED"
    t = _fly(logic, t, 0.4, _sp(8, 1479, vx=3.0))
    assert logic.mode == "LAND" and "EKF variance" in texts
    _fly(logic, t, 3.0, _sp(8, 1479, vx=3.0))
    s = logic.model.snapshot()
    assert s.velocity_ned_m_s[2] > 0.3 and s.ground_speed_m_s < 0.3  # descending, no longer flying the target
    # FS_EKF_ACTION 2 = AltHold; a mode that needs no position (STABILIZE) is left alone
    logic = _logic(ARDUCOPTER)
    logic.params["FS_EKF_ACTION"] = 2.0
    logic.set_position_ok(False, 0.0)
    _fly(logic, 0.0, 1.2)
    assert logic.mode == "ALT_HOLD"
    logic = _logic(ARDUCOPTER, "STABILIZE")
    logic.set_position_ok(False, 0.0)
    _fly(logic, 0.0, 2.0)
    assert logic.mode == "STABILIZE"


def test_px4_offboard_without_local_position_fails_over_to_com_obl_rc_act() -> None:
    with_rc = dataclasses.replace(PX4, manual_control=True)
    # Altitude without the pilot's RC cannot run: Return, which needs a position: a descent
    for personality, action, expected in (
        (PX4, 5.0, "AUTO.LAND"),
        (with_rc, 1.0, "ALTCTL"),
        (PX4, 1.0, "AUTO.LAND"),
        (PX4, 4.0, "AUTO.LAND"),
    ):
        texts: list[str] = []
        logic = _logic(personality, "AUTO.LOITER")
        logic._notify = lambda sev, text, texts=texts: texts.append(text)
        logic.params["COM_OBL_RC_ACT"] = action
        sp = _sp(8, 1479, vx=2.0)
        t = _fly(logic, 0.0, 0.3, sp)
        assert logic.set_mode("OFFBOARD", t)[0] == ACCEPTED
        logic.set_position_ok(False, t)
        t = _fly(logic, t, 0.8, sp)
        assert logic.mode == "OFFBOARD"
        _fly(logic, t, 0.4, sp)
        # Hold needs a position: PX4 descends (reported as AUTO.LAND)
        assert logic.mode == expected, action
        assert any(text.startswith("Failsafe") and expected in text for text in texts), texts


def test_px4_preflight_disarm_counts_in_offboard_on_the_ground() -> None:
    texts: list[str] = []
    logic = _logic(PX4, "AUTO.LOITER", height_m=0.0)
    logic._notify = lambda sev, text: texts.append(text)
    logic.arm(0.0)
    sp = _sp(8, 1479)  # zero velocity: never takes off
    t = _fly(logic, 0.0, 0.3, sp)
    assert logic.set_mode("OFFBOARD", t)[0] == ACCEPTED
    t = _fly(logic, t, 9.0, sp)
    assert logic.armed and logic.task == "velocity"
    _fly(logic, t, 1.5, sp)
    assert not logic.armed and "Disarmed by auto preflight disarming" in texts


def _touchdown_and_disarm_s(
    logic: FlightLogic, sp: dict | None, seconds: float = 30.0
) -> tuple[float, float]:
    """Step until disarmed: (first time on the ground, time disarmed)."""
    t, down, step = 0.0, math.nan, 0.05
    while logic.armed and t < seconds:
        t = _fly(logic, t, step, sp)
        if math.isnan(down) and logic.model.on_ground:
            down = t
    return down, t


def test_px4_disarms_com_disarm_land_after_touching_down_in_any_mode() -> None:
    """Once flown, PX4 disarms 2 s (COM_DISARM_LAND) after its land detector says landed, in
    OFFBOARD too; the fake waited the preflight 10 s, or disarmed AUTO.LAND at the touchdown."""
    for mode, sp in (("OFFBOARD", _sp(8, 1479, vz=1.0)), ("AUTO.LAND", None)):
        logic = _logic(PX4, "AUTO.LOITER", height_m=3.0)
        if sp is not None:
            _fly(logic, 0.0, 0.3, sp)
        assert logic.set_mode(mode, 0.3)[0] == ACCEPTED
        down, off = _touchdown_and_disarm_s(logic, sp)
        assert 1.9 <= off - down <= 2.6, (mode, down, off)


def test_arducopter_land_disarms_once_its_land_detector_says_landed() -> None:
    logic = _logic(ARDUCOPTER, "LAND", height_m=3.0)
    down, off = _touchdown_and_disarm_s(logic, None)
    assert 0.9 <= off - down <= 1.6, (down, off)  # LAND_DETECTOR_TRIGGER_SEC, not the same tick


def test_arducopter_position_only_target_never_times_out() -> None:
    logic = _logic(ARDUCOPTER)
    logic.on_setpoint(_sp(1, 0b110111111000, x=60.0, z=-10.0), 0.0)  # GUID_TIMEOUT is 3 s
    _fly(logic, 0.0, 14.0)
    assert logic.model.pos[0] == pytest.approx(60.0, abs=0.5) and logic.task == "velocity"


def test_arducopter_dispatch_force_accel_and_pos_accel() -> None:
    here = (0.0, 0.0, -10.0)
    # position + acceleration without velocity: the else branch, the vehicle stops
    d = decode_setpoint(ARDUCOPTER, _sp(1, 0b110000111000, x=30.0, z=-10.0), here, 0.0, True)
    assert d.stop and d.guidance is None
    # FORCE with the acceleration used while flying: rejected and the vehicle stops (init(true))
    logic = _logic(ARDUCOPTER)
    t = _fly(logic, 0.0, 2.0, _sp(8, 1479, vx=2.0))
    assert logic.on_setpoint(_sp(8, 0b010000000111 | 512, vx=2.0), t).startswith("stopped")
    _fly(logic, t, 2.0)
    assert float(np.linalg.norm(logic.model.vel)) < 0.1
    # FORCE with the acceleration ignored is flown
    assert logic.on_setpoint(_sp(8, 1479 | 512, vx=2.0), t) == "flown"
    # acceleration alone is flown (set_accel) and times out like a velocity target
    logic = _logic(ARDUCOPTER)
    accel_only = 0b010000111111
    assert logic.on_setpoint(_sp(8, accel_only, afx=1.0), 0.0) == "flown"
    _fly(logic, 0.0, 2.0)
    assert logic.model.vel[0] == pytest.approx(2.0, abs=0.3)
    _fly(logic, 2.0, 4.0)
    assert logic.task == "hold" and float(np.linalg.norm(logic.model.vel)) < 0.3


def test_arducopter_pos_vel_target_moves_with_its_velocity_and_timeout_keeps_the_position() -> None:
    logic = _logic(ARDUCOPTER)
    # position (0, 0, -10) with 2 m/s north: the target moves on at 2 m/s
    logic.on_setpoint(_sp(1, 0b110000000000 | 0b111 << 6, x=0.0, z=-10.0, vx=2.0), 0.0)
    _fly(logic, 0.0, 2.5)
    assert logic.model.vel[0] == pytest.approx(2.0, abs=0.3)
    _fly(logic, 2.5, 6.0)  # GUID_TIMEOUT 3 s: velocity dropped, holds at the target reached by then
    assert float(np.linalg.norm(logic.model.vel)) < 0.1
    assert logic.model.pos[0] == pytest.approx(6.0, abs=0.6)


def _flown_velocity(
    autopilot: str, type_mask: int, vx: float, vz: float, x: float = 0.0
) -> tuple[float, ...]:
    """Fly a body-frame setpoint for 10 s on the stepped fake; the velocity it settles at."""
    sp = dict(coordinate_frame=8 if type_mask == 1479 else 1, type_mask=type_mask, x=x, y=0.0, z=-60.0)
    sp |= dict(vx=vx, vy=0.0, vz=vz, afx=0.0, afy=0.0, afz=0.0, yaw=0.0, yaw_rate=0.0)
    ap = FakeAutopilot(autopilot, clock="stepped")
    try:
        ap.set_mode(ap.personality.follow_mode)
        ap.arm()
        ap.takeoff(60.0, teleport=True)
        for _ in range(200):
            ap.logic.on_setpoint(sp, ap.time_s)
            ap.advance(0.05)
        return tuple(ap.vehicle.velocity_ned_m_s)
    finally:
        ap.stop()


def test_arducopter_guided_flies_velocity_targets_beyond_its_waypoint_speeds() -> None:
    # velaccel_control_run clamps no speed: a daemon that sends 12 m/s forward, 2 m/s down gets
    # them flown (the fake clamped them to WPNAV_SPEED / WPNAV_SPEED_DN and hid such a command)
    v = _flown_velocity("arducopter", 1479, 12.0, 2.0)
    assert v[0] == pytest.approx(12.0, abs=0.05) and v[2] == pytest.approx(2.0, abs=0.05)
    far = _flown_velocity("arducopter", 0b0000_1111_1111_1000, 0.0, 0.0, x=5000.0)  # a position target
    assert math.hypot(far[0], far[1]) <= ARDUCOPTER.params["WPNAV_SPEED"] / 100.0 + 1e-6
    px4 = _flown_velocity("px4", 1479, 20.0, 3.0)  # PositionControl constrains to MPC_XY_VEL_MAX
    assert px4[0] <= PX4.params["MPC_XY_VEL_MAX"] + 1e-6 and px4[2] <= PX4.params["MPC_Z_VEL_MAX_DN"] + 1e-6
