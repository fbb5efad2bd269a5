"""Airframe model and flight rules without the network."""

from __future__ import annotations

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
    p = VehicleParams(velocity_time_constant_s=0.5, max_accel_xy_m_s2=100.0)
    m = _airborne(p)
    _run(m, Guidance(velocity_ned_m_s=(2.0, 0.0, 0.0)), 0.5)
    assert m.vel[0] == pytest.approx(2.0 * (1 - math.exp(-1.0)), rel=0.03)  # 63 % after one tau
    _run(m, Guidance(velocity_ned_m_s=(2.0, 0.0, 0.0)), 3.0)
    assert m.vel[0] == pytest.approx(2.0, abs=0.01)


def test_acceleration_speed_and_yaw_rate_limits() -> None:
    m = _airborne(VehicleParams(max_accel_xy_m_s2=2.0))
    _run(m, Guidance(velocity_ned_m_s=(30.0, 0.0, 0.0), yaw_rate_rad_s=5.0), 1.0, SpeedLimits(6.0, 2.0, 1.0))
    assert m.vel[0] == pytest.approx(2.0, abs=0.05)  # accel-limited ramp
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
    assert (
        abs(s.roll_rad) <= m.params.max_tilt_rad + 1e-9 and abs(s.pitch_rad) <= m.params.max_tilt_rad + 1e-9
    )
    assert s.position_ned_m[2] <= 0.0


def test_ground_stops_descent_and_motors_off_falls() -> None:
    m = MulticopterModel(None, (0.0, 0.0, -1.0))
    for _ in range(200):
        m.step(DT, Guidance(velocity_ned_m_s=(0.0, 0.0, 1.0)), FAST, motors_on=True)
    assert m.on_ground and m.pos[2] == 0.0 and m.vel[2] == 0.0
    m = _airborne()
    for _ in range(50):
        m.step(DT, Guidance(velocity_ned_m_s=(5.0, 0.0, 0.0)), FAST, motors_on=False)
    assert m.vel[2] > 0.0 and m.roll == 0.0 and m.pitch == 0.0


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
    # ArduCopter group semantics: one vel bit ignores all velocity; FORCE rejected
    d = decode_setpoint(ARDUCOPTER, _sp(1, 0b110111001111, vx=3.0), here, 0.0, True)
    assert d.stop and d.guidance is None
    assert decode_setpoint(ARDUCOPTER, _sp(8, 1479 | 512, vx=1.0), here, 0.0, True).reason.startswith("FORCE")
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
