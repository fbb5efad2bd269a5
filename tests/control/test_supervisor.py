"""Lost-target state machine through the controller: transitions at the configured times."""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math

import numpy as np
import pytest

from control import ControlConfig, FollowController, FollowState, TargetObservation
from control.supervisor import Supervisor
from tests.control.scene import Scene

TICK = 0.05


def _cfg(give_up_time_s: float = 4.0) -> ControlConfig:
    return ControlConfig.from_dict(
        {
            "camera": {"capture_latency_s": 0.0},
            "supervisor": {
                "loss_timeout_s": 0.3,
                "coast_time_s": 1.0,
                "give_up_time_s": give_up_time_s,
                "reacquire_frames": 4,
                "reacquire_confidence": 0.7,
            },
        }
    )


def _run(ctl, scene, t0, t1, *, obs=True, conf=0.9, follow=True):
    states = []
    for i in range(round((t1 - t0) / TICK)):
        t = round(t0 + i * TICK, 9)  # exact tick times: transitions are compared to the config
        o = scene.observation(t, conf) if obs else None
        sp = ctl.update(o, scene.vehicle(t, follow=follow), t)
        states.append((t, sp))
    return states


def _states_after_tracking(ctl, scene, alter) -> list[FollowState]:
    """60 ticks from t = 1 s of frames at 0.5 confidence, each passed through ``alter(i, obs)``."""
    states = []
    for i in range(60):
        t = round(1.0 + i * TICK, 9)
        o = alter(i, scene.observation(t, 0.5))
        states.append(ctl.update(o, scene.vehicle(t), t).follow_state)
    return states


def _first(states, state):
    return next(t for t, sp in states if sp.follow_state is state)


def test_acquire_after_n_confident_frames():
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    states = _run(ctl, scene, 0.0, 1.0)
    # frame 4 (t = 0.15) completes the streak
    assert _first(states, FollowState.TRACKING) == pytest.approx(3 * TICK)
    assert all(sp.is_zero for t, sp in states if sp.follow_state is FollowState.ACQUIRING)


def test_low_confidence_frames_never_acquire_but_confirm_does():
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    states = _run(ctl, scene, 0.0, 1.0, conf=0.5)
    assert {sp.follow_state for _, sp in states} == {FollowState.ACQUIRING}
    ctl.operator_confirm()
    states = _run(ctl, scene, 1.0, 1.1, conf=0.5)
    assert states[0][1].follow_state is FollowState.TRACKING


def test_loss_transitions_at_configured_times(caplog):
    """HOLD and GIVE_UP must stop: never run the follow law, only brake to exactly zero and stay."""
    cfg = _cfg()
    # far, off to the right and above the follow height: the follow law commands all four axes
    scene = Scene(cfg, distance_m=25.0, height_m=12.0)
    scene.target = 25.0 * np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0))])
    ctl = FollowController(cfg)
    tracked = _run(ctl, scene, 0.0, 2.0)
    assert ctl.state is FollowState.TRACKING
    moving = tracked[-1][1]
    assert min(moving.vx_m_s, moving.vy_m_s, moving.vz_m_s, moving.yaw_rate_rad_s) > 0.5
    last_good = 2.0 - TICK
    with caplog.at_level(logging.INFO, logger="control"):
        states = _run(ctl, scene, 2.0, 8.0, obs=False)
    sup = cfg.supervisor
    assert _first(states, FollowState.COASTING) == pytest.approx(
        last_good + sup.loss_timeout_s, abs=TICK + 1e-9
    )
    assert _first(states, FollowState.COASTING) >= last_good + sup.loss_timeout_s - 1e-9
    assert _first(states, FollowState.HOLD) == pytest.approx(last_good + sup.coast_time_s, abs=1e-6)
    assert _first(states, FollowState.GIVE_UP) == pytest.approx(last_good + sup.give_up_time_s, abs=1e-6)
    stopping = [sp for _, sp in states if sp.follow_state in (FollowState.HOLD, FollowState.GIVE_UP)]
    assert all(sp.active and sp.reason for sp in stopping)
    # from the first HOLD tick every axis only brakes (within the limits) and, once at zero, stays
    # exactly zero; by GIVE_UP all of them are zero
    for axis in (
        lambda sp: math.hypot(sp.vx_m_s, sp.vy_m_s),
        lambda sp: abs(sp.vz_m_s),
        lambda sp: abs(sp.yaw_rate_rad_s),
    ):
        mags = [axis(sp) for sp in stopping]
        assert all(b <= a for a, b in itertools.pairwise(mags)), mags
    for sp in stopping:
        if sp.follow_state is FollowState.GIVE_UP:
            assert sp.vx_m_s == sp.vy_m_s == sp.vz_m_s == sp.yaw_rate_rad_s == 0.0
    assert any("gave up" in r.message for r in caplog.records)


def test_coasting_slows_down_with_the_time_lost():
    """COASTING must scale the command by 1 - lost/coast_time, not keep flying at tracking speed."""
    cfg = ControlConfig.from_dict(
        {"camera": {"capture_latency_s": 0.0}, "supervisor": {"coast_time_s": 2.0, "reacquire_frames": 4}}
    )
    scene = Scene(cfg, distance_m=14.0)  # 4 m too far: a steady forward command below the limit
    ctl = FollowController(cfg)
    tracked = _run(ctl, scene, 0.0, 4.0)
    speeds = [math.hypot(sp.vx_m_s, sp.vy_m_s) for _, sp in tracked[-3:]]
    v_track = speeds[-1]
    assert speeds == pytest.approx([v_track] * 3, abs=1e-9)  # settled: the limiter is on the command
    assert 2.0 < v_track < cfg.follow.max_horizontal_speed_m_s
    last_good = 4.0 - TICK
    states = _run(ctl, scene, 4.0, 6.0, obs=False)
    coasting = [(t, sp) for t, sp in states if sp.follow_state is FollowState.COASTING]
    assert len(coasting) > 20
    sup, f = cfg.supervisor, cfg.follow
    # the jerk-limited limiter cannot take the step down on entering COASTING and lags the ramp
    # after it (v_track / coast_time per second) by at most rate^2 / (2 jerk)
    rate = v_track / sup.coast_time_s
    step = v_track * (sup.loss_timeout_s + TICK) / sup.coast_time_s
    slack = step + rate**2 / (2 * f.max_horizontal_jerk_m_s3)
    coast_speeds = [v_track]
    for t, sp in coasting:
        speed = math.hypot(sp.vx_m_s, sp.vy_m_s)
        assert speed <= (1.0 - (t - last_good) / sup.coast_time_s) * v_track + slack, (t, speed)
        coast_speeds.append(speed)
    assert all(b < a for a, b in itertools.pairwise(coast_speeds)), coast_speeds  # keeps falling


def test_coasting_slows_down_from_a_saturated_command():
    """A far target's command is above the speed limit: the coast's fade must act on the limited
    command, else the vehicle keeps full speed (or accelerates) through most of the coast."""
    cfg = ControlConfig.from_dict(
        {"camera": {"capture_latency_s": 0.0}, "supervisor": {"coast_time_s": 2.0, "reacquire_frames": 4}}
    )
    scene = Scene(cfg, distance_m=60.0, height_m=12.0)
    ctl = FollowController(cfg)
    tracked = _run(ctl, scene, 0.0, 4.0)
    v_track = math.hypot(tracked[-1][1].vx_m_s, tracked[-1][1].vy_m_s)
    assert v_track == pytest.approx(cfg.follow.max_horizontal_speed_m_s, rel=1e-6)
    states = _run(ctl, scene, 4.0, 6.0, obs=False)
    coast = [math.hypot(sp.vx_m_s, sp.vy_m_s) for _, sp in states if sp.follow_state is FollowState.COASTING]
    assert len(coast) > 20
    assert all(b < a for a, b in itertools.pairwise([v_track, *coast])), coast


def test_explicit_lost_frame_starts_coasting_at_once_and_reacquire_needs_n_frames():
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    _run(ctl, scene, 0.0, 1.0)
    sp = ctl.update(scene.observation(1.0, 0.9, "lost"), scene.vehicle(1.0), 1.0)
    assert sp.follow_state is FollowState.COASTING
    states = _run(ctl, scene, 1.05, 1.5)
    assert _first(states, FollowState.TRACKING) == pytest.approx(1.05 + 3 * TICK)


def test_give_up_needs_operator_confirm():
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    _run(ctl, scene, 0.0, 1.0)
    _run(ctl, scene, 1.0, 6.0, obs=False)
    assert ctl.state is FollowState.GIVE_UP
    states = _run(ctl, scene, 6.0, 8.0)
    assert {sp.follow_state for _, sp in states} == {FollowState.GIVE_UP}
    ctl.operator_confirm()
    assert _run(ctl, scene, 8.0, 8.1)[0][1].follow_state is FollowState.TRACKING


def test_confirm_while_tracking_does_not_bypass_give_up_later():
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    _run(ctl, scene, 0.0, 1.0)
    assert ctl.state is FollowState.TRACKING
    ctl.operator_confirm()  # pressed again while following: nothing to confirm
    _run(ctl, scene, 1.0, 6.0, obs=False)
    assert ctl.state is FollowState.GIVE_UP
    # confident frames alone do not re-acquire after GIVE_UP; a stale confirm must not either
    states = _run(ctl, scene, 6.0, 7.0)
    assert {sp.follow_state for _, sp in states} == {FollowState.GIVE_UP}
    sup = Supervisor(cfg.supervisor)
    sup.confirm()  # the daemon confirms a new selection
    sup.on_frame(0.0, True, 0.9)
    sup.confirm()
    assert sup.state is FollowState.TRACKING and not sup.confirm_pending


def test_a_confirm_after_give_up_holds_on_a_frame_below_the_reacquire_confidence():
    cfg = _cfg()
    sup = Supervisor(cfg.supervisor)
    sup.on_frame(0.0, True, 0.9)
    sup.confirm()
    sup.on_frame(0.05, True, 0.9)
    assert sup.tick(10.0) is FollowState.GIVE_UP
    sup.confirm()
    sup.on_frame(10.0, True, 0.5)  # good enough to track, below reacquire_confidence (0.7)
    assert sup.tick(10.0) is FollowState.TRACKING  # not straight back to GIVE_UP, confirm spent


def test_pilot_mode_change_stops_commanding_at_once_and_stays_off():
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    states = _run(ctl, scene, 0.0, 1.0)
    assert states[-1][1].active
    states = _run(ctl, scene, 1.0, 1.5, follow=False)
    assert all(not sp.active and sp.is_zero for _, sp in states)
    assert states[0][1].follow_state is FollowState.DISENGAGED
    # back in GUIDED/OFFBOARD: a stale stream must not re-engage by itself
    states = _run(ctl, scene, 1.5, 2.5)
    assert all(not sp.active for _, sp in states)
    ctl.operator_confirm()
    states = _run(ctl, scene, 2.5, 3.0)
    assert states[0][1].active and states[0][1].follow_state is FollowState.TRACKING


def test_disarmed_or_not_yet_in_mode_is_inactive():
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    sp = ctl.update(scene.observation(0.0), scene.vehicle(0.0, follow=False), 0.0)
    assert not sp.active and sp.is_zero
    sp = ctl.update(scene.observation(0.05), scene.vehicle(0.05, armed=False), 0.05)
    assert not sp.active and sp.reason == "vehicle disarmed"
    # never engaged before: entering the mode is not a take-over, commanding starts
    states = _run(ctl, scene, 0.1, 0.5)
    assert all(sp.active for _, sp in states)


def test_malformed_box_stops_within_limits_and_reacquires():
    cfg = _cfg(give_up_time_s=20.0)
    scene = Scene(cfg, distance_m=25.0)
    ctl = FollowController(cfg)
    states = _run(ctl, scene, 0.0, 3.0)
    assert states[-1][1].vx_m_s > 2.0  # closing in on the far target
    bad = scene.observation(3.0)
    bad = type(bad)(math.inf, bad.y_px, bad.w_px, bad.h_px, 0.9, 3.0)
    sp = ctl.update(bad, scene.vehicle(3.0), 3.0)
    assert sp.follow_state is FollowState.HOLD
    assert sp.reason == "observation rejected: observation has non-finite values"
    assert ctl.telemetry()["state_reason"].startswith("invalid observation")
    states = [(3.0, sp), *_run(ctl, scene, 3.05, 7.0, obs=False)]
    vx = [s.vx_m_s for _, s in states]
    assert vx[-1] == 0.0  # stopped
    f = cfg.follow
    # jerk-limited: any acceleration under way fades out first, then it only slows down
    assert max(vx) <= vx[0] + f.max_horizontal_accel_m_s2**2 / (2 * f.max_horizontal_jerk_m_s3) + 1e-9
    assert (
        max(abs(b - a) / TICK for a, b in itertools.pairwise(vx))
        <= cfg.follow.max_horizontal_accel_m_s2 + 1e-9
    )
    states = _run(ctl, scene, 7.0, 7.5)
    assert _first(states, FollowState.TRACKING) == pytest.approx(7.0 + 3 * TICK)


def test_box_leaving_the_frame_coasts_but_a_wild_box_holds():
    cfg = _cfg()
    scene = Scene(cfg)
    for dx, state in ((scene.model.camera.width_px * 0.6, FollowState.COASTING), (5000.0, FollowState.HOLD)):
        ctl = FollowController(cfg)
        _run(ctl, scene, 0.0, 1.0)
        o = scene.observation(1.0)
        off = type(o)(o.x_px + dx, o.y_px, o.w_px, o.h_px, 0.9, 1.0)
        assert ctl.update(off, scene.vehicle(1.0), 1.0).follow_state is state


def test_middling_confidence_keeps_filtering_but_does_not_extend_coasting():
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    _run(ctl, scene, 0.0, 1.0)
    ctl.update(scene.observation(1.0, 0.9, "lost"), scene.vehicle(1.0), 1.0)
    # 0.5 is above min_confidence (filter updates) but below reacquire_confidence (0.7)
    states = _run(ctl, scene, 1.05, 3.0, conf=0.5)
    assert _first(states, FollowState.HOLD) == pytest.approx(0.95 + cfg.supervisor.coast_time_s, abs=1e-6)


class _ApproachScene(Scene):
    """The vehicle flies at the standing person at 5 m/s and brakes to a stop (linearly, by
    ``stop_s``) while the person is hidden."""

    def __init__(self, cfg: ControlConfig, brake_s: float, stop_s: float) -> None:
        super().__init__(cfg, distance_m=40.0)
        self.brake_s, self.stop_s = brake_s, stop_s

    def speed(self, t: float) -> float:
        return 5.0 * min(max((self.stop_s - t) / (self.stop_s - self.brake_s), 0.0), 1.0)

    def at(self, t: float) -> None:
        ts = np.linspace(0.0, t, 2001)
        self.drone[0] = float(np.trapezoid([self.speed(x) for x in ts], ts))

    def vehicle(self, t: float, *, follow: bool = True, armed: bool = True):
        self.at(t)
        state = super().vehicle(t, follow=follow, armed=armed)
        return dataclasses.replace(state, velocity_ned_m_s=(self.speed(t), 0.0, 0.0))


def test_a_vehicle_braking_during_an_occlusion_is_not_taken_for_target_motion():
    """The gap was predicted with the closing speed at its end (0): the 3 m the vehicle flew while
    braking were credited to the standing person, estimated at −4 m/s on reacquisition (with the
    target-speed feed-forward: a command to back away)."""
    cfg = ControlConfig.from_dict({"camera": {"capture_latency_s": 0.0}})
    scene = _ApproachScene(cfg, brake_s=2.0, stop_s=3.2)
    ctl = FollowController(cfg)
    ctl.operator_confirm()
    _run(ctl, scene, 0.0, 2.0)
    _run(ctl, scene, 2.0, 3.3, obs=False)  # hidden 1.3 s: within the coast, no filter restart
    back = _run(ctl, scene, 3.3, 3.35)
    assert back[-1][1].follow_state in (FollowState.COASTING, FollowState.TRACKING)
    speed = ctl.telemetry()["kf_target_speed_along_m_s"]
    assert abs(speed) < 1.0, speed


def test_a_stray_low_confidence_frame_is_a_missing_frame_not_a_loss():
    """Every 4th frame at 0.05 (below min_confidence), the others at 0.5 (above it, below the
    re-acquire confidence): the first such frame coasted at once, the 0.5 frames could not bring it
    back, and a target tracked throughout went to HOLD. A real loss still coasts, after
    loss_timeout_s."""
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    _run(ctl, scene, 0.0, 1.0)
    states = _states_after_tracking(
        ctl, scene, lambda i, o: o if i % 4 else dataclasses.replace(o, confidence=0.05)
    )
    assert set(states) == {FollowState.TRACKING}
    lost = _run(ctl, scene, 4.0, 6.0, conf=0.05)
    assert _first(lost, FollowState.COASTING) == pytest.approx(
        3.95 + cfg.supervisor.loss_timeout_s + TICK, abs=TICK
    )


def test_one_gated_outlier_among_middling_frames_is_a_missing_frame_not_a_loss():
    """Frames at 0.5 (above min_confidence, below the re-acquire confidence) and one box 150 px off
    (the tracker on a look-alike for a frame, gated): the outlier coasted at once, the 0.5 frames
    could not bring it back, and a target tracked throughout went to HOLD, then GIVE_UP."""
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    _run(ctl, scene, 0.0, 1.0)
    rejections = []

    def one_outlier(i: int, o: TargetObservation) -> TargetObservation:
        rejections.append(ctl._filter.rejections_in_row)  # of the frame before
        return dataclasses.replace(o, x_px=o.x_px + 150.0) if i == 5 else o

    states = _states_after_tracking(ctl, scene, one_outlier)
    assert rejections[6] == 1  # the outlier was gated, not followed
    assert set(states) == {FollowState.TRACKING}, states


@pytest.mark.parametrize(("fps", "latency_s"), [(20.0, 0.32), (20.0, 0.45), (15.0, 0.26)])
def test_a_pipeline_behind_by_less_than_the_frame_age_limit_keeps_tracking(fps, latency_s):
    """Every frame arrives ``latency_s`` after capture, within max_observation_age_s (0.5 s) and
    accepted: the loss clock ran from capture time, so past loss_timeout_s (0.3 s) every tick
    coasted (a slower companion followed 25-30 % slow, "target lost" on every tick)."""
    cfg = ControlConfig.from_dict({})
    scene = Scene(cfg, distance_m=20.0)
    ctl = FollowController(cfg)
    ctl.operator_confirm()
    states = []
    for i in range(round(10 * fps)):
        t = round(1.0 + i / fps, 9)
        states.append(ctl.update(scene.observation(t - latency_s), scene.vehicle(t), t).follow_state)
    assert set(states[10:]) == {FollowState.TRACKING}, sorted(set(states))
