"""Engagement rules of the daemon against the fake autopilot (stepped clock, loopback UDP): no target
selection on a disarmed vehicle, a bounded ENGAGING, pilot take-over while engaging, request_mode off;
and the operator path's answers (failed actions, retransmitted commands) through the real camera
component and link dispatcher of the MAVLink fuzz harness."""

from __future__ import annotations

import dataclasses
import logging
import math
import random
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.camera_component import STATUS_ACTIVE, STATUS_ERROR
from companion.daemon import STATE_CHANGES_KEPT, ZERO, DaemonState, StreamerConfig, guard_setpoint
from companion.frames import Frame
from companion.operator import (
    ACCEPTED,
    DENIED,
    FAILED,
    MAV_CMD_CAMERA_STOP_TRACKING,
    MAV_CMD_CAMERA_TRACK_RECTANGLE,
    MAV_CMD_IMAGE_START_CAPTURE,
    MAV_CMD_REQUEST_MESSAGE,
    MSG_CAMERA_INFORMATION,
    SUPERSEDED_REASON,
    TEMPORARILY_REJECTED,
    Action,
    ActionKind,
    CommandIn,
    NormBox,
    RecentCommands,
)
from companion.sim import SimOptions, SimSession
from companion.sim_scene import BoxScene
from control.types import FollowState, Setpoint
from sim_tests.fake_autopilot import PX4, Personality, ReceivedMessage
from sim_tests.faults import setpoints_received
from tests.security.mavlink_fuzz import Harness
from tracker.types import Box, TrackResult, TrackState

HOLD_MODE = {"arducopter": "LOITER", "px4": "AUTO.LOITER"}
FOLLOW_MODE = {"arducopter": "GUIDED", "px4": "OFFBOARD"}
OTHER_PILOT_MODE = {"arducopter": "ALT_HOLD", "px4": "POSCTL"}  # neither the found nor the asked mode
PERSONALITIES = ["arducopter", "px4"]


def walker_scene() -> BoxScene:
    return BoxScene(path=lambda t: (12.0, 1.0 * t))


def standing_scene() -> BoxScene:
    """A target a level camera on the ground sees (the review's reproduction)."""
    return BoxScene(path=lambda t: (12.0, 0.0), mount_pitch_deg=0.0)


def ours(ap: Any, msg_type: str, since_s: float = -1.0) -> list[ReceivedMessage]:
    return [m for m in ap.received_of(msg_type) if m.src_component == 191 and m.time_s >= since_s]


def mode_requests(ap: Any) -> list[ReceivedMessage]:
    """Every way of asking for a mode: DO_SET_MODE (176) or the legacy SET_MODE message."""
    commands = [m for m in ours(ap, "COMMAND_LONG") if m.fields["command"] == 176]
    return commands + ours(ap, "SET_MODE")


def centre_box(s: SimSession) -> Box:
    w, h = s.scene.image_size
    return Box(0.4 * w, 0.4 * h, 0.2 * w, 0.2 * h)


@contextmanager
def on_the_ground(
    personality: str, tmp_path: Path, scene: BoxScene | None = None, **opts: Any
) -> Iterator[SimSession]:
    """A session whose vehicle sits disarmed on the ground: the session's arm and take-off skipped."""
    s = SimSession(scene or standing_scene(), SimOptions(personality=personality, out_dir=tmp_path, **opts))
    ap = s.autopilot
    ap.arm = lambda force=False: True  # type: ignore[method-assign]
    ap.takeoff = lambda altitude_m, teleport=False: True  # type: ignore[method-assign]
    with s:
        del ap.arm, ap.takeoff  # the pilot's arm() from here on is the real one
        assert not ap.armed
        yield s


@contextmanager
def hovering_in(
    personality: str | Personality, mode: str, tmp_path: Path, **opts: Any
) -> Iterator[SimSession]:
    """Airborne, armed, in ``mode`` (the pilot flies), no target selected yet."""
    opts.setdefault("auto_select", False)
    with SimSession(walker_scene(), SimOptions(personality=personality, out_dir=tmp_path, **opts)) as s:
        assert s.autopilot.set_mode(mode)
        s.run_for(1.5)  # a heartbeat shows the mode to the daemon
        yield s


def state_log(s: SimSession) -> list[str]:
    return [why for _, why in s.daemon.state_changes]


# -- 1. no selection on a disarmed vehicle ---------------------------------------------------------
@pytest.mark.parametrize("personality", PERSONALITIES)
def test_selection_while_disarmed_is_denied_and_arming_is_no_takeoff(
    personality: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with on_the_ground(personality, tmp_path, auto_select=False) as s:
        ap = s.autopilot
        s.run_for(1.0)
        result, text = s.daemon.apply_action(
            Action(ActionKind.SELECT, box=NormBox(0.4, 0.4, 0.6, 0.6), tracking_mode=2)
        )
        assert result == DENIED and "disarmed" in text  # the camera component sends it as STATUSTEXT
        assert any("selection refused" in r.getMessage() for r in caplog.records)
        s.run_for(3.0)
        assert s.daemon.state == DaemonState.IDLE, state_log(s)
        mode_before = ap.mode
        assert ap.arm()  # the pilot arms, meaning to take off by hand
        s.run_for(8.0)
        assert s.daemon.state == DaemonState.IDLE, state_log(s)
        assert mode_requests(ap) == [] and setpoints_received(ap) == []
        assert ap.mode == mode_before and ap.vehicle.height_m < 0.1


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_auto_selection_on_a_disarmed_vehicle_never_engages(personality: str, tmp_path: Path) -> None:
    """The review's reproduction: selected on the ground (PX4 streamed zeros for 30 s), armed in
    Hold, and two seconds later the daemon switched to OFFBOARD and climbed."""
    with on_the_ground(personality, tmp_path) as s:
        ap = s.autopilot
        s.run_for(10.0)
        assert s.daemon.state == DaemonState.IDLE, state_log(s)
        assert setpoints_received(ap) == []  # no pre-stream to a disarmed PX4 either
        assert ap.arm()
        s.run_for(8.0)
        assert s.daemon.state == DaemonState.IDLE, state_log(s)
        assert mode_requests(ap) == [] and setpoints_received(ap) == []
        assert ap.mode != FOLLOW_MODE[personality] and ap.vehicle.height_m < 0.1


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_selection_on_an_armed_vehicle_on_the_ground_is_denied(personality: str, tmp_path: Path) -> None:
    """Armed but not flown: below the floor the follow law climbs, so accepting the selection would
    make it an autonomous take-off (PX4 in OFFBOARD lifts off on the climb setpoints)."""
    with on_the_ground(personality, tmp_path, auto_select=False) as s:
        ap = s.autopilot
        assert ap.arm()
        s.run_for(1.5)  # a heartbeat shows it armed
        result, text = s.daemon.apply_action(
            Action(ActionKind.SELECT, box=NormBox(0.4, 0.4, 0.6, 0.6), tracking_mode=2)
        )
        assert result == DENIED and "take off first" in text, text
        assert len(text) <= 50, text  # one STATUSTEXT: the operator CLI prints it whole
        s.run_for(6.0)
        assert s.daemon.state == DaemonState.IDLE, state_log(s)
        assert mode_requests(ap) == [] and setpoints_received(ap) == []
        assert ap.vehicle.height_m < 0.1


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_disarm_while_engaging_drops_the_selection(personality: str, tmp_path: Path) -> None:
    # request_mode off: the daemon waits in ENGAGING for the pilot to switch
    with hovering_in(
        personality, HOLD_MODE[personality], tmp_path, overrides=["mavlink.request_mode=false"]
    ) as s:
        ap = s.autopilot
        assert s.select(centre_box(s), *s.scene.image_size) == ACCEPTED
        s.run_for(1.0)
        assert s.daemon.state == DaemonState.ENGAGING, state_log(s)
        assert ap.disarm(force=True)
        t_disarm = s.clock.now_s()
        s.run_for(1.5)  # the next heartbeat shows it
        assert s.daemon.state == DaemonState.IDLE, state_log(s)
        assert "disarmed" in state_log(s)[-1]
        t_seen = next(t for t, why in s.daemon.state_changes if "disarmed" in why)
        assert setpoints_received(ap, t_seen + 0.01) == []  # no zeros to a disarmed vehicle
        assert ap.arm()
        if personality == "arducopter":  # PX4 refuses OFFBOARD without a stream anyway
            assert ap.set_mode("GUIDED")
        t_armed = s.clock.now_s()
        s.run_for(4.0)
        assert s.daemon.state == DaemonState.IDLE, state_log(s)
        assert all(m.is_zero for m in setpoints_received(ap, t_disarm))
        assert setpoints_received(ap, t_armed) == []
        assert mode_requests(ap) == []


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_disarm_while_following_sends_no_zeros(personality: str, tmp_path: Path) -> None:
    """A vehicle disarmed while followed gets no stop burst, as when engaging: PX4 takes a
    setpoint stream as leave to arm in OFFBOARD (before: ~0.5 s of zeros after the disarm)."""
    with hovering_in(personality, HOLD_MODE[personality], tmp_path) as s:
        ap = s.autopilot
        assert s.select(centre_box(s), *s.scene.image_size) == ACCEPTED
        s.run_for(4.0)
        assert s.daemon.state == DaemonState.FOLLOWING, state_log(s)
        assert ap.disarm(force=True)
        s.run_for(2.0)
        assert s.daemon.state != DaemonState.FOLLOWING, state_log(s)
        t_seen = next(t for t, why in s.daemon.state_changes if "left the follow mode" in why)
        assert setpoints_received(ap, t_seen + 0.01) == []


# -- 1 and 8. a bounded ENGAGING; request_mode off never asks for a mode ----------------------------
@pytest.mark.parametrize("personality", PERSONALITIES)
def test_engaging_without_mode_requests_expires_to_idle(
    personality: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="companion.daemon")
    with hovering_in(
        personality, HOLD_MODE[personality], tmp_path, overrides=["mavlink.request_mode=false"]
    ) as s:
        ap = s.autopilot
        limit_s = s.daemon.cfg.engage_limit_s
        assert 5.0 <= limit_s <= 10.0  # a few seconds beyond pre-stream + mode retries
        assert s.select(centre_box(s), *s.scene.image_size) == ACCEPTED
        s.step()
        t_sel = next(t for t, why in s.daemon.state_changes if "target selected" in why)
        while s.clock.now_s() < t_sel + limit_s - 0.5:
            s.run_for(0.5)
            assert s.daemon.state == DaemonState.ENGAGING, state_log(s)
        s.run_for(1.0)
        assert s.daemon.state == DaemonState.IDLE, state_log(s)
        assert "selection expired" in state_log(s)[-1]
        assert any("selection expired" in r.getMessage() for r in caplog.records)
        t_expired = s.clock.now_s()
        s.run_for(1.0)
        assert mode_requests(ap) == [] and ap.mode == HOLD_MODE[personality]
        assert all(m.is_zero for m in setpoints_received(ap))  # PX4's pre-stream only
        assert setpoints_received(ap, t_expired) == []
        if personality == "arducopter":  # the pilot switching much later gets no stale follow
            assert ap.set_mode("GUIDED")
            t_guided = s.clock.now_s()
            s.run_for(2.0)
            assert s.daemon.state == DaemonState.IDLE and setpoints_received(ap, t_guided) == []


# -- 5. a pilot's mode change while engaging is a take-over -----------------------------------------
@pytest.mark.parametrize("personality", PERSONALITIES)
def test_pilot_mode_change_while_engaging_is_a_takeover(personality: str, tmp_path: Path) -> None:
    with hovering_in(personality, HOLD_MODE[personality], tmp_path) as s:
        ap = s.autopilot
        link = s.daemon.link
        # time the selection so that the mode request lands mid-way between two heartbeats: the
        # grant is then never seen before the pilot's switch (PX4 asks after its 1 s pre-stream)
        last_hb = link.telemetry().heartbeat_t_s
        while link.telemetry().heartbeat_t_s == last_hb:
            s.step()
        s.run_for(0.2 if personality == "arducopter" else 0.4)
        assert s.select(centre_box(s), *s.scene.image_size) == ACCEPTED
        for _ in range(60):
            s.step()
            if mode_requests(ap):
                break
        assert len(mode_requests(ap)) == 1 and ap.mode == FOLLOW_MODE[personality]
        assert s.daemon.state == DaemonState.ENGAGING  # the grant is not yet in a heartbeat
        assert ap.set_mode(OTHER_PILOT_MODE[personality])  # the pilot switches away at once
        s.run_for(5.0)
        assert s.daemon.state == DaemonState.PILOT, state_log(s)
        assert len(mode_requests(ap)) == 1  # no re-request against the pilot
        assert ap.mode == OTHER_PILOT_MODE[personality]
        assert all(m.is_zero for m in setpoints_received(ap))
        # still tracked, no longer followed: the ground station must not draw a plain active box
        assert s.daemon.tracking_status().status_flags == STATUS_ACTIVE | STATUS_ERROR


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_a_refused_mode_request_ends_the_engage_with_the_vehicles_reason(
    personality: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The autopilot answered DO_SET_MODE DENIED (final: MAVLink says not to retry), with a
    STATUSTEXT: the daemon ignored the ACK, asked twice more and ended "vehicle stayed in LOITER
    after 3 mode requests", the autopilot's reason lost."""
    from sim_tests.fake_autopilot.flight import DENIED as REFUSED

    with hovering_in(personality, HOLD_MODE[personality], tmp_path) as s:
        ap = s.autopilot
        own = ap.logic.set_mode

        def refuse(mode: str, now_s: float, tell: bool = True) -> tuple[int, str]:
            if mode == ap.personality.follow_mode:
                ap.logic._say(4, "Mode change refused: no position")
                # INFO chatter after the reason (ArduPilot's answer to a stream request) is not it
                ap.send_statustext("No ap_message for mavlink id (230)", severity=6)
                return REFUSED, "refused"
            return own(mode, now_s, tell)

        monkeypatch.setattr(ap.logic, "set_mode", refuse)
        assert s.select(centre_box(s), *s.scene.image_size) == ACCEPTED
        s.run_for(8.0)
        assert len(mode_requests(ap)) == 1
        assert s.daemon.state == DaemonState.IDLE
        assert (
            "vehicle refused the follow mode (DENIED): Mode change refused: no position" in state_log(s)[-1]
        )
        assert ap.mode == HOLD_MODE[personality]


# -- the operator path: failed actions, retransmissions, bounded state log ---------------------------
VEHICLE_ENCODER = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
GCS_ENCODER = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def harness(out_dir: Path) -> Harness:
    h = Harness(require_signed=False, out_dir=out_dir, rng=random.Random(0))
    live_camera(h)
    return h


def next_frame(h: Harness, frame: Frame) -> None:
    """A frame reaching the daemon's loop, up to the selection (as ``Daemon._step`` takes it)."""
    h.daemon._last_frame = frame
    h.daemon._apply_selection(frame)


def live_camera(h: Harness) -> None:
    """A frame just now, as a running camera gives (a selection needs one)."""
    h.daemon._last_frame = Frame(np.zeros((96, 160, 3), np.uint8), h.clock.now_s(), 1, None)


def dispatch(h: Harness, msg: Any, encoder: Any = GCS_ENCODER) -> list[Any]:
    """``msg`` through the real parser and link dispatcher; the replies on the wire."""
    h.sink.take()
    for parsed in h.parser.parse_buffer(bytes(msg.pack(encoder))) or []:
        h.link._dispatch(parsed)
    return list(h.out.parse_buffer(h.sink.take()) or [])


def armed_heartbeat(h: Harness) -> None:
    # ArduCopter, armed, in LOITER (5): a selection is allowed, the daemon would ask for GUIDED
    dispatch(h, mavlink.MAVLink_heartbeat_message(2, 3, 128 | 1, 5, 4, 3), VEHICLE_ENCODER)


def acks(replies: list[Any]) -> list[tuple[int, int]]:
    return [(m.command, m.result) for m in replies if m.get_type() == "COMMAND_ACK"]


def test_an_action_that_raises_is_answered_failed(tmp_path: Path) -> None:
    blocker = tmp_path / "out"
    blocker.write_text("a file where the run folder should be")  # mkdir raises FileExistsError
    h = harness(blocker)
    snapshot = mavlink.MAVLink_command_long_message(1, 100, 2000, 0, 0, 0, 1, 0, 0, 0, 0)
    replies = dispatch(h, snapshot)
    assert acks(replies) == [(2000, FAILED)]
    assert not [m for m in replies if m.get_type() == "CAMERA_IMAGE_CAPTURED"]
    assert h.daemon.apply_action(Action(ActionKind.SNAPSHOT))[0] == FAILED


def test_selection_denied_on_the_wire_while_disarmed(tmp_path: Path) -> None:
    h = harness(tmp_path)
    dispatch(h, mavlink.MAVLink_heartbeat_message(2, 3, 1, 5, 3, 3), VEHICLE_ENCODER)  # disarmed
    track = mavlink.MAVLink_command_long_message(1, 100, 2005, 0, 0.4, 0.4, 0.6, 0.6, 0, 0, 0)
    replies = dispatch(h, track)
    assert acks(replies) == [(2005, DENIED)]
    texts = [m.text for m in replies if m.get_type() == "STATUSTEXT"]
    assert texts and "disarmed" in texts[0]
    assert h.daemon._s.pending is None


def test_state_changes_are_bounded(tmp_path: Path) -> None:
    h = harness(tmp_path)
    h.daemon._tracking = True  # frames of a target being followed publish their setpoints
    states = (FollowState.TRACKING, FollowState.COASTING)
    n = 3 * STATE_CHANGES_KEPT
    for i in range(n):
        sp = Setpoint(float(i), 0.0, 0.0, 0.0, 0.0, states[i % 2], True, "test")
        h.daemon._publish(sp, float(i))
    changes = h.daemon.state_changes
    assert len(changes) == STATE_CHANGES_KEPT
    assert changes[-1] == (float(n - 1), f"follow {states[(n - 1) % 2].value}")  # the newest kept


@pytest.mark.parametrize("state", [FollowState.HOLD, FollowState.GIVE_UP])
def test_hold_and_give_up_streams_exact_zero_whatever_the_control_output(
    state: FollowState, tmp_path: Path
) -> None:
    """The streamer, not the control law's ramp, makes HOLD/GIVE_UP zero, a climb excepted (the wire
    test is in sim_tests/test_daemon_safety.py)."""
    h = harness(tmp_path)
    h.daemon._tracking = True  # frames of a target being followed publish their setpoints
    now = h.clock.now_s()
    h.daemon._publish(Setpoint(now, 6.0, -2.0, 0.5, 0.3, FollowState.COASTING, True, "coasting"), now)
    with h.daemon._lock:
        assert h.daemon._current_setpoint_locked(now) != ZERO
    h.daemon._publish(Setpoint(now, 6.0, -2.0, 0.5, 0.3, state, True, "lost"), now)
    with h.daemon._lock:
        assert h.daemon._current_setpoint_locked(now) == ZERO
    # the one motion the controller keeps there: a climb back above the floor (was dropped too)
    h.daemon._publish(Setpoint(now, 6.0, -2.0, -0.5, 0.3, state, True, "lost, below the floor"), now)
    with h.daemon._lock:
        assert h.daemon._current_setpoint_locked(now) == (0.0, 0.0, -0.5, 0.0)
    h.daemon._publish(Setpoint(now, 0.0, 0.0, -50.0, 0.0, state, True, "lost, below the floor"), now)
    with h.daemon._lock:
        assert h.daemon._current_setpoint_locked(now) == (0.0, 0.0, -h.daemon.cfg.max_vertical_m_s, 0.0)


# -- 2. retransmitted commands -----------------------------------------------------------------------
def track(confirmation: int, x0: float = 0.45) -> CommandIn:
    return CommandIn(
        MAV_CMD_CAMERA_TRACK_RECTANGLE, (x0, 0.3, 0.55, 0.7, math.nan, 0.0, 0.0), confirmation=confirmation
    )


def test_recent_commands_answers_a_retransmission_with_the_first_result() -> None:
    recent = RecentCommands(ttl_s=5.0)
    assert recent.repeat_result(track(0), 10.0) is None
    recent.remember(track(0), ACCEPTED, 10.0)
    assert recent.repeat_result(track(1), 11.0) == (ACCEPTED, "")  # NaN param matched too
    assert recent.repeat_result(track(1, x0=0.2), 11.0) is None  # another box
    other = CommandIn(track(1).command, track(1).params, source_system=42, confirmation=1)
    assert recent.repeat_result(other, 11.0) is None  # another sender
    assert recent.repeat_result(track(2), 14.9) == (ACCEPTED, "")
    assert recent.repeat_result(track(2), 19.8) == (ACCEPTED, "")  # 5 s after the last copy seen
    assert recent.repeat_result(track(3), 24.9) is None  # too old: a new command
    recent.remember(track(0), DENIED, 30.0, "vehicle disarmed")
    # the same result, whatever it was, and the reason line sent with it
    assert recent.repeat_result(track(1), 31.0) == (DENIED, "vehicle disarmed")


def test_qgc_resends_with_confirmation_0_are_copies_up_to_its_three_tries() -> None:
    """QGroundControl resends an unacknowledged command 3-3.5 s apart, every copy with
    confirmation 0: each was taken for a new click (a box seconds old re-selected, and after a
    STOP the vehicle followed again)."""
    recent = RecentCommands()
    recent.remember(track(0), ACCEPTED, 10.0)
    assert recent.repeat_result(track(0), 13.2) == (ACCEPTED, "")  # QGC's second try
    assert recent.repeat_result(track(0), 16.5) == (ACCEPTED, "")  # and its third, the last it sends
    assert recent.repeat_result(track(0), 17.0) is None  # a fourth is the operator's click
    recent.remember(track(0), ACCEPTED, 17.0)
    assert recent.repeat_result(track(0), 21.5) is None  # 4.5 s on: a click, not a resend
    snapshot = CommandIn(MAV_CMD_IMAGE_START_CAPTURE, (0.0, 0.0, 1.0, 0.0, math.nan, math.nan, math.nan))
    recent.remember(snapshot, ACCEPTED, 30.0)
    assert recent.repeat_result(snapshot, 30.5) is None  # every snapshot click has the same params


def test_recent_commands_is_bounded_and_skips_information_requests() -> None:
    recent = RecentCommands(ttl_s=5.0, max_entries=8)

    def from_sender(i: int, confirmation: int) -> CommandIn:
        return CommandIn(track(0).command, track(0).params, source_system=i, confirmation=confirmation)

    for i in range(100):  # a flood of senders
        recent.remember(from_sender(i, 0), ACCEPTED, 1.0)
    assert len(recent._results) == 8
    assert recent.repeat_result(from_sender(99, 1), 1.0) == (ACCEPTED, "")
    info = CommandIn(MAV_CMD_REQUEST_MESSAGE, (float(MSG_CAMERA_INFORMATION), 0, 0, 0, 0, 0, 0))
    recent.remember(info, ACCEPTED, 1.0)
    # the information went out with the lost ACK: answer (and send it) again
    assert recent.repeat_result(CommandIn(info.command, info.params, confirmation=1), 1.5) is None


def test_a_stop_or_a_new_selection_is_never_taken_for_a_repeat() -> None:
    """A STOP whose first copy was lost must stop (once swallowed as a repeat of an earlier STOP it
    was ACKed while the daemon kept following); a copy of a selection the STOP superseded is DENIED,
    never carried out (it re-engaged: the STOP had wiped the record of it); a new click is new; a
    temporary rejection is retried, not replayed."""
    recent = RecentCommands(ttl_s=5.0)
    stop = CommandIn(MAV_CMD_CAMERA_STOP_TRACKING, (0.0,) * 7)
    recent.remember(stop, ACCEPTED, 100.0)
    recent.remember(track(0), ACCEPTED, 101.0)
    assert recent.repeat_result(CommandIn(stop.command, stop.params, confirmation=1), 102.0) is None
    recent.remember(CommandIn(stop.command, stop.params, confirmation=1), ACCEPTED, 102.0)
    # the stop superseded the selection, and the copy is told so
    assert recent.repeat_result(track(1), 103.0) == (DENIED, SUPERSEDED_REASON)
    assert recent.repeat_result(track(0), 107.5) is None  # the operator clicked again, 4.5 s on
    recent.remember(track(0), TEMPORARILY_REJECTED, 108.0)
    assert recent.repeat_result(track(1), 108.5) is None


def test_retransmitted_track_rectangle_is_acked_not_executed_again(tmp_path: Path) -> None:
    h = harness(tmp_path)
    armed_heartbeat(h)
    results = []
    for confirmation in (0, 1, 2):  # one click whose ACK got lost twice
        msg = mavlink.MAVLink_command_long_message(
            1, 100, 2005, confirmation, 0.45, 0.30, 0.55, 0.70, 0, 0, 0
        )
        results += acks(dispatch(h, msg))
        h.clock.t_s += 1.5
    assert results == [(2005, ACCEPTED)] * 3
    assert [a.kind for a in h.applied] == [ActionKind.SELECT]  # selected once, ACKed three times
    h.clock.t_s += 2.5  # a late copy (the pilot may have taken over meanwhile) re-engages nothing
    late = mavlink.MAVLink_command_long_message(1, 100, 2005, 1, 0.45, 0.30, 0.55, 0.70, 0, 0, 0)
    assert acks(dispatch(h, late)) == [(2005, ACCEPTED)]
    assert len(h.applied) == 1
    h.clock.t_s += 4.5  # past QGC's resends (confirmation 0, 3-3.5 s apart)
    armed_heartbeat(h)  # (the harness clock ran on without one, and without frames)
    live_camera(h)
    new_click = mavlink.MAVLink_command_long_message(1, 100, 2005, 0, 0.45, 0.30, 0.55, 0.70, 0, 0, 0)
    assert acks(dispatch(h, new_click)) == [(2005, ACCEPTED)] and len(h.applied) == 2


def test_a_selection_is_not_applied_to_a_frame_long_after_it(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The camera stalled after the ACK: the next frame may show another scene than the operator's,
    so the selection is dropped instead of boxing whatever is at its place then."""
    h = harness(tmp_path)
    armed_heartbeat(h)
    select = Action(ActionKind.SELECT, box=NormBox(0.4, 0.4, 0.6, 0.6), tracking_mode=2)
    image = np.zeros((96, 160, 3), np.uint8)
    assert h.daemon.apply_action(select)[0] == ACCEPTED
    h.clock.t_s += h.daemon.frame_timeout_s + 0.5
    next_frame(h, Frame(image, h.clock.now_s(), 2, Box(64, 38, 32, 20)))
    assert not h.daemon._tracking
    assert any("the next frame came" in r.getMessage() for r in caplog.records)
    live_camera(h)
    assert h.daemon.apply_action(select)[0] == ACCEPTED  # a fresh selection on a live camera applies
    h.clock.t_s += 0.05
    next_frame(h, Frame(image, h.clock.now_s(), 3, Box(64, 38, 32, 20)))
    assert h.daemon._tracking


def test_a_new_selection_never_streams_the_last_targets_command(tmp_path: Path) -> None:
    """A selection within the setpoint timeout (0.3 s) of a STOP, or a re-selection from A to B,
    streamed A's last velocity while the tracker worked on B's first frame (cutting into the STOP's
    zero burst): the new target starts from no command."""
    h = harness(tmp_path)
    armed_heartbeat(h)
    select = Action(ActionKind.SELECT, box=NormBox(0.4, 0.4, 0.6, 0.6), tracking_mode=2)
    image = np.zeros((96, 160, 3), np.uint8)
    moving = Setpoint(h.clock.now_s(), 2.8, 0.0, 0.0, 0.2, FollowState.TRACKING, True, "")
    for stop_first in (True, False):
        assert h.daemon.apply_action(select)[0] == ACCEPTED
        next_frame(h, Frame(image, h.clock.now_s(), 2, Box(64, 38, 32, 20)))
        assert h.daemon._tracking
        with h.daemon._lock:  # target A followed: its last command, made just now
            h.daemon._s.setpoint, h.daemon._s.setpoint_made_s = moving, h.clock.now_s()
        if stop_first:
            assert h.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        h.clock.t_s += 0.05
        assert h.daemon.apply_action(select)[0] == ACCEPTED  # target B
        next_frame(h, Frame(image, h.clock.now_s(), 3, Box(64, 38, 32, 20)))
        with h.daemon._lock:
            assert h.daemon._current_setpoint_locked(h.clock.now_s()) == ZERO, stop_first
            # timed out as of the selection, not for ever: the controller is told of the zeros
            # really sent (from -inf it braked its limits to rest at 6 m/s)
            assert h.daemon._s.setpoint_made_s >= h.clock.now_s() - 2 * h.daemon.cfg.setpoint_timeout_s


def test_a_selection_drawn_on_a_frame_of_another_size_is_dropped(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The camera came back in another mode between the ACK and the next frame: the box, drawn
    on the 160x96 view, was put on the 96x72 one (another part of the picture) and tracked."""
    h = harness(tmp_path)
    armed_heartbeat(h)
    select = Action(ActionKind.SELECT, box=NormBox(0.4, 0.4, 0.6, 0.6), tracking_mode=2)
    assert h.daemon.apply_action(select)[0] == ACCEPTED  # on live_camera's 160x96 frame
    h.clock.t_s += 0.1
    next_frame(h, Frame(np.zeros((72, 96, 3), np.uint8), h.clock.now_s(), 2, Box(38, 29, 19, 14)))
    assert not h.daemon._tracking
    assert any(
        "drawn on a 160x96 frame, the camera now gives 96x72" in r.getMessage() for r in caplog.records
    )
    assert h.daemon.apply_action(select)[0] == ACCEPTED  # drawn on the new view: applies
    h.clock.t_s += 0.05
    next_frame(h, Frame(np.zeros((72, 96, 3), np.uint8), h.clock.now_s(), 3, Box(38, 29, 19, 14)))
    assert h.daemon._tracking


@pytest.mark.parametrize(("vz_m_s", "vertical_reset"), [(0.3, True), (-0.5, False)])
def test_a_hold_streamed_as_a_stop_restarts_the_controller_limits(
    vz_m_s: float, vertical_reset: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """HOLD/GIVE_UP go out as an exact stop (a climb excepted): the daemon tells the controller,
    whose limiter would otherwise resume from the speed it had kept (0 then 9.8 m/s on the wire)."""
    h = harness(tmp_path)
    told: list[bool] = []
    now = h.clock.now_s()
    hold = Setpoint(now, 6.0, -2.0, vz_m_s, 0.3, FollowState.HOLD, True, "lost")
    monkeypatch.setattr(h.daemon.controller, "update", lambda *_args: hold)
    monkeypatch.setattr(h.daemon.controller, "zero_sent", lambda vertical=True: told.append(vertical))
    h.daemon._tracking, h.daemon._tracked_size = True, (160, 96)
    h.daemon._s.setpoint_made_s = now  # a live stream: not the stalled-stream restart
    lost = TrackResult(Box(60.0, 30.0, 20.0, 20.0), 0.0, TrackState.LOST, 1)
    monkeypatch.setattr(h.daemon.tracker, "track", lambda _frame: lost)
    picture = np.random.default_rng(0).integers(0, 256, (96, 160, 3), dtype=np.uint8)  # not black
    h.daemon._step(Frame(picture, now, 2, None))
    assert told == [vertical_reset]


def test_a_stop_while_a_frame_is_computed_leaves_no_state_behind(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The operator's STOP came while the main loop was inside the controller for a frame: the
    STOP cleared the status, then that frame's publish wrote "tracking", its setpoint and bearing
    back, and the status read "idle tracking" for ever (seen in a CI run of the CLI test)."""
    h = harness(tmp_path)
    now = h.clock.now_s()
    moving = Setpoint(now, 3.0, 0.0, 0.0, 0.2, FollowState.TRACKING, True, "")

    def update_then_stopped(*_args: Any) -> Setpoint:
        assert h.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED  # the operator thread
        return moving

    monkeypatch.setattr(h.daemon.controller, "update", update_then_stopped)
    h.daemon._tracking, h.daemon._tracked_size = True, (160, 96)
    tracked = TrackResult(Box(60.0, 30.0, 20.0, 20.0), 0.9, TrackState.TRACKING, 1)
    monkeypatch.setattr(h.daemon.tracker, "track", lambda _frame: tracked)
    picture = np.random.default_rng(0).integers(0, 256, (96, 160, 3), dtype=np.uint8)
    h.daemon._step(Frame(picture, now, 2, None))
    assert h.daemon._s.follow_state == "" and h.daemon._s.setpoint is None
    assert h.daemon.tracking_status().status_flags == 0


def test_a_stalled_stream_tells_the_controller_how_long_it_sent_zeros(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """After a stall the limits resume from the speed the vehicle may still have (the old one less
    the acceleration over the zeros), not from the speed they had kept."""
    h = harness(tmp_path)
    told: list[float] = []
    monkeypatch.setattr(
        h.daemon.controller, "zero_sent", lambda seconds=math.inf, vertical=True: told.append(seconds)
    )
    now = h.clock.now_s()
    h.daemon._s.setpoint_made_s = now - 0.45  # the stream timed out 0.15 s ago (setpoint_timeout_s 0.3)
    picture = np.random.default_rng(0).integers(0, 256, (96, 160, 3), dtype=np.uint8)
    h.daemon._step(Frame(picture, now, 2, None))
    assert told == [pytest.approx(0.45 - h.daemon.cfg.setpoint_timeout_s)]


def test_the_silent_camera_hold_restarts_the_controller_limits(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The camera watchdog streams zeros too: the controller must hear of it like any other hold."""
    h = harness(tmp_path)
    told: list[float] = []
    monkeypatch.setattr(
        h.daemon.controller,
        "zero_sent",
        lambda seconds=math.inf, vertical=True: told.append(seconds),
    )
    h.daemon._tracking, h.daemon._tracked_size = True, (160, 96)
    h.clock.t_s = h.daemon._last_frame.t_arrival_s + h.daemon.frame_timeout_s + 0.1  # its frame: too old
    h.daemon._no_frame()
    assert told == [math.inf]


def test_a_selection_without_a_live_camera_is_temporarily_rejected(tmp_path: Path) -> None:
    """ACCEPTED, it was dropped at the next frame or never applied (a missing camera device):
    the operator saw ACCEPTED and nothing happen."""
    h = harness(tmp_path)
    armed_heartbeat(h)
    select = Action(ActionKind.SELECT, box=NormBox(0.4, 0.4, 0.6, 0.6), tracking_mode=2)
    h.daemon._last_frame = None
    assert h.daemon.apply_action(select) == (TEMPORARILY_REJECTED, "no camera frame")
    live_camera(h)
    h.clock.t_s += h.daemon.frame_timeout_s + 0.1
    armed_heartbeat(h)
    assert h.daemon.apply_action(select) == (TEMPORARILY_REJECTED, "camera silent")
    live_camera(h)
    assert h.daemon.apply_action(select)[0] == ACCEPTED


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("axis", range(4))
def test_a_non_finite_component_makes_the_whole_setpoint_zero(axis: int, bad: float) -> None:
    """Not only the bad component: the others come from the same broken computation."""
    values = [3.0, -2.0, 0.5, 0.3]
    values[axis] = bad
    sent, note = guard_setpoint(Setpoint(0.0, *values, FollowState.TRACKING, True, ""), StreamerConfig())
    assert sent == ZERO and "non-finite" in note


def test_clamped_setpoints_keep_their_direction() -> None:
    """The limits scale the horizontal vector and clip the vertical and yaw at their own sign (a
    left turn clamped to a right one would pass a magnitude-only check)."""
    cfg = StreamerConfig(max_horizontal_m_s=2.0, max_vertical_m_s=1.0, max_yaw_rate_rad_s=1.0)
    (vx, vy, vz, yaw), _ = guard_setpoint(
        Setpoint(0.0, -30.0, 40.0, -5.0, -3.0, FollowState.TRACKING, True, ""), cfg
    )
    assert (vx, vy) == pytest.approx((-1.2, 1.6)) and vz == -1.0 and yaw == -1.0


@pytest.mark.parametrize("personality", PERSONALITIES)
def test_a_stop_before_the_selection_reached_a_frame_cancels_it(personality: str, tmp_path: Path) -> None:
    """SELECT acknowledged, then STOP acknowledged before the next frame: the pending selection must
    go too, or the daemon engages after the operator's acknowledged STOP."""
    with hovering_in(personality, HOLD_MODE[personality], tmp_path) as s:
        ap = s.autopilot
        select = Action(ActionKind.SELECT, box=NormBox(0.4, 0.4, 0.6, 0.6), tracking_mode=2)
        assert s.daemon.apply_action(select)[0] == ACCEPTED
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED  # before any frame
        s.run_for(4.0)
        assert s.daemon.state == DaemonState.IDLE, state_log(s)
        assert mode_requests(ap) == [] and ap.mode == HOLD_MODE[personality]
        assert setpoints_received(ap) == []


def test_a_granted_mode_switch_not_yet_seen_is_waited_for(tmp_path: Path) -> None:
    """The first two mode requests lost, the third ACCEPTED but the heartbeat that would show GUIDED
    lost: the daemon gave up 1.5 s after the request, before the next heartbeat, and the vehicle
    then sat in GUIDED with nobody commanding it. (A 3 s heartbeat timeout, so that one lost
    heartbeat is no link loss.)"""
    opts = SimOptions(
        personality="arducopter", out_dir=tmp_path, overrides=["mavlink.heartbeat_timeout_s=3.0"]
    )
    with SimSession(walker_scene(), opts) as s:
        ap = s.autopilot
        ap.inject_command_loss(176, count=2)
        for _ in range(400):
            s.run_for(0.05)
            if mode_requests(ap):  # the third request, the first to arrive
                break
        assert len(mode_requests(ap)) == 1
        ap.pause_heartbeat()
        s.run_for(1.1)
        ap.resume_heartbeat()
        s.run_for(3.0)
        assert ap.mode == "GUIDED"
        assert s.daemon.state == DaemonState.FOLLOWING, s.daemon.state_changes[-3:]


LAND_ON_OFFBOARD_LOSS = dataclasses.replace(PX4, params={**PX4.params, "COM_OBL_RC_ACT": 4.0})


def px4_hold_requests(ap: Any) -> list[ReceivedMessage]:
    return [m for m in mode_requests(ap) if (m.fields["param2"], m.fields["param3"]) == (4.0, 3.0)]


def test_a_stop_just_after_the_offboard_request_still_hands_px4_back(tmp_path: Path) -> None:
    """STOP right after our OFFBOARD request: PX4 granted it, but no heartbeat had shown it when
    the daemon looked, so nobody asked for Hold and the streamless OFFBOARD ended in Land."""
    with hovering_in(LAND_ON_OFFBOARD_LOSS, "AUTO.LOITER", tmp_path) as s:
        ap = s.autopilot
        link = s.daemon.link
        last_hb = link.telemetry().heartbeat_t_s
        while link.telemetry().heartbeat_t_s == last_hb:
            s.step()
        s.run_for(0.4)  # the request (after the 1 s pre-stream) lands mid-way between heartbeats
        assert s.select(centre_box(s), *s.scene.image_size) == ACCEPTED
        for _ in range(60):
            s.step()
            if mode_requests(ap):
                break
        assert ap.mode == "OFFBOARD" and s.daemon.state == DaemonState.ENGAGING
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(4.0)
        assert ap.mode == "AUTO.LOITER", ap.events[-4:]
        assert px4_hold_requests(ap)


def test_a_lost_hold_request_is_made_again_before_the_offboard_failsafe(tmp_path: Path) -> None:
    with hovering_in(LAND_ON_OFFBOARD_LOSS, "AUTO.LOITER", tmp_path, auto_select=True) as s:
        ap = s.autopilot
        s.run_for(5.0)
        assert s.daemon.state == DaemonState.FOLLOWING and ap.mode == "OFFBOARD", state_log(s)
        ap.inject_command_loss(176, count=1)  # the first Hold request
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(4.0)
        assert ap.mode == "AUTO.LOITER", ap.events[-4:]
        assert not any("Failsafe" in e.detail for e in ap.events), ap.events[-4:]


def test_no_mode_requests_while_the_estimate_is_lost_and_the_expiry_says_why(tmp_path: Path) -> None:
    """Estimate lost while engaging (PX4, during its pre-stream; in Altitude mode, which needs none
    and so has no failsafe): OFFBOARD would be refused, each refusal counted against the selection
    with an unrelated reason. No request goes out, and the expiry names the estimate."""
    with hovering_in("px4", "ALTCTL", tmp_path) as s:
        ap = s.autopilot
        assert s.select(centre_box(s), *s.scene.image_size) == ACCEPTED
        s.step()
        ap.set_position_estimate(False)
        s.run_for(10.0)
        assert mode_requests(ap) == [] and ap.mode == "ALTCTL"
        assert s.daemon.state == DaemonState.IDLE
        assert "(vehicle estimate: constant-position mode)" in state_log(s)[-1], state_log(s)


@pytest.mark.parametrize(
    ("personality", "mode"), [("arducopter", "RTL"), ("arducopter", "LAND"), ("px4", "AUTO.RTL")]
)
def test_no_selection_takes_the_vehicle_out_of_a_return_or_landing(
    personality: str, mode: str, tmp_path: Path
) -> None:
    """A battery or radio failsafe's RTL, or a landing: a selection then was engaged, and the
    daemon switched the vehicle to GUIDED/OFFBOARD, out of the failsafe."""
    with hovering_in(personality, mode, tmp_path) as s:
        ap = s.autopilot
        result, text = s.daemon.apply_action(
            Action(ActionKind.SELECT, box=NormBox(0.4, 0.4, 0.6, 0.6), tracking_mode=2)
        )
        assert result == DENIED and "take it back, then select" in text, text
        s.run_for(3.0)
        assert mode_requests(ap) == [] and s.daemon.state == DaemonState.IDLE
        assert ap.mode == mode


def test_a_shutdown_while_px4_is_handed_back_still_asks_for_hold(tmp_path: Path) -> None:
    """A shutdown a second after a STOP whose Hold requests were lost: the final burst was only for
    a stop within 0.5 s, so nothing was sent and the streamless OFFBOARD ended in Land."""
    with hovering_in(LAND_ON_OFFBOARD_LOSS, "AUTO.LOITER", tmp_path, auto_select=True) as s:
        ap = s.autopilot
        s.run_for(5.0)
        assert s.daemon.state == DaemonState.FOLLOWING and ap.mode == "OFFBOARD", state_log(s)
        ap.inject_command_loss(176, count=2)
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(0.8)
        assert ap.mode == "OFFBOARD"  # both Hold requests lost
        s.daemon.request_stop("test")
        s.camera.end()  # the stepped camera would otherwise hold the main loop in its read
        for _ in range(150):  # 3 s: the shutdown's zero burst sleeps on the simulated clock
            ap.advance(0.02)
            time.sleep(0.002)
        assert s.daemon.state == DaemonState.STOPPED
        assert ap.mode == "AUTO.LOITER", ap.events[-4:]
