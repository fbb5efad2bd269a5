"""Square search/template crops around a box, and the mappings between crop and image (spec §7).

Crops are taken with one ``cv2.warpAffine`` straight to the output size, sampling the image at the
points ``cv2.resize`` (``INTER_LINEAR``, pixel-centre convention) samples in the zero-padded crop,
without building the padded crop first: a 5× search crop around a large box would otherwise
allocate megabytes per frame. It is not the spec's procedure pixel for pixel; the shipped weights
were trained with this crop, so it stays as it is. Against slice + ``copyMakeBorder`` + resize:

- Right/bottom pad quirk (spec §7, ``max(x2 − W + 1, 0)``): not reproduced. When the window
  reaches past the right edge (``x2 ≥ W``) the reference blanks the image's last column ``W − 1``
  (one pixel more padding than needed), and likewise the last row; here that column and row keep
  their pixels. Only :func:`padding_mask` follows the quirk.
- Upscaling (window side < output side, e.g. search crops of targets under 64 px): the outermost
  ring of output pixels blends in the image pixels just outside the window, where ``cv2.resize``
  repeats the window's edge pixel.
- Elsewhere the two agree within 1–2 grey levels (fixed-point interpolation weights).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass(frozen=True)
class CropWindow:
    """Where a square crop sits in the image.

    ``x1, y1`` is the crop's top-left pixel in the image (may be negative), ``size`` its side in image
    pixels (``crop_sz``), ``resize_factor`` = output side / ``size``.
    """

    x1: int
    y1: int
    size: int
    out_size: int

    @property
    def resize_factor(self) -> float:
        return self.out_size / self.size


def crop_window(box: tuple[float, float, float, float], factor: float, out_size: int) -> CropWindow:
    """The square window of side ``ceil(sqrt(w·h)·factor)`` centred on ``box`` (x, y, w, h)."""
    x, y, w, h = box
    if not all(math.isfinite(v) for v in box):
        raise ValueError(f"box must be finite, got {box}")
    if w <= 0 or h <= 0:
        raise ValueError(f"box must have positive size, got w={w}, h={h}")
    side = math.sqrt(w * h) * factor
    if not math.isfinite(side):
        raise ValueError(f"box {box} with factor {factor} gives a crop of no finite size")
    size = math.ceil(side)
    if size < 1:
        raise ValueError(f"crop size {size} < 1 for box {box} and factor {factor}")
    cx, cy = x + 0.5 * w, y + 0.5 * h
    x1 = round(cx - size * 0.5)
    y1 = round(cy - size * 0.5)
    return CropWindow(x1=x1, y1=y1, size=size, out_size=out_size)


def sample_crop(
    image: np.ndarray, box: tuple[float, float, float, float], factor: float, out_size: int
) -> tuple[np.ndarray, CropWindow, np.ndarray]:
    """Crop ``image`` (H×W×3 uint8) around ``box``, zero-padded, resized to ``out_size``.

    Returns the crop (out_size×out_size×3 uint8), its window and the padding mask
    (out_size×out_size bool, True = padding). The mask keeps the reference implementation's
    right/bottom pad of one pixel more than needed.
    """
    crop, win = crop_image(image, box, factor, out_size)
    return crop, win, padding_mask(win, image.shape[1], image.shape[0])


def crop_image(
    image: np.ndarray, box: tuple[float, float, float, float], factor: float, out_size: int
) -> tuple[np.ndarray, CropWindow]:
    """:func:`sample_crop` without the padding mask (the tracker never needs it)."""
    win = crop_window(box, factor, out_size)
    s = win.resize_factor
    # dst pixel u samples src x = (u + 0.5)/s - 0.5 + x1: cv2.resize's bilinear convention.
    inv = np.array(
        [[1.0 / s, 0.0, 0.5 / s - 0.5 + win.x1], [0.0, 1.0 / s, 0.5 / s - 0.5 + win.y1]], dtype=np.float64
    )
    crop = cv2.warpAffine(
        image,
        inv,
        (out_size, out_size),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0, 0, 0),
    )
    return crop, win


def padding_mask(win: CropWindow, width: int, height: int) -> np.ndarray:
    """Boolean out_size×out_size mask of the crop's padding (True = outside the image)."""
    pad_l = max(0, -win.x1)
    pad_t = max(0, -win.y1)
    pad_r = max(win.x1 + win.size - width + 1, 0)
    pad_b = max(win.y1 + win.size - height + 1, 0)
    full = np.ones((win.size, win.size), dtype=np.uint8)
    x_end = win.size - pad_r
    y_end = win.size - pad_b
    if x_end > pad_l and y_end > pad_t:
        full[pad_t:y_end, pad_l:x_end] = 0
    small = cv2.resize(full, (win.out_size, win.out_size), interpolation=cv2.INTER_NEAREST)
    return small.astype(bool)


def _normalize_formula(crop: np.ndarray) -> np.ndarray:
    x = crop.astype(np.float32) * (1.0 / 255.0)
    return (x - IMAGENET_MEAN) / IMAGENET_STD


# The formula applied to every uint8 value: a table lookup gives bit-identical output ~10× faster
# (it runs on every search crop, 3 ms of arithmetic per frame otherwise).
_NORMALIZE_LUT = _normalize_formula(np.arange(256, dtype=np.uint8)[:, None]).reshape(1, 256, 3)


def normalize(crop: np.ndarray) -> np.ndarray:
    """uint8 H×W×3 RGB → float32 3×H×W, ImageNet-normalised."""
    if crop.dtype == np.uint8 and crop.ndim == 3 and crop.shape[2] == 3:
        x = cv2.LUT(crop, _NORMALIZE_LUT)
    else:
        x = _normalize_formula(crop)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def box_to_crop(box: tuple[float, float, float, float], win: CropWindow) -> np.ndarray:
    """GT box (image pixels, x,y,w,h) → normalised crop coordinates (x1, y1, w, h) in [0, 1] units."""
    x, y, w, h = box
    s = win.resize_factor
    crop_cx = win.x1 + win.size * 0.5
    crop_cy = win.y1 + win.size * 0.5
    cx = (win.out_size - 1) * 0.5 + (x + 0.5 * w - crop_cx) * s
    cy = (win.out_size - 1) * 0.5 + (y + 0.5 * h - crop_cy) * s
    bw, bh = w * s, h * s
    return np.array([cx - 0.5 * bw, cy - 0.5 * bh, bw, bh], dtype=np.float64) / win.out_size


def map_back(
    xyxy_norm: np.ndarray, win: CropWindow, prev_center: tuple[float, float]
) -> tuple[float, float, float, float]:
    """Decoded normalised xyxy in the crop → image box (x, y, w, h), spec §7 "back to the image".

    The crop centre is taken as ``prev_center`` (the previous state's centre); the rounding of x1 is
    ignored, as in the reference tracker.
    """
    x1, y1, x2, y2 = (float(v) * win.size for v in xyxy_norm)
    cx, cy = 0.5 * (x1 + x2), 0.5 * (y1 + y2)
    w, h = x2 - x1, y2 - y1
    cx_img = cx + (prev_center[0] - win.size * 0.5)
    cy_img = cy + (prev_center[1] - win.size * 0.5)
    return (cx_img - 0.5 * w, cy_img - 0.5 * h, w, h)


def clip_box(
    box: tuple[float, float, float, float], width: int, height: int, margin: float = 10.0
) -> tuple[float, float, float, float]:
    """Clamp x1 to [0, W−m], x2 to [m, W] and keep at least m pixels of size (same for y); m is at
    least 1 pixel, since a box of no size cannot be tracked from."""
    x, y, w, h = box
    # at least 1 px, and no more than the frame (a margin above its size put the box outside it)
    margin = min(max(margin, 1.0), float(width), float(height))
    x1 = min(max(x, 0.0), width - margin)
    y1 = min(max(y, 0.0), height - margin)
    x2 = min(max(x + w, margin), float(width))
    y2 = min(max(y + h, margin), float(height))
    return (x1, y1, max(margin, x2 - x1), max(margin, y2 - y1))
