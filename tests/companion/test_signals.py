"""``companion run`` as a process (simulator defaults): SIGTERM, SIGINT and SIGHUP (a closed terminal or
SSH session) end in zero velocity; a signal that lands while the daemon loop holds its lock does not
deadlock it."""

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


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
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
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        # a test run under nohup passes SIGHUP on ignored, which the daemon (rightly) keeps
        preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_DFL),
    )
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


# The daemon loop in the main thread, as `companion run` on a vehicle has it; the signal arrives while
# that thread holds the daemon's lock (it takes it many times per frame), so the handler runs there.
SIGNAL_IN_LOCK = """
import logging, os, signal, sys
from pathlib import Path
from companion.app import control_config
from companion.cli import _install_signals
from companion.clock import MonotonicClock
from companion.config import load_config
from companion.daemon import Daemon, StreamerConfig
from companion.frames import Mailbox
from companion.link.pymavlink_link import PymavlinkLink
from companion.trackers import OracleTracker
from control import FollowController
from sim_tests.fake_autopilot import FakeAutopilot

logging.basicConfig(level=logging.INFO)
with FakeAutopilot("arducopter") as ap:
    link = PymavlinkLink(f"udpout:127.0.0.1:{ap.port}", wait_heartbeat_s=5.0)
    link.start()
    daemon = Daemon(
        link=link, mailbox=Mailbox(), tracker=OracleTracker(),
        controller=FollowController(control_config(load_config(), 320, 180)), clock=MonotonicClock(),
        streamer=StreamerConfig(), out_dir=Path(sys.argv[1]),
    )
    _install_signals(daemon.request_stop)
    with daemon._lock:
        os.kill(os.getpid(), signal.SIGTERM)
    code = daemon.run()
    link.close()
sys.exit(code)
"""


def test_signal_while_the_loop_holds_its_lock_does_not_deadlock(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", SIGNAL_IN_LOCK, str(tmp_path)]
    try:
        done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail("the daemon deadlocked in its SIGTERM handler")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "stopping: signal 15" in done.stderr


def test_sighup_ignored_by_nohup_stays_ignored() -> None:
    """Under ``nohup`` SIGHUP is ignored on purpose: the handler must not undo that (the run
    would stop when the SSH session closes)."""
    from companion.cli import _install_signals

    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
        _install_signals(lambda _why: None)
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
        assert callable(signal.getsignal(signal.SIGTERM))
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)
