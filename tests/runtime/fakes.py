"""A backend whose outputs the test scripts: what the tracker does with them is then exact."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tracker.runtime.backend import InferenceBackend


@dataclass(frozen=True)
class Peak:
    """One frame's network answer: grid point ``k`` scores ``score`` and predicts ``xyxy``.

    ``xyxy`` is the box in normalised search-crop coordinates; every other point scores ``floor``.
    """

    score: float
    xyxy: tuple[float, float, float, float] = (0.4, 0.4, 0.6, 0.6)
    k: int = 210  # row 10, column 10: the grid point nearest the crop centre
    floor: float = 0.0


class ScriptedBackend(InferenceBackend):
    """Template features are integers (the encode call's number); ``track`` pops a queued Peak."""

    name = "scripted"

    def __init__(
        self, num_templates: int = 5, n: int = 20, classifier: tuple[np.ndarray, float] | None = None
    ) -> None:
        self.num_templates = num_templates
        self._classifier = classifier
        self.template_size = 80
        self.search_size = 16 * n
        self._n = n
        self.queue: deque[Peak] = deque()
        self.default = Peak(score=0.9)
        self.encoded: list[np.ndarray] = []
        self.searches: list[np.ndarray] = []
        self.feats_seen: list[list[int]] = []

    def encode_template(self, crop_norm: np.ndarray) -> int:
        self.check_template(crop_norm)
        self.encoded.append(crop_norm.copy())
        return len(self.encoded) - 1

    def track(self, search_norm: np.ndarray, feats: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        self.check_search(search_norm, feats)
        self.searches.append(search_norm.copy())
        self.feats_seen.append(list(feats))
        peak = self.queue.popleft() if self.queue else self.default
        n = self._n
        score = np.full(n * n, peak.floor)
        score[peak.k] = peak.score
        c = (np.arange(n) + 0.5) / n
        gx, gy = np.meshgrid(c, c)
        x1, y1, x2, y2 = peak.xyxy
        ltrb = np.stack([gx.ravel() - x1, gy.ravel() - y1, x2 - gx.ravel(), y2 - gy.ravel()], axis=1)
        return score, ltrb

    def push(self, *peaks: Peak) -> None:
        self.queue.extend(peaks)

    def classifier(self) -> tuple[np.ndarray, float] | None:
        return self._classifier

    def track_features(
        self, search_norm: np.ndarray, feats: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """With ``classifier`` given: hidden features (N, 2), channel 0 marking the grid points
        that score above the floor (the peak), channel 1 constant 1."""
        if self._classifier is None:
            raise NotImplementedError("no classifier features")
        score, ltrb = self.track(search_norm, feats)
        hidden = np.stack(
            [(score > score.min()).astype(np.float32), np.ones_like(score, dtype=np.float32)], 1
        )
        return score, ltrb, hidden
