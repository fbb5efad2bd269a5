"""Run outputs: the per-frame JSONL, the annotated video, the .tlog, and ``companion report`` plots."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pymavlink import mavutil

from companion.cli import main
from companion.logs import read_jsonl
from companion.sim import SimOptions, SimSession
from companion.sim_scene import BoxScene


class HeldFile:
    """A log's file whose writes wait for ``release``: a stalled SD card."""

    def __init__(self, inner: Any, release: threading.Event) -> None:
        self.inner = inner
        self.release = release

    def write(self, data: Any) -> Any:
        self.release.wait(10.0)
        return self.inner.write(data)

    def close(self) -> None:
        self.inner.close()


def test_jsonl_video_tlog_and_report(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    scene = BoxScene(path=lambda t: (12.0, 1.0 * t))
    with SimSession(scene, SimOptions(out_dir=out, video=True)) as s:
        s.run_for(4.0)
        frames = s.daemon.frames_processed
    recs = read_jsonl(out / "frames.jsonl")
    assert len(recs) == frames >= 90
    last = recs[-1]
    for key in (
        "t_capture_s",
        "box",
        "confidence",
        "daemon_state",
        "follow_state",
        "setpoint",
        "sent",
        "brg_deg",
        "range_m",
        "vehicle",
        "control",
    ):
        assert key in last, key
    assert last["daemon_state"] == "following" and last["follow_state"] == "tracking"
    # stepped time stands still while the daemon computes: no latency is logged (it had been 0 ms)
    assert not any("latency_ms" in r for r in recs)

    video = cv2.VideoCapture(str(out / "annotated.avi"))
    n = 0
    while video.read()[0]:
        n += 1
    assert n == frames

    tlog = mavutil.mavlink_connection(str(out / "telemetry.tlog"))
    kinds: dict[tuple[str, int], int] = {}
    while (m := tlog.recv_match()) is not None:
        key = (m.get_type(), m.get_srcComponent())
        kinds[key] = kinds.get(key, 0) + 1
    assert kinds[("HEARTBEAT", 191)] >= 1 and kinds[("HEARTBEAT", 1)] >= 1  # ours and the vehicle's
    assert kinds[("SET_POSITION_TARGET_LOCAL_NED", 191)] >= 40
    assert kinds[("ATTITUDE", 1)] >= 40

    assert main(["report", str(out / "frames.jsonl")]) == 0
    for name in ("setpoints.png", "tracking.png", "latency.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 200, name
    assert "setpoints.png" in capsys.readouterr().out

    # a run that ended mid-write (disk full, power cut): its last line is cut short
    cut = tmp_path / "cut"
    cut.mkdir()
    text = (out / "frames.jsonl").read_text()
    (cut / "frames.jsonl").write_text(text[: len(text) - 37])
    assert main(["report", str(cut)]) == 0  # a run folder is taken for its frames.jsonl
    assert (cut / "setpoints.png").is_file()
    (cut / "empty").mkdir()
    (cut / "empty" / "frames.jsonl").write_text("")
    assert main(["report", str(cut / "empty")]) == 1  # a run that logged no frame: an error line
    assert main(["report", str(cut / "missing.jsonl")]) == 1
    assert "holds no records" in capsys.readouterr().err


def test_a_slow_disk_never_holds_back_the_link(tmp_path) -> None:
    """The tlog is written by its own thread: a write that takes seconds (an SD card flush) held
    every send and receive for that long (2.5 s between setpoints measured, then "link lost")."""
    import threading
    import time

    from pymavlink.dialects.v20 import common as mavlink

    from companion.tlog import TlogWriter

    tlog = TlogWriter(tmp_path / "t.tlog")
    release = threading.Event()
    tlog._f = HeldFile(tlog._f, release)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    hb = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
    hb.pack(mav)
    t0 = time.monotonic()
    for _ in range(200):
        tlog.write(hb)
    assert time.monotonic() - t0 < 0.5  # queued, not written
    release.set()
    tlog.close()
    log = mavutil.mavlink_connection(str(tmp_path / "t.tlog"))
    n = 0
    while log.recv_match(type="HEARTBEAT") is not None:
        n += 1
    assert n == 200 and tlog.dropped == 0


def test_a_stalled_frame_log_never_holds_back_the_control_loop(tmp_path) -> None:
    """frames.jsonl was written on the control loop's thread: a 1 s SD-card stall in one write held
    back 15 setpoints (the streamer sent zeros mid-follow). Writes are queued now, as the tlog's."""
    import threading
    import time

    from companion.logs import JsonlLog

    frames = JsonlLog(tmp_path / "frames.jsonl")
    release = threading.Event()
    frames._f = HeldFile(frames._f, release)
    t0 = time.monotonic()
    for i in range(300):
        frames.write({"frame": i})
    assert time.monotonic() - t0 < 0.5  # queued, not written
    release.set()
    frames.close()
    assert [r["frame"] for r in read_jsonl(tmp_path / "frames.jsonl")] == list(range(300))


def test_a_video_cut_short_by_a_kill_still_plays(tmp_path) -> None:
    """The annotated MP4 had its index written only at the end: after a SIGKILL, a power cut or
    systemd's stop timeout it opened nowhere ("moov atom not found"). An AVI plays to its cut."""
    import subprocess
    import sys

    path = tmp_path / "annotated.avi"
    script = f"""
import os, time
import numpy as np
from companion.logs import VideoLog
video = VideoLog({str(path)!r}, 30.0)
for i in range(300):
    video.write(np.full((480, 640, 3), i % 256, np.uint8), {{"follow_state": "tracking"}})
    time.sleep(0.002)
time.sleep(2.0)
os._exit(0)  # no close: as a kill
"""
    subprocess.run([sys.executable, "-c", script], check=True, timeout=120)
    video = cv2.VideoCapture(str(path))
    n = 0
    while video.read()[0]:
        n += 1
    assert video.isOpened() and n >= 100, n


def test_report_skips_foreign_records_and_names_a_damaged_line(tmp_path: Path, caplog) -> None:
    """Records without a time (or not objects) were a KeyError/TypeError traceback, a damaged line
    mid-file a JSON error with no line number."""
    from companion.report import render_report

    log_file = tmp_path / "frames.jsonl"
    good = [{"t_s": 10.0 + i, "setpoint": {"vx_m_s": 1.0}, "follow_state": "tracking"} for i in range(5)]
    lines = [json.dumps(r) for r in good[:2]] + ['{"frame": 3}', "[1, 2]", '{"t_s": null}']
    lines += [json.dumps(r) for r in good[2:]]
    log_file.write_text("\n".join(lines) + "\n")
    written = render_report(log_file)
    assert [p.name for p in written] == ["setpoints.png", "tracking.png", "latency.png"]
    assert "3 records without a time skipped" in caplog.text
    log_file.write_text("\n".join([json.dumps(good[0]), '{"t_s": 1', json.dumps(good[1])]) + "\n")
    with pytest.raises(ValueError, match=r"frames.jsonl:2: not a JSON record"):
        render_report(log_file)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full (Linux)")
def test_a_video_log_on_a_full_disk_stops_instead_of_encoding_into_nothing() -> None:
    """OpenCV's writer reports no failed write: on a full disk every frame was still annotated and
    encoded (24 ms of CPU each at 720p) into nothing, with an FFmpeg warning per frame."""
    from companion.logs import VIDEO_GROWTH_CHECK_FRAMES, VideoLog

    video = VideoLog(Path("/dev/full"), 30.0)
    deadline = time.monotonic() + 20.0
    while not video._queue.failed and time.monotonic() < deadline:
        video.write(np.full((120, 160, 3), 90, np.uint8), {"follow_state": "tracking"})
        time.sleep(0.005)
    frames = video.frames
    assert video._queue.failed and frames <= 2 * VIDEO_GROWTH_CHECK_FRAMES
    video.write(np.full((120, 160, 3), 90, np.uint8), {"follow_state": "tracking"})
    video.close()
    assert video.frames == frames  # nothing encoded after it stopped


def test_annotated_frames_carry_their_number_and_time() -> None:
    """The AVI holds only the processed frames (a slower tracker plays back fast), and nothing on
    them said which log record they were."""
    from companion.logs import annotate

    blank = np.zeros((120, 320, 3), np.uint8)
    first = annotate(blank, {"frame": 1, "t_capture_s": 0.04})
    later = annotate(blank, {"frame": 212, "t_capture_s": 8.48})
    top_row = slice(0, 30)
    assert first[top_row].any() and not np.array_equal(first[top_row], later[top_row])
    assert annotate(blank, {"frame": 3}).shape == blank.shape  # no time logged: drawn without it


def test_a_benchmark_that_timed_no_frame_fails_with_strict_json(tmp_path, capsys) -> None:
    """It wrote NaN (not JSON) and exited 0 when the target was never selected."""
    out = tmp_path / "b.json"
    argv = ["benchmark", "--tracker", "oracle", "--frames", "10", "--width", "320", "--height", "240"]
    floor = ["control.follow.min_height_m=30", "control.follow.follow_height_m=40"]
    assert main([*argv, "--json", str(out), *floor]) == 1
    doc = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert doc["frames_timed"] == 0 and doc["latency_ms_p50"] is None
    assert "no frame was timed" in capsys.readouterr().err


def test_a_demo_lists_its_own_outputs_once(tmp_path) -> None:
    """Run again into the same folder without video, it listed the first run's annotated.avi and
    every plot twice."""
    import os

    from companion.demo import DemoOptions, run_demo

    stale = tmp_path / "annotated.avi"
    stale.write_bytes(b"RIFF")  # an earlier run's video
    os.utime(stale, (time.time() - 3600, time.time() - 3600))
    opts = DemoOptions(out_dir=tmp_path, duration_s=2.0, tracker="oracle", stepped=True, video=False)
    outputs = run_demo(opts)["outputs"]
    assert len(outputs) == len(set(outputs))
    assert str(stale) not in outputs
    assert {str(tmp_path / n) for n in ("frames.jsonl", "latency.png", "summary.json")} <= set(outputs)
