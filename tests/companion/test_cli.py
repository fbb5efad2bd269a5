"""The operator CLI against the running daemon (simulator, real time): the same MAVLink commands a
GCS sends, through the daemon's operator endpoint."""

from __future__ import annotations

import json
import socket
import time
from typing import ClassVar

import cv2
import pytest

from companion.cli import main
from companion.daemon import DaemonState
from companion.sim import SimOptions, SimSession, free_udp_port
from companion.sim_scene import BoxScene


def wait_for(predicate, timeout_s: float = 8.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


@pytest.fixture()
def daemon_url(tmp_path):
    port = free_udp_port()
    scene = BoxScene(path=lambda t: (12.0, 0.5 * t))
    opts = SimOptions(
        stepped=False, out_dir=tmp_path, operator_url=f"udpin:127.0.0.1:{port}", auto_select=False
    )
    with SimSession(scene, opts) as s:
        assert wait_for(lambda: len(s.records) > 5)
        yield s, f"udpout:127.0.0.1:{port}"


def _not_json(constant: str) -> None:
    raise ValueError(f"{constant} is not JSON")


def run_cli(capsys, *args: str) -> tuple[int, str]:
    code = main(list(args))
    return code, capsys.readouterr().out


def test_cli_status_snapshot_track_point_stop(daemon_url, capsys, tmp_path) -> None:
    s, url = daemon_url
    # the daemon's own form of the address (udpin:...) is taken too: before, the client listened there
    code, out = run_cli(capsys, "status", "--url", url.replace("udpout:", "udpin:"), "--json")
    assert code == 0
    status = json.loads(out, parse_constant=_not_json)  # strict: NaN is not JSON (null instead)
    assert status["tracking"] == "idle" and status["state"].startswith("idle")

    code = main(["snapshot", "--url", url, "--out", str(tmp_path / "no" / "such" / "f.jpg")])
    assert code == 1 and "error:" in capsys.readouterr().err  # was a FileNotFoundError traceback
    snap = tmp_path / "frame.jpg"
    code, _ = run_cli(capsys, "snapshot", "--url", url, "--out", str(snap))
    assert code == 0
    img = cv2.imread(str(snap))
    assert img is not None and img.shape[:2] == (180, 320)

    x, y, w, h = s.records[-1]["truth_box"]
    code, out = run_cli(capsys, "track", "--url", url, "--box", f"{x - 2},{y - 2},{w + 4},{h + 4}")
    assert (code, out.strip()) == (0, "ACCEPTED")
    assert wait_for(lambda: s.daemon.state == DaemonState.FOLLOWING), s.daemon.state_changes
    assert wait_for(lambda: s.records[-1].get("follow_state") == "tracking")
    time.sleep(2.2)  # the reported rates are over the last 2 s

    code, out = run_cli(capsys, "status", "--url", url, "--json")
    status = json.loads(out)
    assert status["tracking"] == "active" and status["state"].startswith("following")
    assert status["conf"] == 1.0 and 5.0 < status["range_m"] < 20.0
    assert abs(status["brg_deg"]) < 60.0 and status["hz_sp"] > 10.0, status
    assert status["box_norm"] is not None

    # a box the camera would refuse is refused here, with the reason (the camera's own refusal of
    # such a box: tests/companion/test_operator.py)
    with pytest.raises(SystemExit, match="width and height must be above 0"):
        run_cli(capsys, "track", "--url", url, "--box", "0.6,0.2,-0.1,0.3", "--norm")
    # a pixel box past the frame says so (it had spoken of --norm and 0..1, which were not used)
    with pytest.raises(SystemExit, match=r"--box: outside the camera's 320x180 frame"):
        run_cli(capsys, "track", "--url", url, "--box", "300,100,40,40")
    code, out = run_cli(capsys, "point", "--url", url, "--xy", f"{x + w / 2},{y + h / 2}", "--radius", "8")
    assert (code, out.strip()) == (0, "ACCEPTED")

    code, out = run_cli(capsys, "stop", "--url", url)
    assert (code, out.strip()) == (0, "ACCEPTED")
    assert wait_for(lambda: s.daemon.state == DaemonState.IDLE)
    t_stop = s.clock.now_s()
    assert wait_for(lambda: s.clock.now_s() > t_stop + 1.5)
    after = [m for m in s.autopilot.received_of("SET_POSITION_TARGET_LOCAL_NED") if m.time_s > t_stop]
    velocities = [tuple(m.fields[k] for k in ("vx", "vy", "vz", "yaw_rate")) for m in after]
    assert velocities
    assert set(velocities) == {(0.0, 0.0, 0.0, 0.0)}  # vx, vy, vz and yaw rate
    assert after[-1].time_s < t_stop + 1.0  # zero burst, then nothing
    code, out = run_cli(capsys, "status", "--url", url, "--json")
    status = json.loads(out, parse_constant=_not_json)
    # before: "idle tracking" with the stopped target's confidence and range, for ever
    assert status["state"] == "idle -" and status["conf"] == 0.0 and "range_m" not in status, status


def test_cli_without_daemon_is_a_clear_error(capsys) -> None:
    code = main(["status", "--url", f"udpout:127.0.0.1:{free_udp_port()}", "--timeout", "1"])
    assert code == 1
    assert "no camera component heartbeat" in capsys.readouterr().err


def test_run_refuses_bad_config_and_the_oracle_on_a_real_camera(capsys) -> None:
    assert main(["run", "mavlink.backend=dronekit"]) == 2
    assert "mavlink.backend: 'dronekit' is not one of" in capsys.readouterr().err
    assert main(["run", "camera.source=0", "mavlink.url=udpin:127.0.0.1:9", "tracker.kind=oracle"]) == 2
    assert "only runs with camera.source: sim" in capsys.readouterr().err


def test_every_command_reports_a_bad_override_without_a_traceback(capsys) -> None:
    for command in (["demo", "--stepped", "--no-video"], ["benchmark"]):
        assert main([*command, "camera=1"]) == 2
        assert "config error: override 'camera=1'" in capsys.readouterr().err


@pytest.mark.parametrize(
    "command",
    [
        ["demo", "--speed", "0"],
        ["demo", "--speed", "nan"],
        ["demo", "--speed", "inf"],
        ["demo", "--duration", "nan"],
        ["demo", "--duration", "-5"],
        ["soak", "--minutes", "0"],
        ["soak", "--speed", "-1"],
    ],
)
def test_the_simulator_commands_refuse_a_bad_duration_or_speed(command: list[str], capsys) -> None:
    """A raw traceback (clock speed must be > 0, NaN to integer) or a table of None, before."""
    with pytest.raises(SystemExit) as stop:
        main([*command, "--no-video"] if command[0] == "demo" else command)
    assert stop.value.code == 2
    assert "expected a number above 0" in capsys.readouterr().err


def test_a_demo_that_did_not_complete_says_why(capsys) -> None:
    from companion.demo import print_summary

    print_summary({"completed": False, "error": "the target was never selected"})
    assert capsys.readouterr().out.strip() == "demo did not complete: the target was never selected"


def test_the_client_talks_to_every_operator_url_the_daemon_may_listen_on() -> None:
    """pymavlink's udp: listens like udpin:, and tcpin: listens: the CLI bound the daemon's own
    port ("is the daemon running?", or "Address already in use")."""
    from companion.client import client_url

    assert client_url("udpin:0.0.0.0:14591") == "udpout:127.0.0.1:14591"
    assert client_url("udp:127.0.0.1:14591") == "udpout:127.0.0.1:14591"
    assert client_url("tcpin:0.0.0.0:5760") == "tcp:127.0.0.1:5760"
    assert client_url("udpout:10.0.0.2:14591") == "udpout:10.0.0.2:14591"
    # a host without a dot had been taken for a scheme and kept: the CLI listened on the daemon's port
    assert client_url("udpin:raspberrypi:14590") == "udpout:raspberrypi:14590"
    assert client_url("raspberrypi:14590") == "udpout:raspberrypi:14590"
    assert client_url("localhost:14590") == "udpout:localhost:14590"
    assert client_url("udpbcast:192.168.1.255:14590") == "udpbcast:192.168.1.255:14590"
    assert client_url("/dev/ttyUSB0") == "/dev/ttyUSB0"


def test_a_box_left_of_the_frame_parses_and_a_short_timeout_is_said_as_given(capsys) -> None:
    """``--box -5,...`` was "expected one argument" (argparse took it for an option); a 0.5 s
    timeout was reported as "within 0 s"."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        url = f"udpout:127.0.0.1:{s.getsockname()[1]}"  # nobody answers there
    assert main(["track", "--box", "-5,10,100,100", "--url", url, "--timeout", "0.5"]) == 1
    assert "no camera component heartbeat within 0.5 s" in capsys.readouterr().err


class _ScriptedClient:
    """Stands in for the operator client, to see what the CLI makes of what it answers."""

    closed: ClassVar[list[bool]] = []
    connect_raises: ClassVar[BaseException | None] = None

    def __init__(self, url, *, sysid=255, compid=190, timeout_s=5.0, signing=None) -> None:
        pass

    def connect(self) -> None:
        if self.connect_raises is not None:
            raise self.connect_raises

    def status(self):
        from companion.client import StatusReport

        return 1, StatusReport()

    def close(self) -> None:
        self.closed.append(True)


def test_ctrl_c_while_connecting_exits_130_and_closes_the_socket(monkeypatch, capsys) -> None:
    """A traceback, exit -2, and (in process) the socket left bound."""
    import companion.client

    monkeypatch.setattr(_ScriptedClient, "connect_raises", KeyboardInterrupt())
    monkeypatch.setattr(_ScriptedClient, "closed", [])
    monkeypatch.setattr(companion.client, "OperatorClient", _ScriptedClient)
    assert main(["stop"]) == 130
    assert "may or may not have reached the daemon" in capsys.readouterr().err
    assert _ScriptedClient.closed == [True]


def test_status_json_stays_json_when_the_camera_refuses(monkeypatch, capsys) -> None:
    """``status --json`` printed "TEMPORARILY_REJECTED" on stdout, which a script's JSON parser
    choked on."""
    import companion.client

    monkeypatch.setattr(companion.client, "OperatorClient", _ScriptedClient)
    assert main(["status", "--json"]) == 1
    assert json.loads(capsys.readouterr().out) == {"error": "TEMPORARILY_REJECTED"}


def test_the_cli_sends_as_a_system_the_daemon_takes_commands_from(tmp_path, monkeypatch, capsys) -> None:
    """It always sent as 255: with security.gcs_sysids [254] every track and stop was DENIED."""
    import companion.client

    made: list[int] = []

    class Recorder:
        def __init__(self, url, *, sysid=255, compid=190, timeout_s=5.0, signing=None) -> None:
            made.append(sysid)
            raise companion.client.ClientError("recorded")

    monkeypatch.setattr(companion.client, "OperatorClient", Recorder)
    config = tmp_path / "gcs.yaml"
    config.write_text("security:\n  gcs_sysids: [254, 250]\n")
    assert main(["stop", "--config", str(config)]) == 1
    assert main(["stop", "--config", str(config), "--sysid", "254"]) == 1
    assert main(["stop"]) == 1  # the shipped config: 255
    assert made == [250, 254, 255]  # (the list is kept sorted)
    with pytest.raises(SystemExit) as bad:  # a struct.error traceback at the first send
        main(["stop", "--sysid", "300"])
    assert bad.value.code == 2 and "1..255" in capsys.readouterr().err


@pytest.mark.parametrize("damage", ["latin-1", "folder"])
def test_an_unreadable_config_file_is_a_config_error(tmp_path, capsys, damage) -> None:
    """A Latin-1 comment ("-35°" from a Windows editor) gave a UnicodeDecodeError traceback, a
    folder "[Errno 21]": both exit 1, which a service restarts in vain."""
    config = tmp_path / "c.yaml"
    if damage == "latin-1":
        config.write_bytes("camera:\n  mount_pitch_deg: -35  # -35\xb0 down\n".encode("latin-1"))
    else:
        config.mkdir()
    assert main(["run", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert "config error:" in err and ("not UTF-8" in err if damage == "latin-1" else "cannot read" in err)


def test_options_into_a_pipe_closed_early_exits_0() -> None:
    """`companion options | head -1` printed "error: connection closed by the other side", exit 1."""
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from companion.cli import main; sys.exit(main(['options']))"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None
    proc.stdout.readline()
    proc.stdout.close()  # the reader leaves, as head does
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err.decode()
    assert b"error" not in err


def test_a_bad_key_or_model_file_at_start_is_a_config_error_not_a_restart(tmp_path, capsys) -> None:
    """A missing signing key or unreadable weights exited 1 ("cannot start"), which systemd
    restarts up to its limit; they need mending, as config errors (exit 2) do."""
    real = ["camera.source=0", "mavlink.url=udpin:127.0.0.1:9"]
    assert main(["run", *real, f"security.signing_key_file={tmp_path / 'none.key'}"]) == 2
    assert "config error:" in capsys.readouterr().err
    weights = tmp_path / "w.safetensors"
    weights.write_text("not weights")
    assert main(["run", *real, f"tracker.weights={weights}"]) == 2
    assert "config error:" in capsys.readouterr().err


def test_a_stop_signal_is_taken_while_the_daemon_sits_in_a_native_call() -> None:
    """Signal handlers run on the main thread between bytecodes: with the daemon loop on the main
    thread, a SIGTERM during a 3 s native tracker call waited for it (and a call that never
    returned left systemd to kill the process: no Hold, logs not closed)."""
    import hashlib
    import os
    import signal
    import threading

    from companion.cli import _install_signals, _run_off_the_main_thread

    times: dict[str, float] = {}
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}

    def run() -> int:
        hashlib.pbkdf2_hmac("sha256", b"x", b"y", 4_000_000)  # native, about a second
        times["returned"] = time.monotonic()
        return 0

    try:
        _install_signals(lambda why: times.setdefault("stop", time.monotonic()))
        threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM)).start()
        assert _run_off_the_main_thread(run) == 0
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
    assert times["stop"] < times["returned"] - 0.2, times


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_run_on_the_simulator_ends_when_the_daemon_thread_dies(monkeypatch, tmp_path) -> None:
    """A daemon thread that died of an exception set no exit code: ``companion run`` on the
    simulator spun at full CPU for ever, deaf to SIGTERM."""
    import companion.app
    from companion.config import load_config
    from companion.demo import run_sim

    def broken_run(self) -> int:
        raise OSError("the loop failed")

    monkeypatch.setattr(companion.app.Running, "run", broken_run)
    overrides = ["tracker.kind=oracle", "daemon.duration_s=5", f"output.dir={tmp_path}"]
    overrides.append(f"mavlink.operator_url=udpin:127.0.0.1:{free_udp_port()}")  # not another daemon's
    cfg = load_config(None, overrides)
    started = time.monotonic()
    assert run_sim(cfg, install_signals=lambda stop: None) == 1
    assert time.monotonic() - started < 30.0
