"""The demo's closed loop with the shipped T-SiamTPN model (not the oracle): the real network must keep
the rendered walker in frame and the drone at its follow distance. Stepped clock, so the result does
not depend on machine load."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.demo import DemoOptions, run_demo
from tracker.model.weights import default_model_path


def test_demo_follows_the_walker_with_the_shipped_model(tmp_path: Path) -> None:
    assert default_model_path() is not None, "no shipped default model"
    summary = run_demo(DemoOptions(out_dir=tmp_path, duration_s=30.0, stepped=True, video=False))
    assert summary["completed"] and summary["tracker"].startswith("tsiamtpn")
    assert summary["simulated_s"] == pytest.approx(30.0, abs=0.1)  # the flight, not the connection too
    assert summary["in_frame_ratio"] >= 0.99, summary
    # on the fake ArduCopter's own airframe limits (2.5 m/s², 5 m/s³) 0.76-1.70 m over six runs
    # (0.69-0.87 m on the quicker generic airframe before 2026-12-14; BENCHMARKS.md, demo)
    assert summary["distance_rms_m"] <= 2.0, summary
    assert not any("give_up" in s for s in summary["state_changes"]), summary["state_changes"]
    # Stepped time stands still while the tracker runs, so no latency figure is claimed.
    assert summary["latency_ms_p50"] is None and summary["latency_ms_p95"] is None, summary
