"""Training labels on the score grid (spec §9.1)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from tracker.model.decode import grid_centers


@dataclass(frozen=True, eq=False)
class GridLabels:
    """Per-point labels for a batch on an n×n grid (row-major points).

    ``cls`` (B, n·n) float 0/1, ``reg_mask`` (B, n·n) bool, ``gt_xyxy`` (B, 4) clamped to [0, 1].
    """

    cls: Tensor
    reg_mask: Tensor
    gt_xyxy: Tensor


def xywh_to_xyxy_clamped(box_xywh: Tensor) -> Tensor:
    """(B, 4) normalised x, y, w, h → x1, y1, x2, y2 clamped to [0, 1]."""
    x1y1 = box_xywh[:, :2]
    return torch.cat((x1y1, x1y1 + box_xywh[:, 2:]), dim=1).clamp(0.0, 1.0)


def centerness(gt_xyxy: Tensor, n: int) -> Tensor:
    """FCOS-style centerness without the square root, (B, n·n); 0 outside the box."""
    g = grid_centers(n).to(gt_xyxy.device, gt_xyxy.dtype)
    gx, gy = g[None, :, 0], g[None, :, 1]
    l = gx - gt_xyxy[:, 0:1]  # noqa: E741
    t = gy - gt_xyxy[:, 1:2]
    r = gt_xyxy[:, 2:3] - gx
    b = gt_xyxy[:, 3:4] - gy
    tiny = torch.finfo(gt_xyxy.dtype).tiny
    cx = torch.minimum(l, r).clamp(min=0) / torch.maximum(l, r).clamp(min=tiny)
    cy = torch.minimum(t, b).clamp(min=0) / torch.maximum(t, b).clamp(min=tiny)
    return cx * cy


def build_labels(box_xywh: Tensor, n: int, cls_threshold: float = 0.01) -> GridLabels:
    """cls = centerness > 0.01, regression mask = centerness > 0 (strictly inside the box)."""
    gt = xywh_to_xyxy_clamped(box_xywh)
    ctr = centerness(gt, n)
    return GridLabels(cls=(ctr > cls_threshold).to(box_xywh.dtype), reg_mask=ctr > 0, gt_xyxy=gt)
