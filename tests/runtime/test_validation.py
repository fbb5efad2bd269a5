"""Bad input gets a clear ValueError and leaves the tracker exactly as it was."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from tests.runtime.fakes import Peak, ScriptedBackend
from tracker.runtime.config import TrackerConfig, with_overrides
from tracker.runtime.tracker import TSiamTPNTracker
from tracker.types import Box

W, H = 160, 120
BOX = (40.0, 30.0, 30.0, 20.0)


def frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def started() -> TSiamTPNTracker:
    backend = ScriptedBackend()
    # A drifting answer, so the state moves frame by frame and a disturbed state would show.
    backend.default = Peak(0.9, (0.42, 0.41, 0.63, 0.6))
    tracker = TSiamTPNTracker(backend, None)
    tracker.initialize(frame(0), BOX)
    tracker.track(frame(1))
    return tracker


def test_track_before_initialize() -> None:
    tracker = TSiamTPNTracker(ScriptedBackend())
    with pytest.raises(ValueError, match="before initialize"):
        tracker.track(frame(1))
    assert not tracker.initialized


BAD_FRAMES: dict[str, object] = {
    "float dtype": frame(2).astype(np.float32),
    "grey 2-D": frame(2)[:, :, 0],
    "four channels": np.zeros((H, W, 4), np.uint8),
    "empty": np.zeros((0, 0, 3), np.uint8),
    "zero width": np.zeros((H, 0, 3), np.uint8),
    "not an array": [[1, 2, 3]],
}

BAD_BOXES: dict[str, object] = {
    "nan": (float("nan"), 30.0, 30.0, 20.0),
    "inf size": (40.0, 30.0, float("inf"), 20.0),
    "zero width": (40.0, 30.0, 0.0, 20.0),
    "negative height": (40.0, 30.0, 30.0, -5.0),
    "right of frame": (W + 1.0, 30.0, 30.0, 20.0),
    "above frame": (40.0, -25.0, 30.0, 20.0),
    "three values": (40.0, 30.0, 30.0),
    "strings": ("a", "b", "c", "d"),
    "finite but overflowing": (0.0, 0.0, 1e200, 1e200),
}


def _twin_check(bad_call: Callable[[TSiamTPNTracker], object]) -> None:
    """A tracker that saw the bad call tracks on exactly like one that did not."""
    victim, twin = started(), started()
    before = victim.box
    with pytest.raises(ValueError):
        bad_call(victim)
    assert victim.box == before and victim.state is twin.state
    for i in range(2, 5):
        assert victim.track(frame(i)) == twin.track(frame(i))


@pytest.mark.parametrize("name", sorted(BAD_FRAMES))
def test_bad_frame_in_track(name: str) -> None:
    _twin_check(lambda t: t.track(BAD_FRAMES[name]))  # type: ignore[arg-type]


@pytest.mark.parametrize("name", sorted(BAD_FRAMES))
def test_bad_frame_in_initialize(name: str) -> None:
    _twin_check(lambda t: t.initialize(BAD_FRAMES[name], BOX))  # type: ignore[arg-type]


@pytest.mark.parametrize("name", sorted(BAD_BOXES))
def test_bad_box_in_initialize(name: str) -> None:
    _twin_check(lambda t: t.initialize(frame(5), BAD_BOXES[name]))  # type: ignore[arg-type]


def test_partly_outside_box_and_box_type_are_accepted() -> None:
    tracker = TSiamTPNTracker(ScriptedBackend())
    tracker.initialize(frame(0), Box(-10.0, -5.0, 30.0, 20.0))
    r = tracker.track(frame(1))
    assert r.box.x >= 0.0 and r.box.y >= 0.0


def test_backend_rejects_wrong_template_count() -> None:
    backend = ScriptedBackend(num_templates=5)
    with pytest.raises(ValueError, match="expected 5 template"):
        backend.track(np.zeros((3, 320, 320), np.float32), [0, 0])
    with pytest.raises(ValueError, match="float32"):
        backend.encode_template(np.zeros((3, 80, 80), np.float64))


def test_strided_views_track_like_contiguous_frames() -> None:
    """A BGR→RGB view (negative stride) is a valid frame and gives the same result as a copy."""
    a, b = TSiamTPNTracker(ScriptedBackend()), TSiamTPNTracker(ScriptedBackend())
    bgr = frame(7)
    view = bgr[:, :, ::-1]
    a.initialize(view, BOX)
    b.initialize(np.ascontiguousarray(view), BOX)
    assert a.track(frame(8)[:, :, ::-1]) == b.track(np.ascontiguousarray(frame(8)[:, :, ::-1]))
    assert np.array_equal(a.backend.encoded[0], b.backend.encoded[0])  # type: ignore[attr-defined]


def test_a_zero_clip_margin_still_leaves_a_box_to_track_from() -> None:
    """crops.clip_margin_px 0 is allowed: a target running off the right edge was clipped to width 0,
    and every later frame then failed with 'box must have positive size'."""
    backend = ScriptedBackend()
    backend.default = Peak(0.9, (0.9, 0.4, 1.4, 0.6))  # the answer lies right of the crop
    cfg = with_overrides(TrackerConfig(), {"crops": {"clip_margin_px": 0}, "smoothing": {"enabled": False}})
    tracker = TSiamTPNTracker(backend, cfg)
    tracker.initialize(frame(0), (W - 20.0, 30.0, 18.0, 20.0))
    for i in range(1, 6):
        r = tracker.track(frame(i))
        assert r.box.w >= 1.0 and r.box.h >= 1.0 and r.box.x + r.box.w <= W
