"""The self-match probe, on synthetic scenes with the model-free pixel backend."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.eval.test_cli import make_dataset, parse
from tests.runtime.scene import Scene
from tracker.eval.cli import add_probe_arguments, run_probe
from tracker.eval.probe import SelfMatch, self_match, summary_rows
from tracker.eval.sequences import Sequence
from tracker.runtime.config import load_tracker_config
from tracker.runtime.pixel_backend import PixelCorrelationBackend

CONFIG = load_tracker_config("follow-wide")  # 5× search crops at 320 px, templates 1.5× at 80


def scene_sequence(n: int = 40, gt_shift: float = 0.0, absent: tuple[int, ...] = ()) -> Sequence:
    """A textured square drifting right; ``gt_shift`` moves the ground truth off it except on every
    10th frame (where the probe cuts its templates)."""
    scene = Scene(width=320, height=240, size_px=24, path=lambda i: (60.0 + 2.0 * i, 100.0), seed=3)
    frames = [scene.frame(i) for i in range(n)]
    gt = np.array([scene.box(i) for i in range(n)])
    gt[np.arange(n) % 10 != 0, 0] += gt_shift
    gt[list(absent)] = np.nan
    return Sequence("square", frames, gt)  # type: ignore[arg-type]


def backend() -> PixelCorrelationBackend:
    return PixelCorrelationBackend(template_factor=1.5, search_factor=5.0)


def test_a_matching_backend_scores_its_own_frame_and_near_frames_high() -> None:
    result = self_match(backend(), CONFIG, scene_sequence(), every=10, gaps=(0, 3))
    assert len(result.scores[0]) == 4 and len(result.scores[3]) == 4  # templates at 0, 10, 20, 30
    assert result.scores[0].min() > 0.95
    assert result.scores[3].min() > 0.8
    assert (result.off[0] < result.scores[0]).all()  # the background matches less well


def test_a_box_off_the_target_scores_low() -> None:
    # Templates on the square, searches around a box 60 px right of it (2.5 sides): the square
    # sits at the crop's edge, outside the box the probe reads.
    result = self_match(backend(), CONFIG, scene_sequence(gt_shift=60.0), every=10, gaps=(0, 3))
    assert result.scores[3].max() < 0.6
    assert result.scores[0].min() > 0.95  # template frames are unshifted


def test_absent_frames_are_skipped() -> None:
    result = self_match(backend(), CONFIG, scene_sequence(absent=(10, 23)), every=10, gaps=(0, 3))
    # Frame 10 gives no template (so neither pair from it); frame 23 = 20 + 3 is no search.
    assert len(result.scores[0]) == 3 and len(result.scores[3]) == 2


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="every"):
        self_match(backend(), CONFIG, scene_sequence(), every=0)
    with pytest.raises(ValueError, match="gaps"):
        self_match(backend(), CONFIG, scene_sequence(), gaps=(-1,))


def test_summary_rows_per_sequence_and_overall() -> None:
    a = SelfMatch(
        "a", {0: np.array([0.9, 0.2]), 3: np.array([0.6])}, {0: np.array([0.5, 0.4]), 3: np.array([0.1])}
    )
    b = SelfMatch(
        "b", {0: np.array([0.7, 0.8]), 3: np.zeros(0)}, {0: np.array([0.1, np.nan]), 3: np.zeros(0)}
    )
    rows = {r["sequence"]: r for r in summary_rows([a, b])}
    assert rows["a"]["gap0_mean"] == pytest.approx(0.55) and rows["a"]["gap0_above"] == pytest.approx(0.5)
    assert rows["a"]["gap0_off_mean"] == pytest.approx(0.45) and rows["a"]["gap0_wins"] == pytest.approx(0.5)
    assert rows["b"]["gap0_off_mean"] == pytest.approx(0.1)  # a crop with no point away from the box
    assert rows["b"]["gap0_wins"] == pytest.approx(1.0)  # ... is not counted as a loss
    assert rows["all"]["gap0_mean"] == pytest.approx(0.65) and rows["all"]["gap0_above"] == pytest.approx(
        0.75
    )
    assert rows["all"]["gap3_count"] == 1 and np.isnan(rows["b"]["gap3_mean"])  # type: ignore[arg-type]


def test_probe_command_prints_and_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_dataset(tmp_path / "clips")
    report = tmp_path / "probe.json"
    args = parse(
        add_probe_arguments,
        [
            "--root",
            str(tmp_path / "clips"),
            "--backend",
            "pixel",
            "--every",
            "2",
            "--gaps",
            "0,1",
            "--json",
            str(report),
        ],
    )
    assert run_probe(args) == 0
    out = capsys.readouterr().out
    assert "gap 0: on" in out and "slow" in out and "fast" in out and "all" in out
    doc = json.loads(report.read_text())
    rows = {r["sequence"]: r for r in doc["rows"]}
    # frames 0, 2, 4, 6 give templates (3 is absent: no pair ends there); the square matches itself
    assert rows["slow"]["gap0_count"] == 4 and rows["slow"]["gap0_mean"] > 0.9
