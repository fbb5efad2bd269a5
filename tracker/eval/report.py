"""Tables and JSON reports of evaluation runs. Scores are reported in percent."""

from __future__ import annotations

import datetime as dt
import json
import math
import platform
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tracker.eval.bench import FRAME_H, FRAME_W, BenchResult
from tracker.eval.metrics import AggregateScores, SequenceScores, aggregate, per_attribute
from tracker.eval.runner import TrackerRun
from tracker.eval.sequences import segment_sequence

ABSENT_WORDING = {
    "exclude": "absent-target frames excluded",
    "pysot": "absent-target frames counted as pysot does (a miss in success, a hit in precision)",
    "miss": "absent-target frames counted as misses in every metric (pytracking's LaSOT rule)",
}


def _pct(x: float) -> float:
    return round(100.0 * x, 4)


def _summary(a: AggregateScores | SequenceScores) -> dict[str, float]:
    return {
        "success_auc": _pct(a.success_auc),
        "precision_20": _pct(a.precision_20),
        "norm_precision": _pct(a.norm_precision),
    }


def machine_name() -> str:
    """CPU model name (``lscpu``'s "Model name") or the platform string when unknown."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def tracker_report(run: TrackerRun, attributes: Mapping[str, Sequence[str]]) -> dict[str, Any]:
    """``overall`` (mean of per-sequence curves, fps over all frames), ``sequences`` and
    ``attributes`` (per-attribute means, only when attributes are known)."""
    overall = aggregate(run.scores)
    names = [s.name for s in run.scores]
    biases = [abs(s.size_bias) for s in run.scores if not math.isnan(s.size_bias)]
    seqs = {}
    for r, s in zip(run.runs, run.scores):
        seqs[s.name] = {
            **_summary(s),
            "mean_iou": round(s.mean_iou, 4),
            "size_bias": None if math.isnan(s.size_bias) else round(s.size_bias, 4),
            "frames": len(r.boxes),
            "frames_counted": s.frames_counted,
            "lost_frames": r.lost_frames,
            "fps": round(r.fps, 2),
        }
    report: dict[str, Any] = {
        "overall": {
            **_summary(overall),
            "fps": round(run.fps, 2),
            "mean_abs_size_bias": round(sum(biases) / len(biases), 4) if biases else None,
            "sequences": _distinct_sequences(names),
            "segments": overall.sequences,
            "frames_counted": overall.frames_counted,
        },
        "sequences": seqs,
    }
    by_attr = per_attribute(run.scores, attributes)
    if by_attr:
        report["attributes"] = {
            code: {
                **_summary(a),
                "sequences": _distinct_sequences(n for n in names if code in attributes.get(n, ())),
                "segments": a.sequences,
            }
            for code, a in by_attr.items()
        }
    return report


def _distinct_sequences(names: Iterable[str]) -> int:
    """How many sequences ``names`` cover, TRE segments of one sequence counted once."""
    return len({segment_sequence(n) for n in names})


def eval_report(
    runs: Mapping[str, TrackerRun],
    attributes: Mapping[str, Sequence[str]],
    dataset: str,
    fmt: str,
    tre_segments: int = 1,
    absent: str = "exclude",
    settings: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``--json`` document: one entry per tracker under ``results``; the first tracker's
    ``overall`` and ``sequences`` are repeated at top level. With ``tre_segments`` > 1 the
    sequences are TRE segments (``<name>@<first frame>``). ``absent`` names the absent-frame rule
    the scores were computed with (tracker.eval.metrics); ``settings`` what the trackers ran with
    (backend, threads, preset, weights and their SHA-256)."""
    results = {name: tracker_report(run, attributes) for name, run in runs.items()}
    first = next(iter(results.values()))
    return {
        "dataset": dataset,
        "format": fmt,
        "date_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine_name(),
        "units": "scores in percent; fps = frames per second of tracker time (decoding excluded)",
        "pooling": f"mean over sequences of per-sequence curves; {ABSENT_WORDING[absent]}",
        "absent_frames": absent,
        "tre_segments": tre_segments,
        "settings": dict(settings or {}),
        "trackers": list(results),
        "overall": first["overall"],
        "sequences": first["sequences"],
        "results": results,
    }


def bench_report(results: Mapping[str, BenchResult], backend: str, threads: int) -> dict[str, Any]:
    """The ``bench --json`` document; ``results[<tracker>].fps`` = 1000 / mean track latency."""
    return {
        "date_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine_name(),
        "input": f"{FRAME_W}x{FRAME_H}",
        "backend": backend,
        "threads": threads,
        "units": "ms; fps from the mean track() latency; init = initialize() with template encoding",
        "results": {
            name: {
                "fps": round(r.fps, 2),
                "track_ms_p50": round(r.track_ms_p50, 3),
                "track_ms_p95": round(r.track_ms_p95, 3),
                "track_ms_mean": round(r.track_ms_mean, 3),
                "init_ms_p50": round(r.init_ms_p50, 3),
                "init_ms_p95": round(r.init_ms_p95, 3),
                "frames": r.frames,
                "inits": r.inits,
            }
            for name, r in results.items()
        },
    }


def write_json(path: Path, doc: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n")


def format_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A plain fixed-width text table."""
    cells = [[str(h) for h in headers]] + [
        [f"{c:.1f}" if isinstance(c, float) else str(c) for c in r] for r in rows
    ]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    lines = [
        "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths)))
        for row in cells
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def eval_tables(doc: Mapping[str, Any]) -> str:
    """Overall table (one row per tracker), then per-sequence success AUC, then per-attribute AUC."""
    results = doc["results"]
    names = list(results)
    out = [
        format_table(
            ["tracker", "AUC", "P@20", "Pnorm", "FPS"],
            [
                [
                    n,
                    r["overall"]["success_auc"],
                    r["overall"]["precision_20"],
                    r["overall"]["norm_precision"],
                    r["overall"]["fps"],
                ]
                for n, r in results.items()
            ],
        )
    ]
    seq_names = list(results[names[0]]["sequences"])
    out.append(
        format_table(
            ["sequence (AUC / P@20)", *names],
            [
                [s]
                + [
                    f"{results[n]['sequences'][s]['success_auc']:.1f} / "
                    f"{results[n]['sequences'][s]['precision_20']:.1f}"
                    for n in names
                ]
                for s in seq_names
            ],
        )
    )
    if "attributes" in results[names[0]]:
        codes = list(results[names[0]]["attributes"])
        out.append(
            format_table(
                ["attribute (AUC / P@20)", "seqs", *names],
                [
                    [c, results[names[0]]["attributes"][c]["sequences"]]
                    + [
                        f"{results[n]['attributes'][c]['success_auc']:.1f} / "
                        f"{results[n]['attributes'][c]['precision_20']:.1f}"
                        for n in names
                    ]
                    for c in codes
                ],
            )
        )
    return "\n\n".join(out)
