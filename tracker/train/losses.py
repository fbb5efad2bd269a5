"""Training loss (spec §9.2): λ_cls·cls + λ_giou·(1 − GIoU) + λ_L1·L1, over the score grid."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from tracker.model.decode import ltrb_to_xyxy
from tracker.train.labels import GridLabels


@dataclass(frozen=True)
class LossWeights:
    cls: float = 5.0
    giou: float = 2.0
    l1: float = 2.0


@dataclass(frozen=True, eq=False)
class LossTerms:
    """The weighted total and its unweighted parts (scalar tensors)."""

    total: Tensor
    cls: Tensor
    giou: Tensor
    l1: Tensor


def giou(a: Tensor, b: Tensor) -> Tensor:
    """Generalised IoU of matching xyxy boxes (..., 4) → (...)."""
    area_a = (a[..., 2] - a[..., 0]).clamp(min=0) * (a[..., 3] - a[..., 1]).clamp(min=0)
    area_b = (b[..., 2] - b[..., 0]).clamp(min=0) * (b[..., 3] - b[..., 1]).clamp(min=0)
    lt = torch.maximum(a[..., :2], b[..., :2])
    rb = torch.minimum(a[..., 2:], b[..., 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=-1)
    union = area_a + area_b - inter
    iou = inter / union.clamp(min=1e-7)
    hull = (torch.maximum(a[..., 2:], b[..., 2:]) - torch.minimum(a[..., :2], b[..., :2])).clamp(min=0)
    hull_area = hull.prod(dim=-1)
    return iou - (hull_area - union) / hull_area.clamp(min=1e-7)


def classification_loss(cls_logits: Tensor, labels: GridLabels) -> Tensor:
    """BCE-with-logits (1 channel) or 2-way cross-entropy (2 channels), mean over all points."""
    if cls_logits.shape[1] == 1:
        return F.binary_cross_entropy_with_logits(cls_logits.flatten(1), labels.cls)
    logits = cls_logits.flatten(2)  # (B, 2, n·n)
    return F.cross_entropy(logits, labels.cls.long())


def tracking_loss(cls_logits: Tensor, ltrb: Tensor, labels: GridLabels, w: LossWeights) -> LossTerms:
    """Loss of head outputs ``cls_logits`` (B, 1|2, n, n) and ``ltrb`` (B, 4, n, n) against labels.

    GIoU and L1 (sum over the 4 coordinates) are averaged over the regression mask; the mask count
    is kept ≥ 1 so a batch without inside points gives a zero box loss, not NaN.
    """
    cls_logits = cls_logits.float()
    pred = ltrb_to_xyxy(ltrb.float())  # (B, n·n, 4)
    gt = labels.gt_xyxy[:, None, :].expand_as(pred)
    mask = labels.reg_mask.to(pred.dtype)
    count = mask.sum().clamp(min=1.0)
    l_cls = classification_loss(cls_logits, labels)
    l_giou = ((1.0 - giou(pred, gt)) * mask).sum() / count
    l_l1 = ((pred - gt).abs().sum(dim=-1) * mask).sum() / count
    total = w.cls * l_cls + w.giou * l_giou + w.l1 * l_l1
    return LossTerms(total=total, cls=l_cls, giou=l_giou, l1=l_l1)
