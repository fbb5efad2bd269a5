"""The one-pass runner, the OpenCV adapter's failure handling, and the tracker registry."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tracker.eval.runner import evaluate, run_sequence, write_results
from tracker.eval.sequences import ImageFrames, Sequence, read_boxes
from tracker.eval.trackers import (
    OpenCVTracker,
    TrackerOptions,
    TrackerUnavailableError,
    has_opencv_contrib,
    make_tracker,
)
from tracker.types import Box, TrackResult, TrackState

from .test_readers import write_images


class ScriptedTracker:
    """Plays back a fixed list of boxes, one per ``track`` call."""

    def __init__(self, script: list[tuple[float, float, float, float]]) -> None:
        self.script = script
        self.init_box: tuple[float, float, float, float] | None = None
        self.i = 0

    def initialize(self, frame_rgb: np.ndarray, box_xywh: tuple[float, float, float, float]) -> None:
        self.init_box = box_xywh
        self.i = 0

    def track(self, frame_rgb: np.ndarray) -> TrackResult:
        box = self.script[self.i]
        self.i += 1
        state = TrackState.LOST if math.isnan(box[0]) else TrackState.TRACKING
        return TrackResult(Box(*box), 0.5, state, self.i)


def small_sequence(tmp_path: Path, n: int = 4) -> Sequence:
    write_images(tmp_path / "img", n)
    gt = np.array([[1 + i, 2, 8, 6] for i in range(n)], float)
    return Sequence("s", ImageFrames(sorted((tmp_path / "img").iterdir())), gt)


def test_first_row_is_the_init_box_and_bad_boxes_keep_the_previous(tmp_path: Path) -> None:
    seq = small_sequence(tmp_path)
    trk = ScriptedTracker([(2, 2, 8, 6), (math.nan, 0, 1, 1), (4, 2, 0, 6)])
    run = run_sequence({"t": trk}, seq)["t"]
    assert trk.init_box == (1.0, 2.0, 8.0, 6.0)
    np.testing.assert_array_equal(run.boxes, [[1, 2, 8, 6], [2, 2, 8, 6], [2, 2, 8, 6], [2, 2, 8, 6]])
    assert run.repaired_frames == 2 and run.lost_frames == 1
    assert run.fps > 0 and np.isfinite(run.boxes).all()


def test_target_absent_in_frame_one_is_refused(tmp_path: Path) -> None:
    seq = small_sequence(tmp_path, 2)
    seq.gt[0] = np.nan
    with pytest.raises(ValueError, match="absent in frame 1"):
        run_sequence({"t": ScriptedTracker([])}, seq)


def test_evaluate_scores_and_writes_raw_results(tmp_path: Path) -> None:
    seq = small_sequence(tmp_path / "data")
    perfect = ScriptedTracker([tuple(r) for r in seq.gt[1:]])  # type: ignore[misc]
    off = ScriptedTracker([(100, 100, 8, 6)] * 3)
    out = tmp_path / "out"
    runs = evaluate({"perfect": perfect, "off": off}, [seq], out, per_tracker_dirs=True, show_progress=False)
    assert runs["perfect"].scores[0].success_auc == pytest.approx(20 / 21)
    # off: only the init frame matches
    assert runs["off"].scores[0].precision_20 == pytest.approx(1 / 4)
    lines = (out / "off" / "s.txt").read_text().splitlines()
    assert lines[0] == "1.0000,2.0000,8.0000,6.0000" and len(lines) == 4
    np.testing.assert_array_equal(read_boxes(out / "perfect" / "s.txt"), seq.gt)


def test_write_results_format(tmp_path: Path) -> None:
    write_results(tmp_path / "x" / "a.txt", np.array([[1.23456, 2, 3, 4.5]]))
    assert (tmp_path / "x" / "a.txt").read_text() == "1.2346,2.0000,3.0000,4.5000\n"


class FailingCV:
    """An OpenCV-style tracker that finds the target once, then reports failure."""

    def __init__(self) -> None:
        self.calls = 0
        self.init_rect: tuple[int, int, int, int] | None = None
        self.init_shape: tuple[int, ...] | None = None

    def init(self, image: np.ndarray, rect: tuple[int, int, int, int]) -> None:
        self.init_rect = rect
        self.init_shape = image.shape

    def update(self, image: np.ndarray) -> tuple[bool, tuple[int, int, int, int]]:
        self.calls += 1
        return (True, (5, 5, 4, 4)) if self.calls == 1 else (False, (0, 0, 0, 0))


def test_opencv_adapter_keeps_previous_box_on_failure() -> None:
    impl = FailingCV()
    trk = OpenCVTracker(lambda: impl, has_score=False)
    frame = np.zeros((24, 32, 3), np.uint8)
    trk.initialize(frame, (1.4, 2.6, 8.0, 6.0))
    assert impl.init_rect == (1, 3, 8, 6)  # rounded to OpenCV's integer rect
    r1, r2 = trk.track(frame), trk.track(frame)
    assert r1.state is TrackState.TRACKING and r1.box == Box(5, 5, 4, 4) and r1.confidence == 1.0
    assert r2.state is TrackState.LOST and r2.box == Box(5, 5, 4, 4) and r2.confidence == 0.0
    assert r2.frame_index == 2
    with pytest.raises(ValueError, match="outside"):
        trk.initialize(frame, (100, 100, 5, 5))
    with pytest.raises(ValueError, match="finite"):
        trk.initialize(frame, (math.nan, 1, 5, 5))


def test_opencv_mil_tracks_a_moving_square(tmp_path: Path) -> None:
    trk = make_tracker("mil", TrackerOptions())
    # a textured square on a noisy background: MIL samples with a process-wide RNG that no seed
    # controls, and on a flat square its box had drifted 25 px when other tests ran first
    background = np.random.default_rng(0).integers(0, 60, (120, 160, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:30, 0:30]
    check = np.where((yy // 6 + xx // 6) % 2 == 0, 250, 120).astype(np.uint8)
    square = np.stack([check, check // 2, 255 - check], axis=-1)
    frames = []
    for i in range(6):
        f = background.copy()
        f[40:70, 40 + 3 * i : 70 + 3 * i] = square
        frames.append(f)
    trk.initialize(frames[0], (40, 40, 30, 30))
    results = [trk.track(f) for f in frames[1:]]
    assert all(np.isfinite(r.box.as_tuple()).all() for r in results)
    assert abs(results[-1].box.x - 55) < 10


def test_registry_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown tracker"):
        make_tracker("nope", TrackerOptions())
    with pytest.raises(TrackerUnavailableError, match="--peer-models"):
        make_tracker("vittrack", TrackerOptions())
    with pytest.raises(TrackerUnavailableError, match="not found"):
        make_tracker("nanotrack", TrackerOptions(peer_models_dir=tmp_path))
    if not has_opencv_contrib():
        with pytest.raises(TrackerUnavailableError, match="opencv-contrib"):
            make_tracker("csrt", TrackerOptions())


def test_tsiamtpn_entry_builds_the_runtime_tracker(tmp_path: Path) -> None:
    """The registry's T-SiamTPN entry with the model-free pixel backend (no weights needed)."""
    trk = make_tracker("tsiamtpn", TrackerOptions(backend="pixel"))
    seq = small_sequence(tmp_path, 3)
    run = run_sequence({"tsiamtpn": trk}, seq)["tsiamtpn"]
    assert run.boxes.shape == (3, 4) and np.isfinite(run.boxes).all()


def test_tsiamtpn_entries_pick_their_presets() -> None:
    opts = TrackerOptions(backend="pixel", preset="dtb70")
    assert make_tracker("tsiamtpn", opts).config.name == "dtb70"  # type: ignore[attr-defined]
    assert make_tracker("tsiamtpn", TrackerOptions(backend="pixel")).config.name == "default"  # type: ignore[attr-defined]
    # the baseline always runs the SiamTPN preset (no smoothing, correction or update)
    base = make_tracker("siamtpn", opts).config  # type: ignore[attr-defined]
    assert base.name == "siamtpn" and not base.smoothing.enabled and not base.update.enabled
