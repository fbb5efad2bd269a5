"""Hostile MAVLink input, bounded: 100,000 random, malformed and out-of-range datagrams through the
daemon's parser, link dispatcher, command handler and streamer (see ``mavlink_fuzz``): no crash, no
setpoint outside the limits, no state change from a message that must be refused."""

from __future__ import annotations

import pytest

from tests.security.mavlink_fuzz import FuzzFailureError, Harness, run_fuzz

INPUTS = 100_000


def test_100k_hostile_inputs_signing_on() -> None:
    report = run_fuzz(INPUTS, seed=20261213, require_signed=True)
    assert report.inputs == INPUTS
    # the run really reached every part: commands acted on and refused, setpoints moving and clamped
    assert report.actions_applied > 100 and report.commands_refused > 100
    # 11,025 and 674 on every run: signing time and the camera's rate limits are on the harness's
    # clock (on the wall clock the count drifted over 9.4k-11.6k, and 10,000 failed one run in five)
    assert report.setpoints_checked > 10_000 and report.nonzero_setpoints > 200
    assert report.messages_by_outcome["bad_data"] > 1000  # unsigned/forged/garbled ones dropped


def test_short_run_signing_off_sysid_check_only() -> None:
    report = run_fuzz(10_000, seed=7, require_signed=False)
    assert report.inputs == 10_000 and report.actions_applied > 10 and report.commands_refused > 10


def test_the_harness_catches_a_refused_command_that_acts(tmp_path) -> None:
    """The invariant check is live: a handler that ignored the policy would be caught."""
    import random

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion.security import CommandPolicy
    from tests.security.mavlink_fuzz import FuzzReport

    h = Harness(require_signed=False, out_dir=tmp_path, rng=random.Random(0))
    h.camera.policy = CommandPolicy.of(range(1, 256))  # a broken policy: everyone may command
    enc = mavlink.MAVLink(None, srcSystem=99, srcComponent=190)  # 99 is not a configured GCS
    packet = bytes(mavlink.MAVLink_command_long_message(1, 100, 2010, 0, *([0.0] * 7)).pack(enc))
    with pytest.raises(FuzzFailureError, match="although it must be refused"):
        h.feed(packet, FuzzReport(), "probe")
