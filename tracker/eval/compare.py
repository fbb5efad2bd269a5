"""Paired comparison of two evaluation runs on the same sequences (``tsiamtpn compare``).

Ten clips or four held-out sequences are few: one drift moves a mean by several points. The
difference of two runs is taken per sequence and resampled over sequences (a paired bootstrap),
so the interval says how much of a lead the spread of the sequences allows. TRE segments
(``<name>@<first frame>``) of one sequence are resampled together: they share the target, and
their scores are not independent.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tracker.eval.sequences import segment_sequence

METRICS = ("success_auc", "precision_20", "norm_precision")


@dataclass(frozen=True)
class PairedDifference:
    """``mean_a`` − ``mean_b`` = ``difference`` (percent points of ``metric``, pooled like the
    evaluation: a mean over segments) with its bootstrap interval ``[low, high]`` at
    ``confidence``; ``per_sequence`` the mean difference of each sequence's segments."""

    metric: str
    mean_a: float
    mean_b: float
    difference: float
    low: float
    high: float
    confidence: float
    per_sequence: dict[str, float]

    @property
    def wins(self) -> int:
        return sum(d > 0 for d in self.per_sequence.values())

    @property
    def losses(self) -> int:
        return sum(d < 0 for d in self.per_sequence.values())


def read_sequence_scores(path: Path, tracker: str | None = None) -> dict[str, dict[str, float]]:
    """Per-sequence (or per-segment) scores of one tracker in a ``tsiamtpn eval --json`` file;
    ``tracker`` may be left out when the file holds one."""
    doc: Any = json.loads(Path(path).read_text())
    results = doc.get("results") if isinstance(doc, dict) else None
    if not isinstance(results, dict) or not results:
        raise ValueError(f"{path}: not a tsiamtpn eval --json report (no 'results')")
    if tracker is None:
        if len(results) > 1:
            raise ValueError(f"{path} holds several trackers ({', '.join(results)}): name one")
        tracker = next(iter(results))
    if tracker not in results:
        raise ValueError(f"{path}: no tracker {tracker!r} (has {', '.join(results)})")
    seqs = results[tracker].get("sequences")
    if not isinstance(seqs, dict) or not seqs:
        raise ValueError(f"{path}: tracker {tracker!r} has no sequences")
    return seqs


def read_absent_rule(path: Path) -> str:
    """The absent-frame rule a ``tsiamtpn eval --json`` report was scored under (reports written
    before the rule was recorded used ``exclude``)."""
    doc: Any = json.loads(Path(path).read_text())
    return str(doc.get("absent_frames", "exclude")) if isinstance(doc, dict) else "exclude"


def check_comparable(
    path_a: Path, path_b: Path, a: dict[str, dict[str, float]], b: dict[str, dict[str, float]]
) -> None:
    """Refuse two reports whose scores do not measure the same thing: another absent-frame rule,
    dataset layout or TRE split, or a sequence of the same name with another frame count (UAV123
    and UAV123@10fps share their names)."""
    docs = [json.loads(Path(p).read_text()) for p in (path_a, path_b)]
    rules = {read_absent_rule(p) for p in (path_a, path_b)}
    if len(rules) > 1:
        raise ValueError(f"the runs score absent-target frames differently ({' and '.join(sorted(rules))})")
    # reports written before these were recorded: the layout unknown, one pass
    for key, what, default in (("format", "dataset layouts", None), ("tre_segments", "TRE splits", 1)):
        values = [d.get(key, default) for d in docs]
        if values[0] != values[1]:
            raise ValueError(f"the runs have different {what} ({values[0]} and {values[1]})")
    frames = [n for n in sorted(set(a) & set(b)) if a[n].get("frames") != b[n].get("frames")]
    if frames:
        n = frames[0]
        raise ValueError(
            f"sequence {n} has {a[n].get('frames')} frames in one run and {b[n].get('frames')} in the "
            f"other ({len(frames)} such): not the same data"
        )


def paired_difference(
    a: dict[str, dict[str, float]],
    b: dict[str, dict[str, float]],
    metric: str = "success_auc",
    resamples: int = 10000,
    confidence: float = 0.95,
    seed: int = 0,
) -> PairedDifference:
    """A − B on ``metric`` over their common segments, which must be the same set."""
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    if not 0.0 < confidence < 1.0 or resamples < 1:
        raise ValueError("confidence must lie in (0, 1) and resamples be ≥ 1")
    if set(a) != set(b):
        only = sorted(set(a) ^ set(b))
        raise ValueError(f"the runs cover different sequences (in one only: {', '.join(only[:8])})")
    groups: dict[str, list[float]] = defaultdict(list)
    for name in sorted(a):
        va, vb = float(a[name][metric]), float(b[name][metric])
        if not (np.isfinite(va) and np.isfinite(vb)):
            raise ValueError(f"{name}: {metric} is not finite")
        groups[segment_sequence(name)].append(va - vb)
    names = sorted(groups)
    sums = np.array([sum(groups[n]) for n in names])
    counts = np.array([len(groups[n]) for n in names], dtype=np.float64)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(names), size=(resamples, len(names)))
    boot = sums[picks].sum(axis=1) / counts[picks].sum(axis=1)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(boot, [tail, 1.0 - tail])
    return PairedDifference(
        metric=metric,
        mean_a=float(np.mean([a[n][metric] for n in a])),
        mean_b=float(np.mean([b[n][metric] for n in b])),
        difference=float(sums.sum() / counts.sum()),
        low=float(low),
        high=float(high),
        confidence=confidence,
        per_sequence={n: float(np.mean(groups[n])) for n in names},
    )
