"""The real daemon against the fake autopilot (stepped clock, loopback UDP): streaming, engagement,
shutdown. Pilot take-over, link loss and target loss are in sim_tests/test_closed_loop.py, tracker
errors in sim_tests/test_fault_matrix.py."""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import pytest

from companion.camera_component import STATUS_IDLE
from companion.daemon import DaemonState
from companion.operator import ACCEPTED, Action, ActionKind
from companion.sim import SimOptions, SimSession
from companion.sim_scene import BoxScene
from companion.trackers import OracleTracker
from sim_tests.fake_autopilot import ARDUCOPTER, ReceivedMessage, without_estimator_report
from tracker.types import Box


def walker_scene() -> BoxScene:
    return BoxScene(path=lambda t: (12.0, 1.0 * t))


def setpoints(ap, since_s: float = -1.0) -> list[ReceivedMessage]:
    return [m for m in ap.received_of("SET_POSITION_TARGET_LOCAL_NED") if m.time_s >= since_s]


def is_zero(m: ReceivedMessage) -> bool:
    f = m.fields
    return (f["vx"], f["vy"], f["vz"], f["yaw_rate"]) == (0.0, 0.0, 0.0, 0.0)


def trailing_zeros(msgs: list[ReceivedMessage]) -> int:
    """How many setpoints at the end of ``msgs`` are zero velocity (all four values)."""
    n = 0
    for m in reversed(msgs):
        if not is_zero(m):
            break
        n += 1
    return n


def stop_burst_len(s: SimSession) -> int:
    """Setpoints in a zero-velocity stop burst: stop_burst_s at the stream rate, as configured."""
    cfg = s.daemon.cfg
    return max(1, math.ceil(cfg.stop_burst_s * cfg.rate_hz))


@pytest.fixture(params=["arducopter", "px4"])
def session(request, tmp_path):
    opts = SimOptions(personality=request.param, out_dir=tmp_path)
    with SimSession(walker_scene(), opts) as s:
        s.run_for(5.0)
        assert s.daemon.state == DaemonState.FOLLOWING, s.daemon.state_changes
        yield s


def test_streams_body_velocity_at_20_hz_while_following(session) -> None:
    ap = session.autopilot
    t0 = session.clock.now_s()
    session.run_for(3.0)
    window = [m for m in setpoints(ap, t0) if m.src_component == 191]
    assert 55 <= len(window) <= 65, len(window)  # 20 Hz in simulated time
    assert {m.fields["coordinate_frame"] for m in window} == {8}
    assert {m.fields["type_mask"] for m in window} == {1479}
    assert any(not is_zero(m) for m in window)
    assert ap.mode == ("GUIDED" if session.opts.personality == "arducopter" else "OFFBOARD")


def test_shutdown_ends_in_zero_velocity(tmp_path) -> None:
    opts = SimOptions(personality="arducopter", out_dir=tmp_path)
    session = SimSession(walker_scene(), opts)
    with session:
        session.run_for(5.0)
        assert session.daemon.state == DaemonState.FOLLOWING
        t_stop = session.clock.now_s()
    tail = setpoints(session.autopilot, t_stop)
    assert trailing_zeros(tail) >= stop_burst_len(session)
    assert session.exit_code == 0


def test_px4_prestreams_zero_setpoints_before_asking_for_offboard(tmp_path) -> None:
    opts = SimOptions(personality="px4", out_dir=tmp_path)
    with SimSession(walker_scene(), opts) as s:
        s.run_for(4.0)
        ap = s.autopilot
        assert ap.mode == "OFFBOARD"
        mode_cmds = [m for m in ap.received_of("COMMAND_LONG") if m.fields["command"] == 176]
        first_request_s = mode_cmds[0].time_s
        before = setpoints(ap)
        before = [m for m in before if m.time_s < first_request_s]
        assert len(before) >= 15 and all(is_zero(m) for m in before)  # about 1 s at 20 Hz


def test_refused_mode_switch_gives_up_instead_of_fighting(tmp_path) -> None:
    # a vehicle that does not report its estimate: the daemon learns of the loss from the refusal
    # (one that reports it has its selection refused first: sim_tests/test_fault_matrix.py)
    opts = SimOptions(personality=without_estimator_report(ARDUCOPTER), out_dir=tmp_path)
    with SimSession(walker_scene(), opts) as session:
        # airborne, no frame processed yet (stepped clock): now ArduCopter refuses GUIDED
        session.autopilot.set_position_estimate(False)
        session.run_for(7.0)
        ap = session.autopilot
        requests = [m for m in ap.received_of("COMMAND_LONG") if m.fields["command"] == 176]
        assert session.daemon.state == DaemonState.IDLE, session.daemon.state_changes
        assert len(requests) == 3 and ap.mode != "GUIDED"  # FAILED (no position yet) is retried
        # and the autopilot's reason is kept (it was lost)
        last = session.daemon.state_changes[-1][1]
        assert "after 3 mode requests" in last and "FAILED" in last and "requires position" in last, last
        sent = setpoints(ap)  # never in GUIDED: only the zero stop burst of giving up
        assert len(sent) >= stop_burst_len(session) and all(is_zero(m) for m in sent), len(sent)


class UnsureTracker(OracleTracker):
    """The oracle, reporting that it hardly sees the selected target (a network's weak selection)."""

    def __init__(self) -> None:
        super().__init__()
        self.selection_score = 0.01


def test_selection_score_reaches_the_state_log_and_the_status(tmp_path) -> None:
    opts = SimOptions(personality="arducopter", out_dir=tmp_path)
    with SimSession(walker_scene(), opts, tracker=UnsureTracker()) as s:
        s.run_for(2.0)
        selected = [why for _, why in s.daemon.state_changes if "target selected" in why]
        assert selected and selected[-1].endswith("(selection score 0.01)"), s.daemon.state_changes
        assert s.daemon.tracking_status().values["sel_score"] == 0.01


class SlowStartTracker(OracleTracker):
    """The oracle, whose initialize() waits until the test releases it (a network warming up)."""

    def __init__(self) -> None:
        super().__init__()
        self.entered = threading.Event()
        self.release = threading.Event()

    def initialize(self, frame, box):  # type: ignore[no-untyped-def]
        self.entered.set()
        self.release.wait(10.0)
        super().initialize(frame, box)


def test_operator_stop_during_target_initialisation_is_kept(tmp_path) -> None:
    tracker = SlowStartTracker()
    opts = SimOptions(personality="arducopter", out_dir=tmp_path, auto_select=False)
    with SimSession(walker_scene(), opts, tracker=tracker) as s:
        ap = s.autopilot
        assert ap.set_mode("LOITER")  # the pilot flies: a selection would ask for GUIDED
        s.run_for(0.5)
        w, h = s.scene.image_size
        assert s.select(Box(0.4 * w, 0.4 * h, 0.2 * w, 0.2 * h), w, h) == ACCEPTED
        stepping = threading.Thread(target=s.step)  # the frame the selection is applied on
        stepping.start()
        assert tracker.entered.wait(5.0)
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        tracker.release.set()
        stepping.join(15.0)
        s.run_for(4.0)  # long enough for the mode requests of a (wrongly) kept selection
        assert s.daemon.state == DaemonState.IDLE, s.daemon.state_changes
        assert s.daemon.tracking_status().status_flags == STATUS_IDLE  # no target
        assert not [m for m in ap.received_of("COMMAND_LONG") if m.fields["command"] == 176]
        assert ap.mode == "LOITER"


def test_streamer_failure_stops_the_daemon_with_zero_velocity(tmp_path) -> None:
    opts = SimOptions(personality="arducopter", out_dir=tmp_path)
    with SimSession(walker_scene(), opts) as s:
        s.run_for(5.0)
        assert s.daemon.state == DaemonState.FOLLOWING

        def broken_tick() -> None:
            raise RuntimeError("camera component failed")

        s.daemon.tickers.append(broken_tick)  # runs on the streamer thread: the streamer dies
        t_fail = s.clock.now_s()
        deadline = time.monotonic() + 10.0
        while s.exit_code is None and time.monotonic() < deadline:
            s.autopilot.advance(s.frame_period_s)  # the shutdown's zero burst sleeps on this clock
            time.sleep(0.005)
        assert s.exit_code == 1
        tail = [m for m in setpoints(s.autopilot, t_fail) if m.src_component == 191]
    assert trailing_zeros(tail) >= stop_burst_len(s)


def test_a_camera_back_at_another_resolution_drops_the_target(session) -> None:
    """The box is in the old frame's pixels: after a camera came back at 640×480 instead of
    1280×720 the daemon kept steering on it (the target 'at the right edge': a hard yaw). It now
    drops the target with a zero burst and asks for a new selection."""
    import cv2

    assert session.daemon.state == DaemonState.FOLLOWING
    read = session.camera.read

    def smaller():  # type: ignore[no-untyped-def]
        raw = read()
        image = cv2.resize(raw.image, (raw.image.shape[1] // 2, raw.image.shape[0] // 2))
        return dataclasses.replace(raw, image=image, truth_box=None)

    session.camera.read = smaller
    t_change = session.clock.now_s()
    session.run_for(1.5)
    assert session.daemon.state == DaemonState.IDLE, session.daemon.state_changes
    assert any("frame size changed" in why for _, why in session.daemon.state_changes)
    after = setpoints(session.autopilot, t_change + 0.2)
    assert after and all(is_zero(m) for m in after)


class StallingTracker(OracleTracker):
    """The oracle, whose track() stalls for seconds once ``stall`` is set (a hung network call)."""

    def __init__(self) -> None:
        super().__init__()
        self.stall = threading.Event()
        self.stalled = threading.Event()

    def track(self, frame):  # type: ignore[no-untyped-def]
        if self.stall.is_set():
            self.stalled.set()
            time.sleep(3.0)
        return super().track(frame)


def test_a_stop_sends_its_zeros_at_once_while_the_tracker_hangs(tmp_path) -> None:
    """SIGTERM mid-follow while the main thread is inside a slow tracker call: the streamer sends
    the zero burst at once (before: silence until the call returned, and none if it never did)."""
    tracker = StallingTracker()
    opts = SimOptions(personality="arducopter", out_dir=tmp_path, stepped=False)
    with SimSession(walker_scene(), opts, tracker=tracker) as s:
        ap = s.autopilot
        assert ap.wait_until(lambda: s.daemon.state == DaemonState.FOLLOWING, timeout_s=10.0)
        tracker.stall.set()
        assert tracker.stalled.wait(5.0)
        t_stop = s.clock.now_s()
        s.daemon.request_stop("test")
        zeros = lambda: [m for m in setpoints(ap, t_stop) if is_zero(m)]  # noqa: E731
        assert ap.wait_until(lambda: len(zeros()) >= stop_burst_len(s), timeout_s=2.0)
        assert zeros()[0].time_s - t_stop < 0.5  # at once, not after the 3 s tracker call
        # a tick sent just before the stop may be stamped after it on receipt; nothing later moves
        assert all(is_zero(m) for m in setpoints(ap, t_stop + 0.1))


class SlowTracker(OracleTracker):
    """The oracle at 0.3 s a frame (a slow computer): a stop usually lands inside a track() call."""

    def track(self, frame):  # type: ignore[no-untyped-def]
        time.sleep(0.3)
        return super().track(frame)


def test_a_long_stop_burst_is_sent_whole(tmp_path) -> None:
    """A 3 s stop burst taken by the streamer: the shutdown waited for it only 2 s and then
    closed the link under it (45 of 80 zeros measured for 4 s)."""
    opts = SimOptions(
        personality="arducopter", out_dir=tmp_path, stepped=False, overrides=["mavlink.stop_burst_s=3.0"]
    )
    s = SimSession(walker_scene(), opts, tracker=SlowTracker())
    with s:
        ap = s.autopilot
        assert ap.wait_until(lambda: s.daemon.state == DaemonState.FOLLOWING, timeout_s=10.0)
        t_stop = s.clock.now_s()
        s.daemon.request_stop("test")
        s._thread.join(10.0)  # type: ignore[union-attr]
        zeros = [m for m in setpoints(ap, t_stop) if is_zero(m)]
    assert len(zeros) >= stop_burst_len(s) - 1, len(zeros)
