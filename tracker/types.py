"""Plain data types shared by the tracker runtime, the evaluation toolkit and the daemon."""

from __future__ import annotations

import enum
from dataclasses import dataclass


class TrackState(enum.StrEnum):
    """Tracker health as reported with every result."""

    TRACKING = "tracking"
    UNCERTAIN = "uncertain"
    LOST = "lost"


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in image pixels: top-left corner ``(x, y)`` and size ``(w, h)``."""

    x: float
    y: float
    w: float
    h: float

    @property
    def cx(self) -> float:
        return self.x + self.w / 2.0

    @property
    def cy(self) -> float:
        return self.y + self.h / 2.0

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.x, self.y, self.w, self.h)


@dataclass(frozen=True)
class TrackResult:
    """One tracked frame.

    ``box`` is in pixels of the frame passed to ``track``; ``confidence`` in [0, 1] is the
    network's score at the grid point the window-blended score chose; ``frame_index`` counts
    tracked frames (1 = first frame after ``initialize``).
    """

    box: Box
    confidence: float
    state: TrackState
    frame_index: int
