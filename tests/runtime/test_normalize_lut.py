"""The table-lookup normalisation equals the formula bit for bit (it replaced the formula)."""

from __future__ import annotations

import numpy as np

from tracker.runtime.crops import IMAGENET_MEAN, IMAGENET_STD, normalize


def test_lookup_equals_the_formula_for_every_value() -> None:
    rng = np.random.default_rng(0)
    crop = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    crop[0, :3] = [[0, 0, 0], [255, 255, 255], [1, 128, 254]]
    x = crop.astype(np.float32) * (1.0 / 255.0)
    expect = ((x - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1)
    out = normalize(crop)
    assert out.dtype == np.float32 and out.shape == (3, 37, 53) and out.flags["C_CONTIGUOUS"]
    assert np.array_equal(out, expect)
    strided = crop[::2, ::3]  # a non-contiguous view goes through the same table
    assert np.array_equal(normalize(strided), expect[:, ::2, ::3])
