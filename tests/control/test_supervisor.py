"""Lost-target state machine through the controller: transitions at the configured times."""

from __future__ import annotations

import itertools
import logging
import math

import pytest

from control import ControlConfig, FollowController, FollowState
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
    cfg = _cfg()
    scene = Scene(cfg)
    ctl = FollowController(cfg)
    _run(ctl, scene, 0.0, 2.0)
    assert ctl.state is FollowState.TRACKING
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
    for _, sp in states:
        if sp.follow_state in (FollowState.HOLD, FollowState.GIVE_UP):
            assert sp.vx_m_s == sp.vy_m_s == sp.yaw_rate_rad_s == 0.0
            assert sp.active and sp.reason
    assert any("gave up" in r.message for r in caplog.records)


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
