"""Trackers the daemon can run: the T-SiamTPN network, or an oracle for simulation tests.

The oracle reads the simulated world's ground-truth box carried by the frame; it exists so that
closed-loop control tests do not depend on the (possibly untrained) network. Never use it on a vehicle.
"""

from __future__ import annotations

import logging
import math
from typing import Protocol

import numpy as np

from companion.frames import Frame
from tracker.types import Box, TrackResult, TrackState

log = logging.getLogger(__name__)


class FrameTracker(Protocol):
    name: str

    @property
    def selection_score(self) -> float | None:
        """How well the tracker sees the target it was last initialised on (0–1; None: not measured)."""
        ...

    def initialize(self, frame: Frame, box: Box) -> None: ...

    def track(self, frame: Frame) -> TrackResult: ...

    def reset(self) -> None: ...


class NetworkTracker:
    """``tracker.runtime.TSiamTPNTracker`` with the shipped (or a given) model and a tracker preset."""

    def __init__(
        self, weights: str = "default", preset: str = "follow", backend: str = "auto", threads: int = 1
    ) -> None:
        from tracker.model.weights import default_model_path, load_default_model, load_model
        from tracker.runtime.config import load_tracker_config
        from tracker.runtime.factory import tracker_on

        if weights == "default":
            model, _ = load_default_model()
            path = default_model_path()
            self.weights_name = path.name if path is not None else "untrained (no shipped weights)"
        else:
            model, _ = load_model(weights)
            self.weights_name = weights
        self.backend_name = backend
        self._tracker = tracker_on(model, load_tracker_config(preset), backend, threads)
        self.name = f"tsiamtpn ({self.weights_name}, preset {preset}, backend {backend})"

    def initialize(self, frame: Frame, box: Box) -> None:
        self._tracker.initialize(frame.image_rgb, box)

    @property
    def selection_score(self) -> float | None:
        return self._tracker.selection_score

    def track(self, frame: Frame) -> TrackResult:
        return self._tracker.track(frame.image_rgb)

    def reset(self) -> None:
        self._tracker.reset()


class OracleTracker:
    """Test/sim only: reports the frame's ground-truth box, with optional noise and dropout."""

    def __init__(self, noise_px: float = 0.0, dropout: float = 0.0, seed: int = 0) -> None:
        self.noise_px = noise_px
        self.dropout = dropout
        self._rng = np.random.default_rng(seed)
        self._last: Box | None = None
        self._index = 0
        self.name = f"oracle (simulator ground truth, noise {noise_px:g} px, dropout {dropout:g})"
        self.selection_score: float | None = None  # the simulator's truth needs no recognising

    def initialize(self, frame: Frame, box: Box) -> None:
        self._last = box
        self._index = 0

    def track(self, frame: Frame) -> TrackResult:
        if self._last is None:
            raise ValueError("track() called before initialize()")
        self._index += 1
        truth = frame.truth_box
        if truth is None or truth.w <= 0 or truth.h <= 0 or self._rng.random() < self.dropout:
            return TrackResult(box=self._last, confidence=0.0, state=TrackState.LOST, frame_index=self._index)
        if self.noise_px > 0:
            n = self._rng.normal(0.0, self.noise_px, 4)
            x0, y0 = truth.x + n[0], truth.y + n[1]
            x1, y1 = truth.x + truth.w + n[2], truth.y + truth.h + n[3]
            truth = Box(x0, y0, max(1.0, x1 - x0), max(1.0, y1 - y0))
        self._last = truth
        return TrackResult(box=truth, confidence=1.0, state=TrackState.TRACKING, frame_index=self._index)

    def reset(self) -> None:
        self._last = None


def result_is_sane(result: TrackResult, width_px: int, height_px: int) -> bool:
    """Finite box with positive size that overlaps the image, confidence in [0, 1]."""
    b = result.box
    values = (b.x, b.y, b.w, b.h, result.confidence)
    if not all(math.isfinite(v) for v in values):
        return False
    return (
        b.w > 0
        and b.h > 0
        and 0.0 <= result.confidence <= 1.0
        and b.x < width_px
        and b.y < height_px
        and b.x + b.w > 0
        and b.y + b.h > 0
    )
