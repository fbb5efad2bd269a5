"""Per-frame latency of the inference backends: the network call alone and a whole ``track``.

``python -m tracker.runtime.latency --backends torch,onnx-int8 --threads 1,2`` builds every
(backend, threads) pair once, then times them in interleaved rounds, so a busy spell on a shared
machine hits all of them alike. It prints one row per pair (wall median and p90 in ms, the
process CPU time per network call, FPS of ``track``) and the load average before and after,
since on a shared box that decides what the wall figures mean. With one thread the CPU time is
close to what the call takes on an idle core.
The tracker-level benchmark on 1280×720 frames is ``tsiamtpn bench`` (tracker/eval/bench.py).
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from tracker.runtime.backend import InferenceBackend, make_backend
from tracker.runtime.config import load_tracker_config
from tracker.runtime.tracker import TSiamTPNTracker

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Latency:
    """Timings of one backend and thread count, in milliseconds."""

    backend: str
    threads: int
    network_ms_p50: float
    network_ms_p90: float
    network_cpu_ms_p50: float  # process CPU time per call, all threads: robust to other load
    track_ms_p50: float
    track_ms_p90: float

    @property
    def track_fps(self) -> float:
        return 1000.0 / self.track_ms_p50


def _scene(seed: int = 0) -> tuple[list[np.ndarray], tuple[float, float, float, float]]:
    """A 1280×720 textured clip with a textured 96×64 target drifting right."""
    import cv2

    rng = np.random.default_rng(seed)
    bg = cv2.GaussianBlur(rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8), (0, 0), 3)
    target = cv2.resize(
        rng.integers(0, 256, (8, 12, 3), dtype=np.uint8), (96, 64), interpolation=cv2.INTER_NEAREST
    )
    frames = []
    for i in range(30):
        f = bg.copy()
        x = 500 + 3 * i
        f[300:364, x : x + 96] = target
        frames.append(f)
    return frames, (500.0, 300.0, 96.0, 64.0)


def measure(
    backends: dict[tuple[str, int], InferenceBackend], rounds: int, per_round: int, warmup: int = 3
) -> list[Latency]:
    """Time every backend: ``rounds`` × ``per_round`` network calls and as many ``track`` calls."""
    frames, box = _scene()
    net: dict[tuple[str, int], list[float]] = {k: [] for k in backends}
    cpu: dict[tuple[str, int], list[float]] = {k: [] for k in backends}
    trk: dict[tuple[str, int], list[float]] = {k: [] for k in backends}
    trackers, feats, searches = {}, {}, {}
    for key, b in backends.items():
        # crops of the backend's own input sizes (a backend built with smaller network.* sizes
        # refused fixed 80 / 320 px ones); one seed, so backends of equal sizes get equal crops
        rng = np.random.default_rng(1)
        searches[key] = rng.standard_normal((3, b.search_size, b.search_size)).astype(np.float32)
        template = rng.standard_normal((3, b.template_size, b.template_size)).astype(np.float32)
        feats[key] = [b.encode_template(template)] * b.num_templates
        trackers[key] = TSiamTPNTracker(b, load_tracker_config("default"))
        trackers[key].initialize(frames[0], box)
        for _ in range(warmup):
            b.track(searches[key], feats[key])
    for r in tqdm(range(rounds), desc="latency rounds", leave=False):
        for key, b in backends.items():
            _apply_threads(b)
            for _ in range(per_round):
                t, c = time.perf_counter(), time.process_time()
                b.track(searches[key], feats[key])
                net[key].append(time.perf_counter() - t)
                cpu[key].append(time.process_time() - c)
            for j in range(per_round):
                f = frames[(r * per_round + j) % len(frames)]
                t = time.perf_counter()
                trackers[key].track(f)
                trk[key].append(time.perf_counter() - t)
    out = []
    for key in backends:
        n, k = np.asarray(net[key]) * 1e3, np.asarray(trk[key]) * 1e3
        out.append(
            Latency(
                backend=key[0],
                threads=key[1],
                network_ms_p50=float(np.median(n)),
                network_ms_p90=float(np.percentile(n, 90)),
                network_cpu_ms_p50=float(np.median(cpu[key]) * 1e3),
                track_ms_p50=float(np.median(k)),
                track_ms_p90=float(np.percentile(k, 90)),
            )
        )
    return out


def _apply_threads(backend: InferenceBackend) -> None:
    # torch's thread count is process-wide: set it again before each torch backend's turn.
    if backend.name.startswith("torch"):
        import torch

        torch.set_num_threads(backend.threads)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tracker.runtime.latency", description=__doc__.splitlines()[0])
    p.add_argument("--backends", default="torch,torch-bf16,onnx,onnx-int8")
    p.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    p.add_argument("--model-config", default=None, help="model YAML (default: the shipped model)")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--per-round", type=int, default=5)
    p.add_argument("--cache-dir", default=None, help="ONNX export cache")
    p.add_argument("--spin", action="store_true", help="let ONNX Runtime workers spin between ops")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.model_config:
        from tracker.model import build_model

        model = build_model(args.model_config).eval()
    else:
        from tracker.model.weights import load_default_model

        model = load_default_model()[0]
    threads = [int(t) for t in args.threads.split(",")]
    spin: dict[str, Any] = {"spinning": True} if args.spin else {}
    backends = {
        (name, t): make_backend(name, model, t, cache_dir=args.cache_dir, **(spin if "onnx" in name else {}))
        for name in args.backends.split(",")
        for t in threads
    }
    load_before = os.getloadavg()
    results = measure(backends, args.rounds, args.per_round)
    load_after = os.getloadavg()
    print(f"cpus={os.cpu_count()} load before={load_before[0]:.2f} after={load_after[0]:.2f}")
    print(
        f"{'backend':12s} {'thr':>3s} {'net p50':>8s} {'net p90':>8s} {'net cpu':>8s} "
        f"{'track p50':>9s} {'track p90':>9s} {'FPS':>6s}"
    )
    for r in results:
        print(
            f"{r.backend:12s} {r.threads:3d} {r.network_ms_p50:8.1f} {r.network_ms_p90:8.1f} "
            f"{r.network_cpu_ms_p50:8.1f} "
            f"{r.track_ms_p50:9.1f} {r.track_ms_p90:9.1f} {r.track_fps:6.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
