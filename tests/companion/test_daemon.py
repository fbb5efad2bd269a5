"""The real daemon against the fake autopilot (stepped clock, loopback UDP): streaming, engagement,
and every way out of commanding ending in explicit zero velocity."""

from __future__ import annotations

import pytest

from companion.daemon import DaemonState
from companion.sim import SimOptions, SimSession
from companion.sim_scene import BoxScene
from sim_tests.fake_autopilot import ReceivedMessage

HOLD_MODE = {"arducopter": "LOITER", "px4": "AUTO.LOITER"}


def walker_scene() -> BoxScene:
    return BoxScene(path=lambda t: (12.0, 1.0 * t))


def setpoints(ap, since_s: float = -1.0) -> list[ReceivedMessage]:
    return [m for m in ap.received_of("SET_POSITION_TARGET_LOCAL_NED") if m.time_s >= since_s]


def is_zero(m: ReceivedMessage) -> bool:
    f = m.fields
    return (f["vx"], f["vy"], f["vz"], f["yaw_rate"]) == (0.0, 0.0, 0.0, 0.0)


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


def test_pilot_mode_change_stops_the_stream_with_zero_velocity(session) -> None:
    ap = session.autopilot
    assert ap.set_mode(HOLD_MODE[session.opts.personality])
    t_change = session.clock.now_s()
    session.run_for(3.0)
    assert session.daemon.state == DaemonState.PILOT
    after = setpoints(ap, t_change)
    last = after[-1]
    assert is_zero(last)
    # seen at the next heartbeat (1 Hz), then a 0.5 s zero burst, then silence
    assert t_change < last.time_s <= t_change + 1.6
    assert sum(is_zero(m) for m in after) >= 8
    # no re-engagement when the pilot switches back: that needs a new operator selection
    # (PX4 refuses OFFBOARD without a stream; ArduCopter accepts GUIDED: nothing may be sent either way)
    ap.set_mode("GUIDED" if session.opts.personality == "arducopter" else "OFFBOARD")
    t_quiet = session.clock.now_s()
    session.run_for(2.0)
    assert setpoints(ap, t_quiet) == []
    assert session.daemon.state == DaemonState.PILOT


def test_vehicle_heartbeat_loss_stops_commanding_with_zero_velocity(session) -> None:
    ap = session.autopilot
    ap.inject_loss(1.0, "tx")  # the vehicle goes silent; our packets still reach it
    t_loss = session.clock.now_s()
    session.run_for(4.0)
    assert session.daemon.state == DaemonState.LINK_LOST
    after = setpoints(ap, t_loss)
    zeros = [m for m in after if is_zero(m)]
    assert zeros and is_zero(after[-1])
    assert zeros[0].time_s - t_loss <= 3.0  # heartbeat timeout 2 s (+1 s heartbeat period)
    assert after[-1].time_s < session.clock.now_s() - 1.0  # then the stream stops


def test_shutdown_ends_in_zero_velocity(tmp_path) -> None:
    opts = SimOptions(personality="arducopter", out_dir=tmp_path)
    session = SimSession(walker_scene(), opts)
    with session:
        session.run_for(5.0)
        assert session.daemon.state == DaemonState.FOLLOWING
        t_stop = session.clock.now_s()
    tail = setpoints(session.autopilot, t_stop)
    assert len(tail) >= 8 and all(is_zero(m) for m in tail[-8:])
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
