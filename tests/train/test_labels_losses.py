"""Labels (spec §9.1) and losses (§9.2) against hand-computed cases."""

from __future__ import annotations

import math

import pytest
import torch

from tracker.train.labels import build_labels, centerness
from tracker.train.losses import LossWeights, giou, tracking_loss
from tracker.train.trainer import on_off_target_scores


def test_centerness_hand_values():
    # 4×4 grid: centres at 0.125, 0.375, 0.625, 0.875. Box x 0.25..0.75, y 0.25..0.75.
    ctr = centerness(torch.tensor([[0.25, 0.25, 0.75, 0.75]]), 4).view(4, 4)
    # point (0.375, 0.375): l = t = 0.125, r = b = 0.375 → (1/3)·(1/3)
    assert ctr[1, 1].item() == pytest.approx(1 / 9)
    assert ctr[1, 2].item() == pytest.approx(1 / 9)
    assert ctr[0, 0].item() == 0.0  # outside
    assert ctr[0, 1].item() == 0.0  # outside in y


def test_labels_threshold_and_mask():
    # Box x 0.3..0.8, y 0.3..0.8 on a 4×4 grid.
    labels = build_labels(torch.tensor([[0.3, 0.3, 0.5, 0.5]]), 4)
    cls = labels.cls.view(4, 4)
    mask = labels.reg_mask.view(4, 4)
    # point (0.375, 0.375): l = 0.075, r = 0.425 → 0.1765²  ≈ 0.031 > 0.01 → positive
    assert cls[1, 1] == 1 and mask[1, 1]
    # point (0.625, 0.375): cx = 0.175/0.325, cy = 0.075/0.425 → 0.095 > 0.01
    assert cls[1, 2] == 1
    assert cls.sum() == 4 and mask.sum() == 4
    assert torch.allclose(labels.gt_xyxy, torch.tensor([[0.3, 0.3, 0.8, 0.8]]))


def test_labels_weak_centerness_is_negative_but_regressed():
    # Box 0.37..0.9: point 0.375 has l = 0.005, r = 0.525 → (0.005/0.525)² ≈ 9e-5 < 0.01.
    labels = build_labels(torch.tensor([[0.37, 0.37, 0.53, 0.53]]), 4)
    ctr = centerness(labels.gt_xyxy, 4).view(4, 4)
    assert ctr[1, 1].item() == pytest.approx((0.005 / 0.525) ** 2, rel=1e-4)
    assert labels.reg_mask.view(4, 4)[1, 1] and labels.cls.view(4, 4)[1, 1] == 0
    # point 0.625: (0.255/0.275)² ≈ 0.86 → positive
    assert labels.cls.view(4, 4)[2, 2] == 1


def test_labels_clamp_box_to_crop():
    labels = build_labels(torch.tensor([[-0.2, 0.5, 0.6, 0.7]]), 4)
    assert torch.allclose(labels.gt_xyxy, torch.tensor([[0.0, 0.5, 0.4, 1.0]]))


def test_giou_hand_values():
    a = torch.tensor([0.0, 0.0, 2.0, 2.0])
    assert giou(a, a).item() == pytest.approx(1.0)
    # Overlap 1×1 = 1, union 4 + 4 − 1 = 7, hull 3×3 = 9 → 1/7 − 2/9
    b = torch.tensor([1.0, 1.0, 3.0, 3.0])
    assert giou(a, b).item() == pytest.approx(1 / 7 - 2 / 9)
    # Disjoint: union 2, hull 3×1 → 0 − 1/3
    c, d = torch.tensor([0.0, 0.0, 1.0, 1.0]), torch.tensor([2.0, 0.0, 3.0, 1.0])
    assert giou(c, d).item() == pytest.approx(-1 / 3)


def _perfect_ltrb(gt, n):
    c = (torch.arange(n) + 0.5) / n
    gy, gx = torch.meshgrid(c, c, indexing="ij")
    ltrb = torch.stack((gx - gt[0], gy - gt[1], gt[2] - gx, gt[3] - gy)).clamp(min=0)
    return ltrb[None]


def test_loss_perfect_boxes_leave_only_classification():
    box = torch.tensor([[0.3, 0.3, 0.5, 0.5]])
    labels = build_labels(box, 4)
    ltrb = _perfect_ltrb(labels.gt_xyxy[0], 4)
    cls = torch.zeros(1, 1, 4, 4)  # logit 0 → BCE = ln 2 everywhere
    t = tracking_loss(cls, ltrb, labels, LossWeights())
    assert t.giou.item() == pytest.approx(0.0, abs=1e-6)
    assert t.l1.item() == pytest.approx(0.0, abs=1e-6)
    assert t.cls.item() == pytest.approx(math.log(2))
    assert t.total.item() == pytest.approx(5 * math.log(2))


def test_loss_box_terms_hand_values():
    # One inside point set (box covers the 4 central points of a 4×4 grid); all ltrb = 0, so each
    # prediction is the grid point itself: L1 = |g−x1| + |g−y1| + |g−x2| + |g−y2| = 2·0.5 = 1.0 for
    # every inside point of the box 0.3..0.8 (per axis |g−0.3| + |g−0.8| = 0.5 for g in [0.3, 0.8]).
    labels = build_labels(torch.tensor([[0.3, 0.3, 0.5, 0.5]]), 4)
    ltrb = torch.zeros(1, 4, 4, 4)
    t = tracking_loss(torch.zeros(1, 1, 4, 4), ltrb, labels, LossWeights())
    assert t.l1.item() == pytest.approx(1.0)
    # Degenerate point box inside gt: IoU 0, hull = gt (0.25 area), union = 0.25 → GIoU 0 → loss 1
    assert t.giou.item() == pytest.approx(1.0)
    assert t.total.item() == pytest.approx(5 * math.log(2) + 2 * 1.0 + 2 * 1.0)


def test_loss_softmax_classification_for_siamtpn():
    labels = build_labels(torch.tensor([[0.3, 0.3, 0.5, 0.5]]), 4)
    cls = torch.zeros(1, 2, 4, 4)  # equal logits → CE = ln 2
    t = tracking_loss(cls, torch.zeros(1, 4, 4, 4), labels, LossWeights())
    assert t.cls.item() == pytest.approx(math.log(2))


def test_loss_without_inside_points_is_finite():
    # A box between grid points has no strictly-inside point: box terms are 0, not NaN.
    labels = build_labels(torch.tensor([[0.01, 0.01, 0.05, 0.05]]), 4)
    assert labels.reg_mask.sum() == 0
    t = tracking_loss(torch.zeros(1, 1, 4, 4), torch.rand(1, 4, 4, 4), labels, LossWeights())
    assert torch.isfinite(t.total) and t.giou.item() == 0.0 and t.l1.item() == 0.0


def test_on_and_off_target_scores():
    # 4 × 4 grid; sample 0 has a target over the centre 2 × 2 points, sample 1 none.
    boxes = torch.tensor([[0.25, 0.25, 0.5, 0.5], [0.0, 0.0, 0.0, 0.0]])
    labels = build_labels(boxes, 4)
    score = torch.zeros(2, 16)
    score[0, 5] = 0.7  # (1, 1): inside the box, positive
    score[0, 0] = 0.4  # (0, 0): outside the box
    score[0, 15] = 0.2
    score[1, 3] = 0.9
    on, off = on_off_target_scores(score, labels)
    assert labels.cls[0, 5] == 1 and not labels.reg_mask[0, 0]
    assert on[0] == pytest.approx(0.7) and off[0] == pytest.approx(0.4)
    assert math.isnan(float(on[1])) and off[1] == pytest.approx(0.9)  # no target: nothing is on it
