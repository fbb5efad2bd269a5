"""Decoding of head outputs on the score grid (spec §5, §8)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def grid_centers(n: int) -> Tensor:
    """(n·n, 2) normalised (x, y) centres ``((j+0.5)/n, (i+0.5)/n)``, row-major."""
    c = (torch.arange(n, dtype=torch.float32) + 0.5) / n
    gy, gx = torch.meshgrid(c, c, indexing="ij")
    return torch.stack((gx.flatten(), gy.flatten()), dim=1)


def ltrb_to_xyxy(ltrb: Tensor) -> Tensor:
    """(B, 4, n, n) distances → (B, n·n, 4) normalised xyxy boxes ``(gx−l, gy−t, gx+r, gy+b)``."""
    n = ltrb.shape[-1]
    d = ltrb.flatten(2).transpose(1, 2)
    g = grid_centers(n).to(ltrb.device, ltrb.dtype)
    return torch.cat((g - d[..., :2], g + d[..., 2:]), dim=-1)


def foreground_score(cls: Tensor) -> Tensor:
    """(B, 1|2, n, n) logits → (B, n·n) foreground probabilities (sigmoid, or softmax index 1)."""
    if cls.shape[1] == 1:
        return torch.sigmoid(cls.flatten(1))
    return torch.softmax(cls.flatten(2), dim=1)[:, 1]


def hanning_window(n: int) -> np.ndarray:
    """(n·n,) flattened ``outer(hanning(n), hanning(n))`` (zero endpoints, peak ≈ 0.993 for n = 20)."""
    h = np.hanning(n)
    return np.outer(h, h).astype(np.float32).flatten()
