"""Fault matrix: the real daemon follows a walker (fake autopilot, loopback UDP, stepped clock), then
one fault strikes. For each: the daemon keeps running (or exits cleanly), nothing out of limits or
non-finite reaches the vehicle, no motion is commanded from a picture older than 0.5 s, zero velocity
follows within 0.5 s of the moment it cannot follow safely, and the log says why.

Evidence is what the fake autopilot received on the wire. RELIABILITY.md tabulates the results.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from companion.camera_component import STATUS_ACTIVE, STATUS_ERROR
from companion.daemon import DaemonState
from companion.sim import SimOptions
from companion.sim_scene import BoxScene
from sim_tests.fake_autopilot import ARDUCOPTER, Personality
from sim_tests.faults import (
    CameraFault,
    DiskFull,
    FaultSession,
    FaultyTracker,
    SetpointOnWire,
    first_zero_after,
    nonzero_between,
    setpoints_received,
)

MAX_H_M_S, MAX_V_M_S, MAX_YAW_RAD_S = 10.0, 2.0, math.radians(90.0)  # configs/default.yaml clamps
SAFE_S = 0.5  # the bound: zero velocity within this long
TICK_S = 0.05  # the 20 Hz streamer's period: a setpoint "at" t may leave up to one tick later
HOLD_MODE = {"arducopter": "LOITER", "px4": "AUTO.LOITER"}


OBSERVED: dict[str, dict[str, object]] = {}


@pytest.fixture(scope="module", autouse=True)
def _write_observations() -> Iterator[None]:
    """``FAULT_MATRIX_JSON=path`` writes what each scenario measured (for RELIABILITY.md)."""
    yield
    path = os.environ.get("FAULT_MATRIX_JSON")
    if path:
        Path(path).write_text(json.dumps(OBSERVED, indent=2, sort_keys=True) + "\n")


def observe(request: pytest.FixtureRequest, s: FaultSession, **values: object) -> None:
    OBSERVED[request.node.name] = {
        **{k: round(v, 3) if isinstance(v, float) else v for k, v in values.items()},
        "daemon_state": s.daemon.state.value,
        "daemon_alive": s.daemon_alive,
        "exit_code": s.exit_code,
    }


def walker() -> BoxScene:
    return BoxScene(path=lambda t: (12.0, 1.0 * t))


@contextmanager
def following(
    tmp_path: Path,
    personality: str | Personality = "arducopter",
    jumping_clock: bool = False,
    scene: BoxScene | None = None,
) -> Iterator[FaultSession]:
    opts = SimOptions(personality=personality, out_dir=tmp_path)
    with FaultSession(scene or walker(), opts, jumping_clock=jumping_clock) as s:
        s.tick(4.0)
        assert s.daemon.state == DaemonState.FOLLOWING, s.daemon.state_changes
        assert any(not sp.is_zero for sp in setpoints_received(s.autopilot, s.sim_time_s - 1.0))
        yield s


def assert_wire_safe(setpoints: list[SetpointOnWire]) -> None:
    """Nothing non-finite or beyond the last-line clamps ever reached the vehicle."""
    for sp in setpoints:
        assert sp.finite, sp
        assert math.hypot(sp.vx_m_s, sp.vy_m_s) <= MAX_H_M_S + 1e-6, sp
        assert abs(sp.vz_m_s) <= MAX_V_M_S + 1e-6 and abs(sp.yaw_rate_rad_s) <= MAX_YAW_RAD_S + 1e-6, sp


def assert_no_motion_from_stale_pictures(s: FaultSession, since_s: float) -> None:
    """Every non-zero setpoint follows a processed camera frame by at most 0.5 s (plus one tick)."""
    frame_times = sorted(r["t_capture_s"] for r in s.records if r.get("vision_fault") is None)
    for sp in setpoints_received(s.autopilot, since_s):
        if sp.is_zero:
            continue
        newest = max((t for t in frame_times if t <= sp.time_s), default=-math.inf)
        assert sp.time_s - newest <= SAFE_S + TICK_S, (sp, newest)


def assert_zero_within(s: FaultSession, unsafe_s: float, bound_s: float = SAFE_S) -> float:
    """Zero velocity from ``unsafe_s + bound_s`` on, and a zero was sent by then; returns its delay."""
    sps = setpoints_received(s.autopilot, unsafe_s - 1.0)
    assert nonzero_between(sps, unsafe_s + bound_s + TICK_S, math.inf) == []
    t_zero = first_zero_after(sps, unsafe_s)
    assert t_zero is not None and t_zero - unsafe_s <= bound_s + TICK_S, (t_zero, unsafe_s)
    return t_zero - unsafe_s


def logged(caplog: pytest.LogCaptureFixture, text: str) -> bool:
    return any(text in r.getMessage() for r in caplog.records)


def resumes_following(s: FaultSession, sim_s: float = 4.0) -> bool:
    t0 = s.sim_time_s
    s.tick(sim_s)
    late = setpoints_received(s.autopilot, t0 + sim_s / 2)
    return s.daemon.state == DaemonState.FOLLOWING and any(not sp.is_zero for sp in late)


# -- camera ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("fault", "why"),
    [
        (CameraFault.UNPLUGGED, "camera silent"),
        (CameraFault.FROZEN, "camera frozen"),
        (CameraFault.BLACK, "black frame"),
    ],
)
def test_camera_fault_holds_within_half_a_second_and_recovers(fault, why, tmp_path, caplog, request) -> None:
    caplog.set_level(logging.INFO)
    with following(tmp_path) as s:
        t_fault = s.sim_time_s  # the last good picture was taken at or before this
        s.camera.fault = fault
        s.tick(3.0)
        assert s.daemon_alive
        delay = assert_zero_within(s, t_fault)
        assert logged(caplog, why), why
        s.camera.fault = CameraFault.NONE
        assert resumes_following(s), s.daemon.state_changes[-4:]
        assert_wire_safe(setpoints_received(s.autopilot))
        assert_no_motion_from_stale_pictures(s, t_fault)
        observe(request, s, zero_after_s=delay, resumed=True)


def test_following_resumes_within_the_acceleration_limit_after_a_camera_fault(tmp_path) -> None:
    """The daemon stopped the vehicle through a short black-frame fault (shorter than the 0.3 s
    target-loss timeout: the controller stays TRACKING) while the controller's limiter kept its
    speed: the first setpoint after it stepped from 0 to that speed. It now ramps up from standstill.
    (A silent camera reconnects with a back-off, by which time the controller's own coast has slowed
    it: the watchdog's hold is checked in tests/companion/test_daemon_engage.py.)"""
    accel_m_s2 = 4.0  # control.follow.max_horizontal_accel_m_s2
    runner = BoxScene(path=lambda t: (12.0 + 2.0 * t, 0.0))  # running away: followed at ~2 m/s
    with following(tmp_path, scene=runner) as s:
        s.camera.fault = CameraFault.BLACK
        s.tick(0.25)
        t_back = s.sim_time_s
        s.camera.fault = CameraFault.NONE
        s.tick(3.0)
        after = [sp for sp in setpoints_received(s.autopilot, t_back) if sp.finite]
    speeds = [(sp.time_s, math.hypot(sp.vx_m_s, sp.vy_m_s)) for sp in after]
    assert max(v for _, v in speeds) > 0.5  # it did follow again
    steps = [(v1 - v0) / max(t1 - t0, TICK_S) for (t0, v0), (t1, v1) in itertools.pairwise(speeds)]
    # one frame period of slack on top of a tick: the 25 fps frames and the 20 Hz stream beat
    assert max(steps) <= accel_m_s2 * (1.0 + 0.04 / TICK_S) + 0.1, [round(x, 2) for x in steps]


def test_corrupt_jpeg_frames_never_steer_on_stale_pictures(tmp_path, caplog, request) -> None:
    """Undecodable frames are dropped (camera silent -> hold); the few that decode damaged hide the
    target from the tracker, which is a target loss: coast (decaying) then hold, per the loss policy."""
    caplog.set_level(logging.INFO)
    with following(tmp_path) as s:
        t_fault = s.sim_time_s
        s.camera.fault = CameraFault.CORRUPT_JPEG
        s.tick(4.0)
        assert s.daemon_alive
        coast_s = 1.5  # control.supervisor.coast_time_s
        delay = assert_zero_within(s, t_fault, coast_s + SAFE_S)
        assert logged(caplog, "camera silent") or logged(caplog, "coasting")
        assert_no_motion_from_stale_pictures(s, t_fault)
        decoded = sum(1 for r in s.records if r["t_capture_s"] > t_fault)
        s.camera.fault = CameraFault.NONE
        assert resumes_following(s)
        assert_wire_safe(setpoints_received(s.autopilot))
        observe(request, s, zero_after_s=delay, damaged_frames_decoded_in_4_s=decoded, resumed=True)


def test_a_flickering_fault_is_announced_once_and_never_to_a_pilot(tmp_path) -> None:
    """Black frames every other frame for 2 s (dusk near the black threshold): each start of a
    hold went to the ground station as a STATUSTEXT, at half the frame rate; and after the pilot
    took over, "holding" was announced for a vehicle the daemon no longer commanded."""

    def holding_notices() -> int:
        return sum(
            m.fields["text"].startswith("holding:")
            for m in s.autopilot.received_of("STATUSTEXT")
            if m.src_component == 100
        )

    with following(tmp_path) as s:
        for _ in range(25):
            s.camera.fault = CameraFault.BLACK
            s.tick(0.04)
            s.camera.fault = CameraFault.NONE
            s.tick(0.04)
        assert holding_notices() == 1
        assert s.autopilot.set_mode(HOLD_MODE["arducopter"])
        s.tick(2.0)
        assert s.daemon.state == DaemonState.PILOT
        s.tick(10.0)  # past the hold-down
        s.camera.fault = CameraFault.BLACK
        s.tick(0.5)
        assert holding_notices() == 1


@pytest.mark.parametrize("every", [8, 20])
def test_frame_rate_drop(every, tmp_path, caplog, request) -> None:
    """25 fps -> 3.1 fps keeps following between frames; 25 -> 1.25 fps holds in every gap."""
    caplog.set_level(logging.INFO)
    with following(tmp_path) as s:
        t_fault = s.sim_time_s
        s.camera.slow_every = every
        s.camera.fault = CameraFault.SLOW
        s.tick(6.0)
        assert s.daemon_alive
        assert_no_motion_from_stale_pictures(s, t_fault)
        sps = setpoints_received(s.autopilot, t_fault)
        moving = sum(not sp.is_zero for sp in sps) / len(sps)
        if every == 8:
            assert s.daemon.state == DaemonState.FOLLOWING and moving > 0.5, moving
        else:
            assert logged(caplog, "camera silent")
        assert_wire_safe(setpoints_received(s.autopilot))
        observe(request, s, fps=25.0 / every, share_of_setpoints_moving=moving)


# -- vehicle link -----------------------------------------------------------------------------------
def test_heartbeat_lost_then_back(tmp_path, caplog, request) -> None:
    caplog.set_level(logging.INFO)
    with following(tmp_path) as s:
        ap, cfg = s.autopilot, s.daemon.cfg
        ap.pause_heartbeat()  # other telemetry keeps flowing
        t_pause = s.sim_time_s
        t_last_hb = max(m.time_s for m in ap.sent if m.msg_type == "HEARTBEAT")
        s.tick(3.5)
        assert s.daemon.state == DaemonState.LINK_LOST
        t_lost = next(t for t, what in s.daemon.state_changes if what.startswith("link_lost"))
        # declared once the timeout has run out since the last heartbeat, at a streamer tick
        silent_s = t_lost - t_last_hb
        assert cfg.heartbeat_timeout_s < silent_s <= cfg.heartbeat_timeout_s + 3 * TICK_S, silent_s
        assert logged(caplog, "vehicle heartbeat lost")
        delay = assert_zero_within(s, t_lost)
        # only zeros from the tick it was declared on (one tick of transit allowed)
        after = setpoints_received(ap, t_lost + TICK_S)
        assert after and all(sp.is_zero for sp in after), after
        # a whole burst (the vehicle, still in GUIDED, would fly the last velocity until its own
        # 3 s timeout on a link that is lossy by definition); a tick at either end for transit
        burst = setpoints_received(ap, t_lost)
        assert len(burst) >= math.ceil(cfg.stop_burst_s * cfg.rate_hz) - 2, len(burst)
        ap.resume_heartbeat()
        t_back = s.sim_time_s
        s.tick(2.0)
        tel = s.daemon.link.telemetry()
        assert tel is not None and tel.heartbeat_t_s >= t_back, tel  # the daemon hears it again
        # no re-engagement by itself: after the stop burst nothing at all, heartbeat back or not,
        # until a new operator selection commands the vehicle again
        assert setpoints_received(ap, t_lost + cfg.stop_burst_s + 2 * TICK_S) == []
        assert s.daemon.state == DaemonState.LINK_LOST
        scene = s.scene
        assert isinstance(scene, BoxScene)
        truth = scene.truth(s.sim_time_s, s.autopilot.vehicle)
        assert truth is not None
        assert s.select(truth, scene.width_px, scene.height_px) == 0
        assert resumes_following(s, 5.0)
        assert_wire_safe(setpoints_received(s.autopilot))
        observe(
            request,
            s,
            link_lost_after_s=t_lost - t_pause,
            link_lost_after_last_heartbeat_s=silent_s,
            zero_after_link_lost_s=delay,
            reselected=True,
        )


@pytest.mark.parametrize("loss", [0.1, 0.3])
def test_udp_loss_and_reordering(loss, tmp_path, caplog, request) -> None:
    caplog.set_level(logging.INFO)
    with following(tmp_path) as s:
        s.autopilot.inject_loss(loss, "both")
        s.autopilot.inject_reorder(0.2, 0.15, "both")
        t_fault = s.sim_time_s
        s.tick(10.0)
        assert s.daemon_alive
        sps = setpoints_received(s.autopilot, t_fault)
        assert_wire_safe(sps)
        assert_no_motion_from_stale_pictures(s, t_fault)
        lost = [t for t, what in s.daemon.state_changes if what.startswith("link_lost")]
        moving = sum(not sp.is_zero for sp in sps) / max(1, len(sps))
        if lost:  # two heartbeats in a row lost: the daemon stopped commanding, with zeros
            assert_zero_within(s, lost[0])
            assert logged(caplog, "vehicle heartbeat lost")
        else:
            assert s.daemon.state == DaemonState.FOLLOWING
            assert moving > 0.5
        observe(
            request,
            s,
            link_lost_at_s=(lost[0] - t_fault) if lost else None,
            setpoints_received=len(sps),
            share_moving=moving,
        )


# -- the vehicle's position estimate ------------------------------------------------------------------
@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_a_lost_position_estimate_holds_at_once_and_a_brief_one_follows_on(
    personality, tmp_path, caplog, request
) -> None:
    """GPS lost: the autopilot's estimator report says so at once, its failsafe changes the mode only
    about a second later (and its heartbeat shows it up to a second after that). The daemon steered
    the vehicle on its vision until then. It now holds within 0.5 s of the report and keeps the
    target: an estimate back before the failsafe is followed on."""
    caplog.set_level(logging.INFO)
    with following(tmp_path, personality) as s:
        t_lost = s.sim_time_s
        s.autopilot.set_position_estimate(False)
        s.tick(0.7)
        delay = assert_zero_within(s, t_lost)
        assert logged(caplog, "holding (zero velocity): vehicle estimate: constant-position mode")
        assert s.daemon.state == DaemonState.FOLLOWING
        # held, not followed: the ground station must not see a plain active box
        assert s.daemon.tracking_status().status_flags == STATUS_ACTIVE | STATUS_ERROR
        s.autopilot.set_position_estimate(True)
        assert resumes_following(s), s.daemon.state_changes[-4:]
        assert s.daemon.tracking_status().status_flags == STATUS_ACTIVE
        assert logged(caplog, "fault cleared (vehicle estimate")
        assert_wire_safe(setpoints_received(s.autopilot))
        observe(request, s, zero_after_s=delay, resumed=True)


def test_a_lasting_estimate_loss_ends_in_the_autopilots_failsafe_and_refuses_selections(
    tmp_path, caplog, request
) -> None:
    caplog.set_level(logging.INFO)
    alt_hold_on_ekf_failsafe = dataclasses.replace(
        ARDUCOPTER, params={**ARDUCOPTER.params, "FS_EKF_ACTION": 2.0}
    )  # a LAND (the default, 1) refuses every selection already
    with following(tmp_path, alt_hold_on_ekf_failsafe) as s:
        t_lost = s.sim_time_s
        s.autopilot.set_position_estimate(False)
        s.tick(3.0)
        delay = assert_zero_within(s, t_lost)
        assert s.autopilot.mode == "ALT_HOLD" and s.daemon.state == DaemonState.PILOT
        scene = s.scene
        assert isinstance(scene, BoxScene)
        truth = scene.truth(s.sim_time_s, s.autopilot.vehicle)
        assert truth is not None
        assert s.select(truth, scene.width_px, scene.height_px) == 1  # TEMPORARILY_REJECTED
        assert logged(caplog, "target selection refused: vehicle estimate: constant-position mode")
        # the operator is told, through the vehicle link to the ground station (the camera's compid)
        texts = [m.fields["text"] for m in s.autopilot.received_of("STATUSTEXT") if m.src_component == 100]
        assert "holding: vehicle estimate: constant-position mode" in texts, texts
        assert "stopped: vehicle left the follow mode (ALT_HOLD)" in texts, texts
        assert_wire_safe(setpoints_received(s.autopilot))
        observe(request, s, zero_after_s=delay, autopilot_mode=s.autopilot.mode)


# -- vehicle mode and arming ------------------------------------------------------------------------
@pytest.mark.parametrize("personality", ["arducopter", "px4"])
@pytest.mark.parametrize("change", ["mode", "disarm"])
def test_mode_or_arming_change_mid_follow(personality, change, tmp_path, caplog, request) -> None:
    caplog.set_level(logging.INFO)
    with following(tmp_path, personality) as s:
        t_change = s.sim_time_s
        ok = s.autopilot.set_mode(HOLD_MODE[personality]) if change == "mode" else s.autopilot.disarm(True)
        assert ok
        s.tick(3.0)
        assert s.daemon_alive and s.daemon.state == DaemonState.PILOT
        t_seen = next(t for t, what in s.daemon.state_changes if what.startswith("pilot"))
        assert t_seen - t_change <= 1.0 + 2 * TICK_S  # the next 1 Hz heartbeat, then a streamer tick
        if change == "mode":
            delay = assert_zero_within(s, t_seen)
            cfg = s.daemon.cfg
            burst = setpoints_received(s.autopilot, t_seen)  # a tick at either end for transit
            assert len(burst) >= math.ceil(cfg.stop_burst_s * cfg.rate_hz) - 2, len(burst)
            assert all(sp.is_zero for sp in burst), burst
            # the zero burst, then silence: no stream the pilot's mode would have to ignore
            assert setpoints_received(s.autopilot, t_seen + s.daemon.cfg.stop_burst_s + 2 * TICK_S) == []
        else:  # nothing at all to a disarmed vehicle: PX4 takes a stream as leave to arm in OFFBOARD
            assert setpoints_received(s.autopilot, t_seen + TICK_S) == []
            delay = 0.0
        assert logged(caplog, "vehicle left the follow mode")
        assert_wire_safe(setpoints_received(s.autopilot))
        observe(request, s, seen_after_s=t_seen - t_change, zero_after_seen_s=delay)


# -- clock, tracker, disk -----------------------------------------------------------------------------
@pytest.mark.parametrize("jump_s", [30.0, -30.0])
def test_clock_jump(jump_s, tmp_path, caplog, request) -> None:
    caplog.set_level(logging.INFO)
    with following(tmp_path, jumping_clock=True) as s:
        t_jump = s.sim_time_s
        s.jump_clock(jump_s)
        s.tick(3.0)
        assert s.daemon_alive
        delay = assert_zero_within(s, t_jump)
        assert logged(caplog, "vehicle heartbeat lost" if jump_s > 0 else "time went backwards")
        assert_wire_safe(setpoints_received(s.autopilot))
        observe(request, s, zero_after_s=delay)


def test_vehicle_clock_reset_resyncs_and_keeps_following(tmp_path, caplog, request) -> None:
    """The autopilot's time_boot_ms restarts at 0 (a reboot in the air, or a wrapped counter)."""
    caplog.set_level(logging.INFO)
    with following(tmp_path) as s:
        t_reset = s.sim_time_s
        s.autopilot._boot_s = s.sim_time_s  # no public hook for this in the fake autopilot
        s.tick(3.0)
        assert s.daemon_alive and s.daemon.state == DaemonState.FOLLOWING
        assert logged(caplog, "vehicle clock jumped")
        sps = setpoints_received(s.autopilot, t_reset)
        assert_wire_safe(sps)
        assert_no_motion_from_stale_pictures(s, t_reset)
        assert sum(not sp.is_zero for sp in sps[-20:]) >= 15  # following again after the re-sync
        zeros = [round(sp.time_s - t_reset, 2) for sp in sps if sp.is_zero]
        observe(request, s, zero_setpoints_at_s=zeros)


def test_tracker_exceptions_hold_and_recover(tmp_path, caplog, request) -> None:
    caplog.set_level(logging.INFO)
    with following(tmp_path) as s:
        tracker = FaultyTracker(s.daemon.tracker)
        s.daemon.tracker = tracker
        tracker.raising = True
        t_fault = s.sim_time_s
        s.tick(2.0)
        assert s.daemon_alive and tracker.raised >= 40
        assert s.daemon.state == DaemonState.FOLLOWING  # still in charge (GUIDED), holding
        delay = assert_zero_within(s, t_fault)
        assert logged(caplog, "tracker error: RuntimeError: injected tracker failure")
        tracker.raising = False
        assert resumes_following(s)
        assert_wire_safe(setpoints_received(s.autopilot))
        observe(request, s, zero_after_s=delay, exceptions=tracker.raised, resumed=True)


def test_log_disk_full_keeps_following(tmp_path, caplog, request) -> None:
    caplog.set_level(logging.INFO)
    with following(tmp_path) as s:
        assert s.daemon.jsonl is not None and s.running is not None
        tlog = s.running.link.tlog  # type: ignore[attr-defined]
        DiskFull.apply(s.daemon.jsonl)
        DiskFull.apply(tlog)
        t_full = s.sim_time_s
        s.tick(3.0)
        assert s.daemon_alive and s.daemon.state == DaemonState.FOLLOWING
        assert logged(caplog, "frame log") and logged(caplog, "telemetry log")
        late = setpoints_received(s.autopilot, t_full + 1.0)
        # still streaming (20 Hz = 40 in 2 s; a loaded machine loses a few lock-step ticks)
        assert len(late) >= 30 and any(not sp.is_zero for sp in late)
        observe(request, s, setpoints_in_2_s_after=len(late))


def test_camera_driver_crash_exits_cleanly_with_zero_velocity(tmp_path, caplog, request) -> None:
    caplog.set_level(logging.INFO)
    with following(tmp_path) as s:
        t_crash = s.sim_time_s
        s.camera.crash = True
        s.tick(2.0)
        assert not s.daemon_alive and s.exit_code == 0
        sps = setpoints_received(s.autopilot, t_crash)
        assert sps and all(sp.is_zero for sp in sps[-5:])
        delay = assert_zero_within(s, t_crash)
        assert logged(caplog, "capture thread failed")
        observe(request, s, zero_after_s=delay)
