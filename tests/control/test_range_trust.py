"""An uncertain (dead-reckoned) range must not drive the vehicle; yaw keeps following the bearing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control import ControlConfig, FollowController
from control.bearing import BearingModel
from control.config import ControlConfigError
from control.follow_law import follow_command, range_weight
from control.kalman import Estimate
from control.types import AttitudeSample, TargetObservation, VehicleState
from tests.control.kinematic_world import PERSON, Drone, box_corners, project_box


def _estimate(range_m: float, sigma_m: float, speed_m_s: float = 1.0) -> Estimate:
    return Estimate(
        0.0, math.radians(10.0), 0.0, -0.6, 0.0, 0.01, 0.01, range_m, speed_m_s, speed_m_s, sigma_m
    )


def test_horizontal_command_fades_with_the_relative_range_sigma():
    f = ControlConfig().follow
    sure = follow_command(_estimate(24.0, 0.3), 0.0, 0.0, (0.0, 0.0), 8.0, f)
    lost = follow_command(_estimate(24.0, 12.0), 0.0, 0.0, (0.0, 0.0), 8.0, f)
    assert math.hypot(sure.vn_m_s, sure.ve_m_s) > 5.0 and sure.range_weight == 1.0
    assert lost.vn_m_s == lost.ve_m_s == 0.0 and lost.range_weight == 0.0
    assert lost.yaw_rate_rad_s == pytest.approx(sure.yaw_rate_rad_s) and lost.yaw_rate_rad_s > 0.1
    # linear in between; relative to the follow distance at close range
    mid = 0.5 * (f.range_trust_rel_sigma + f.range_ignore_rel_sigma)
    assert range_weight(20.0, 20.0 * mid, f) == pytest.approx(0.5)
    assert range_weight(2.0, 1.0, f) == 1.0 and range_weight(0.0, 1.0, f) == 1.0


def test_thresholds_must_be_ordered():
    with pytest.raises(ControlConfigError, match="range_ignore_rel_sigma"):
        ControlConfig.from_dict({"follow": {"range_trust_rel_sigma": 0.3, "range_ignore_rel_sigma": 0.2}})


def test_no_closing_on_a_dead_reckoned_range():
    """A walker (2 m/s away) stops while its box is cut by the bottom border: no range fixes, the
    range filter dead-reckons the old speed. Without the guard the vehicle crept to 4.7 m."""
    cfg = ControlConfig()
    ctl = FollowController(cfg)
    model = BearingModel(cfg.camera)
    height_px = cfg.camera.height_px
    drone = Drone(np.array([0.0, 0.0, -cfg.follow.follow_height_m]), 0.0)
    cut = (6.0, 14.0)
    ctl.operator_confirm()
    dt = 1.0 / 30.0
    closest = math.inf
    weights = []
    for i in range(round(14.0 / dt)):
        t = i * dt
        att = drone.attitude()
        target = np.array([10.0 + 2.0 * (min(max(t, 2.0), 7.0) - 2.0), 0.0])
        box = project_box(model, drone.pos_ned_m, att, box_corners(target, 0.0, PERSON), clip=True)
        assert box is not None
        x, y, w, h = box
        if cut[0] <= t < cut[1]:  # same centre, bottom at the border: only the range sources go
            cy = y + h / 2.0
            y, h = cy - (height_px - cy), 2.0 * (height_px - cy)
        obs = TargetObservation(x, y, w, h, 0.9, t, tracker_state="tracking", target_class="person")
        veh = VehicleState(
            t, -drone.pos_ned_m[2], tuple(drone.vel_ned_m_s), True, True, AttitudeSample(t, *att)
        )
        drone.step(ctl.update(obs, veh, t), dt)
        if t >= cut[0]:
            closest = min(closest, float(np.hypot(*(target - drone.pos_ned_m[:2]))))
        elif t > 1.0:
            weights.append(ctl.telemetry()["range_weight"])
    assert all(wt == 1.0 for wt in weights)  # normal tracking is not affected
    assert ctl.telemetry()["range_weight"] == 0.0
    assert closest > 8.0
