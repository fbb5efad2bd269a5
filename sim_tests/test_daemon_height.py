"""The daemon's height above ground against a vehicle with a downward rangefinder whose home is not
at the local origin (real vehicles: the estimator's origin is where it started, home where it armed).

The link's height sources, in order: the downward DISTANCE_SENSOR (streamed unasked by vehicles that
have one), GLOBAL_POSITION_INT.relative_alt, LOCAL_POSITION_NED z above HOME_POSITION z. Here -z
alone would be 5 m off; every source the daemon may use must give the true height.
"""

from __future__ import annotations

import math

import pytest

from companion.daemon import DaemonState
from companion.sim import SimOptions, SimSession
from companion.sim_scene import BoxScene
from sim_tests.fake_autopilot.personality import ARDUCOPTER, PX4, with_rangefinder

HOME_DOWN_M = -5.0  # the local origin is 5 m below home


@pytest.mark.parametrize("base", [ARDUCOPTER, PX4], ids=["arducopter", "px4"])
def test_daemon_height_with_rangefinder_and_home_off_the_origin(base, tmp_path) -> None:
    vehicle = with_rangefinder(base, hz=10.0, home_down_m=HOME_DOWN_M)
    opts = SimOptions(personality=vehicle, out_dir=tmp_path)  # type: ignore[arg-type]  # a Personality works too
    scene = BoxScene(path=lambda t: (12.0, 1.0 * t))
    with SimSession(scene, opts) as s:
        s.run_for(6.0)
        assert s.daemon.state == DaemonState.FOLLOWING, s.daemon.state_changes
        ap = s.autopilot
        # the vehicle streams it unasked; the link asks for it too (10 Hz), as for a vehicle whose
        # SRn_EXTRA3 is 0 (test_daemon_height_from_a_rangefinder_with_stream_rates_at_zero)
        tel = s.daemon.link.telemetry()
        assert tel is not None and math.isfinite(tel.rangefinder_height_m)
        assert tel.rangefinder_height_m == pytest.approx(ap.vehicle.height_m, abs=0.1)
        recs = [r for r in s.records if r.get("vehicle") and r["vehicle"]["height_agl_m"] is not None]
        assert len(recs) > 100
        last = recs[-1]["vehicle"]
        # what the daemon logs and the controller uses: the true height (takeoff 8 m), not -z
        assert last["height_agl_m"] == pytest.approx(ap.vehicle.height_m, abs=0.15)
        assert last["height_agl_m"] == pytest.approx(8.0, abs=1.0)
        assert last["down_m"] == pytest.approx(ap.vehicle.position_ned_m[2] + HOME_DOWN_M, abs=0.2)
        assert all(abs(r["vehicle"]["height_agl_m"] - 8.0) < 1.5 for r in recs)
        # without the rangefinder the next sources still give the height above home
        ap.set_stream_rate("DISTANCE_SENSOR", 0.0)
        s.run_for(2.0)
        tel = s.daemon.link.telemetry()
        assert tel.height_agl(s.clock.now_s()) == pytest.approx(ap.vehicle.height_m, abs=0.15)
        assert tel.local_height_m == pytest.approx(ap.vehicle.height_m, abs=0.15)


@pytest.mark.parametrize("base", [ARDUCOPTER, PX4], ids=["arducopter", "px4"])
def test_daemon_height_from_a_rangefinder_with_stream_rates_at_zero(base, tmp_path) -> None:
    """docs/deployment.md: SRn_* may stay 0 and the height comes first from a downward rangefinder.
    ArduPilot sends DISTANCE_SENSOR only in SRn_EXTRA3 (PX4 only when asked): the link must ask."""
    vehicle = with_rangefinder(base, hz=0.0, home_down_m=HOME_DOWN_M)  # a rangefinder, stream off
    opts = SimOptions(personality=vehicle, out_dir=tmp_path)  # type: ignore[arg-type]
    scene = BoxScene(path=lambda t: (12.0, 1.0 * t))
    with SimSession(scene, opts) as s:
        s.run_for(6.0)
        assert s.daemon.state == DaemonState.FOLLOWING, s.daemon.state_changes
        ap = s.autopilot
        asked = [
            m.fields["param2"]
            for m in ap.received_of("COMMAND_LONG")
            if m.fields["command"] == 511 and m.fields["param1"] == 132
        ]
        assert asked and asked[0] == pytest.approx(100_000.0)  # 10 Hz
        assert len(asked) == 1  # it came: not asked again
        sent = [m for m in ap.sent if m.msg_type == "DISTANCE_SENSOR"]
        assert len(sent) > 40  # ~10 Hz since the request
        tel = s.daemon.link.telemetry()
        now = s.clock.now_s()
        assert tel is not None and now - tel.rangefinder_t_s < 0.5
        assert tel.rangefinder_height_m == pytest.approx(ap.vehicle.height_m, abs=0.1)
        assert tel.height_agl(now) == tel.rangefinder_height_m  # the first source, in use
        recs = [r for r in s.records if r.get("vehicle") and r["vehicle"]["height_agl_m"] is not None]
        assert recs[-1]["vehicle"]["height_agl_m"] == pytest.approx(ap.vehicle.height_m, abs=0.15)
