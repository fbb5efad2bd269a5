"""``companion.app.build`` and ``companion run`` against the fake autopilot: the config's last-line
clamps and timeouts reach the setpoint streamer and the wire (in its units); every vehicle run logs
into a folder of its own and exits non-zero when its camera fails; the camera component answers on
the vehicle link as itself, addressed, without flooding the other links."""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from companion.cli import main
from companion.daemon import DaemonState
from companion.frames import RawFrame
from companion.logs import LATEST, RunBudget, new_run_dir, read_jsonl, release_run_dir
from companion.operator import (
    ACCEPTED,
    DENIED,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MSG_CAMERA_TRACKING_IMAGE_STATUS,
    UNSUPPORTED,
    CommandIn,
    handle_command,
)
from companion.sim import SimOptions, SimSession
from companion.sim_scene import BoxScene
from companion.trackers import OracleTracker
from sim_tests.fake_autopilot import FakeAutopilot
from sim_tests.faults import setpoints_received

LIMITS = [
    "mavlink.max_horizontal_m_s=1.0",
    "mavlink.max_vertical_m_s=0.3",
    "mavlink.max_yaw_rate_deg_s=10",
    "mavlink.heartbeat_timeout_s=4.0",
    "mavlink.setpoint_timeout_s=0.5",
    "control.follow.follow_height_m=14",  # 6 m above the take-off height: the climb hits the clamp
]


# -- item: the config's clamps and timeouts reach the streamer ----------------------------------------
def test_clamps_and_timeouts_reach_the_streamer_in_its_units(tmp_path: Path) -> None:
    scene = BoxScene(path=lambda t: (12.0, 4.0 * t))  # a runner crossing: more than 1 m/s and 10 deg/s
    with SimSession(scene, SimOptions(out_dir=tmp_path, overrides=LIMITS)) as s:
        cfg = s.daemon.cfg
        assert (cfg.max_horizontal_m_s, cfg.max_vertical_m_s) == (1.0, 0.3)
        assert cfg.max_yaw_rate_rad_s == pytest.approx(math.radians(10.0))  # deg/s in, rad/s out
        assert (cfg.heartbeat_timeout_s, cfg.setpoint_timeout_s) == (4.0, 0.5)
        s.run_for(6.0)
        sent = setpoints_received(s.autopilot)
    assert len(sent) > 60
    horizontal = [math.hypot(v.vx_m_s, v.vy_m_s) for v in sent]
    assert max(horizontal) <= 1.0 + 1e-4 and max(horizontal) > 0.99  # clamped at the configured 1 m/s
    assert max(abs(v.vz_m_s) for v in sent) <= 0.3 + 1e-4 and max(abs(v.vz_m_s) for v in sent) > 0.29
    yaw = [abs(v.yaw_rate_rad_s) for v in sent]
    assert max(yaw) <= math.radians(10.0) + 1e-4 and max(yaw) > math.radians(10.0) - 1e-3


def test_a_status_rate_faster_than_the_streamer_ticks_is_refused(tmp_path: Path) -> None:
    """The status stream goes out on the streamer's ticks: at 10 Hz ticks a GCS asking for 50 Hz
    was told ACCEPTED and got 10."""
    overrides = ["mavlink.setpoint_rate_hz=10", "mavlink.setpoint_timeout_s=0.5"]
    with SimSession(
        BoxScene(path=lambda t: (12.0, 0.0)), SimOptions(out_dir=tmp_path, overrides=overrides)
    ) as s:
        assert s.running is not None and s.running.camera is not None
        ctx = s.running.camera.ctx
    assert ctx.min_interval_us == 100_000
    fast = CommandIn(MAV_CMD_SET_MESSAGE_INTERVAL, (MSG_CAMERA_TRACKING_IMAGE_STATUS, 20_000, 0, 0, 0, 0, 0))
    kept = CommandIn(MAV_CMD_SET_MESSAGE_INTERVAL, (MSG_CAMERA_TRACKING_IMAGE_STATUS, 100_000, 0, 0, 0, 0, 0))
    assert handle_command(fast, ctx)[0] == DENIED and handle_command(kept, ctx)[0] == ACCEPTED


def test_the_configured_heartbeat_timeout_decides_link_loss(tmp_path: Path) -> None:
    scene = BoxScene(path=lambda t: (12.0, 1.0 * t))
    with SimSession(scene, SimOptions(out_dir=tmp_path, overrides=["mavlink.heartbeat_timeout_s=4.0"])) as s:
        s.run_for(5.0)
        assert s.daemon.state == DaemonState.FOLLOWING, s.daemon.state_changes
        t0 = s.clock.now_s()
        s.autopilot.pause_heartbeat()
        while s.daemon.state != DaemonState.LINK_LOST and s.clock.now_s() < t0 + 8.0:
            s.step()
        lost_after_s = s.clock.now_s() - t0
        assert s.daemon.state == DaemonState.LINK_LOST, s.daemon.state_changes
    # the last heartbeat came up to 1 s before the pause; the default 2 s would call it at <= 2.1 s
    assert 3.0 <= lost_after_s <= 4.2, lost_after_s


# -- item: one folder per run, latest, bounded -------------------------------------------------------
def test_run_folders_never_overwrite_point_latest_and_stay_bounded(tmp_path: Path) -> None:
    base = tmp_path / "logs"
    legacy = base / LATEST  # the layout before run folders: a real folder named latest
    legacy.mkdir(parents=True)
    (legacy / "frames.jsonl").write_text('{"old": 1}\n')
    runs = []
    for i in range(4):
        run = new_run_dir(base, keep=3)
        assert run.is_dir() and not any(run.iterdir())  # fresh and empty
        assert run.stat().st_mode & 0o007 == 0  # other users cannot read a run's logs
        assert (base / LATEST).is_symlink() and (base / LATEST).resolve() == run.resolve()
        (run / "frames.jsonl").write_text(f'{{"run": {i}}}\n')
        release_run_dir(run)  # the run ended
        runs.append(run)
    assert [r.name[:5] for r in runs] == ["00001", "00002", "00003", "00004"]
    kept = sorted(p for p in base.iterdir() if p.name[:1].isdigit())
    assert kept == runs[1:]  # the oldest beyond keep=3 went
    assert read_jsonl(base / LATEST / "frames.jsonl") == [{"run": 3}]
    (aside,) = base.glob("latest-before-runs-*")  # the old logs were moved, not deleted
    assert read_jsonl(aside / "frames.jsonl") == [{"old": 1}]
    # a restart loop that never flies must not push the last flight's logs out
    for _ in range(5):
        release_run_dir(new_run_dir(base, keep=3))
    assert runs[3].is_dir()


def earlier_flights(base: Path, n: int, keep: int) -> list[Path]:
    """``n`` finished run folders under ``base`` that logged a frame each, oldest first."""
    runs = []
    for i in range(n):
        run = new_run_dir(base, keep=keep)
        (run / "frames.jsonl").write_text(f'{{"run": {i}}}\n')
        release_run_dir(run)
        runs.append(run)
    return runs


def test_a_flight_without_frames_but_with_the_vehicles_telemetry_is_not_pruned_first(tmp_path: Path) -> None:
    """The flight whose camera never gave a frame (the one to look into) has the whole flight in
    its telemetry.tlog, but counted as "never flew" and was deleted before any older run."""
    base = tmp_path / "logs"
    flown = earlier_flights(base, 3, keep=4)
    blind = new_run_dir(base, keep=4)
    (blind / "frames.jsonl").write_text("")
    (blind / "telemetry.tlog").write_bytes(b"\0" * (256 * 1024))  # minutes of a vehicle's traffic
    release_run_dir(blind)
    no_vehicle = new_run_dir(base, keep=4)  # a start that never heard a vehicle: our heartbeats only
    (no_vehicle / "telemetry.tlog").write_bytes(b"\0" * 600)
    release_run_dir(no_vehicle)
    release_run_dir(new_run_dir(base, keep=4))
    kept = sorted(p for p in base.iterdir() if p.name[:1].isdigit())
    assert blind in kept and no_vehicle not in kept and flown[0] not in kept, kept


def test_earlier_runs_are_pruned_to_the_byte_budget_oldest_first(tmp_path: Path) -> None:
    """Run folders were bounded by count only: 20 runs of a day's flying with video filled the
    card, and the next flight's logs stopped."""
    base = tmp_path / "logs"
    runs = earlier_flights(base, 4, keep=20)
    for run in runs:
        (run / "annotated.avi").write_bytes(b"\0" * 300_000)
    in_use = new_run_dir(base, keep=20)  # another daemon logs into it: never deleted
    (in_use / "annotated.avi").write_bytes(b"\0" * 300_000)
    release_run_dir(new_run_dir(base, keep=20, keep_bytes=1_000_000))
    kept = sorted(p for p in base.iterdir() if p.name[:1].isdigit())
    # 1.2 MB of finished runs: the oldest goes; the one in use stays, and no other goes for its
    # bytes (with a large one in use, every earlier flight had been deleted)
    assert runs[0] not in kept and runs[1] in kept and in_use in kept, kept
    release_run_dir(in_use)
    release_run_dir(new_run_dir(base, keep=20))  # no byte budget: count only
    assert runs[2].is_dir()


def test_a_growing_run_makes_earlier_ones_give_way_to_the_byte_budget(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """output.keep_mb held only at a start: a day-long run grew past it (about 100 MB an hour)
    until the card was full. While it runs, the oldest earlier runs make room; a run over the
    limit by itself is said once."""
    caplog.set_level(logging.INFO, logger="companion.logs")
    base = tmp_path / "logs"
    runs = earlier_flights(base, 3, keep=20)
    for run in runs:
        (run / "annotated.avi").write_bytes(b"\0" * 300_000)
    current = new_run_dir(base, keep=20, keep_bytes=1_000_000)
    (current / "frames.jsonl").write_bytes(b"\0" * 500_000)
    budget = RunBudget(base, current, 1_000_000, check_s=0.05).start()
    try:
        deadline = time.monotonic() + 5.0
        while runs[1].exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not runs[0].exists() and not runs[1].exists() and runs[2].is_dir() and current.is_dir()
        (current / "frames.jsonl").write_bytes(b"\0" * 1_200_000)
        budget.check()
        budget.check()
        assert not runs[2].exists() and current.is_dir()
        assert sum("alone hold" in r.getMessage() for r in caplog.records) == 1
        # named by the configured limit, not by what was left of it for the earlier runs
        assert any("(output.keep_mb 1)" in r.getMessage() for r in caplog.records), caplog.text
    finally:
        budget.close()
        release_run_dir(current)


def test_a_run_folder_in_use_by_another_process_is_never_pruned(tmp_path: Path) -> None:
    """A second ``companion run`` on the service's output.dir (keep_runs 1) must not delete the
    folder the running service logs into; once that process is gone its folder is fair game."""
    base = tmp_path / "logs"
    service = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from companion.logs import new_run_dir; "
            "print(new_run_dir(sys.argv[1], keep=1), flush=True); sys.stdin.read()",
            str(base),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert service.stdout is not None
        running = Path(service.stdout.readline().strip())
        assert running.is_dir() and not any(running.iterdir())
        second = new_run_dir(base, keep=1)
        assert running.is_dir() and second.is_dir()  # before: the service's folder was deleted
        release_run_dir(second)
    finally:
        service.communicate("", timeout=30)  # the service stops: its lock goes with the process
    third = new_run_dir(base, keep=1)
    assert not running.exists() and not second.exists() and third.is_dir()
    release_run_dir(third)


class FakeCamera:
    """A live camera whose driver fails after ``frames`` frames (or a file that ends)."""

    def __init__(self, frames: int, live: bool = True, end: type[Exception] = RuntimeError) -> None:
        self.left = frames
        self.live = live
        self.end = end
        self.rng = np.random.default_rng(0)

    def open(self) -> None:
        pass

    def read(self) -> RawFrame:
        if self.left <= 0:
            raise self.end("camera driver crashed" if self.end is RuntimeError else "end of file")
        self.left -= 1
        time.sleep(0.02)
        return RawFrame(self.rng.integers(0, 256, (180, 320, 3), dtype=np.uint8))

    def close(self) -> None:
        pass


def fake_run(monkeypatch: pytest.MonkeyPatch, camera: Callable[[], Any]) -> None:
    """``companion run`` on a new ``camera()`` each start, with the oracle tracker, pytest's signal
    handlers kept."""
    monkeypatch.setattr("companion.app.make_reader", lambda *a, **k: camera())
    monkeypatch.setattr("companion.app.make_tracker", lambda cfg: OracleTracker())
    monkeypatch.setattr("companion.cli._install_signals", lambda stop: None)


def run_args(ap: FakeAutopilot, out_dir: Path, *extra: str) -> list[str]:
    """``companion run`` arguments against the fake autopilot ``ap``, logging under ``out_dir``."""
    return [
        "run",
        "camera.source=/dev/video-test",
        f"mavlink.url=udpout:127.0.0.1:{ap.port}",
        "mavlink.operator_url=",
        "mavlink.wait_heartbeat_s=5",
        "camera.width_px=320",
        "camera.height_px=180",
        f"output.dir={out_dir}",
        *extra,
    ]


@pytest.mark.parametrize(
    ("live", "end", "code"),
    [(True, RuntimeError, 1), (True, EOFError, 1), (False, EOFError, 0), (False, RuntimeError, 1)],
    ids=["camera-crash", "live-camera-ends", "file-ends", "file-reader-crash"],
)
def test_companion_run_logs_each_run_apart_and_exits_1_when_its_camera_fails(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    live: bool,
    end: Any,
    code: int,
) -> None:
    fake_run(monkeypatch, lambda: FakeCamera(15, live, end))
    base = tmp_path / "var"
    with FakeAutopilot("arducopter") as ap:
        args = run_args(ap, base, "output.keep_runs=2")
        with caplog.at_level(logging.ERROR, logger="companion"):
            assert main(args) == code
        if code:
            assert "exiting with code 1" in caplog.text
        first = (base / LATEST).resolve()
        first_log = (first / "frames.jsonl").read_bytes()
        assert first_log.count(b"\n") >= 5 and (first / "telemetry.tlog").stat().st_size > 0
        assert main(args) == code  # the restart: a new folder, the failed run's logs untouched
        second = (base / LATEST).resolve()
        assert second != first and (first / "frames.jsonl").read_bytes() == first_log
    assert main(["report", str(base / LATEST / "frames.jsonl")]) == 0
    assert (second / "setpoints.png").is_file()


# -- item: the camera answers on the vehicle link as itself, addressed -----------------------------
def test_camera_on_the_vehicle_link_answers_as_itself_without_flooding_other_links(tmp_path: Path) -> None:
    scene = BoxScene(path=lambda t: (12.0, 1.0 * t))
    with SimSession(scene, SimOptions(out_dir=tmp_path)) as s:
        s.run_for(2.0)  # the camera's heartbeats reach the autopilot, which then routes to it
        gcs = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{s.autopilot.port}", source_system=255, source_component=190
        )
        radio = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{s.autopilot.port}", source_system=250, source_component=68
        )
        try:
            for conn in (gcs, radio):
                conn.mav.heartbeat_send(6, 8, 0, 0, 4)  # the autopilot learns both links
            time.sleep(0.2)
            gcs.mav.command_long_send(
                1, 100, MAV_CMD_REQUEST_MESSAGE, 0, MSG_CAMERA_TRACKING_IMAGE_STATUS, 0, 0, 0, 0, 0, 0
            )
            gcs.mav.command_long_send(1, 191, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # to the onboard computer
            got: dict[str, list[Any]] = {"gcs": [], "radio": []}
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                s.run_for(0.1)
                for name, conn in (("gcs", gcs), ("radio", radio)):
                    while (m := conn.recv_match(blocking=False)) is not None:
                        if m.get_srcSystem() == 1 and m.get_srcComponent() in (100, 191):
                            got[name].append(m)
        finally:
            gcs.close()
            radio.close()
    acks = [m for m in got["gcs"] if m.get_type() == "COMMAND_ACK"]
    camera_ack = [m for m in acks if m.command == MAV_CMD_REQUEST_MESSAGE]
    assert camera_ack and camera_ack[0].get_srcComponent() == 100  # the camera, not the link's 191
    assert (camera_ack[0].target_system, camera_ack[0].target_component) == (255, 190)
    own = [m for m in acks if m.command == 400]
    assert own and own[0].get_srcComponent() == 191 and own[0].result == UNSUPPORTED
    radio_types = {m.get_type() for m in got["radio"]}
    assert "COMMAND_ACK" not in radio_types  # addressed to the GCS: not forwarded to the radio
    assert not radio_types & {"NAMED_VALUE_FLOAT", "STATUSTEXT"}  # the untargeted extras stay home
    assert any(m.get_type() == "CAMERA_TRACKING_IMAGE_STATUS" for m in got["gcs"])


def test_a_start_that_fails_after_making_its_run_folder_releases_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A start that failed half-way (here: the link) kept its run folder marked in use, and its
    open files, until the process ended."""
    import companion.app as app
    from companion.config import load_config

    def no_link(*_args: Any, **_kwargs: Any) -> Any:
        raise RuntimeError("no vehicle")

    monkeypatch.setattr(app, "make_link", no_link)
    from companion.sim import free_udp_port

    # a port of its own: the default operator port may be another daemon's on this machine
    operator = f"mavlink.operator_url=udpin:127.0.0.1:{free_udp_port()}"
    cfg = load_config(
        None, [f"output.dir={tmp_path / 'logs'}", "camera.source=sim", "mavlink.url=sim", operator]
    )
    with pytest.raises(RuntimeError, match="no vehicle"):
        app.build(cfg, tracker=OracleTracker(), new_run=True)
    (failed,) = [p for p in (tmp_path / "logs").iterdir() if p.name[:1].isdigit()]
    later = new_run_dir(tmp_path / "logs", keep=1)
    assert not failed.exists()  # no longer held: pruned like any finished run
    release_run_dir(later)


def test_the_simulator_films_with_the_configured_camera(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """``companion run`` against the simulator renders with ``camera.hfov_deg`` and
    ``mount_pitch_deg`` (it used a fixed 80°, −35° camera and told the daemon so, silently)."""
    import companion.demo as demo
    from companion.config import load_config

    seen: list[Any] = []

    class StopError(Exception):
        pass

    def capture(scene: Any, opts: SimOptions, *_args: Any, **_kwargs: Any) -> Any:
        seen.extend((scene, opts))
        raise StopError

    monkeypatch.setattr(demo, "SimSession", capture)
    cfg = load_config(
        None,
        [
            f"output.dir={tmp_path}",
            *("camera.source=sim", "mavlink.url=sim", "camera.hfov_deg=62", "camera.mount_pitch_deg=-50"),
            "mavlink.autopilot=px4",
        ],
    )
    with pytest.raises(StopError):
        demo.run_sim(cfg, install_signals=lambda _stop: None)
    assert (seen[0].hfov_deg, seen[0].mount_pitch_deg) == pytest.approx((62.0, -50.0))
    # the configured autopilot is simulated (an ArduCopter had read PX4's OFFBOARD request as RTL)
    assert seen[1].personality == "px4"


def test_the_simulated_vehicle_is_the_configured_one_and_so_is_its_camera_model(
    caplog: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    """``mavlink.sysid`` 3 against a simulated vehicle 1 failed after 10 s ("not our vehicle"), and
    calibrated intrinsics under ``control.camera`` steered by a camera other than the one rendered."""
    from companion.config import load_config

    cfg = load_config(
        None, ["mavlink.sysid=3", "control.camera.fx_px=500", "control.camera.mount_yaw_deg=15"]
    )
    scene = BoxScene(path=lambda t: (12.0, 0.0))
    with caplog.at_level(logging.WARNING, logger="companion.sim"):
        session = SimSession(
            scene, SimOptions(out_dir=tmp_path, stepped=True), base=cfg, tracker=OracleTracker()
        )
    assert "control.camera.fx_px, mount_yaw_deg ignored" in caplog.text
    with session:
        assert session.daemon.link.telemetry() is not None  # it found its vehicle
        camera = session.daemon.controller.cfg.camera
        assert camera.fx_px is None and camera.mount_yaw_deg == 0.0
        assert camera.hfov_deg == pytest.approx(scene.hfov_deg)


def test_a_simulated_camera_that_replaces_the_configured_one_is_logged(
    caplog: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    from companion.config import load_config

    cfg = load_config(None, ["camera.hfov_deg=62"])
    scene = BoxScene(path=lambda t: (12.0, 0.0))  # a 90° camera
    with caplog.at_level(logging.WARNING, logger="companion.sim"):
        SimSession(scene, SimOptions(out_dir=tmp_path), base=cfg, tracker=OracleTracker())
    assert "camera.hfov_deg 62 replaced by the simulated camera's 90" in caplog.text
    assert "mount_pitch_deg" not in caplog.text


def test_a_log_folder_that_cannot_be_written_does_not_stop_the_start(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """A full or read-only card (here: output.dir under a plain file) stopped every start ("cannot
    start", exit 1, a service restarting in vain); the daemon now follows without logs."""
    fake_run(monkeypatch, lambda: FakeCamera(15, False, EOFError))
    (tmp_path / "card").write_text("not a folder")
    with FakeAutopilot("arducopter") as ap:
        args = run_args(ap, tmp_path / "card" / "logs")
        with caplog.at_level(logging.ERROR, logger="companion"):
            assert main(args) == 0  # the file camera ended: a normal end
    assert "NO LOGS for this run" in caplog.text


def test_old_runs_are_pruned_before_the_new_folder_is_made(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On a full card the new run folder needs the room of the runs it replaces: they were
    deleted only after it was made, so the mkdir failed with ENOSPC and nothing was freed."""
    import companion.logs as logs

    base = tmp_path / "logs"
    for _ in range(3):
        run = new_run_dir(base, keep=5)
        (run / "frames.jsonl").write_text("{}\n")
        release_run_dir(run)
    make = logs._make_run_dir

    def full_until_pruned(b: Path, seq: int):  # type: ignore[no-untyped-def]
        if len(logs._runs(b)) >= 2:
            raise OSError(28, "No space left on device")
        return make(b, seq)

    monkeypatch.setattr(logs, "_make_run_dir", full_until_pruned)
    run = new_run_dir(base, keep=2)
    assert len(logs._runs(base)) == 2 and run.is_dir()
    release_run_dir(run)


def test_an_old_run_that_cannot_be_deleted_is_not_said_deleted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """On a card remounted read-only the prune logged "deleted old run folder" for folders still
    there (rmtree's errors ignored), and counted them towards output.keep_runs."""
    import companion.logs as logs

    base = tmp_path / "logs"
    for _ in range(2):
        run = new_run_dir(base, keep=5)
        release_run_dir(run)
    read_only = OSError(30, "Read-only file system")
    monkeypatch.setattr(
        logs.shutil, "rmtree", lambda path, onerror: onerror(os.rmdir, str(path), (OSError, read_only, None))
    )
    with caplog.at_level(logging.INFO, logger="companion.logs"):
        release_run_dir(new_run_dir(base, keep=1))
    assert "cannot delete old run folder" in caplog.text and "Read-only file system" in caplog.text
    assert "deleted old run folder" not in caplog.text


def test_the_service_keeps_its_signing_replay_state_beside_its_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from companion.security import SIGNING_STATE_FILE, write_signing_key

    key = bytes(range(1, 33))
    write_signing_key(tmp_path / "signing.key", key)
    fake_run(monkeypatch, lambda: FakeCamera(15))
    base = tmp_path / "var"
    with FakeAutopilot("arducopter", signing_key=key) as ap:
        assert main(run_args(ap, base, f"security.signing_key_file={tmp_path / 'signing.key'}")) == 1
    state = json.loads((base / SIGNING_STATE_FILE).read_text())
    assert state["wall"] > 0 and [1, 1] in [s[1:3] for s in state["streams"]]  # the autopilot's


def test_a_port_open_to_the_network_without_signing_is_warned_about(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    from companion.app import is_loopback, listening_host
    from companion.sim import free_udp_port

    assert listening_host("udpin:0.0.0.0:14550") == "0.0.0.0"
    assert listening_host("udp:0.0.0.0:14550") == "0.0.0.0"  # pymavlink's udp: listens
    assert listening_host("udp://:14540") == "0.0.0.0"  # and MAVSDK's
    assert listening_host("udpin://:14540") == "0.0.0.0"  # MAVSDK's form, all addresses
    assert listening_host("tcpin:[::1]:5760") == "::1"
    assert listening_host("udpout:10.0.0.2:14550") is None and listening_host("/dev/ttyAMA0") is None
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5") and not is_loopback("pi.local")
    fake_run(monkeypatch, lambda: FakeCamera(5))
    with FakeAutopilot("arducopter") as ap, caplog.at_level(logging.WARNING, logger="companion.app"):
        args = run_args(ap, tmp_path / "var", f"mavlink.operator_url=udpin:0.0.0.0:{free_udp_port()}")
        assert main(args) == 1
    assert "mavlink.operator_url" in caplog.text and "with signing off: any host" in caplog.text
    caplog.clear()
    with FakeAutopilot("arducopter") as ap, caplog.at_level(logging.WARNING, logger="companion.app"):
        assert (
            main(run_args(ap, tmp_path / "var", f"mavlink.operator_url=udpin:127.0.0.1:{free_udp_port()}"))
            == 1
        )
    assert "with signing off" not in caplog.text


def test_a_simulation_that_cannot_take_off_leaves_no_vehicle_running(tmp_path: Path) -> None:
    """A refused take-off raised and left the fake autopilot's threads and socket open."""
    session = SimSession(
        BoxScene(path=lambda t: (12.0, 0.0)),
        SimOptions(out_dir=tmp_path, takeoff_m=0.0),
        tracker=OracleTracker(),
    )
    with pytest.raises(RuntimeError, match="refused arm/takeoff"):
        session.__enter__()
    assert session.autopilot._threads == [] and session.autopilot._sock.fileno() == -1


def test_a_second_daemon_on_the_same_port_touches_no_run_folder(tmp_path: Path) -> None:
    """A mistaken second ``companion run`` beside the service: it made its run folder, pruned an
    old flight's logs and moved ``latest`` to its own empty folder, then the link refused the port."""
    import socket

    import companion.app as app
    from companion.config import load_config
    from companion.link.base import LinkError

    base = tmp_path / "logs"
    flights = earlier_flights(base, 2, keep=2)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as service:
        service.bind(("127.0.0.1", 0))
        port = service.getsockname()[1]
        cfg = load_config(
            None, [f"output.dir={base}", "output.keep_runs=2", f"mavlink.url=udpin:127.0.0.1:{port}"]
        )
        with pytest.raises(LinkError, match="already in use"):
            app.build(cfg, tracker=OracleTracker(), new_run=True)
    assert sorted(p for p in base.iterdir() if p.name[:1].isdigit()) == flights  # none pruned, none made
    assert (base / LATEST).resolve() == flights[-1].resolve()


def test_an_operator_port_never_opened_is_not_checked(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With ``mavlink.camera: false`` no operator endpoint opens; its port in use refused the start."""
    import socket

    fake_run(monkeypatch, lambda: FakeCamera(5))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other, FakeAutopilot("arducopter") as ap:
        other.bind(("127.0.0.1", 0))
        taken = f"mavlink.operator_url=udpin:127.0.0.1:{other.getsockname()[1]}"
        main(run_args(ap, tmp_path / "var", taken, "mavlink.camera=false"))
        assert "already in use" not in capsys.readouterr().err
        assert (tmp_path / "var" / LATEST / "frames.jsonl").stat().st_size > 0  # it ran
