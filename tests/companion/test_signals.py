"""``companion run`` as a process (simulator defaults): SIGTERM and SIGINT end in zero velocity."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_with_zero_velocity(sig: signal.Signals, tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "companion.cli",
        "run",
        "tracker.kind=oracle",
        f"output.dir={out}",
        "camera.width_px=320",
        "camera.height_px=180",
        "mavlink.operator_url=",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60.0
        log = out / "frames.jsonl"
        while time.monotonic() < deadline:
            if log.is_file() and log.read_text().count('"daemon_state":"following"') > 20:
                break
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            time.sleep(0.2)
        else:
            pytest.fail("the daemon did not start following within 60 s")
        proc.send_signal(sig)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    tlog = mavutil.mavlink_connection(str(out / "telemetry.tlog"))
    sent = []
    while (m := tlog.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        if m.get_srcComponent() == 191:
            sent.append((m.vx, m.vy, m.vz, m.yaw_rate))
    assert any(v != (0.0, 0.0, 0.0, 0.0) for v in sent)  # it was flying
    assert len(sent) > 10 and all(v == (0.0, 0.0, 0.0, 0.0) for v in sent[-8:])
