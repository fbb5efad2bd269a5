"""Closed loop in the kinematic world: a walker and a car stay in frame at the follow distance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control import ControlConfig, FollowState
from control.follow_law import follow_command
from control.kalman import Estimate
from tests.control.kinematic_world import CAR, PERSON, run_follow


def walker(t: float) -> tuple[np.ndarray, float]:
    """1.5 m/s straight for 10 s, then a 10 m radius turn."""
    v = 1.5
    if t < 10.0:
        return np.array([v * t, 0.0]), 0.0
    a = (t - 10.0) * v / 10.0
    return np.array([15.0 + 10.0 * math.sin(a), 10.0 * (1.0 - math.cos(a))]), a


def car(t: float) -> tuple[np.ndarray, float]:
    """From standstill at 2 m/s² to 8 m/s, then a 40 m radius turn."""
    if t < 4.0:
        return np.array([t * t, 0.0]), 0.0
    if t < 12.0:
        return np.array([16.0 + 8.0 * (t - 4.0), 0.0]), 0.0
    a = (t - 12.0) * 8.0 / 40.0
    return np.array([80.0 + 40.0 * math.sin(a), 40.0 * (1.0 - math.cos(a))]), a


@pytest.mark.parametrize(("path", "shape"), [(walker, PERSON), (car, CAR)], ids=["walker", "car"])
def test_follows_in_frame_at_distance(path, shape):
    cfg = ControlConfig.from_dict({})
    res = run_follow(path, shape, cfg, 25.0, noise_px=1.5, seed=4, settle_s=0.0)
    assert res.in_frame_fraction >= 0.99
    assert res.distance_rms_m <= 1.5
    states = [s.follow_state for s in res.setpoints[5:]]
    assert all(s is FollowState.TRACKING for s in states)
    speeds = [math.hypot(s.vx_m_s, s.vy_m_s) for s in res.setpoints]
    assert max(speeds) <= cfg.follow.max_horizontal_speed_m_s + 1e-9


# From 60 m at 8 m height the person is 7.6° below the horizon, at the top edge of the image of a
# camera pitched 35° down: the forward tilt of the acceleration tips it out for a while.
@pytest.mark.parametrize(("start_m", "min_in_frame"), [(20.0, 0.85), (30.0, 0.85), (60.0, 0.7)])
def test_a_far_selection_is_approached_without_overflying_the_target(start_m, min_in_frame):
    """Closing at range_gain × error arrived at speed: from 30 m the vehicle passed over the
    standing person (closest 0.0 m) and gave up; from 20 m it came within 3 m."""
    cfg = ControlConfig.from_dict({})
    res = run_follow(
        lambda t: (np.zeros(2), 0.0), PERSON, cfg, 20.0, noise_px=0.5, settle_s=0.0, start_distance_m=start_m
    )
    distance = res.distance_errors_m + cfg.follow.follow_distance_m
    assert distance.min() >= 0.7 * cfg.follow.follow_distance_m
    assert abs(distance[-1] - cfg.follow.follow_distance_m) <= 0.5
    assert res.setpoints[-1].follow_state is FollowState.TRACKING
    assert res.in_frame_fraction >= min_in_frame


def test_occlusion_coasts_then_recovers():
    """The walker is hidden for 1 s: the vehicle coasts on the prediction and picks it up again."""
    cfg = ControlConfig.from_dict({})
    hidden = (8.0, 9.0)
    res = run_follow(walker, PERSON, cfg, 14.0, noise_px=1.0, seed=2, settle_s=0.0, hidden_s=hidden)

    def at(t: float):
        return min(res.setpoints, key=lambda s: abs(s.t_s - t))

    assert at(8.5).follow_state is FollowState.COASTING
    assert at(8.5).vx_m_s > 0.3  # still moving with the target, decelerating
    assert at(8.9).vx_m_s < 0.7 * at(7.9).vx_m_s  # the coast fades (1.51 -> 0.76 m/s here)
    assert at(13.0).follow_state is FollowState.TRACKING
    assert np.abs(res.distance_errors_m).max() < 2.5


@pytest.mark.parametrize("angle_deg", [90.0, -135.0])
def test_follow_angle_moves_the_vehicle_around_the_target(angle_deg):
    cfg = ControlConfig.from_dict({"follow": {"follow_angle_deg": angle_deg}})
    res = run_follow(lambda t: (np.array([1.5 * t, 0.0]), 0.0), PERSON, cfg, 30.0, noise_px=1.5, settle_s=0.0)
    assert res.in_frame_fraction >= 0.99
    bearing = math.degrees(math.atan2(res.final_offset_ne_m[1], res.final_offset_ne_m[0]))
    assert bearing == pytest.approx(angle_deg, abs=5.0)  # the target walks north: course 0
    assert float(np.hypot(*res.final_offset_ne_m)) == pytest.approx(cfg.follow.follow_distance_m, abs=1.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_target_turning_back_at_the_vehicle_is_gone_round_not_lost(seed: int):
    """Followed from behind (follow angle 180°), the walker turns back at the drone: the angle
    error sits at ±180° and flipped sign with noise, sideways commands of ±10 m/s filled the speed
    limit, the range grew to 19-23 m and the target left the frame. Now the vehicle keeps going
    round the way it started, with at most a quarter turn's push."""

    def u_turn(t: float) -> tuple[np.ndarray, float]:
        if t < 8.0:
            return np.array([1.5 * t, 0.0]), 0.0
        return np.array([12.0 - 1.5 * (t - 8.0), 0.0]), math.pi

    cfg = ControlConfig.from_dict({"follow": {"follow_angle_deg": 180.0}})
    res = run_follow(u_turn, PERSON, cfg, 24.0, noise_px=1.5, seed=seed, settle_s=0.0)
    assert res.in_frame_fraction >= 0.99
    assert np.max(res.distance_errors_m) < 4.0  # 10 m wanted
    bearing = math.degrees(math.atan2(res.final_offset_ne_m[1], res.final_offset_ne_m[0]))
    assert abs(bearing) < 30.0  # behind the south-walking target again: north of it


def test_near_the_far_side_the_follow_angle_keeps_the_way_round_the_vehicle_goes():
    """Behind wanted (180°), the target walking SSW and the drone 10 m south of it: matching only
    the target's own sideways walk is no motion round it, so the shorter way (east) is taken; a
    vehicle already going round west (the azimuth turning anticlockwise) keeps going west."""
    cfg = ControlConfig.from_dict({"follow": {"follow_angle_deg": 180.0, "lateral_ff_gain": 0.0}}).follow
    course = math.radians(-150.0)
    t_across, t_along = 1.5 * math.sin(course), 1.5 * math.cos(course)

    def east_command(vehicle_east_m_s: float, az_rate_rad_s: float) -> float:
        est = Estimate(0.0, 0.0, az_rate_rad_s, -0.67, 0.0, 0.01, 0.01, 10.0, 0.0, t_along, 0.2)
        return follow_command(est, 0.0, 0.0, (0.0, vehicle_east_m_s), 8.0, cfg).ve_m_s

    assert east_command(t_across, 0.0) > 1.0  # matching the walk sideways: not going round
    assert east_command(0.0, t_across / 10.0) > 1.0  # standing still, the target walking by
    assert east_command(-2.0, (t_across + 2.0) / 10.0) < -1.0  # going round west already: keeps that way
