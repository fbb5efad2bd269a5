"""A model-free backend: normalised cross-correlation of grey pixels.

It speaks the same interface as the network backends, so the tracker's machinery (smoothing,
correction, template update, lost / re-acquire) can be tested and simulated deterministically
without trained weights. It estimates position only: the box it reports always has the template's
square size (sqrt(w·h) of the initial box, scaled by the crop factors). Not a tracker for real use.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from tracker.runtime.backend import InferenceBackend


@dataclass(frozen=True)
class PixelTemplate:
    """Grey target patch at search-crop scale, and whether it has any texture to match."""

    patch: np.ndarray
    textured: bool


class PixelCorrelationBackend(InferenceBackend):
    """Scores each grid cell by the best NCC of the template's target patch inside that cell."""

    name = "pixel"

    def __init__(
        self,
        num_templates: int = 5,
        template_size: int = 80,
        search_size: int = 320,
        template_factor: float = 1.5,
        search_factor: float = 5.0,
        stride: int = 16,
    ) -> None:
        if search_size % stride:
            raise ValueError(f"search_size {search_size} is not a multiple of stride {stride}")
        self.num_templates = num_templates
        self.template_size = template_size
        self.search_size = search_size
        self.stride = stride
        # Side of the target (sqrt(w·h)) in each crop's pixels.
        self._target_t = template_size / template_factor
        self._target_s = search_size / search_factor
        self._patch = max(4, round(self._target_s))

    def encode_template(self, crop_norm: np.ndarray) -> PixelTemplate:
        self.check_template(crop_norm)
        grey = crop_norm.mean(axis=0)
        scale = self._target_s / self._target_t
        side = round(self.template_size * scale)
        resized = cv2.resize(grey, (side, side), interpolation=cv2.INTER_LINEAR)
        o = (side - self._patch) // 2
        patch = np.ascontiguousarray(resized[o : o + self._patch, o : o + self._patch], dtype=np.float32)
        return PixelTemplate(patch=patch, textured=bool(patch.std() > 1e-3))

    def track(self, search_norm: np.ndarray, feats: Sequence[PixelTemplate]) -> tuple[np.ndarray, np.ndarray]:
        self.check_search(search_norm, feats)
        grey = np.ascontiguousarray(search_norm.mean(axis=0), dtype=np.float32)
        half = self._patch // 2
        # Padding by half a patch puts the match centred on continuous pixel (u, v) at ncc[v, u].
        padded = cv2.copyMakeBorder(
            grey, half, self._patch - half, half, self._patch - half, cv2.BORDER_CONSTANT, value=0.0
        )
        total = np.zeros((self.search_size, self.search_size), dtype=np.float64)
        cache: dict[int, np.ndarray] = {}
        for feat in feats:
            key = id(feat)
            if key not in cache:
                cache[key] = self._ncc(padded, feat)
            total += cache[key]
        ncc = total / len(feats)
        return self._cells(ncc)

    def _ncc(self, padded: np.ndarray, feat: PixelTemplate) -> np.ndarray:
        if not feat.textured:
            return np.zeros((self.search_size, self.search_size), dtype=np.float64)
        res = cv2.matchTemplate(padded, feat.patch, cv2.TM_CCOEFF_NORMED)
        res = np.nan_to_num(res[: self.search_size, : self.search_size], nan=0.0, posinf=0.0, neginf=0.0)
        return np.clip(res, 0.0, 1.0).astype(np.float64)

    def _cells(self, ncc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, s = self.search_size // self.stride, self.stride
        cells = ncc.reshape(n, s, n, s).transpose(0, 2, 1, 3).reshape(n * n, s * s)
        best = cells.argmax(axis=1)
        score = cells[np.arange(n * n), best]
        rows, cols = np.divmod(np.arange(n * n), n)
        u = cols * s + best % s  # matched centre, search-crop pixels
        v = rows * s + best // s
        gx = (cols + 0.5) / n
        gy = (rows + 0.5) / n
        half = 0.5 * self._target_s / self.search_size
        cx, cy = u / self.search_size, v / self.search_size
        ltrb = np.stack([gx - (cx - half), gy - (cy - half), (cx + half) - gx, (cy + half) - gy], axis=1)
        return score, np.maximum(ltrb, 0.0)
