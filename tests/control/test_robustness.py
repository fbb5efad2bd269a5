"""Whatever comes in, every setpoint is finite and within limits, and nothing raises."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import control.controller as controller_module
from control import (
    AttitudeSample,
    ControlConfig,
    FollowController,
    FollowState,
    Setpoint,
    TargetObservation,
    VehicleState,
)
from control.follow_law import FollowCommand
from tests.control.scene import Scene

CFG = ControlConfig.from_dict({})
BAD = [math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -1.0]


def _num(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.one_of(st.floats(lo, hi), st.sampled_from(BAD), st.floats(allow_nan=True, allow_infinity=True))


def _check(sp: Setpoint) -> None:
    f = CFG.follow
    vals = (sp.vx_m_s, sp.vy_m_s, sp.vz_m_s, sp.yaw_rate_rad_s, sp.t_s)
    assert all(isinstance(v, float) and math.isfinite(v) for v in vals), sp
    assert math.hypot(sp.vx_m_s, sp.vy_m_s) <= f.max_horizontal_speed_m_s + 1e-9
    assert -f.max_climb_m_s - 1e-9 <= sp.vz_m_s <= f.max_descent_m_s + 1e-9
    assert abs(sp.yaw_rate_rad_s) <= math.radians(f.max_yaw_rate_deg_s) + 1e-9
    if not sp.active:
        assert sp.is_zero


observations = st.builds(
    TargetObservation,
    x_px=_num(-100, 1400),
    y_px=_num(-100, 800),
    w_px=_num(-10, 2000),
    h_px=_num(-10, 2000),
    confidence=_num(0, 1),
    t_capture_s=_num(-1, 30),
    tracker_state=st.sampled_from(["tracking", "uncertain", "lost", "???"]),
    target_class=st.sampled_from([None, "person", "car", "whale"]),
    gimbal_pitch_rad=st.one_of(st.none(), _num(-1, 1)),
    image_width_px=st.one_of(st.none(), st.sampled_from([0, -5, 640, 1280, 10**9])),
    image_height_px=st.one_of(st.none(), st.sampled_from([0, 360, 720, 10**9])),
)
attitudes = st.builds(
    AttitudeSample, t_s=_num(0, 30), roll_rad=_num(-0.5, 0.5), pitch_rad=_num(-0.5, 0.5), yaw_rad=_num(-4, 4)
)
vehicles = st.builds(
    VehicleState,
    t_s=_num(0, 30),
    height_agl_m=st.one_of(st.none(), _num(-5, 50)),
    velocity_ned_m_s=st.one_of(st.none(), st.tuples(_num(-20, 20), _num(-20, 20), _num(-5, 5))),
    in_follow_mode=st.booleans(),
    armed=st.booleans(),
    attitude=st.one_of(st.none(), attitudes),
)
steps = st.lists(
    st.tuples(st.one_of(st.none(), observations), st.one_of(st.none(), vehicles), _num(-1, 30)),
    min_size=1,
    max_size=25,
)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(steps)
def test_arbitrary_inputs_give_finite_limited_setpoints(seq):
    """From a controller that follows (a target 20 m off: it moves), arbitrary inputs. Started
    disengaged, it had only ever made zeros, and the limits were never tried."""
    scene = Scene(CFG, distance_m=20.0)
    ctl = FollowController(CFG)
    ctl.operator_confirm()
    moving = 0
    for i in range(20):
        t = i * 0.05
        sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
        _check(sp)
        moving += not sp.is_zero
    assert moving > 0 and ctl.state == FollowState.TRACKING
    for obs, veh, now in seq:
        _check(ctl.update(obs, veh, now))
    assert isinstance(ctl.telemetry(), dict)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(st.one_of(st.none(), observations), st.sampled_from([0.05, 0.0, -0.5, 0.01, 3.0])),
        min_size=5,
        max_size=40,
    )
)
def test_garbage_mixed_into_a_good_track(seq):
    """A working track with bad boxes and clock glitches mixed in: limits hold throughout."""
    scene = Scene(CFG)
    ctl = FollowController(CFG)
    ctl.operator_confirm()
    t = 0.0
    for i in range(20):
        t = i * 0.05
        _check(ctl.update(scene.observation(t), scene.vehicle(t), t))
    for obs, dt in seq:
        t += dt
        use = obs if obs is not None else scene.observation(t)
        _check(ctl.update(use, scene.vehicle(t), t))


def _tracking(scene: Scene) -> tuple[FollowController, float]:
    ctl = FollowController(CFG)
    ctl.operator_confirm()
    t = 0.0
    for i in range(20):
        t = i * 0.05
        ctl.update(scene.observation(t), scene.vehicle(t), t)
    return ctl, t + 0.05


def test_unsafe_vehicle_state_gives_zero_with_reason():
    scene = Scene(CFG, distance_m=20.0)
    late = CFG.supervisor.max_state_age_s + 0.1
    cases = {  # reason: (changed fields, seconds after the last following tick)
        "height above ground unknown": (dict(height_agl_m=None), 0.05),
        "height above ground not finite or out of range": (dict(height_agl_m=math.nan), 0.05),
        "vehicle state is stale": (dict(t_s=-5.0), 0.05),
        "vehicle state time is not finite": (dict(t_s=math.inf), 0.05),
        "vehicle state from the future": (dict(t_s=1000.0), 0.05),
        # the vehicle state is fresh but no attitude sample has come since the last tick
        "attitude is stale": (dict(attitude=None), late),
    }
    for why, (change, delay) in cases.items():
        ctl, t = _tracking(scene)
        good = ctl.update(scene.observation(t), scene.vehicle(t), t)
        assert not good.is_zero  # it was following
        now = t + delay
        fields = dict(
            t_s=now,
            height_agl_m=scene.height_m,
            velocity_ned_m_s=(0.0, 0.0, 0.0),
            in_follow_mode=True,
            armed=True,
            attitude=scene.attitude(now),
        )
        fields.update(change)
        sp = ctl.update(None, VehicleState(**fields), now)
        assert sp.is_zero and sp.active and sp.reason == why
    ctl, t = _tracking(scene)
    assert ctl.update(None, None, t).reason == "no vehicle state"
    sp = FollowController(CFG).update(None, VehicleState(0.0, 8.0, (0.0, 0.0, 0.0), True, True), 0.0)
    assert sp.is_zero and sp.active and sp.reason == "no attitude received"


def test_bad_observations_are_rejected_with_a_reason():
    scene = Scene(CFG)
    ctl, t = _tracking(scene)
    good = scene.observation(t)
    bad = {
        "non-finite": TargetObservation(math.nan, good.y_px, good.w_px, good.h_px, 0.9, t),
        "far larger": TargetObservation(0.0, 0.0, 1e7, 1e7, 0.9, t),
        "from the future": TargetObservation(good.x_px, good.y_px, good.w_px, good.h_px, 0.9, t + 5.0),
        "confidence": TargetObservation(good.x_px, good.y_px, good.w_px, good.h_px, 7.0, t),
        "stale": TargetObservation(
            good.x_px, good.y_px, good.w_px, good.h_px, 0.9, t - CFG.supervisor.max_observation_age_s - 0.05
        ),
        # rays would use the calibrated size, the box check the given one
        "only one of width and height": TargetObservation(
            good.x_px, good.y_px, good.w_px, good.h_px, 0.9, t, image_width_px=640
        ),
    }
    for key, obs in bad.items():
        sp = ctl.update(obs, scene.vehicle(t), t)
        assert key in sp.reason
        t += 0.05
    ctl.update(scene.observation(t), scene.vehicle(t), t)
    sp = ctl.update(scene.observation(t - 0.2), scene.vehicle(t + 0.05), t + 0.05)
    assert "went backwards" in sp.reason


def test_stale_observations_do_not_keep_the_track():
    """Frames from a slow tracker, each too old when it arrives, must not count as seeing the target."""
    sup = CFG.supervisor
    scene = Scene(CFG, distance_m=20.0)
    ctl, t0 = _tracking(scene)
    last_good = t0 - 0.05
    late = sup.max_observation_age_s + 0.05
    states, stale = [], 0
    for i in range(60):
        now = round(t0 + i * 0.05, 9)
        captured = round(now - late, 9)
        obs = scene.observation(captured) if captured > last_good else None  # newer than the last good
        sp = ctl.update(obs, scene.vehicle(now), now)
        if obs is not None:
            stale += 1
            assert sp.reason == "observation rejected: observation is stale"
        states.append((now, sp.follow_state))
    assert stale > 2 * sup.reacquire_frames  # enough confident frames to re-acquire, were they fresh
    coast = next(i for i, (_, s) in enumerate(states) if s is FollowState.COASTING)
    assert states[coast][0] == pytest.approx(last_good + sup.loss_timeout_s, abs=0.05 + 1e-9)
    assert FollowState.TRACKING not in [s for _, s in states[coast:]]
    hold = next(t for t, s in states if s is FollowState.HOLD)
    assert hold == pytest.approx(last_good + sup.coast_time_s, abs=0.05 + 1e-9)


def _law_returning(value: float):
    def law(*_args, **_kwargs):
        return FollowCommand(value, value, value, value, 0.0, None, None)

    return law


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # inf in the limiter
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_follow_command_gives_zero_with_reason(monkeypatch, value):
    """A non-finite command from the follow law must become a zero stop and not poison the limiters."""
    scene = Scene(CFG, distance_m=20.0)
    ctl, t = _tracking(scene)
    with monkeypatch.context() as m:
        m.setattr(controller_module, "follow_command", _law_returning(value))
        sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
    assert sp.is_zero and sp.active and sp.reason == "non-finite command replaced by zero"
    t += 0.05
    sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
    _check(sp)
    assert not sp.is_zero and sp.reason == ""  # following again from the reset limiters


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_huge_command_is_clamped_to_every_limit(monkeypatch, sign):
    """Should the limiters let a huge command through, the setpoint still stays inside every limit."""
    f = CFG.follow
    scene = Scene(CFG, distance_m=20.0)
    ctl, t = _tracking(scene)
    monkeypatch.setattr(controller_module, "follow_command", _law_returning(sign * 1e6))
    for limiter in (ctl._horizontal, ctl._vertical, ctl._yaw):
        monkeypatch.setattr(limiter, "step", lambda target, _dt: target)  # limits nothing
    sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
    assert sp.active and sp.follow_state is FollowState.TRACKING
    # yaw 0 (body = NED): equal north and east commands share the speed limit evenly
    assert sp.vx_m_s == pytest.approx(sign * f.max_horizontal_speed_m_s / math.sqrt(2.0))
    assert sp.vy_m_s == pytest.approx(sign * f.max_horizontal_speed_m_s / math.sqrt(2.0))
    assert sp.vz_m_s == (f.max_descent_m_s if sign > 0 else -f.max_climb_m_s)
    assert sp.yaw_rate_rad_s == sign * math.radians(f.max_yaw_rate_deg_s)


def test_an_inactive_setpoint_is_always_zero(monkeypatch):
    """An inactive ("do not command") setpoint must never carry a velocity, whatever produced it."""
    scene = Scene(CFG, distance_m=20.0)
    ctl, t = _tracking(scene)

    def command(*_args, **_kwargs):
        return Setpoint(t, 3.0, -2.0, 1.0, 0.5, FollowState.TRACKING, False, "")

    monkeypatch.setattr(ctl, "_command", command)
    sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
    assert not sp.active and sp.is_zero


def test_clock_going_backwards_stops_and_holds():
    scene = Scene(CFG, distance_m=20.0)
    ctl, t = _tracking(scene)
    sp = ctl.update(scene.observation(t - 3.0), scene.vehicle(t - 3.0), t - 3.0)
    assert sp.is_zero and sp.reason == "time went backwards"
    assert ctl.state.value == "hold"


def test_clock_going_backwards_clears_the_histories_and_recovers():
    scene = Scene(CFG, distance_m=20.0)
    ctl = FollowController(CFG)
    ctl.operator_confirm()
    for i in range(20):
        t = 100.0 + i * 0.05
        ctl.update(scene.observation(t), scene.vehicle(t), t)
    assert ctl.state.value == "tracking"
    t = 50.0  # far behind everything stamped on the old clock
    assert ctl.update(scene.observation(t), scene.vehicle(t), t).reason == "time went backwards"
    for _ in range(20):
        t += 0.05
        sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
    assert ctl.state.value == "tracking" and sp.reason == "" and not sp.is_zero
    assert ctl._attitude.latest()[0] == pytest.approx(t)


def test_attitude_sample_from_the_future_is_dropped():
    """One bad timestamp must not make every later sample "go backwards" (nor look fresh)."""
    scene = Scene(CFG, distance_m=20.0)
    ctl, t = _tracking(scene)
    ctl.add_attitude(AttitudeSample(t + 3600.0, 0.0, 0.0, 0.0))
    for _ in range(40):
        t += 0.05
        sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
        assert sp.follow_state.value == "tracking" and not sp.is_zero, sp.reason
    assert ctl._attitude.latest()[0] == pytest.approx(t)


def test_stops_while_disengaged_are_inactive():
    """A pilot take-over stays a take-over through a bad clock: no active (zero) setpoints."""
    scene = Scene(CFG, distance_m=20.0)
    ctl, t = _tracking(scene)
    ctl.update(None, scene.vehicle(t, follow=False), t)
    ctl.update(None, scene.vehicle(t + 0.05), t + 0.05)  # back in the mode, not confirmed
    assert ctl.state.value == "disengaged"
    for now in (t, math.nan):
        sp = ctl.update(scene.observation(t), scene.vehicle(t), now)
        assert not sp.active and sp.reason in ("time went backwards", "now_s is not finite")
    # and through a telemetry gap: the pilot's GUIDED was overridden with active zeros
    sp = ctl.update(None, None, t + 0.1)
    assert not sp.active and sp.reason == "no vehicle state"


def test_internal_error_is_caught(monkeypatch):
    scene = Scene(CFG, distance_m=20.0)
    ctl, t = _tracking(scene)

    def boom(*_args, **_kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(ctl._filter, "estimate_at", boom)
    sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
    assert sp.is_zero and sp.active and "internal error" in sp.reason


def test_numpy_scalars_are_ordinary_numbers():
    scene = Scene(CFG)
    ctl = FollowController(CFG)
    ctl.operator_confirm()
    for i in range(10):
        t = i * 0.05
        o = scene.observation(t)
        obs = TargetObservation(
            np.float32(o.x_px),
            np.float32(o.y_px),
            np.float32(o.w_px),
            np.float32(o.h_px),
            np.float32(0.9),
            np.float64(t),
            image_width_px=np.int64(1280),
            image_height_px=np.int64(720),
        )
        sp = ctl.update(obs, scene.vehicle(t), np.float64(t))
        assert sp.reason == "", sp.reason
    assert sp.follow_state.value == "tracking"


def test_a_target_straight_below_turns_the_vehicle_no_yaw():
    """A down-looking camera, a person 2 cm off the nadir and 1 px of box noise: the azimuth swung
    by tens of degrees per frame and the vehicle spun at 25-50 deg/s over a target standing still."""
    cfg = ControlConfig.from_dict({"camera": {"mount_pitch_deg": -90.0}})
    scene = Scene(cfg, distance_m=0.02)
    rng = np.random.default_rng(1)
    ctl = FollowController(cfg)
    ctl.operator_confirm()
    yaw_rates = []
    for i in range(200):
        t = round(i * 0.05, 9)
        o = scene.observation(t)
        noisy = TargetObservation(
            *(v + rng.normal(0.0, 1.0) for v in (o.x_px, o.y_px, o.w_px, o.h_px)), 0.9, t
        )
        yaw_rates.append(ctl.update(noisy, scene.vehicle(t), t).yaw_rate_rad_s)
    assert max(abs(r) for r in yaw_rates) < 1e-9, max(yaw_rates)
