"""What the controller carries across gaps: a target seen again after seconds without a bearing
starts a fresh filter (no stale rate fed forward), and after a stop the caller made (``zero_sent``)
the command ramps up from standstill."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control import ControlConfig, FollowController
from tests.control.scene import Scene

CFG = ControlConfig.from_dict({})
DT = 0.05


def _follow(ctl: FollowController, scene: Scene, t0: float, seconds: float, walk_m_s: float = 0.0) -> float:
    """Frames every DT for ``seconds`` while the target walks right at ``walk_m_s``; the next time."""
    t = t0
    for _ in range(round(seconds / DT)):
        scene.target = scene.target + np.array([0.0, walk_m_s * DT])
        ctl.update(scene.observation(t), scene.vehicle(t), t)
        t = round(t + DT, 9)
    return t


@pytest.mark.parametrize("gap_s", [2.0, 5.0, 60.0])
def test_a_target_seen_again_after_a_gap_is_not_turned_after_at_the_old_rate(gap_s: float) -> None:
    scene = Scene(CFG, distance_m=20.0)
    ctl = FollowController(CFG)
    ctl.operator_confirm()
    t = _follow(ctl, scene, 0.0, 3.0, walk_m_s=2.0)  # ~5.7°/s to the right
    assert ctl.update(scene.observation(t), scene.vehicle(t), t).yaw_rate_rad_s > math.radians(2.0)
    t = round(t + gap_s, 9)  # no frame at all (a stalled camera, a pipeline hang) ...
    scene.target = np.array([20.0, 0.0])  # ... and then the target stands dead ahead
    first = ctl.update(scene.observation(t), scene.vehicle(t), t)
    assert "filter restarted after" in first.reason
    rates = [first.yaw_rate_rad_s]
    for _ in range(10):
        t = round(t + DT, 9)
        rates.append(ctl.update(scene.observation(t), scene.vehicle(t), t).yaw_rate_rad_s)
    # before: −8°/s of fed-forward rate for a target at rest straight ahead, for many frames
    assert max(abs(r) for r in rates) < math.radians(0.5), [round(math.degrees(r), 2) for r in rates]


def test_after_an_exact_stop_the_command_ramps_up_from_standstill() -> None:
    """The daemon streams HOLD as an exact zero and says so (``zero_sent``): re-acquired, the
    command starts from zero within the limits, not from the speed the limiter had kept (the review
    measured 0 then 9.8 m/s after one early-stamped frame)."""
    scene = Scene(CFG, distance_m=60.0)  # far: full speed towards it
    ctl = FollowController(CFG)
    ctl.operator_confirm()
    t = _follow(ctl, scene, 0.0, 6.0)
    assert math.hypot(*_horizontal(ctl, scene, t)) > 5.0
    t = round(t + DT, 9)
    ctl.zero_sent()
    step = CFG.follow.max_horizontal_accel_m_s2 * DT
    assert math.hypot(*_horizontal(ctl, scene, t)) <= step + 1e-9


def _horizontal(ctl: FollowController, scene: Scene, t: float) -> tuple[float, float]:
    sp = ctl.update(scene.observation(t), scene.vehicle(t), t)
    return sp.vx_m_s, sp.vy_m_s


def test_a_climb_kept_on_the_wire_keeps_its_ramp() -> None:
    scene = Scene(CFG, distance_m=20.0, height_m=2.0)  # below the 3 m floor
    ctl = FollowController(CFG)
    ctl.operator_confirm()
    climbs = []
    for i in range(40):
        t = i * DT
        climbs.append(ctl.update(None, scene.vehicle(t), t).vz_m_s)
        ctl.zero_sent(vertical=False)
    assert min(climbs) == pytest.approx(-CFG.follow.floor_climb_m_s)  # reached: never reset


def test_after_a_short_stall_the_command_resumes_near_what_the_vehicle_still_does() -> None:
    scene = Scene(CFG, distance_m=60.0)
    ctl = FollowController(CFG)
    ctl.operator_confirm()
    t = _follow(ctl, scene, 0.0, 6.0)
    before = math.hypot(*_horizontal(ctl, scene, t))
    ctl.zero_sent(0.15)  # the stream sent zeros for 0.15 s
    after = math.hypot(*_horizontal(ctl, scene, round(t + DT, 9)))
    accel = CFG.follow.max_horizontal_accel_m_s2
    assert before - accel * 0.15 - accel * DT - 1e-9 <= after <= before - accel * 0.15 + accel * DT + 1e-9


def test_a_weak_box_after_a_gap_does_not_restart_the_filter() -> None:
    """After a gap the filter restarts only on a box at ``reacquire_confidence``, as the
    rejection restart does: a fresh filter on a weak box (0.1 ≤ conf < 0.3, likely a look-alike)
    would gate out the real target's next bearings."""
    scene = Scene(CFG, distance_m=20.0)
    ctl = FollowController(CFG)
    ctl.operator_confirm()
    t = _follow(ctl, scene, 0.0, 2.0)
    t = round(t + 5.0, 9)
    weak = 0.5 * (CFG.supervisor.min_confidence + CFG.supervisor.reacquire_confidence)
    out = ctl.update(scene.observation(t, confidence=weak), scene.vehicle(t), t)
    assert "filter restarted" not in out.reason
    t = round(t + DT, 9)
    assert "filter restarted after" in ctl.update(scene.observation(t), scene.vehicle(t), t).reason
