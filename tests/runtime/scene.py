"""Synthetic video for tracker tests: a textured square moving over a textured background.

An optional occluder (a band with its own texture) hides the target while it passes behind it.
Everything is seeded, so each test sees the same frames.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

Path = Callable[[int], tuple[float, float]]


def texture(rng: np.random.Generator, height: int, width: int, blur_px: float) -> np.ndarray:
    """Smooth random RGB texture, uint8, full contrast."""
    noise = rng.random((height, width, 3)).astype(np.float32)
    smooth = cv2.GaussianBlur(noise, (0, 0), blur_px)
    lo, hi = smooth.min(), smooth.max()
    return ((smooth - lo) / (hi - lo) * 255.0).astype(np.uint8)


@dataclass(frozen=True)
class Scene:
    """Frame ``i`` shows the target at ``path(i)`` (top-left, pixels), hidden where the band is.

    ``band`` is (x1, x2): a full-height occluder column, or None. A path point outside the frame
    hides the target altogether.
    """

    width: int
    height: int
    size_px: int
    path: Path
    band: tuple[int, int] | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        object.__setattr__(self, "_background", texture(rng, self.height, self.width, 3.0))
        object.__setattr__(self, "_target", texture(rng, self.size_px, self.size_px, 1.0))
        object.__setattr__(self, "_occluder", texture(rng, self.height, self.width, 3.0))

    def box(self, i: int) -> tuple[float, float, float, float]:
        x, y = self.path(i)
        return (float(round(x)), float(round(y)), float(self.size_px), float(self.size_px))

    def frame(self, i: int) -> np.ndarray:
        img = self._background.copy()  # type: ignore[attr-defined]
        x, y, s = round(self.path(i)[0]), round(self.path(i)[1]), self.size_px
        x1, y1, x2, y2 = max(x, 0), max(y, 0), min(x + s, self.width), min(y + s, self.height)
        if x2 > x1 and y2 > y1:
            img[y1:y2, x1:x2] = self._target[y1 - y : y2 - y, x1 - x : x2 - x]  # type: ignore[attr-defined]
        if self.band is not None:
            b1, b2 = self.band
            img[:, b1:b2] = self._occluder[:, b1:b2]  # type: ignore[attr-defined]
        return img

    def visible(self, i: int) -> bool:
        """At least half of the target is inside the frame and not behind the band."""
        x, y = self.path(i)
        s = self.size_px
        in_x = max(0.0, min(x + s, self.width) - max(x, 0.0))
        in_y = max(0.0, min(y + s, self.height) - max(y, 0.0))
        hidden_x = 0.0
        if self.band is not None:
            lo, hi = max(x, 0.0, self.band[0]), min(x + s, float(self.width), self.band[1])
            hidden_x = max(0.0, hi - lo)
        return (in_x - hidden_x) * in_y >= 0.5 * s * s


def iou(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)
