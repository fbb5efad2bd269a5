"""Bearing/range Kalman filter: convergence at constant angular rate, gating, prediction, unwrap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control import ControlConfig, FollowController, FollowState, TargetObservation
from control.bearing import Bearing
from control.config import FilterConfig
from control.kalman import BearingRangeFilter
from tests.control.scene import Scene


def _track(kf: BearingRangeFilter, az_rate: float, el_rate: float, n: int, sigma: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    az0, el0 = math.radians(30.0), math.radians(-35.0)
    for i in range(n):
        t = i / 30.0
        kf.update_angles(
            t, az0 + az_rate * t + rng.normal(0, sigma), el0 + el_rate * t + rng.normal(0, sigma), 1.0
        )
    t_end = (n - 1) / 30.0
    return t_end, az0 + az_rate * t_end, el0 + el_rate * t_end


def test_converges_on_constant_angular_rate():
    cfg = FilterConfig(angle_sigma_deg=0.5)
    kf = BearingRangeFilter(cfg)
    sigma = math.radians(0.5)
    az_rate, el_rate = math.radians(12.0), math.radians(-3.0)
    rng = np.random.default_rng(0)
    az0, el0 = math.radians(30.0), math.radians(-35.0)
    errs, rate_errs = [], []
    for i in range(150):
        t = i / 30.0
        az, el = az0 + az_rate * t, el0 + el_rate * t
        kf.update_angles(t, az + rng.normal(0, sigma), el + rng.normal(0, sigma), 1.0)
        est = kf.estimate_at(t)
        if t >= 2.0:
            errs.append([est.azimuth_rad - az, est.elevation_rad - el])
            rate_errs.append([est.azimuth_rate_rad_s - az_rate, est.elevation_rate_rad_s - el_rate])
    rms = np.degrees(np.sqrt(np.mean(np.square(errs), axis=0)))
    rate_rms = np.degrees(np.sqrt(np.mean(np.square(rate_errs), axis=0)))
    # converged: no lag on a constant rate, and smoother than the raw 0.5 deg measurements
    assert abs(np.degrees(np.mean(errs, axis=0))).max() < 0.2
    assert rms.max() < 0.4
    assert rate_rms.max() < 3.0
    assert abs(np.degrees(np.mean(rate_errs, axis=0))).max() < 0.5


def test_rejects_5_sigma_outlier_and_keeps_state():
    cfg = FilterConfig(angle_sigma_deg=0.5, gate_sigma=4.0)
    kf = BearingRangeFilter(cfg)
    az_rate = math.radians(10.0)
    t, _, _ = _track(kf, az_rate, 0.0, 90, math.radians(0.5))
    t1 = t + 1 / 30
    before = kf.estimate_at(t1)
    assert before is not None
    # innovation std at t1: sqrt(P_pred + R); place the measurement 5 of them away in elevation
    s = math.hypot(before.elevation_sigma_rad, math.radians(0.5))
    res = kf.update_angles(t1, before.azimuth_rad, before.elevation_rad + 5.0 * s, 1.0)
    assert not res.accepted
    assert res.mahalanobis == pytest.approx(5.0, rel=0.05)
    after = kf.estimate_at(t1)
    assert after is not None
    assert after.elevation_rad == pytest.approx(before.elevation_rad, abs=1e-12)
    # a 2-sigma measurement passes
    assert kf.update_angles(
        t1 + 1 / 30, before.azimuth_rad + az_rate / 30, before.elevation_rad + 2.0 * s, 1.0
    ).accepted


def test_confidence_scales_measurement_noise():
    outcomes = []
    for conf in (1.0, 0.3):
        kf = BearingRangeFilter(FilterConfig())
        _track(kf, 0.0, 0.0, 60, 0.0)
        before = kf.estimate_at(2.0)
        kf.update_angles(2.0, before.azimuth_rad + math.radians(1.0), before.elevation_rad, conf)
        outcomes.append(kf.estimate_at(2.0).azimuth_rad - before.azimuth_rad)
    assert 0 < outcomes[1] < outcomes[0] / 3  # a low-confidence box moves the estimate much less


def test_predicts_through_missing_measurements():
    kf = BearingRangeFilter(FilterConfig())
    az_rate = math.radians(8.0)
    t, az, _ = _track(kf, az_rate, 0.0, 90, math.radians(0.2))
    est = kf.estimate_at(t + 1.0)
    assert abs(math.degrees(est.azimuth_rad - (az + az_rate))) < 1.0
    assert est.azimuth_sigma_rad > kf.estimate_at(t).azimuth_sigma_rad  # uncertainty grows


def test_azimuth_unwraps_across_180():
    kf = BearingRangeFilter(FilterConfig())
    rate = math.radians(30.0)
    for i in range(120):  # 175 deg -> 175 + 120 deg
        t = i / 30.0
        az = math.radians(175.0) + rate * t
        wrapped = (az + math.pi) % (2 * math.pi) - math.pi
        assert kf.update_angles(t, wrapped, math.radians(-30.0), 1.0).accepted
    est = kf.estimate_at(119 / 30.0)
    assert math.degrees(est.azimuth_rad) == pytest.approx(175.0 + 30.0 * 119 / 30.0, abs=0.5)
    assert math.degrees(est.azimuth_rate_rad_s) == pytest.approx(30.0, abs=1.0)


def test_range_filter_uses_vehicle_closing_speed_as_input():
    kf = BearingRangeFilter(FilterConfig())
    kf.update_angles(0.0, 0.0, -0.6, 1.0)
    # the target walks away at 1.5 m/s while the vehicle closes at 1.5 m/s: the range stays 10 m
    for i in range(90):
        t = i / 30.0
        kf.update_angles(t, 0.0, -0.6, 1.0, 1.5)
        kf.update_range(t, 10.0, 0.3, 1.5)
    est = kf.estimate_at(3.0, 1.5)
    assert est.range_m == pytest.approx(10.0, abs=0.2)
    assert est.target_speed_along_m_s == pytest.approx(1.5, abs=0.2)
    assert est.range_rate_m_s == pytest.approx(0.0, abs=0.2)
    # a range 8 sigma off is gated
    assert not kf.update_range(3.01, 20.0, 0.3, 1.5).accepted


def test_controller_restarts_filter_after_repeated_confident_rejections():
    """The tracker jumps to a new place and stays there confidently: after N rejections the filter
    restarts on it instead of coasting forever."""
    cfg = ControlConfig.from_dict({"filter": {"reset_after_rejections": 4}})
    scene = Scene(cfg)
    ctl, t = _following(cfg, scene)
    good = scene.observation(t)
    reasons = []
    for _ in range(11):
        t = round(t + 0.05, 9)
        jumped = TargetObservation(good.x_px + 300, good.y_px, good.w_px, good.h_px, 0.9, t)
        reasons.append(ctl.update(jumped, scene.vehicle(t), t).reason)
    assert sum(r.startswith("observation rejected: bearing gated") for r in reasons) == 3
    assert "filter restarted" in reasons[3]
    # the restarted track still needs the re-acquire streak before following again
    assert sum(r == "" for r in reasons) == len(reasons) - 3 - (cfg.supervisor.reacquire_frames - 1)
    assert ctl.state is FollowState.TRACKING
    assert ctl.telemetry()["bearing_az_deg"] == pytest.approx(ctl.telemetry()["kf_az_deg"], abs=1.0)


def test_sigma_scale_trusts_a_cut_axis_less():
    moved = []
    for scale in ((1.0, 1.0), (1.0, 5.0)):
        kf = BearingRangeFilter(FilterConfig())
        _track(kf, 0.0, 0.0, 60, 0.0)
        before = kf.estimate_at(2.0)
        kf.update_angles(2.0, before.azimuth_rad, before.elevation_rad + math.radians(1.0), 1.0, 0.0, scale)
        moved.append(kf.estimate_at(2.0).elevation_rad - before.elevation_rad)
    assert 0 < moved[1] < moved[0] / 4


def test_range_filter_restarts_after_repeated_rejections():
    kf = BearingRangeFilter(FilterConfig(reset_after_rejections=3))
    kf.update_angles(0.0, 0.0, -0.6, 1.0)
    for i in range(30):
        kf.update_range(i / 30, 10.0, 0.3)
    results = [kf.update_range(1.0 + i / 30, 25.0, 0.3) for i in range(4)]
    assert [r.accepted for r in results] == [False, False, False, True]
    assert results[3].reason == "range filter restarted"
    assert kf.predicted_range()[0] == pytest.approx(25.0)


def test_non_finite_measurements_are_rejected_and_keep_state():
    """``nan > gate`` is False: a NaN must not pass the gate and poison the filter."""
    kf = BearingRangeFilter(FilterConfig())
    assert not kf.update_angles(0.0, math.nan, -0.5, 0.9).accepted  # nor start the filter
    assert not kf.initialized
    kf.update_angles(0.0, 0.1, -0.5, 0.9)
    kf.update_range(0.0, 10.0, 1.0)
    for az, el in ((math.nan, -0.5), (0.1, math.inf)):
        assert not kf.update_angles(0.1, az, el, 0.9).accepted
    assert not kf.update_range(0.1, math.nan, 1.0).accepted
    assert not kf.update_range(0.1, 10.0, math.nan).accepted
    assert kf.finite and kf.rejections_in_row == 0
    assert kf.update_angles(0.2, 0.1, -0.5, 0.9).accepted
    assert kf.predicted_range()[0] == pytest.approx(10.0)


def _following(cfg: ControlConfig, scene: Scene) -> tuple[FollowController, float]:
    ctl = FollowController(cfg)
    ctl.operator_confirm()
    t = 0.0
    for i in range(20):
        t = round(i * 0.05, 9)
        ctl.update(scene.observation(t), scene.vehicle(t), t)
    assert ctl.state is FollowState.TRACKING
    return ctl, t


def _good_frames(ctl: FollowController, scene: Scene, t: float, n: int) -> tuple[float, str]:
    reason = ""
    for _ in range(n):
        t = round(t + 0.05, 9)
        reason = ctl.update(scene.observation(t), scene.vehicle(t), t).reason
    return t, reason


def test_nan_bearing_is_a_malformed_observation(monkeypatch):
    """Undistortion can give NaN rays for some pixels: hold, keep the filter, re-acquire."""
    cfg = ControlConfig.from_dict({})
    scene = Scene(cfg, distance_m=20.0)
    ctl, t = _following(cfg, scene)
    real = ctl._model.bearing
    monkeypatch.setattr(ctl._model, "bearing", lambda *a, **k: Bearing(math.nan, math.nan))
    t = round(t + 0.05, 9)
    sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
    assert "bearing not finite" in sp.reason and ctl.state is FollowState.HOLD
    monkeypatch.setattr(ctl._model, "bearing", real)
    assert ctl._filter.finite
    _good_frames(ctl, scene, t, cfg.supervisor.reacquire_frames)
    assert ctl.state is FollowState.TRACKING and ctl.telemetry()["kf_az_deg"] == pytest.approx(0.0, abs=0.5)


def test_non_finite_filter_state_is_reset():
    cfg = ControlConfig.from_dict({})
    scene = Scene(cfg, distance_m=20.0)
    ctl, t = _following(cfg, scene)
    ctl._filter._angles.x[:] = math.nan  # however it got there
    t, _ = _good_frames(ctl, scene, t, 1)
    assert ctl.state is FollowState.HOLD and "filter state not finite" in ctl.telemetry()["state_reason"]
    assert ctl._filter.finite
    _, reason = _good_frames(ctl, scene, t, cfg.supervisor.reacquire_frames + 1)
    assert ctl.state is FollowState.TRACKING and reason == ""
    assert ctl.telemetry()["kf_az_deg"] == pytest.approx(0.0, abs=0.5)
