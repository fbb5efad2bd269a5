"""What reaches the vehicle when the daemon stops commanding: exact zeros at once on HOLD / GIVE_UP
(a fast target, the controller still moving), on an operator STOP, and no zero burst at shutdown
overriding a GUIDED vehicle the daemon was not commanding. Both personalities, stepped clock, the
real daemon against the fake autopilot over loopback UDP; evidence is what the autopilot received."""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from pathlib import Path
from typing import Any

import pytest

from companion.camera_component import STATUS_IDLE
from companion.cli import STATUS_LABELS
from companion.daemon import DaemonState
from companion.operator import ACCEPTED, Action, ActionKind
from sim_tests.fake_autopilot import PX4, FakeAutopilot
from sim_tests.faults import setpoints_received
from sim_tests.test_closed_loop import CAR, WALKER, session

TICK_S = 0.05  # the 20 Hz streamer's period


def settle_delivery() -> None:
    """Let datagrams already sent reach the autopilot before simulated time moves on (so each is
    stamped with the time it was sent at, on a loaded machine too)."""
    time.sleep(0.05)


# -- 7. HOLD and GIVE_UP: exact zero at once, with a fast target -------------------------------------
@pytest.mark.parametrize("personality", ["arducopter", "px4"])
@pytest.mark.parametrize(
    ("state", "extra"),
    [
        ("hold", ()),
        # GIVE_UP as soon as COASTING ends: straight from a moving coast, with no HOLD before it
        ("give_up", ("control.supervisor={coast_time_s: 1.5, give_up_time_s: 1.5}",)),
    ],
    ids=["hold", "give_up"],
)
def test_hold_and_give_up_send_exact_zero_at_once(
    personality: str, state: str, extra: tuple[str, ...], tmp_path: Path
) -> None:
    t_gone = 11.0  # the car does 8 m/s from 7 s on
    with session(personality, CAR, tmp_path, hidden=lambda t: t >= t_gone, extra=extra) as s:
        s.run_for(t_gone + 3.0)
        ap = s.autopilot
        states = [(r["t_s"], r["follow_state"]) for r in s.records if r["follow_state"]]
        t_state = next(t for t, st in states if st == state)
        assert "coasting" in {st for t, st in states if t_gone < t < t_state}
        if state == "give_up":
            assert "hold" not in {st for t, st in states if t_gone < t <= t_state}
        s.run_for(1.0)
        before = setpoints_received(ap, t_state - 0.5)
        before = [m for m in before if m.time_s < t_state]
        after = setpoints_received(ap, t_state + TICK_S)
        assert s.daemon.state == DaemonState.FOLLOWING  # still in charge, holding
    # the controller was still moving the vehicle right up to it (a coast, not a ramp to zero; on
    # ArduCopter's airframe limits the vehicle has fallen behind the car and the coast is slower)
    assert before and math.hypot(before[-1].vx_m_s, before[-1].vy_m_s) > 0.5, before[-3:]
    assert len(after) >= 15
    assert after[0].is_zero, (t_state, after[0])
    # and the tick on which the state changed: every later tick was zero anyway (the controller's
    # limits restart at the stop), so only this one shows the rule acting at once
    first = [m for m in setpoints_received(ap) if m.time_s > t_state]
    assert first[0].is_zero and first[0].time_s <= t_state + 2 * TICK_S, (t_state, first[:2])
    assert all(m.is_zero for m in after), [m for m in after if not m.is_zero][:3]


# -- 9. STOP while following: zero at once, status idle ---------------------------------------------
@pytest.mark.parametrize("personality", ["arducopter", "px4"])
def test_stop_while_following_sends_zero_at_once_and_reports_idle(personality: str, tmp_path: Path) -> None:
    with session(personality, WALKER, tmp_path) as s:
        s.run_for(6.0)
        ap = s.autopilot
        assert s.daemon.state == DaemonState.FOLLOWING
        settle_delivery()
        assert any(not m.is_zero for m in setpoints_received(ap, s.clock.now_s() - 1.0))
        t_stop = s.clock.now_s()
        # what the camera component calls for MAV_CMD_CAMERA_STOP_TRACKING
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(2.0)
        after = [m for m in setpoints_received(ap) if m.time_s > t_stop]
        status = s.daemon.tracking_status()  # what CAMERA_TRACKING_IMAGE_STATUS / STATUSTEXT carry
        assert s.daemon.state == DaemonState.IDLE
    assert after and after[0].is_zero and after[0].time_s <= t_stop + 2 * TICK_S
    assert all(m.is_zero for m in after)
    assert len(after) >= 8 and after[-1].time_s <= t_stop + 1.0  # the stop burst, then silence
    # `companion status` shows these: tracking "idle", state "idle ...", no box
    assert status.status_flags == STATUS_IDLE and STATUS_LABELS[status.status_flags] == "idle"
    assert status.tracking_mode == 0 and status.box_norm is None
    assert status.text.startswith("idle")


# -- 4. the shutdown burst is only for our own commanding ---------------------------------------------
def test_shutdown_does_not_override_a_guided_vehicle_it_was_not_commanding(tmp_path: Path) -> None:
    s = session("arducopter", WALKER, tmp_path)
    with s:
        s.run_for(6.0)
        ap = s.autopilot
        assert s.daemon.state == DaemonState.FOLLOWING
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(2.0)  # the stop burst is over; a GCS may fly the vehicle in GUIDED now
        assert ap.mode == "GUIDED" and s.daemon.state == DaemonState.IDLE
        t_quiet = s.clock.now_s()
        assert setpoints_received(ap, t_quiet - 1.0) == []
    # the session ended: the daemon shut down (a restart) without touching the GCS's guided target
    assert s.exit_code == 0
    assert setpoints_received(ap, t_quiet) == []


def test_shutdown_right_after_a_stop_still_ends_in_zeros(tmp_path: Path) -> None:
    s = session("arducopter", WALKER, tmp_path)
    with s:
        s.run_for(6.0)
        ap = s.autopilot
        assert s.daemon.state == DaemonState.FOLLOWING
        settle_delivery()
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        t_stop = s.clock.now_s()  # shut down within the stop burst: the shutdown's own burst runs
    tail = [m for m in setpoints_received(ap) if m.time_s > t_stop]
    assert len(tail) >= 8 and all(m.is_zero for m in tail)
    assert s.exit_code == 0


# -- 10. a stop on PX4 hands it back to Hold -----------------------------------------------------------
LAND_ON_OFFBOARD_LOSS = dataclasses.replace(PX4, params={**PX4.params, "COM_OBL_RC_ACT": 4.0})


def hold_requests(ap: FakeAutopilot, since_s: float) -> list[float]:
    """When our component asked for PX4's Hold (DO_SET_MODE 1, AUTO, LOITER)."""
    return [
        m.time_s
        for m in ap.received_of("COMMAND_LONG")
        if m.src_component == 191
        and m.fields["command"] == 176
        and (m.fields["param2"], m.fields["param3"]) == (4.0, 3.0)
        and m.time_s >= since_s
    ]


def select_the_target(s: Any) -> None:
    """The operator selects the simulated target's true box (ACCEPTED)."""
    truth = s.scene.truth(s.clock.now_s(), s.autopilot.vehicle)
    assert truth is not None
    assert s.select(truth, s.scene.width_px, s.scene.height_px) == ACCEPTED


def run_until_offboard(s: Any, limit_s: float) -> None:
    """Step until the autopilot is in OFFBOARD, for at most ``limit_s``."""
    t0 = s.clock.now_s()
    while s.autopilot.mode != "OFFBOARD" and s.clock.now_s() - t0 < limit_s:
        s.run_for(TICK_S)


def follow_then_pilot_takes_over(s: Any) -> None:
    """Following for 6 s, then the pilot switches PX4 to Position: the daemon is out (PILOT)."""
    s.run_for(6.0)
    assert s.autopilot.set_mode("POSCTL")
    s.run_for(2.5)
    assert s.daemon.state == DaemonState.PILOT, s.daemon.state_changes[-3:]


def test_a_stop_hands_px4_back_to_hold_instead_of_its_offboard_failsafe(tmp_path: Path) -> None:
    """Left in OFFBOARD without a stream, PX4 runs its offboard-loss failsafe: with COM_OBL_RC_ACT 4
    (Land, which deployment.md allowed) every STOP landed the drone, and every STOP raised a
    failsafe warning. The daemon now asks for Hold, as MAVSDK's offboard.stop() does, streaming
    zeros until a heartbeat shows it."""
    with session(LAND_ON_OFFBOARD_LOSS, WALKER, tmp_path) as s:
        s.run_for(6.0)
        ap = s.autopilot
        assert s.daemon.state == DaemonState.FOLLOWING and ap.mode == "OFFBOARD"
        t_stop = s.clock.now_s()
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(3.0)
        asked = hold_requests(ap, t_stop)
        assert ap.mode == "AUTO.LOITER", ap.events[-5:]
        # at once, then every 0.5 s until a heartbeat shows Hold (1 Hz: one or two more)
        assert asked[0] - t_stop <= 2 * TICK_S and 1 <= len(asked) <= 3, [t - t_stop for t in asked]
        # zeros go on until then: the offboard-loss timeout never runs out
        after = [m.time_s for m in setpoints_received(ap, t_stop)]
        assert all(b - a <= 2 * TICK_S for a, b in itertools.pairwise(after)) and after[-1] > asked[-1]
        assert not any("Failsafe" in e.detail for e in ap.events if e.time_s > t_stop), ap.events[-5:]
        # the operator's own STOP is not announced back to them
        assert not [m for m in ap.received_of("STATUSTEXT") if m.fields["text"].startswith("stopped:")]


@pytest.mark.parametrize("answer", ["DENIED", "TEMPORARILY_REJECTED"])
def test_a_hold_px4_refuses_is_told_and_its_failsafe_follows_the_zeros(
    answer: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """PX4 refused our Hold: the zeros went on for the hand-back window and its offboard-loss
    failsafe then acted, with nothing said to the operator; a TEMPORARILY_REJECTED answer was
    never asked again."""
    from sim_tests.fake_autopilot import flight

    with session(PX4, WALKER, tmp_path) as s:
        s.run_for(6.0)
        ap = s.autopilot
        assert s.daemon.state == DaemonState.FOLLOWING and ap.mode == "OFFBOARD"
        own = ap.logic.set_mode

        def refuse_hold(mode: str, now_s: float, tell: bool = True) -> tuple[int, str]:
            return (getattr(flight, answer), "refused") if mode == "AUTO.LOITER" else own(mode, now_s, tell)

        monkeypatch.setattr(ap.logic, "set_mode", refuse_hold)
        t_stop = s.clock.now_s()
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(6.0)
        asked = hold_requests(ap, t_stop)
        if answer == "DENIED":
            assert len(asked) == 1, [t - t_stop for t in asked]  # final: not asked again
        else:  # asked again every 0.5 s within the hand-back window
            assert 4 <= len(asked) <= 7 and asked[-1] - t_stop < 3.0, [t - t_stop for t in asked]
        zeros = [m.time_s - t_stop for m in setpoints_received(ap, t_stop)]
        assert 2.9 <= zeros[-1] <= 3.2, zeros[-3:]  # the window, then PX4's own failsafe
        assert any("offboard setpoints lost" in e.detail for e in ap.events if e.time_s > t_stop), ap.events[
            -5:
        ]
        told = [m.fields["text"] for m in ap.received_of("STATUSTEXT") if "refused Hold" in m.fields["text"]]
        assert told == [f"PX4 refused Hold ({answer})"], told


def test_a_hold_px4_grants_on_the_second_try_is_not_told_as_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A first TEMPORARILY_REJECTED was announced "PX4 refused Hold" at once, though the retry
    half a second later was granted and no failsafe came."""
    from sim_tests.fake_autopilot import flight

    with session(PX4, WALKER, tmp_path) as s:
        s.run_for(6.0)
        ap = s.autopilot
        own = ap.logic.set_mode
        answers = iter([flight.TEMPORARILY_REJECTED])

        def busy_once(mode: str, now_s: float, tell: bool = True) -> tuple[int, str]:
            if mode == "AUTO.LOITER" and (answer := next(answers, None)) is not None:
                return answer, "busy"
            return own(mode, now_s, tell)

        monkeypatch.setattr(ap.logic, "set_mode", busy_once)
        t_stop = s.clock.now_s()
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(4.0)
        assert ap.mode == "AUTO.LOITER" and len(hold_requests(ap, t_stop)) == 2
        assert not [m for m in ap.received_of("STATUSTEXT") if "refused Hold" in m.fields["text"]]


def test_a_selection_right_after_a_px4_stop_engages_once_hold_shows(tmp_path: Path) -> None:
    """A selection while our Hold request is still on its way: the vehicle still showed OFFBOARD, so
    the daemon "followed" for a moment and then took the switch to Hold for the pilot's."""
    with session("px4", WALKER, tmp_path) as s:
        s.run_for(6.0)
        assert s.daemon.state == DaemonState.FOLLOWING
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(0.7)  # the Hold request is out, its heartbeat not yet
        select_the_target(s)
        s.run_for(8.0)
        assert s.daemon.state == DaemonState.FOLLOWING, s.daemon.state_changes[-4:]
        assert not any(what.startswith("pilot") for _, what in s.daemon.state_changes), s.daemon.state_changes


def test_a_selection_waiting_out_a_hold_request_never_leaves_a_failsafe_return(tmp_path: Path) -> None:
    """A selection made while our Hold request settled took whatever mode the vehicle showed when
    the wait ended, a failsafe's RTL included, and then asked for OFFBOARD out of it."""
    with session("px4", WALKER, tmp_path) as s:
        s.run_for(6.0)
        ap = s.autopilot
        assert s.daemon.state == DaemonState.FOLLOWING
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(0.5)
        select_the_target(s)
        s.run_for(0.5)
        t_rtl = s.clock.now_s()
        assert ap.set_mode("AUTO.RTL")  # a battery failsafe, say, while the selection waits
        s.run_for(4.0)
        assert ap.mode == "AUTO.RTL" and s.daemon.state == DaemonState.IDLE, s.daemon.state_changes[-3:]
        offboard_requests = [
            m
            for m in ap.received_of("COMMAND_LONG")
            if m.src_component == 191
            and m.fields["command"] == 176
            and m.fields["param2"] == 6.0
            and m.time_s > t_rtl
        ]
        assert offboard_requests == []


def test_a_shutdown_soon_after_a_reselection_still_hands_px4_back_to_hold(tmp_path: Path) -> None:
    """A stop, a re-selection and a shutdown within the hand-back window, once PX4 has granted the
    new OFFBOARD request: the exit took that request's ACK for the answer to the stop's Hold
    request, asked for no Hold, and left PX4 in OFFBOARD to its offboard-loss failsafe (Land)."""
    s = session(LAND_ON_OFFBOARD_LOSS, WALKER, tmp_path)
    with s:
        s.run_for(6.0)
        ap = s.autopilot
        assert s.daemon.state == DaemonState.FOLLOWING
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        t_stop = s.clock.now_s()
        s.run_for(0.3)
        select_the_target(s)
        run_until_offboard(s, 2.5)
        s.run_for(TICK_S)  # the ACK reaches the daemon
        t_exit = s.clock.now_s()
        assert ap.mode == "OFFBOARD" and t_exit - t_stop < 3.0, (t_exit - t_stop, ap.mode)
    assert s.exit_code == 0
    assert hold_requests(ap, t_exit), [t - t_stop for t in hold_requests(ap, t_stop)]
    assert ap.mode == "AUTO.LOITER", ap.events[-5:]


def test_a_stop_after_a_reselection_hands_back_an_offboard_granted_but_not_yet_shown(tmp_path: Path) -> None:
    """PX4 granted OFFBOARD, no heartbeat showed it yet, and the operator redrew the box: the new
    selection forgot the granted request, so the STOP that followed took PX4 for out of OFFBOARD,
    asked for no Hold, and its offboard-loss failsafe landed it."""
    with session(LAND_ON_OFFBOARD_LOSS, WALKER, tmp_path) as s:
        ap = s.autopilot
        follow_then_pilot_takes_over(s)  # and the operator selects again, twice
        for _ in range(2):
            select_the_target(s)
            run_until_offboard(s, 5.0)
            s.run_for(TICK_S)  # granted; the heartbeat showing it has not come
        assert s.daemon.state == DaemonState.ENGAGING, s.daemon.state_changes[-3:]
        t_stop = s.clock.now_s()
        assert s.daemon.apply_action(Action(ActionKind.STOP))[0] == ACCEPTED
        s.run_for(5.0)
        assert hold_requests(ap, t_stop) and ap.mode == "AUTO.LOITER", [
            e for e in ap.events if e.time_s > t_stop
        ]


def test_a_shutdown_with_an_offboard_request_unanswered_waits_for_the_answer(tmp_path: Path) -> None:
    """The daemon went while its OFFBOARD request was unanswered (a slow radio): it looked twice,
    before and after its 0.5 s of zeros, found no answer either time and asked for no Hold, and
    PX4, in OFFBOARD with nothing streaming, ran its offboard-loss failsafe."""
    s = session(LAND_ON_OFFBOARD_LOSS, WALKER, tmp_path)
    with s:
        ap = s.autopilot
        follow_then_pilot_takes_over(s)
        ap.inject_latency(1.2, "tx")  # the vehicle's answers come 1.2 s late
        s.run_for(3.0)  # its heartbeats too: the gap as the latency began is over
        select_the_target(s)
        run_until_offboard(s, 5.0)
        t_exit = s.clock.now_s()
        assert ap.mode == "OFFBOARD" and s.daemon.state == DaemonState.ENGAGING, s.daemon.state_changes[-3:]
    assert s.exit_code == 0
    assert hold_requests(ap, t_exit), [e for e in ap.events if e.time_s > t_exit]
    assert not any("Failsafe" in e.detail for e in ap.events if e.time_s > t_exit), ap.events[-5:]
