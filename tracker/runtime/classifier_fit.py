"""The first-frame classifier fit: the network's final classification layer refitted to one target.

The shipped network scores some targets near 0 even in the frame their template was cut from (it
learnt its few training targets more than template matching; BENCHMARKS.md, the self-match
probe). Its head ends in a 1×1 convolution over a hidden map (C channels per grid point); at
``initialize`` the tracker collects that map on search crops of the first frame around the target
and away from it, labels each grid point as the training does (inside the box, centerness > 0.01),
and refits the layer's C weights and bias by logistic regression from the trained values, pulled
back toward them by an L2 term. All numpy: 400 steps over 11 crops take ~80 ms, beside the
crops' network runs.
"""

from __future__ import annotations

import numpy as np

from tracker.runtime.backend import sigmoid


def grid_labels(box_xyxy: tuple[float, float, float, float], n: int) -> np.ndarray:
    """(n·n,) 0/1 labels of an n×n grid (row-major) for a box in normalised crop coordinates:
    1 where the point's centerness (FCOS, no square root) exceeds 0.01, as in training."""
    x1, y1, x2, y2 = (min(max(v, 0.0), 1.0) for v in box_xyxy)
    c = (np.arange(n) + 0.5) / n
    mesh_x, mesh_y = np.meshgrid(c, c)
    gx, gy = mesh_x.ravel(), mesh_y.ravel()
    left, right, top, bottom = gx - x1, x2 - gx, gy - y1, y2 - gy
    tiny = np.finfo(np.float64).tiny
    cx = np.clip(np.minimum(left, right), 0.0, None) / np.maximum(np.maximum(left, right), tiny)
    cy = np.clip(np.minimum(top, bottom), 0.0, None) / np.maximum(np.maximum(top, bottom), tiny)
    return (cx * cy > 0.01).astype(np.float64)


def fit_classifier(
    hidden: np.ndarray,
    labels: np.ndarray,
    initial: tuple[np.ndarray, float],
    steps: int,
    learning_rate: float,
    l2: float,
) -> tuple[np.ndarray, float]:
    """Logistic-regression refit of a final layer (weights (C,), bias) from ``initial``.

    ``hidden`` (M, C) feature rows and ``labels`` (M,) 0/1. Minimises the mean binary
    cross-entropy plus ``l2``·‖w − w₀‖² with ``steps`` Adam steps (β 0.9 / 0.999)."""
    x = np.asarray(hidden, dtype=np.float64)
    y = np.asarray(labels, dtype=np.float64)
    if x.ndim != 2 or y.shape != (x.shape[0],):
        raise ValueError(f"hidden must be (M, C) and labels (M,), got {x.shape} and {y.shape}")
    w0 = np.asarray(initial[0], dtype=np.float64)
    params = np.concatenate([w0, [float(initial[1])]])
    m, v = np.zeros_like(params), np.zeros_like(params)
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    for t in range(1, steps + 1):
        err = sigmoid(x @ params[:-1] + params[-1]) - y
        grad = np.concatenate([x.T @ err / len(y) + 2.0 * l2 * (params[:-1] - w0), [err.mean()]])
        m = beta1 * m + (1.0 - beta1) * grad
        v = beta2 * v + (1.0 - beta2) * grad * grad
        params = params - learning_rate * (m / (1.0 - beta1**t)) / (np.sqrt(v / (1.0 - beta2**t)) + eps)
    return params[:-1], float(params[-1])
