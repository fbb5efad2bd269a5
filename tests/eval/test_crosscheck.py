"""Cross-check against independently measured peer scores on ../shared/clips.

Protocol of the reference numbers: OpenCV 5.1, one pass, initialised with the first frame's ground
truth, the previous box kept on reported failure, every frame with a present target counted (the
first included), per-sequence curves averaged. The toolkit must land within 1 point of each.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tracker.eval.metrics import aggregate
from tracker.eval.readers import load_sequences
from tracker.eval.runner import TrackerRun, evaluate
from tracker.eval.trackers import (
    NANOTRACK_BACKBONE,
    NANOTRACK_HEAD,
    VITTRACK_MODEL,
    TrackerOptions,
    has_opencv_contrib,
    make_tracker,
)

# success AUC, precision@20, normalised precision, in percent
REFERENCE = {
    "vittrack": (70.6, 93.1, 78.5),
    "nanotrack": (64.8, 86.0, 71.6),
    "csrt": (52.6, 77.9, 61.8),
}

pytestmark = [pytest.mark.slow, pytest.mark.shared]


def _run(shared_dir: Path, names: list[str]) -> dict[str, TrackerRun]:
    peers = shared_dir / "peers"
    for f in (VITTRACK_MODEL, NANOTRACK_BACKBONE, NANOTRACK_HEAD):
        if not (peers / f).is_file():
            pytest.skip(f"peer model {peers / f} not found")
    options = TrackerOptions(peer_models_dir=peers)
    trackers = {n: make_tracker(n, options) for n in names}
    return evaluate(trackers, load_sequences(shared_dir / "clips", "clips"), show_progress=False)


def _assert_close(name: str, run: TrackerRun) -> None:
    agg = aggregate(run.scores)
    got = (100 * agg.success_auc, 100 * agg.precision_20, 100 * agg.norm_precision)
    for label, g, want in zip(("AUC", "P@20", "Pnorm"), got, REFERENCE[name]):
        assert abs(g - want) <= 1.0, f"{name} {label}: {g:.2f} vs reference {want}"


def test_vittrack_and_nanotrack_reproduce_reference_scores(shared_dir: Path) -> None:
    runs = _run(shared_dir, ["vittrack", "nanotrack"])
    assert len(runs["vittrack"].scores) == 10
    for name, run in runs.items():
        _assert_close(name, run)


def test_csrt_reproduces_reference_scores(shared_dir: Path) -> None:
    if not has_opencv_contrib():
        pytest.skip("CSRT needs opencv-contrib; its cross-check is recorded in BENCHMARKS.md")
    _assert_close("csrt", _run(shared_dir, ["csrt"])["csrt"])
