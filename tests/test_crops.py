"""Crops and the crop ↔ image mappings of spec §7."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from tracker.runtime.crops import box_to_crop, clip_box, crop_window, map_back, normalize, sample_crop


def reference_crop(image: np.ndarray, box, factor: float, size: int) -> np.ndarray:
    """The reference procedure: slice, zero-pad (right/bottom one pixel extra), bilinear resize."""
    x, y, w, h = box
    sz = math.ceil(math.sqrt(w * h) * factor)
    x1 = round(x + 0.5 * w - sz * 0.5)
    y1 = round(y + 0.5 * h - sz * 0.5)
    x2, y2 = x1 + sz, y1 + sz
    H, W = image.shape[:2]
    pl, pt = max(0, -x1), max(0, -y1)
    pr, pb = max(x2 - W + 1, 0), max(y2 - H + 1, 0)
    patch = image[y1 + pt : y2 - pb, x1 + pl : x2 - pr]
    padded = cv2.copyMakeBorder(patch, pt, pb, pl, pr, cv2.BORDER_CONSTANT, value=(0, 0, 0))
    return cv2.resize(padded, (size, size), interpolation=cv2.INTER_LINEAR)


def test_crop_matches_reference_inside_image():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    image = cv2.GaussianBlur(image, (7, 7), 2.0)  # smooth, so interpolation detail does not dominate
    box = (120.0, 90.0, 30.0, 24.0)
    crop, win, mask = sample_crop(image, box, 1.5, 80)
    ref = reference_crop(image, box, 1.5, 80)
    assert crop.shape == (80, 80, 3)
    assert np.abs(crop.astype(int) - ref.astype(int)).mean() < 1.5
    assert not mask.any()
    assert win.size == math.ceil(math.sqrt(30 * 24) * 1.5)


def test_crop_pads_with_zeros_outside_image():
    image = np.full((100, 100, 3), 200, np.uint8)
    crop, _, mask = sample_crop(image, (0.0, 0.0, 20.0, 20.0), 5.0, 64)
    assert crop[0, 0].tolist() == [0, 0, 0]
    assert crop[-1, -1].tolist() == [200, 200, 200]
    assert mask[0, 0] and not mask[-1, -1]
    # A crop entirely outside the image is all padding.
    crop, _, mask = sample_crop(image, (500.0, 500.0, 10.0, 10.0), 2.0, 32)
    assert not crop.any() and mask.all()


def test_gt_to_crop_and_back_round_trip():
    box = (200.0, 120.0, 40.0, 60.0)
    prev = (205.0, 115.0, 40.0, 60.0)  # crop centred on the previous state
    win = crop_window(prev, 5.0, 320)
    x, y, w, h = box_to_crop(box, win)
    xyxy = np.array([x, y, x + w, y + h])
    back = map_back(xyxy, win, (prev[0] + prev[2] / 2, prev[1] + prev[3] / 2))
    assert np.allclose(back, box, atol=1.0)


def test_clip_box_keeps_margin():
    assert clip_box((-50.0, -20.0, 30.0, 30.0), 640, 480) == (0.0, 0.0, 10.0, 10.0)
    x, y, w, h = clip_box((630.0, 470.0, 100.0, 100.0), 640, 480)
    assert (x, y) == (630.0, 470.0) and w == 10.0 and h == 10.0


@pytest.mark.parametrize("box", [(0, 0, 0, 10), (0, 0, 10, -1), (math.nan, 0, 10, 10), (0, 0, math.inf, 5)])
def test_bad_boxes_raise(box):
    with pytest.raises(ValueError):
        crop_window(box, 1.5, 80)


def test_normalize_layout():
    out = normalize(np.zeros((8, 8, 3), np.uint8))
    assert out.shape == (3, 8, 8) and out.dtype == np.float32
    assert np.isclose(out[0, 0, 0], -0.485 / 0.229)


def test_crop_keeps_the_edge_column_the_reference_pad_quirk_blanks():
    # The documented deviation (module docstring): the window ends exactly at the right edge
    # (x2 = W), where the reference pads one column too many and blanks the image's last column.
    image = np.full((100, 100, 3), 200, np.uint8)
    box = (80.0, 40.0, 20.0, 20.0)  # window x1 = 80, side 20: columns 80..99
    crop, win, mask = sample_crop(image, box, 1.0, 20)
    assert win.x1 + win.size == 100
    ref = reference_crop(image, box, 1.0, 20)
    assert ref[:, -1].max() == 0 and mask[:, -1].all()  # the quirk: reference and mask
    assert crop[:, -1].min() == 200  # this crop keeps the pixels
