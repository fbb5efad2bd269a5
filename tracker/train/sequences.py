"""Plain data for training: a sequence's frames, boxes and visibility, and a dataset of sequences."""

from __future__ import annotations

import math
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np


@dataclass(frozen=True, eq=False)
class TrainSequence:
    """One annotated sequence (or, with ``is_image``, one box of a still image).

    ``boxes_px`` is (N, 4) float64 x, y, w, h in image pixels (NaN where unknown); ``visible`` is (N,)
    bool: the dataset's own visibility rule applied per frame. ``others_px``: for a box of a still
    image, the image's other boxes. ``group``: sequences of one group show one target (ranges of
    one video) or one scene (the boxes of one still image), so none is "another target" for the
    others; empty = a group of its own, named after the sequence.
    """

    name: str
    frames: SequenceABC[str]
    boxes_px: np.ndarray
    visible: np.ndarray
    is_image: bool = False
    # Still images: the other objects' boxes (K, 4) in the same image, look-alikes to crop around.
    others_px: np.ndarray | None = None
    group: str = ""

    def __post_init__(self) -> None:
        if not self.group:
            object.__setattr__(self, "group", self.name)
        if self.boxes_px.shape != (len(self.frames), 4):
            raise ValueError(
                f"{self.name}: {len(self.frames)} frames but boxes of shape {self.boxes_px.shape}"
            )
        if self.visible.shape != (len(self.frames),):
            raise ValueError(f"{self.name}: visibility of shape {self.visible.shape}")

    def __len__(self) -> int:
        return len(self.frames)

    def box(self, index: int) -> tuple[float, float, float, float]:
        x, y, w, h = (float(v) for v in self.boxes_px[index])
        return (x, y, w, h)

    def nearest_visible(self, index: int) -> int:
        """The visible frame nearest to ``index`` (``index`` itself when visible; the earlier of two
        at the same distance)."""
        ids = np.flatnonzero(self.visible)
        if len(ids) == 0:
            raise ValueError(f"{self.name}: no visible frame")
        return int(ids[np.argmin(np.abs(ids - index))])  # argmin: the first, i.e. earlier, on a tie


@dataclass(frozen=True)
class PatternFrames(SequenceABC[str]):
    """Frame paths from a format pattern: frame ``i`` is ``pattern.format(i + first)``."""

    pattern: str
    length: int
    first: int = 0

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index):  # type: ignore[no-untyped-def, override]
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(self.length))]
        if not -self.length <= index < self.length:
            raise IndexError(index)
        return self.pattern.format(index % self.length + self.first)


class TrackingDataset(Protocol):
    """What the samplers need from a dataset: a name, a sequence count and random access."""

    @property
    def name(self) -> str: ...

    def __len__(self) -> int: ...

    def sequence(self, index: int) -> TrainSequence: ...


@dataclass(frozen=True, eq=False)
class ListDataset:
    """A dataset held as a list of sequences (small datasets and fixtures)."""

    name: str
    sequences: list[TrainSequence] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.sequences)

    def sequence(self, index: int) -> TrainSequence:
        return self.sequences[index]


def valid_boxes(boxes_px: np.ndarray) -> np.ndarray:
    """(N,) bool: finite boxes with positive width and height."""
    finite = np.isfinite(boxes_px).all(axis=1)
    with np.errstate(invalid="ignore"):
        return finite & (boxes_px[:, 2] > 0) & (boxes_px[:, 3] > 0)


def parse_box_lines(text: str, source: str = "<text>") -> np.ndarray:
    """Parse ``x,y,w,h`` lines (comma, tab or space separated; ``NaN`` kept) into an (N, 4) array."""
    rows: list[list[float]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        parts = line.replace(",", " ").replace("\t", " ").split()
        if len(parts) < 4:
            raise ValueError(f"{source}:{lineno}: expected 4 values, got {line!r}")
        try:
            rows.append([float(p) for p in parts[:4]])
        except ValueError as exc:
            raise ValueError(f"{source}:{lineno}: not a number in {line!r}") from exc
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4)


def read_boxes(path: Path) -> np.ndarray:
    return parse_box_lines(path.read_text(), str(path))


def load_bgr(path: str) -> np.ndarray:
    """Read an image file as H×W×3 uint8 BGR (OpenCV's order; training converts crops to RGB)."""
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise OSError(f"cannot read image {path}")
    return bgr


def load_rgb(path: str) -> np.ndarray:
    """Read an image file as H×W×3 uint8 RGB."""
    return cv2.cvtColor(load_bgr(path), cv2.COLOR_BGR2RGB)


def box_is_usable(box: tuple[float, float, float, float]) -> bool:
    return all(math.isfinite(v) for v in box) and box[2] > 0 and box[3] > 0
