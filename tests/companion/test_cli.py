"""The operator CLI against the running daemon (simulator, real time): the same MAVLink commands a
GCS sends, through the daemon's operator endpoint."""

from __future__ import annotations

import json
import time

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

    code, out = run_cli(capsys, "track", "--url", url, "--box", "0.6,0.2,-0.1,0.3", "--norm")
    assert (code, out.strip()) == (1, "DENIED")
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
