"""One-pass evaluation runs: initialise on frame 1 with the ground truth, track every later frame.

The first output row is the initial box (the raw-results convention of the UAV123 / OTB toolkits).
When a tracker returns an unusable box (not finite, no area) the previous box is kept and logged,
so every frame has a row and a broken tracker scores low instead of crashing the run.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tracker.eval.metrics import SequenceScores, score_sequence
from tracker.eval.sequences import Sequence
from tracker.eval.trackers import Tracker
from tracker.types import TrackState

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class SequenceRun:
    """Boxes and timing of one tracker on one sequence."""

    sequence: str
    boxes: np.ndarray  # (N, 4) x, y, w, h; row 0 is the initial box
    init_time_s: float
    track_time_s: float  # sum over frames 2..N of track() wall time
    lost_frames: int
    repaired_frames: int  # unusable boxes replaced by the previous one

    @property
    def fps(self) -> float:
        """Tracked frames per second of tracker time (initialisation included, decoding excluded)."""
        total = self.init_time_s + self.track_time_s
        return len(self.boxes) / total if total > 0 else math.inf


def _usable(box: tuple[float, float, float, float]) -> bool:
    return all(math.isfinite(v) for v in box) and box[2] > 0 and box[3] > 0


class _Recorder:
    """Boxes and timing of one tracker while a sequence plays."""

    def __init__(self, tracker: Tracker, seq: Sequence) -> None:
        self.tracker = tracker
        self.seq = seq
        self.boxes = np.empty((len(seq), 4), dtype=np.float64)
        self.init_time = self.track_time = 0.0
        self.lost = self.repaired = 0
        self.prev: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def step(self, i: int, frame: np.ndarray) -> None:
        if i == 0:
            init_box = (float(v) for v in self.seq.gt[0])
            self.prev = tuple(init_box)  # type: ignore[assignment]
            t0 = time.perf_counter()
            self.tracker.initialize(frame, self.prev)
            self.init_time = time.perf_counter() - t0
            self.boxes[0] = self.prev
            return
        t0 = time.perf_counter()
        result = self.tracker.track(frame)
        self.track_time += time.perf_counter() - t0
        box = result.box.as_tuple()
        if result.state is TrackState.LOST:
            self.lost += 1
        if not _usable(box):
            log.warning("%s frame %d: unusable box %s, keeping the previous one", self.seq.name, i + 1, box)
            self.repaired += 1
            box = self.prev
        self.boxes[i] = box
        self.prev = box

    def result(self) -> SequenceRun:
        seq, boxes = self.seq.name, self.boxes
        return SequenceRun(seq, boxes, self.init_time, self.track_time, self.lost, self.repaired)


def run_sequence(
    trackers: Mapping[str, Tracker], seq: Sequence, progress: tqdm | None = None
) -> dict[str, SequenceRun]:
    """Run every tracker over ``seq`` once, frame by frame, so each frame is decoded only once."""
    if not _usable(tuple(float(v) for v in seq.gt[0])):  # type: ignore[arg-type]
        raise ValueError(f"{seq.name}: the target is absent in frame 1, cannot initialise")
    recorders = {name: _Recorder(t, seq) for name, t in trackers.items()}
    for i, frame in enumerate(seq.frames):
        for rec in recorders.values():
            rec.step(i, frame)
        if progress is not None:
            progress.update(len(recorders))
    return {name: rec.result() for name, rec in recorders.items()}


def write_results(path: Path, boxes: np.ndarray) -> None:
    """Write one ``x,y,w,h`` line per frame (the UAV123 / OTB raw-results format), with enough
    digits that scoring the file gives the report's figures (two decimals flipped IoU thresholds)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{x:.4f},{y:.4f},{w:.4f},{h:.4f}\n" for x, y, w, h in boxes))


@dataclass(frozen=True, eq=False)
class TrackerRun:
    """All sequences of one tracker: runs and their scores, in sequence order."""

    tracker: str
    runs: list[SequenceRun]
    scores: list[SequenceScores]

    @property
    def fps(self) -> float:
        frames = sum(len(r.boxes) for r in self.runs)
        total = sum(r.init_time_s + r.track_time_s for r in self.runs)
        return frames / total if total > 0 else math.inf


def evaluate(
    trackers: Mapping[str, Tracker],
    sequences: Iterable[Sequence],
    results_dir: Path | None = None,
    per_tracker_dirs: bool = False,
    show_progress: bool = True,
    absent: str = "exclude",
) -> dict[str, TrackerRun]:
    """Run the trackers over each sequence, score them (``absent``: the absent-frame rule of
    :func:`score_sequence`), and write raw results when ``results_dir`` is given. ``initialize``
    starts each sequence afresh, so one tracker object serves them all."""
    seqs = list(sequences)
    runs: dict[str, list[SequenceRun]] = {name: [] for name in trackers}
    scores: dict[str, list[SequenceScores]] = {name: [] for name in trackers}
    total = sum(len(s) for s in seqs) * len(trackers)
    with tqdm(total=total, unit="frame", desc="eval", disable=not show_progress) as bar:
        for seq in seqs:
            bar.set_postfix_str(seq.name)
            results = run_sequence(trackers, seq, bar)
            for name, run in results.items():
                runs[name].append(run)
                scores[name].append(score_sequence(seq.name, run.boxes, seq.gt, absent))
                if results_dir is not None:
                    out = results_dir / name if per_tracker_dirs else results_dir
                    write_results(out / f"{seq.name}.txt", run.boxes)
    return {name: TrackerRun(name, runs[name], scores[name]) for name in trackers}
