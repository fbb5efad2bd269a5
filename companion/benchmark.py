"""``companion benchmark``: capture-to-setpoint latency of the running daemon.

The real daemon runs closed loop against the fake autopilot on the wall clock, with frames of the
requested size captured at 30 fps. Latency is measured per processed frame from its capture stamp
(taken when the camera read returned) to the moment the control setpoint for it was published to
the streamer; frames dropped because the tracker was busy are counted, not timed.
"""

from __future__ import annotations

import logging
import math
import os
import platform
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from companion.sim import SimOptions, SimSession
from companion.sim_scene import BoxScene

log = logging.getLogger(__name__)


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else math.nan


def run_latency_benchmark(
    frames: int = 300,
    width_px: int = 1280,
    height_px: int = 720,
    tracker: str = "tsiamtpn",
    fps: float = 30.0,
    warmup_frames: int = 10,
    overrides: list[str] | None = None,
) -> dict[str, Any]:
    scene = BoxScene(path=lambda t: (12.0, 1.0 * t), width_px=width_px, height_px=height_px)
    with tempfile.TemporaryDirectory() as tmp:
        opts = SimOptions(
            tracker=tracker,
            stepped=False,
            speed=1.0,
            fps=fps,
            out_dir=Path(tmp),
            overrides=list(overrides or []),
        )
        with SimSession(scene, opts) as s:
            while s.daemon.frames_processed < frames + warmup_frames:
                s.run_for(0.5)
                if s.exit_code is not None:
                    break
            captured = s.running.capture.stats.captured if s.running else 0
            dropped = s.running.daemon.mailbox.dropped if s.running else 0
            tracker_name = s.running.tracker.name if s.running else tracker
            processed = s.daemon.frames_processed
            tracker_s = s.daemon.tracker_time_s
        timed = [r for r in list(s.records)[warmup_frames:] if r.get("latency_ms") is not None]
        lat = [r["latency_ms"] for r in timed]
        by_state: dict[str, list[float]] = {}
        for r in timed:
            by_state.setdefault(str(r.get("tracker_state")), []).append(r["latency_ms"])
    return {
        "tracker": tracker_name,
        "frame_size": f"{width_px}x{height_px}",
        "capture_fps": fps,
        "overrides": list(overrides or []),
        "frames_timed": len(lat),
        "latency_ms_p50": round(percentile(lat, 50), 1),
        "latency_ms_p95": round(percentile(lat, 95), 1),
        "latency_ms_max": round(max(lat), 1) if lat else math.nan,
        "tracker_ms_mean": round(1000 * tracker_s / max(processed, 1), 1),
        "latency_ms_p95_by_tracker_state": {k: round(percentile(v, 95), 1) for k, v in by_state.items()},
        "frames_by_tracker_state": {k: len(v) for k, v in by_state.items()},
        "frames_captured": captured,
        "frames_dropped_stale": dropped,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
