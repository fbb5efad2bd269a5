"""Closed loop, both personalities: the real daemon (oracle tracker) flies the fake autopilot over
loopback UDP after a simulated walker or car; occlusion, loss, link loss and pilot take-over."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import pytest

from companion.daemon import DaemonState
from companion.sim import SimOptions, SimSession
from companion.sim_scene import BoxScene
from companion.sim_world import WorldScene
from sim_tests.fake_autopilot import Personality
from sim_tests.world import (
    Actor,
    CameraRig,
    Intrinsics,
    Prop,
    Stop,
    Straight,
    TargetPath,
    World,
    person,
    wall,
)

FOLLOW_DISTANCE_M = 10.0
HOLD_MODE = {"arducopter": "LOITER", "px4": "AUTO.LOITER"}


@dataclass(frozen=True)
class Target:
    """Stands 12 m ahead of the drone until ``start_s``, speeds up at 2 m/s² to ``speed_m_s`` heading
    north (away), and after 20 m curves 45° to the right on a radius of 40 m."""

    speed_m_s: float
    size_m: tuple[float, float, float]
    target_class: str
    # how closely it is followed (measured 2026-12-15, ArduCopter / PX4: walker RMS 0.17 / 0.09 m,
    # mean +0.17 / +0.08; car RMS 0.76 / 0.52, mean +0.13 / +0.07, but 2.2 m RMS in one loaded CI
    # run, the car falling 7.5 m behind once): a bound of 1.5 m RMS for both had passed a
    # controller holding 10.7 m instead of 10, which the walker's bounds catch
    rms_bound_m: float = 0.4
    bias_bound_m: float = 0.3
    start_s: float = 3.0

    def distance_m(self, t_s: float) -> float:
        t = max(0.0, t_s - self.start_s)
        t_ramp = self.speed_m_s / 2.0
        if t < t_ramp:
            return t * t
        return t_ramp * t_ramp + self.speed_m_s * (t - t_ramp)

    def path(self, t_s: float) -> tuple[float, float]:
        d = self.distance_m(t_s)
        straight, radius, turn = 20.0, 40.0, math.radians(45.0)
        if d <= straight:
            return (12.0 + d, 0.0)
        arc = min(d - straight, radius * turn)
        psi = arc / radius
        n = 12.0 + straight + radius * math.sin(psi)
        e = radius * (1.0 - math.cos(psi))
        rest = d - straight - arc
        return (n + rest * math.cos(psi), e + rest * math.sin(psi))


WALKER = Target(1.5, (0.5, 0.5, 1.7), "person")
CAR = Target(8.0, (1.8, 4.5, 1.5), "car", rms_bound_m=3.0, bias_bound_m=1.0)


def session(
    personality: str | Personality,
    target: Target,
    tmp_path,
    hidden=lambda t: False,
    extra=(),
    latency_frames: int = 0,
) -> SimSession:
    """The walker or the car against the fake autopilot; ``extra``: more config overrides;
    ``latency_frames``: a camera pipeline that deep, stamped on arrival (see SimCamera)."""
    scene = BoxScene(path=target.path, size_m=target.size_m, hidden=hidden)
    overrides = [
        f"control.range={{default_class: {target.target_class}}}",
        f"control.follow={{follow_distance_m: {FOLLOW_DISTANCE_M}}}",
        *extra,
    ]
    opts = SimOptions(
        personality=personality, out_dir=tmp_path, overrides=overrides, camera_latency_frames=latency_frames
    )
    return SimSession(scene, opts)


def follow_errors(s: SimSession, after_s: float) -> tuple[float, list[float]]:
    """In-frame ratio over the whole flight and distance errors after ``after_s``."""
    recs = [r for r in s.records if r.get("follow_state") is not None]
    in_frame = sum(r["truth_box"] is not None for r in recs) / len(recs)
    errors = []
    for r in recs:
        if r["t_capture_s"] < after_s:
            continue
        n, e, _ = s.scene.target_position_ned_m(r["t_capture_s"])
        v = r["vehicle"]
        errors.append(math.hypot(v["north_m"] - n, v["east_m"] - e) - FOLLOW_DISTANCE_M)
    return in_frame, errors


def setpoints(ap, since_s: float = -1.0):
    return [m for m in ap.received_of("SET_POSITION_TARGET_LOCAL_NED") if m.time_s >= since_s]


def horizontal_speed(m) -> float:
    return math.hypot(m.fields["vx"], m.fields["vy"])


def is_zero(m) -> bool:
    f = m.fields
    return (f["vx"], f["vy"], f["vz"], f["yaw_rate"]) == (0.0, 0.0, 0.0, 0.0)


def assert_follows_for_24_s(s: SimSession, target: Target) -> None:
    """Following throughout: the target in frame, and after 8 s the distance within the target's
    RMS bound and on average within its bias bound of the follow distance."""
    s.run_for(24.0)
    assert s.daemon.state == DaemonState.FOLLOWING
    in_frame, errors = follow_errors(s, s.records[0]["t_capture_s"] + 8.0)
    rms = math.sqrt(sum(e * e for e in errors) / len(errors))
    mean = sum(errors) / len(errors)
    assert in_frame >= 0.99, in_frame
    assert rms <= target.rms_bound_m, (rms, max(errors), min(errors))
    assert abs(mean) <= target.bias_bound_m, (mean, rms)


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
@pytest.mark.parametrize("target", [WALKER, CAR], ids=["walker", "car"])
def test_follows_walker_and_car(personality: str, target: Target, tmp_path) -> None:
    with session(personality, target, tmp_path) as s:
        assert_follows_for_24_s(s, target)


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_follows_through_a_camera_that_stamps_frames_on_arrival(personality: str, tmp_path) -> None:
    """A camera pipeline 3 frames (120 ms) deep that gives no exposure time, as most real ones:
    the daemon stamps each frame on arrival and takes ``capture_latency_s`` off to find the
    attitude it was taken at (elsewhere in these tests the frames carry their exposure time).
    Measured: RMS 0.11 m (ArduCopter) and 0.05 m (PX4); with ``capture_latency_s`` 0 instead,
    2.6–3.6 m and the walker out of frame 6–8 % of the time."""
    with session(personality, WALKER, tmp_path, latency_frames=3) as s:
        assert s.daemon.controller.cfg.camera.capture_latency_s == pytest.approx(0.12)
        assert_follows_for_24_s(s, WALKER)


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_one_second_occlusion_coasts_and_reacquires(personality: str, tmp_path) -> None:
    t_hide = 10.0
    with session(personality, WALKER, tmp_path, hidden=lambda t: t_hide <= t < t_hide + 1.0) as s:
        s.run_for(16.0)
        states = [(r["t_capture_s"], r["follow_state"]) for r in s.records if r["follow_state"]]
        t_coast = next(r["t_s"] for r in s.records if r["follow_state"] == "coasting")
        sps = setpoints(s.autopilot)
    during = {st for t, st in states if t_hide < t < t_hide + 1.0}
    after = [st for t, st in states if t > t_hide + 2.5]
    assert "coasting" in during and "hold" not in during
    assert after and all(st == "tracking" for st in after)
    # the commanded horizontal speed at every setpoint while hidden: from the declared loss on it
    # decays (coasting scales the follow law down), never above the speed before the occlusion
    v_before = horizontal_speed(next(m for m in reversed(sps) if m.time_s < t_hide))
    coasting = [horizontal_speed(m) for m in sps if t_coast <= m.time_s < t_hide + 1.0]
    assert 1.0 < v_before < 4.0 and len(coasting) >= 15, (v_before, len(coasting))  # 20 Hz, ~1 s
    assert all(b <= a + 0.005 for a, b in itertools.pairwise(coasting)), coasting
    assert max(coasting) <= v_before + 0.005, (v_before, coasting)
    assert coasting[-1] < 0.6 * v_before, (v_before, coasting)  # scale 1 - 1 s / 1.5 s coast time


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_target_gone_for_good_gives_zero_velocity_and_hold(personality: str, tmp_path) -> None:
    t_gone = 10.0
    with session(personality, WALKER, tmp_path, hidden=lambda t: t >= t_gone) as s:
        s.run_for(16.0)
        ap = s.autopilot
        hold_t = next(r["t_s"] for r in s.records if r["follow_state"] == "hold")
        after_hold = setpoints(ap, hold_t + 0.5)
        first_zero = next(m.time_s for m in setpoints(ap, hold_t) if is_zero(m))
        speed = math.hypot(*ap.vehicle.velocity_ned_m_s[:2])
        assert s.daemon.state == DaemonState.FOLLOWING  # still in GUIDED/OFFBOARD, holding
    assert hold_t - t_gone < 2.5  # coasting time 1.5 s plus the loss timeout
    assert first_zero - hold_t <= 0.5
    assert after_hold and all(is_zero(m) for m in after_hold)
    assert speed < 0.3


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_pilot_switching_back_to_the_follow_mode_does_not_re_engage(personality: str, tmp_path) -> None:
    """The take-over itself (zero burst within 0.5 s of the next heartbeat) is in the fault matrix
    (test_mode_or_arming_change_mid_follow); here: after it, no setpoints until a new selection."""
    with session(personality, WALKER, tmp_path) as s:
        s.run_for(6.0)
        ap = s.autopilot
        assert ap.set_mode(HOLD_MODE[personality])
        s.run_for(3.0)  # the next 1 Hz heartbeat, the 0.5 s zero burst, and PX4's 1 s stream memory
        assert s.daemon.state == DaemonState.PILOT
        # ArduCopter grants GUIDED; PX4 refuses OFFBOARD without a stream: none may start for it
        back = ap.set_mode("GUIDED" if personality == "arducopter" else "OFFBOARD")
        assert back == (personality == "arducopter")
        t_quiet = s.clock.now_s()
        s.run_for(2.0)  # two heartbeats in the follow mode (ArduCopter)
        assert setpoints(ap, t_quiet) == []
        assert s.daemon.state == DaemonState.PILOT


@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_link_loss_stops_the_stream_with_zero_velocity(personality: str, tmp_path) -> None:
    with session(personality, WALKER, tmp_path) as s:
        s.run_for(6.0)
        ap = s.autopilot
        ap.inject_loss(1.0, "tx")  # the vehicle goes silent; our packets still reach it
        t_loss = s.clock.now_s()
        s.run_for(4.0)
        assert s.daemon.state == DaemonState.LINK_LOST
        after = setpoints(ap, t_loss)
        zeros = [m for m in after if is_zero(m)]
        assert zeros and is_zero(after[-1])
        assert zeros[0].time_s - t_loss <= 3.0  # heartbeat timeout 2 s (+ up to 1 s heartbeat period)
        # the zeros above may be the controller's (its vehicle state went stale first): the link-loss
        # burst itself is a full burst of zeros from the tick the loss was declared on
        t_lost = next(t for t, what in s.daemon.state_changes if what.startswith("link_lost"))
        burst = [m for m in after if m.time_s >= t_lost]
        cfg = s.daemon.cfg
        # a tick at either end for transit and scheduling
        assert len(burst) >= math.ceil(cfg.stop_burst_s * cfg.rate_hz) - 2, (t_lost, len(burst))
        assert all(is_zero(m) for m in burst) and burst[0].time_s <= t_lost + 0.1, burst[:2]
        assert after[-1].time_s < s.clock.now_s() - 1.0  # then the stream stops


@pytest.mark.parametrize("waits", [False, True], ids=["walks-on", "waits-behind-it"])
def test_a_walker_whose_legs_a_wall_hides_is_not_closed_in_on(waits: bool, tmp_path) -> None:
    # A person walks past a 1.4 m wall across the path, on or to wait just behind it: the camera
    # sees only the upper body, and the tracker boxes what it sees. Both ranges then read far (the
    # box's bottom is the wall's top, its height half the person's): the daemon that believed them
    # closed to 5.5 m (5.2 m for the one waiting) and lost the person below the frame. Ranged from
    # the box's top while it is squat, it stays near 10 m.
    walk = [Straight((30.6 - 12.0) / 1.5), Stop(30.0)] if waits else [Straight(40.0)]
    world = World(
        Actor(person(), TargetPath((12.0, 0.0), 0.0, 1.5, walk)),
        props=(Prop(wall(length_m=30.0, height_m=1.4), 30.0, 0.0),),
    )
    scene = WorldScene(world, CameraRig(Intrinsics.from_hfov(640, 360, 80.0), mount_pitch_deg=-35.0), True)
    states: dict[str, int] = {}
    closest = math.inf
    with SimSession(scene, SimOptions(out_dir=tmp_path)) as s:
        for _ in range(25 * 22):
            s.step()
            states[scene.last_truth_state] = states.get(scene.last_truth_state, 0) + 1
            if s.clock.now_s() > 8.0:  # the approach from 15 m is over
                v = s.autopilot.vehicle.position_ned_m
                p = world.target.placement(s.clock.now_s())
                closest = min(closest, math.hypot(v[0] - p.north_m, v[1] - p.east_m))
        assert s.daemon.state == DaemonState.FOLLOWING
    assert states.get("partial", 0) >= (200 if waits else 50)  # seconds of a half-hidden person
    assert states.get("out_of_frame", 0) == 0
    assert closest > 8.0, closest
