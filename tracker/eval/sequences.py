"""A test sequence: lazily decoded RGB frames plus per-frame ground-truth boxes.

Frames are read one at a time when iterated, so a long sequence never sits in memory.
"""

from __future__ import annotations

import itertools
import logging
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from tracker.eval.metrics import present_mask
from tracker.files import frame_number

log = logging.getLogger(__name__)

_SEPARATORS = re.compile(r"[,\s;]+")
# One field separator: a comma or semicolon (spaces around it allowed) or a run of blanks, so an
# empty field (``1,,2,3``) stays visible instead of collapsing.
_FIELD_SEPARATOR = re.compile(r"\s*[,;]\s*|\s+")


def _parse_box(tokens: list[str], where: str, text: str) -> list[float]:
    if "" in tokens:
        raise ValueError(f"{where}: empty field in {text!r}")
    if len(tokens) not in (4, 8):
        raise ValueError(
            f"{where}: expected 4 values x,y,w,h or 8 (a polygon), got {len(tokens)} in {text!r}"
        )
    try:
        values = [float(t) for t in tokens]
    except ValueError as exc:
        raise ValueError(f"{where}: not a number in {text!r}") from exc
    if len(values) == 4:
        return values
    # VOT polygon x1,y1,...,x4,y4: its axis-aligned bounding rectangle, as ../shared/clips/bag
    # was converted (w = max x - min x, no +1); a NaN corner gives a NaN (absent) row.
    if any(math.isnan(v) for v in values):
        return [math.nan] * 4
    xs, ys = values[0::2], values[1::2]
    return [min(xs), min(ys), max(xs) - min(xs), max(ys) - min(ys)]


def read_boxes(path: Path) -> np.ndarray:
    """Read one box per line into an (N, 4) float array of ``x,y,w,h``; line *i* is frame *i*.

    Values are comma, semicolon, tab or space separated. A line of 8 values is a VOT polygon and
    becomes its axis-aligned bounding rectangle. ``NaN`` (any case) is kept as NaN: it marks a
    frame where the target is absent. Any other value count, an empty field or a blank line
    before the last box is an error naming ``path:line`` (a skipped line would shift every later
    frame); trailing blank lines and a UTF-8 byte-order mark are fine.
    """
    rows: list[list[float]] = []
    blank = 0  # first blank line since the last box
    for lineno, line in enumerate(path.read_text(encoding="utf-8-sig").splitlines(), start=1):
        text = line.strip()
        if not text:
            blank = blank or lineno
            continue
        if blank:
            raise ValueError(
                f"{path}:{blank}: blank line before the box of line {lineno} (one line per frame)"
            )
        rows.append(_parse_box(_FIELD_SEPARATOR.split(text), f"{path}:{lineno}", text))
    if not rows:
        raise ValueError(f"{path}: no boxes")
    return np.asarray(rows, dtype=np.float64)


def read_flags(path: Path) -> np.ndarray:
    """Read 0/1 flags, one per line or comma separated on one line (LaSOT, GOT-10k labels)."""
    tokens = [t for t in _SEPARATORS.split(path.read_text().strip()) if t]
    try:
        return np.asarray([int(float(t)) for t in tokens], dtype=bool)
    except ValueError as exc:
        raise ValueError(f"{path}: flags must be 0 or 1") from exc


class ImageFrames:
    """Frames stored as image files, decoded on demand."""

    def __init__(self, paths: list[Path]) -> None:
        if not paths:
            raise ValueError("no image files")
        self.paths = paths

    def __len__(self) -> int:
        return len(self.paths)

    def __iter__(self) -> Iterator[np.ndarray]:
        for p in self.paths:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise OSError(f"cannot decode image {p}")
            yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class VideoFrames:
    """The first ``count`` frames of one video file, decoded in order."""

    def __init__(self, path: Path, count: int) -> None:
        if count <= 0:
            raise ValueError(f"{path}: frame count must be positive, got {count}")
        self.path = path
        self.count = count

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[np.ndarray]:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise OSError(f"cannot open video {self.path}")
        try:
            for i in range(self.count):
                ok, img = cap.read()
                if not ok:
                    raise OSError(f"{self.path}: ends after {i} frames, expected {self.count}")
                yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        finally:
            cap.release()


def video_frame_count(path: Path) -> int:
    """Frame count from the container; decodes the whole video when the container does not say."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise OSError(f"cannot open video {path}")
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if n > 0:
            return n
        n = 0
        while cap.grab():
            n += 1
        return n
    finally:
        cap.release()


class SkipFrames:
    """The frames of ``source`` from index ``start`` on (earlier ones are decoded and dropped)."""

    def __init__(self, source: ImageFrames | VideoFrames | SkipFrames, start: int) -> None:
        if not 0 <= start < len(source):
            raise ValueError(f"start {start} outside 0..{len(source) - 1}")
        self.source = source
        self.start = start

    def __len__(self) -> int:
        return len(self.source) - self.start

    def __iter__(self) -> Iterator[np.ndarray]:
        if isinstance(self.source, ImageFrames):  # images: no need to decode the skipped ones
            yield from ImageFrames(self.source.paths[self.start :])
            return
        for i, frame in enumerate(self.source):
            if i >= self.start:
                yield frame


@dataclass(frozen=True, eq=False)
class Sequence:
    """One tracking sequence. ``gt`` is (N, 4) x,y,w,h with NaN rows where the target is absent."""

    name: str
    frames: ImageFrames | VideoFrames | SkipFrames
    gt: np.ndarray
    attributes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.gt.ndim != 2 or self.gt.shape[1] != 4:
            raise ValueError(f"{self.name}: ground truth must be (N, 4), got {self.gt.shape}")
        if len(self.frames) != len(self.gt):
            raise ValueError(f"{self.name}: {len(self.frames)} frames but {len(self.gt)} ground-truth rows")

    def __len__(self) -> int:
        return len(self.gt)


def with_absent(gt: np.ndarray, absent: np.ndarray, name: str) -> np.ndarray:
    """Copy of ``gt`` with rows flagged absent set to NaN."""
    if len(absent) != len(gt):
        raise ValueError(f"{name}: {len(absent)} absence flags for {len(gt)} ground-truth rows")
    out = gt.copy()
    out[absent] = np.nan
    return out


def check_consecutive(name: str, images: list[Path]) -> None:
    """The images' frame numbers (the last digit run of each name) must follow one another: a
    missing file shifted every later ground-truth row onto the next image without a word."""
    found = [frame_number(path) for path in images]
    numbers = [n for n in found if n is not None]
    if len(numbers) < len(found):
        return  # not numbered: nothing to check against
    for before, after in itertools.pairwise(numbers):
        if after != before + 1:
            raise ValueError(
                f"{name}: frame {before + 1} is missing (after {before}, the next image is {after})"
            )


def match_frames(name: str, images: list[Path], gt: np.ndarray) -> list[Path]:
    """Pair images with ground truth rows; extra trailing images (unannotated) are dropped, a
    missing one inside the annotated range is an error."""
    if len(images) < len(gt):
        raise ValueError(f"{name}: {len(images)} images but {len(gt)} ground-truth rows")
    if len(images) > len(gt):
        log.warning("%s: using the first %d of %d images (annotated range)", name, len(gt), len(images))
    check_consecutive(name, images[: len(gt)])
    return images[: len(gt)]


SEGMENT_MARK = "@"  # a TRE segment is named <sequence>@<first frame, 1-based>


def segment_sequence(name: str) -> str:
    """The sequence a result name belongs to: ``name`` without its TRE segment suffix, if any."""
    return name.rsplit(SEGMENT_MARK, 1)[0]


def temporal_segments(seq: Sequence, count: int, min_frames: int = 20) -> list[Sequence]:
    """OTB's temporal robustness evaluation (TRE): ``seq`` from ``count`` evenly spaced start
    frames to its end, each start moved on to the next frame where the target is visible.

    Named ``<name>@<first frame, 1-based>``; segments shorter than ``min_frames`` are left out
    (the full sequence, from frame 1, always stays). Averaging scores over segments makes one
    early drift weigh less than in a single pass."""
    if count < 1:
        raise ValueError(f"segment count must be >= 1, got {count}")
    n = len(seq)
    visible = present_mask(seq.gt)
    starts: list[int] = []
    for k in range(count):
        first = round(k * n / count)
        later = np.flatnonzero(visible[first:])
        if not later.size:
            continue
        start = first + int(later[0])
        if starts and (n - start < min_frames or start == starts[-1]):
            continue
        starts.append(start)
    return [
        Sequence(
            f"{seq.name}{SEGMENT_MARK}{start + 1}",
            seq.frames if start == 0 else SkipFrames(seq.frames, start),
            seq.gt[start:],
            seq.attributes,
        )
        for start in starts
    ]
