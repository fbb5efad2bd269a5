"""Controller step responses respect every speed, acceleration and jerk limit; floor and deadbands."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control import ControlConfig, FollowController, FollowState
from control.follow_law import FLOOR_RAMP_M, deadband, floor_scale, vertical_speed
from control.limits import ScalarLimiter, VectorLimiter
from tests.control.scene import Scene

DT = 0.05


def _step_run(cfg: ControlConfig, scene: Scene, seconds: float):
    ctl = FollowController(cfg)
    ctl.operator_confirm()
    out = []
    for i in range(round(seconds / DT)):
        t = round(i * DT, 9)
        out.append(ctl.update(scene.observation(t), scene.vehicle(t), t))
    return out


def _check_limits(sps, cfg: ControlConfig, tol: float = 1e-6):
    f = cfg.follow
    v = np.array([[s.vx_m_s, s.vy_m_s] for s in sps])  # static vehicle, yaw 0: body = NED
    vz = np.array([s.vz_m_s for s in sps])
    yr = np.array([s.yaw_rate_rad_s for s in sps])
    assert np.all(np.linalg.norm(v, axis=1) <= f.max_horizontal_speed_m_s + tol)
    assert np.all(vz <= f.max_descent_m_s + tol) and np.all(vz >= -f.max_climb_m_s - tol)
    assert np.all(np.abs(yr) <= math.radians(f.max_yaw_rate_deg_s) + tol)
    a = np.diff(v, axis=0) / DT
    j = np.diff(a, axis=0) / DT
    assert np.all(np.linalg.norm(a, axis=1) <= f.max_horizontal_accel_m_s2 + tol)
    assert np.all(np.linalg.norm(j, axis=1) <= f.max_horizontal_jerk_m_s3 + tol)
    az = np.diff(vz) / DT
    assert np.all(np.abs(az) <= f.max_vertical_accel_m_s2 + tol)
    assert np.all(np.abs(np.diff(az) / DT) <= f.max_vertical_jerk_m_s3 + tol)
    ay = np.diff(yr) / DT
    assert np.all(np.abs(ay) <= math.radians(f.max_yaw_accel_deg_s2) + tol)
    assert np.all(np.abs(np.diff(ay) / DT) <= math.radians(f.max_yaw_jerk_deg_s3) + tol)
    return v, vz, yr


@pytest.mark.parametrize("height_m", [8.0, 20.0])
def test_step_response_far_target_off_axis(height_m):
    cfg = ControlConfig.from_dict({"camera": {"mount_pitch_deg": -20.0}})
    scene = Scene(cfg, distance_m=40.0, height_m=height_m)
    scene.target = np.array([40.0 * math.cos(math.radians(35)), 40.0 * math.sin(math.radians(35))])
    sps = _step_run(cfg, scene, 8.0)
    assert all(s.follow_state is FollowState.TRACKING for s in sps[1:])
    v, vz, yr = _check_limits(sps, cfg)
    f = cfg.follow
    # the limits are reached, not just respected: full speed toward the target, full yaw rate right
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(f.max_horizontal_speed_m_s, rel=1e-6)
    assert yr.max() == pytest.approx(math.radians(f.max_yaw_rate_deg_s), rel=1e-6)
    heading = math.degrees(math.atan2(v[-1, 1], v[-1, 0]))
    assert heading == pytest.approx(35.0, abs=2.0)
    if height_m > f.follow_height_m:
        assert vz.max() == pytest.approx(f.max_descent_m_s, rel=1e-6)


def test_step_response_target_too_close_backs_off():
    cfg = ControlConfig.from_dict({"camera": {"mount_pitch_deg": -45.0}})
    scene = Scene(cfg, distance_m=5.0)
    sps = _step_run(cfg, scene, 4.0)
    v, _, _ = _check_limits(sps, cfg)
    assert v[-1, 0] < -3.0  # backs away at the range gain's speed


def test_hard_floor_never_descends_and_climbs_below_it():
    cfg = ControlConfig.from_dict({})
    f = cfg.follow
    assert vertical_speed(f.min_height_m - 0.5, f) == -f.floor_climb_m_s
    for h in np.linspace(0.0, 50.0, 101):
        vd = vertical_speed(float(h), f)
        if h <= f.min_height_m:
            assert vd < 0.0
        assert vd <= f.height_gain_per_s * max(h - f.min_height_m, 0.0) + 1e-12
    scene = Scene(cfg, height_m=f.min_height_m - 1.0)
    sps = _step_run(cfg, scene, 3.0)
    assert all(s.vz_m_s <= 0.0 for s in sps)
    assert sps[-1].vz_m_s == pytest.approx(-f.floor_climb_m_s)


@pytest.mark.parametrize("below_m", [0.01, 0.0])
def test_hard_floor_drops_a_descent_on_the_tick_it_is_reached(below_m):
    """A descent under way must stop at the floor at once, not ramp down within the limits."""
    cfg = ControlConfig.from_dict({})
    f = cfg.follow
    scene = Scene(cfg, height_m=20.0)
    ctl = FollowController(cfg)
    ctl.operator_confirm()
    for i in range(round(2.0 / DT)):
        t = round(i * DT, 9)
        sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
    assert sp.vz_m_s == pytest.approx(f.max_descent_m_s)  # the limiter is commanding the descent
    scene.height_m = f.min_height_m - below_m
    for i in range(1, 10):
        t = round(2.0 + i * DT, 9)
        sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
        assert sp.vz_m_s <= 0.0, (i, sp.vz_m_s)


def test_deadbands():
    assert deadband(0.1, 0.2) == 0.0
    assert deadband(-0.5, 0.2) == pytest.approx(-0.3)
    cfg = ControlConfig.from_dict({"follow": {"range_deadband_m": 1.0, "yaw_deadband_deg": 3.0}})
    scene = Scene(cfg, distance_m=10.5)
    scene.target = np.array([10.5 * math.cos(math.radians(1.0)), 10.5 * math.sin(math.radians(1.0))])
    sps = _step_run(cfg, scene, 3.0)
    assert abs(sps[-1].vx_m_s) < 0.05 and abs(sps[-1].yaw_rate_rad_s) < 1e-3


@pytest.mark.parametrize("dt", [0.01, 0.05, 0.1])
def test_limiters_alone(dt):
    rng = np.random.default_rng(3)
    lim = VectorLimiter(2, 10.0, 4.0, 8.0)
    sc = ScalarLimiter(-2.0, 1.5, 2.0, 5.0)
    targets = [np.array([30.0, 5.0])] * int(4 / dt) + [np.array([-3.0, -9.0])] * int(4 / dt)
    targets += [rng.normal(size=2) * 6 for _ in range(100)] + [np.zeros(2)] * int(6 / dt)
    vs, ss = [], []
    for i, tg in enumerate(targets):
        vs.append(lim.step(tg, dt))
        ss.append(sc.step(5.0 if i < len(targets) // 2 else -5.0, dt))
    v = np.array(vs)
    a = np.diff(v, axis=0) / dt
    assert np.linalg.norm(v, axis=1).max() <= 10.0 + 1e-9
    assert np.linalg.norm(a, axis=1).max() <= 4.0 + 1e-9
    assert np.linalg.norm(np.diff(a, axis=0) / dt, axis=1).max() <= 8.0 + 1e-6
    assert np.allclose(v[-1], 0.0)  # settles exactly on the target
    s = np.array(ss)
    assert s.max() == pytest.approx(1.5) and s.min() == pytest.approx(-2.0)
    assert np.abs(np.diff(s) / dt).max() <= 2.0 + 1e-9


def test_floor_scale_ramps_horizontal_speed_in_above_the_floor():
    f = ControlConfig().follow
    assert floor_scale(f.min_height_m - 1.0, f) == 0.0
    assert floor_scale(f.min_height_m, f) == 0.0
    assert floor_scale(f.min_height_m + FLOOR_RAMP_M / 2, f) == pytest.approx(0.5)
    assert floor_scale(f.min_height_m + FLOOR_RAMP_M, f) == 1.0
    assert floor_scale(f.follow_height_m, f) == 1.0


@pytest.mark.parametrize("height_m", [1.0, 2.0, 3.0])
def test_no_horizontal_motion_at_or_below_the_floor(height_m):
    """Like PX4 follow below its safety altitude: climb first; yaw still keeps the target in view."""
    cfg = ControlConfig.from_dict({"camera": {"mount_pitch_deg": -10.0}})
    f = cfg.follow
    scene = Scene(cfg, distance_m=25.0, height_m=height_m)
    scene.target = np.array([25.0 * math.cos(math.radians(20)), 25.0 * math.sin(math.radians(20))])
    sps = _step_run(cfg, scene, 4.0)
    assert sps[-1].follow_state is FollowState.TRACKING
    assert all(s.vx_m_s == 0.0 and s.vy_m_s == 0.0 for s in sps)
    assert sps[-1].vz_m_s == pytest.approx(-f.floor_climb_m_s)
    assert max(s.yaw_rate_rad_s for s in sps) > 0.1


def test_horizontal_speed_is_reduced_just_above_the_floor():
    cfg = ControlConfig.from_dict({"camera": {"mount_pitch_deg": -10.0}})
    f = cfg.follow
    low = _step_run(cfg, Scene(cfg, distance_m=12.0, height_m=f.min_height_m + FLOOR_RAMP_M / 2), 4.0)
    high = _step_run(cfg, Scene(cfg, distance_m=12.0, height_m=f.follow_height_m), 4.0)
    assert low[-1].follow_state is high[-1].follow_state is FollowState.TRACKING
    assert 0.0 < low[-1].vx_m_s < high[-1].vx_m_s < f.max_horizontal_speed_m_s


@pytest.mark.parametrize("dt", [0.05, 0.18, 0.2, 0.3, 1.0])
def test_landing_on_the_target_respects_the_acceleration_limit(dt):
    f = ControlConfig().follow
    yaw_max = math.radians(f.max_yaw_rate_deg_s)
    accel = math.radians(f.max_yaw_accel_deg_s2)
    yaw = ScalarLimiter(-yaw_max, yaw_max, accel, math.radians(f.max_yaw_jerk_deg_s3))
    for target in np.linspace(0.0, yaw_max, 50):
        yaw.reset(0.0)
        assert abs(yaw.step(float(target), dt)) / dt <= accel + 1e-9
    lim = VectorLimiter(2, 10.0, 4.0, 8.0)
    out = lim.step(np.array([8.0 * dt * dt, 0.0]), dt)  # within jerk * dt^2, beyond accel * dt at 1 s
    assert np.linalg.norm(out) / dt <= 4.0 + 1e-9
