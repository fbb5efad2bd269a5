"""Smoke tests of lost / re-acquire on synthetic video, with the pixel-correlation backend.

The backend is model-free and deterministic, so these runs are exact repeats: a moving textured
square that passes behind an occluder (re-acquired by the wider search), and one that vanishes and
reappears across the frame (re-acquired by the whole-frame scan).
"""

from __future__ import annotations

import math

from tests.runtime.scene import Scene, iou
from tracker.runtime.config import load_tracker_config, with_overrides
from tracker.runtime.factory import tracker_on
from tracker.types import TrackResult, TrackState

# NCC of the target against this background stays below ~0.45; the target itself scores ~0.99.
FOLLOW = with_overrides(
    load_tracker_config("follow"),
    {"health": {"uncertain_conf_th": 0.5}, "recovery": {"lost_after_frames": 5, "reacquire_conf_th": 0.6}},
)


def run(scene: Scene, frames: int) -> list[TrackResult]:
    tracker = tracker_on(None, FOLLOW, "pixel")
    tracker.initialize(scene.frame(0), scene.box(0))
    return [tracker.track(scene.frame(i)) for i in range(1, frames)]


def test_occluded_target_is_lost_then_reacquired() -> None:
    scene = Scene(
        width=480,
        height=270,
        size_px=32,
        path=lambda i: (30 + 3.0 * i, 110 + 25 * math.sin(i / 12)),
        band=(180, 300),
    )
    results = run(scene, 130)
    frames = range(1, 130)
    hidden = [i for i in frames if not scene.visible(i)]
    assert hidden, "the scene must hide the target for a while"
    first_hidden, last_hidden = hidden[0], hidden[-1]
    by_frame = dict(zip(frames, results))
    before = [by_frame[i] for i in frames if i < first_hidden - 3]
    assert all(r.state is TrackState.TRACKING for r in before)
    assert min(iou(r.box.as_tuple(), scene.box(i)) for i, r in zip(frames, before)) > 0.7
    during = [by_frame[i].state for i in hidden]
    assert TrackState.LOST in during
    assert during[-1] is TrackState.LOST  # still lost up to the last hidden frame
    # Re-acquired within a few frames of reappearing, and on target from then on.
    back = next(i for i in frames if i > last_hidden and by_frame[i].state is TrackState.TRACKING)
    assert back - last_hidden <= 5
    after = [i for i in frames if i >= back + 3]
    assert all(by_frame[i].state is TrackState.TRACKING for i in after)
    assert min(iou(by_frame[i].box.as_tuple(), scene.box(i)) for i in after) > 0.7


def test_target_reappearing_far_away_is_found_by_the_scan() -> None:
    def path(i: int) -> tuple[float, float]:
        if i < 15:
            return (40.0 + 2 * i, 40.0)
        if i < 35:
            return (-500.0, -500.0)  # gone
        return (400.0 - i, 200.0)  # back at the far corner, moving left

    scene = Scene(width=480, height=270, size_px=32, path=path, seed=3)
    results = run(scene, 80)
    states = [r.state for r in results]
    assert states[14:34].count(TrackState.LOST) >= 10
    first_back = next(i for i, r in enumerate(results, start=1) if i >= 35 and r.state is TrackState.TRACKING)
    assert first_back - 35 <= 8  # 8 tiles at 2 per frame: one sweep of the frame takes 4 frames
    assert iou(results[first_back - 1].box.as_tuple(), scene.box(first_back)) > 0.5
    assert all(iou(r.box.as_tuple(), scene.box(i)) > 0.7 for i, r in enumerate(results, start=1) if i > 70)
