"""build_tracker and the latency tool, on the model-free backend (fast, no network)."""

from __future__ import annotations

import math

from tests.runtime.fakes import ScriptedBackend
from tests.runtime.scene import Scene, iou
from tracker.runtime.backend import make_backend
from tracker.runtime.factory import build_tracker
from tracker.runtime.latency import measure
from tracker.types import TrackState


def test_build_tracker_pixel_tracks_a_square() -> None:
    tracker = build_tracker("follow", backend="pixel")
    assert tracker.config.name == "follow" and tracker.backend.name == "pixel"
    scene = Scene(width=320, height=240, size_px=30, path=lambda i: (60 + 2.0 * i, 80 + 10 * math.sin(i / 5)))
    tracker.initialize(scene.frame(0), scene.box(0))
    for i in range(1, 20):
        r = tracker.track(scene.frame(i))
    assert r.state is TrackState.TRACKING and iou(r.box.as_tuple(), scene.box(19)) > 0.7


def test_latency_measure_reports_every_pair() -> None:
    backends = {("pixel", 1): make_backend("pixel"), ("pixel", 2): make_backend("pixel", threads=2)}
    rows = measure(backends, rounds=1, per_round=2, warmup=1)
    assert [(r.backend, r.threads) for r in rows] == [("pixel", 1), ("pixel", 2)]
    assert all(r.network_ms_p50 > 0 and r.track_ms_p90 >= r.track_ms_p50 > 0 for r in rows)


def test_latency_measure_feeds_each_backend_crops_of_its_own_sizes() -> None:
    """The test crops were fixed at 80 / 320 px: a backend built for smaller network inputs
    refused them."""
    small = ScriptedBackend(n=16)
    small.template_size = 64
    rows = measure({("scripted", 1): small, ("pixel", 1): make_backend("pixel")}, rounds=1, per_round=1)
    assert [r.backend for r in rows] == ["scripted", "pixel"]
    assert {s.shape for s in small.searches} == {(3, 256, 256)}
    assert {c.shape for c in small.encoded} == {(3, 64, 64)}
