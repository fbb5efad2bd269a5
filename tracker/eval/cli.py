"""``tsiamtpn eval`` and ``tsiamtpn bench``: argument sets and entry points for ``tracker.cli``.

Both take several trackers in one run: ``--tracker a b``, ``--tracker a --tracker b`` or ``--tracker a,b``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

import cv2
from tqdm import tqdm

from tracker.eval.bench import FRAME_H, FRAME_W, bench
from tracker.eval.compare import METRICS, check_comparable, paired_difference, read_sequence_scores
from tracker.eval.metrics import ABSENT_RULES, aggregate, present_mask
from tracker.eval.plots import save_plots
from tracker.eval.readers import FORMATS, detect_format, load_sequences, read_attributes
from tracker.eval.report import bench_report, eval_report, eval_tables, format_table, machine_name, write_json
from tracker.eval.runner import evaluate
from tracker.eval.sequences import Sequence, temporal_segments
from tracker.eval.trackers import (
    FORMAT_PRESETS,
    TRACKERS,
    Tracker,
    TrackerOptions,
    TrackerUnavailableError,
    make_tracker,
)
from tracker.runtime.backend import resolved_backend_name

log = logging.getLogger(__name__)


def _tracker_names(values: list[str] | None) -> list[str]:
    names = [n.strip() for v in values or ["tsiamtpn"] for n in v.split(",") if n.strip()]
    if not names:
        raise ValueError(f"--tracker names no tracker; choose from {', '.join(TRACKERS)}")
    unknown = [n for n in names if n not in TRACKERS]
    if unknown:
        raise ValueError(f"unknown tracker(s) {', '.join(unknown)}; choose from {', '.join(TRACKERS)}")
    return list(dict.fromkeys(names))  # keep order, drop repeats


def _tracker_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--tracker",
        action="extend",
        nargs="+",
        metavar="NAME",
        help=f"tracker(s) to run, several allowed: {', '.join(TRACKERS)} (default tsiamtpn)",
    )
    p.add_argument(
        "--peer-models", type=Path, default=None, metavar="DIR", help="folder of the peer ONNX models"
    )
    p.add_argument("--backend", default="auto", help="T-SiamTPN inference backend (default auto)")
    p.add_argument("--threads", type=int, default=1, help="threads per tracker (OpenCV and T-SiamTPN)")
    p.add_argument("--preset", default=None, help="T-SiamTPN tracker preset (default: the dataset's own)")
    p.add_argument("--weights", type=Path, default=None, help="T-SiamTPN safetensors (default: shipped)")
    p.add_argument("--siamtpn-weights", type=Path, default=None, help="SiamTPN baseline safetensors")


def _build_trackers(args: argparse.Namespace, preset: str | None) -> dict[str, Tracker]:
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    cv2.setNumThreads(args.threads)
    options = TrackerOptions(
        peer_models_dir=args.peer_models,
        backend=args.backend,
        threads=args.threads,
        preset=args.preset or preset,
        weights=args.weights,
        siamtpn_weights=args.siamtpn_weights,
    )
    return {name: make_tracker(name, options) for name in _tracker_names(args.tracker)}


def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``tsiamtpn eval``."""
    p.add_argument("--root", type=Path, required=True, metavar="DIR", help="dataset folder")
    p.add_argument("--format", default="auto", choices=FORMATS, help="dataset layout (default: detect)")
    p.add_argument("--sequence", action="append", metavar="NAME", help="evaluate only these sequences")
    p.add_argument(
        "--attributes",
        type=Path,
        default=None,
        metavar="FILE",
        help='JSON {"seq": ["SV", ...]} of attribute codes, for layouts that ship none (OTB, DTB70, LaSOT)',
    )
    p.add_argument(
        "--results-dir",
        type=Path,
        default=Path("eval-out"),
        metavar="OUT",
        help="raw results OUT/<seq>.txt (OUT/<tracker>/<seq>.txt for several trackers) and plots",
    )
    p.add_argument(
        "--json", type=Path, default=None, metavar="FILE", help="JSON report (default OUT/eval.json)"
    )
    p.add_argument(
        "--tre",
        type=int,
        default=1,
        metavar="K",
        help="temporal robustness, after OTB's TRE: run each sequence from K evenly spaced start frames "
        "and average over all segments, each weighing the same (default 1: one pass from frame 1). "
        "Not OTB's own figures: starts leaving under 20 frames are dropped, and OTB pools a sequence's "
        "segments frame by frame; compare TRE rows with each other only",
    )
    p.add_argument(
        "--absent-frames",
        default="exclude",
        choices=ABSENT_RULES,
        help="frames where the target is absent: exclude them from every metric (default, GOT-10k's "
        "rule), count them as pysot does for UAV123/OTB/DTB70 (a miss in success, a hit in precision), "
        "or as misses in every metric (miss: pytracking's LaSOT rule)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _tracker_arguments(p)


def _selection(args: argparse.Namespace) -> tuple[str, list[str] | None]:
    """The dataset layout (``--format``, detected when auto) and the ``--sequence`` names (None: all)."""
    fmt = detect_format(args.root) if args.format == "auto" else args.format
    names = [n for v in args.sequence for n in v.split(",")] if args.sequence else None
    return fmt, names


def _check_json_path(path: Path | None) -> None:
    """Fail before the run, not after it, on a --json that names a folder."""
    if path is not None and path.is_dir():
        raise ValueError(f"--json {path} is a folder; name a file")


def _one_pass(seq: Sequence) -> Sequence:
    """``seq`` from frame 1, or from the target's first frame in view where it is absent there."""
    if present_mask(seq.gt[:1])[0]:
        return seq
    later = temporal_segments(seq, 1)
    if not later:
        raise ValueError(f"{seq.name}: the target is never in view")
    log.warning("%s: the target is absent in frame 1; evaluated as %s", seq.name, later[0].name)
    return later[0]


def _weights_record(path: Path | None) -> dict[str, str] | None:
    """Path and SHA-256 of a weights file (``None``: the shipped default); ``None`` for none."""
    from tracker.model.weights import default_model_path, sha256_of

    chosen = path if path is not None else default_model_path()
    return None if chosen is None else {"path": str(chosen), "sha256": sha256_of(chosen)}


def _run_settings(args: argparse.Namespace, names: list[str], preset: str | None) -> dict[str, Any]:
    """What the trackers ran with, so that two reports can be told apart."""
    # the backend that ran: "auto" read the same for an int8 run and a torch one
    settings: dict[str, Any] = {"backend": resolved_backend_name(args.backend), "threads": args.threads}
    if "tsiamtpn" in names:
        settings["preset"] = args.preset or preset or "default"
        settings["weights"] = None if args.backend == "pixel" else _weights_record(args.weights)
    if "siamtpn" in names and args.siamtpn_weights is not None:
        settings["siamtpn_weights"] = _weights_record(args.siamtpn_weights)
    if args.peer_models is not None:
        settings["peer_models"] = str(args.peer_models)
    return settings


def _warn_of_other_results(out: Path, trackers: list[str], names: list[str]) -> None:
    """Results files an earlier run left in ``out`` that this run will not rewrite: they stay, but
    they are not part of this run's report (nothing here reads them back)."""
    folders = [out / t for t in trackers] if len(trackers) > 1 else [out]
    ours = {f"{n}.txt" for n in names}
    others = sorted(
        str(p.relative_to(out)) for f in folders if f.is_dir() for p in f.glob("*.txt") if p.name not in ours
    )
    if others:
        log.warning(
            "%s holds %d results file(s) of another run (%s%s); they are not part of this report",
            out,
            len(others),
            ", ".join(others[:4]),
            ", …" if len(others) > 4 else "",
        )


def run_eval(args: argparse.Namespace) -> int:
    """Run ``tsiamtpn eval``; returns the exit status."""
    _check_json_path(args.json)
    fmt, names = _selection(args)
    if args.tre < 1:
        raise ValueError(f"--tre must be >= 1, got {args.tre}")
    sequences = load_sequences(args.root, fmt, names)
    attributes = {s.name: s.attributes for s in sequences if s.attributes}
    if args.attributes is not None:  # read before the long run, so a bad file fails fast
        attributes.update(read_attributes(args.attributes))
    if args.tre > 1:
        segments = [(s.name, seg) for s in sequences for seg in temporal_segments(s, args.tre)]
    else:
        # one pass from frame 1, or, where the target is absent there, from its first frame in
        # view (before: an error after every earlier sequence had run, and no report)
        segments = [(s.name, _one_pass(s)) for s in sequences]
    attributes = {seg.name: attributes[base] for base, seg in segments if base in attributes}
    sequences = [seg for _, seg in segments]
    try:
        trackers = _build_trackers(args, FORMAT_PRESETS.get(fmt))
    except TrackerUnavailableError as exc:
        print(f"tsiamtpn eval: error: {exc}", file=sys.stderr)
        return 2
    out: Path = args.results_dir
    _warn_of_other_results(out, list(trackers), [seq.name for seq in sequences])
    runs = evaluate(
        trackers,
        sequences,
        out,
        per_tracker_dirs=len(trackers) > 1,
        show_progress=not args.no_progress,
        absent=args.absent_frames,
    )
    doc = eval_report(
        runs,
        attributes,
        dataset=str(args.root),
        fmt=fmt,
        tre_segments=args.tre,
        absent=args.absent_frames,
        settings=_run_settings(args, list(trackers), FORMAT_PRESETS.get(fmt)),
    )
    json_path: Path = args.json or out / "eval.json"
    write_json(json_path, doc)
    plots = save_plots(
        {n: aggregate(r.scores) for n, r in runs.items()}, out, title=f"{args.root.name} ({fmt})"
    )
    print(eval_tables(doc))
    print(f"\nscores: {doc['pooling']}")
    print(f"raw results in {out}/, report {json_path}, plots {', '.join(str(p) for p in plots)}")
    return 0


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``tsiamtpn bench``."""
    p.add_argument("--frames", type=int, default=200, help="timed track() calls per tracker")
    p.add_argument("--warmup", type=int, default=20, help="untimed track() calls first")
    p.add_argument("--inits", type=int, default=10, help="timed initialize() calls (template encoding)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="JSON report")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _tracker_arguments(p)


def run_bench(args: argparse.Namespace) -> int:
    """Run ``tsiamtpn bench``; returns the exit status."""
    _check_json_path(args.json)
    try:
        trackers = _build_trackers(args, None)
    except TrackerUnavailableError as exc:
        print(f"tsiamtpn bench: error: {exc}", file=sys.stderr)
        return 2
    results = bench(trackers, args.frames, args.warmup, args.inits, show_progress=not args.no_progress)
    rows = [
        [n, r.track_ms_p50, r.track_ms_p95, r.fps, r.init_ms_p50, r.init_ms_p95] for n, r in results.items()
    ]
    print(f"input {FRAME_W}x{FRAME_H}, {args.threads} thread(s), {machine_name()}")
    print(format_table(["tracker", "p50 ms", "p95 ms", "FPS", "init p50 ms", "init p95 ms"], rows))
    if args.json is not None:
        write_json(args.json, bench_report(results, resolved_backend_name(args.backend), args.threads))
    return 0


def add_probe_arguments(p: argparse.ArgumentParser) -> None:
    """``tsiamtpn probe``: the self-match probe (tracker.eval.probe) on a dataset folder."""
    p.add_argument("--root", type=Path, required=True, metavar="DIR", help="dataset folder")
    p.add_argument("--format", default="auto", choices=FORMATS, help="dataset layout (default: detect)")
    p.add_argument("--sequence", action="append", metavar="NAME", help="probe only these sequences")
    p.add_argument("--weights", type=Path, default=None, help="T-SiamTPN safetensors (default: shipped)")
    p.add_argument(
        "--preset", default="follow-wide", help="tracker preset for crops and sizes (default follow-wide)"
    )
    p.add_argument("--backend", default="torch", help="inference backend (default torch, fp32)")
    p.add_argument("--every", type=int, default=15, help="a template every N frames (default 15)")
    p.add_argument("--gaps", default="0,3,10", help="frames from template to search (default 0,3,10)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="JSON report")


def run_probe(args: argparse.Namespace) -> int:
    """Run ``tsiamtpn probe``; prints per sequence the mean score and the share above 0.5 per gap."""
    _check_json_path(args.json)
    from tracker.eval.probe import self_match, summary_rows
    from tracker.runtime.factory import build_tracker

    gaps = [int(g) for g in args.gaps.split(",") if g.strip()]
    fmt, names = _selection(args)
    tracker = build_tracker(args.preset, backend=args.backend, weights=args.weights)
    results = [
        self_match(tracker.backend, tracker.config, seq, every=args.every, gaps=gaps)
        for seq in tqdm(load_sequences(args.root, fmt, names), desc="probe", unit="seq")
    ]
    rows = summary_rows(results)
    header = ["sequence", *(f"gap {g}: on / >0.5 / off / on>off (n)" for g in gaps)]
    print(" | ".join(header))
    for row in rows:
        cells = [
            f"{row[f'gap{g}_mean']:.3f} / {row[f'gap{g}_above']:.2f} / {row[f'gap{g}_off_mean']:.3f} / "
            f"{row[f'gap{g}_wins']:.2f} ({row[f'gap{g}_count']})"
            for g in gaps
        ]
        print(" | ".join([str(row["sequence"]), *cells]))
    if args.json is not None:
        write_json(args.json, {"root": str(args.root), "preset": args.preset, "gaps": gaps, "rows": rows})
    return 0


def _run_file(value: str) -> tuple[Path, str | None]:
    """``FILE`` or ``FILE:TRACKER`` (the tracker inside a report holding several)."""
    path, sep, tracker = value.rpartition(":")
    if sep and path and not Path(value).exists():
        return Path(path), tracker
    return Path(value), None


def add_compare_arguments(p: argparse.ArgumentParser) -> None:
    """``tsiamtpn compare``: a paired bootstrap of two ``eval --json`` reports (tracker.eval.compare)."""
    p.add_argument("a", metavar="A.json[:TRACKER]", help="the run to judge")
    p.add_argument("b", metavar="B.json[:TRACKER]", help="the run it is compared with")
    p.add_argument(
        "--metric", action="append", choices=METRICS, help="metric(s) to compare (default: all three)"
    )
    p.add_argument("--resamples", type=int, default=10000, help="bootstrap resamples (default 10000)")
    p.add_argument("--confidence", type=float, default=0.95, help="interval level (default 0.95)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")


def run_compare(args: argparse.Namespace) -> int:
    """Run ``tsiamtpn compare``; prints per-sequence differences and A − B with its interval."""
    a = read_sequence_scores(*_run_file(args.a))
    b = read_sequence_scores(*_run_file(args.b))
    check_comparable(_run_file(args.a)[0], _run_file(args.b)[0], a, b)
    results = [
        paired_difference(a, b, m, resamples=args.resamples, confidence=args.confidence, seed=args.seed)
        for m in args.metric or METRICS
    ]
    names = list(results[0].per_sequence)
    print(" | ".join(["sequence", *(f"Δ {r.metric}" for r in results)]))
    for n in names:
        print(" | ".join([n, *(f"{r.per_sequence[n]:+.1f}" for r in results)]))
    for r in results:
        print(
            f"{r.metric}: A {r.mean_a:.1f} − B {r.mean_b:.1f} = {r.difference:+.1f} "
            f"({r.confidence:.0%} interval {r.low:+.1f} … {r.high:+.1f}, {len(names)} sequences "
            f"resampled; A ahead on {r.wins}, behind on {r.losses})"
        )
    return 0
