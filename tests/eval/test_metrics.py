"""OPE metrics against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tracker.eval.metrics import (
    CENTER_THRESHOLDS_PX,
    IOU_THRESHOLDS,
    NORM_THRESHOLDS,
    aggregate,
    aggregate_frames,
    center_error_px,
    iou,
    normalized_center_error,
    per_attribute,
    present_mask,
    score_sequence,
    size_bias,
)

NAN4 = [math.nan] * 4
SHIFT = np.array([100.0, 0.0, 0.0, 0.0])  # moves a box 100 px right


def test_threshold_grids_are_the_toolkits() -> None:
    assert len(IOU_THRESHOLDS) == 21 and IOU_THRESHOLDS[1] == pytest.approx(0.05)
    assert CENTER_THRESHOLDS_PX[0] == 0 and CENTER_THRESHOLDS_PX[-1] == 50 and len(CENTER_THRESHOLDS_PX) == 51
    assert NORM_THRESHOLDS[-1] == pytest.approx(0.5) and len(NORM_THRESHOLDS) == 51


def test_iou_hand_cases() -> None:
    pred = np.array([[0, 0, 10, 10], [5, 0, 10, 10], [20, 20, 5, 5], [0, 0, 10, 10], [2, 2, 4, 4]], float)
    gt = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 10], [10, 0, 10, 10], [0, 0, 10, 10]], float)
    # identical, half shifted (50 / 150), disjoint, touching edge, contained (16 / 100)
    np.testing.assert_allclose(iou(pred, gt), [1.0, 1 / 3, 0.0, 0.0, 0.16])


def test_iou_of_invalid_boxes_is_zero() -> None:
    pred = np.array([[0, 0, 0, 10], NAN4, [0, 0, -5, 10]], float)
    gt = np.array([[0, 0, 10, 10]] * 3, float)
    np.testing.assert_array_equal(iou(pred, gt), [0.0, 0.0, 0.0])


def test_center_errors() -> None:
    pred = np.array([[3, 4, 10, 10], [0, 0, 20, 20]], float)
    gt = np.array([[0, 0, 10, 10], [0, 0, 10, 10]], float)
    np.testing.assert_allclose(center_error_px(pred, gt), [5.0, math.hypot(5, 5)])
    # per-axis division by the GT size: (3/10, 4/10) -> 0.5; (5/10, 5/10) -> 0.7071
    np.testing.assert_allclose(normalized_center_error(pred, gt), [0.5, math.hypot(0.5, 0.5)])
    assert center_error_px(np.array([NAN4]), gt[:1])[0] == math.inf


def test_success_curve_and_auc_by_hand() -> None:
    gt = np.array([[0, 0, 10, 10]] * 3, float)
    pred = np.array([[0, 0, 10, 10], [5, 0, 10, 10], [50, 50, 10, 10]], float)  # IoU 1, 1/3, 0
    s = score_sequence("s", pred, gt)
    # success counts IoU > t: IoU 1 passes 20 of 21 thresholds (not t = 1), 1/3 passes t <= 0.30 (7)
    assert s.success_curve[0] == pytest.approx(2 / 3)
    assert s.success_curve[6] == pytest.approx(2 / 3)  # t = 0.30
    assert s.success_curve[7] == pytest.approx(1 / 3)  # t = 0.35
    assert s.success_curve[-1] == 0.0
    assert s.success_auc == pytest.approx(27 / 63)
    assert s.mean_iou == pytest.approx((1 + 1 / 3) / 3)


def test_precision_and_normalized_precision_by_hand() -> None:
    gt = np.array([[0, 0, 10, 10]] * 4, float)
    # centre errors 0, 2.5, 20, 30 px; normalised 0, 0.25, 2.0, 3.0
    pred = np.array([[0, 0, 10, 10], [2.5, 0, 10, 10], [20, 0, 10, 10], [30, 0, 10, 10]], float)
    s = score_sequence("s", pred, gt)
    assert s.precision_20 == pytest.approx(3 / 4)  # error <= 20 counts
    assert s.precision_curve[2] == pytest.approx(1 / 4)  # 2.5 > 2 px
    assert s.precision_curve[3] == pytest.approx(2 / 4)
    # 0 passes all 51 thresholds, 0.25 passes 0.25..0.50 (26), the others none
    assert s.norm_precision == pytest.approx((51 + 26) / (4 * 51))


def test_absent_frames_are_excluded() -> None:
    gt = np.array([[0, 0, 10, 10], NAN4, [0, 0, 0, 0], [0, 0, 10, 10]], float)
    pred = np.array([[0, 0, 10, 10], [500, 500, 1, 1], [500, 500, 1, 1], [0, 0, 10, 10]], float)
    s = score_sequence("s", pred, gt)
    assert s.frames_counted == 2
    assert s.success_auc == pytest.approx(20 / 21)
    assert s.precision_20 == 1.0
    np.testing.assert_array_equal(present_mask(gt), [True, False, False, True])


def test_pysot_rule_counts_absent_frames_as_success_misses_and_precision_hits() -> None:
    # 100 frames, target absent in 30; the tracker is exact where visible and holds its box after
    gt = np.tile([50.0, 50.0, 40.0, 40.0], (100, 1))
    gt[60:90] = np.nan
    pred = np.tile([50.0, 50.0, 40.0, 40.0], (100, 1))
    s = score_sequence("s", pred, gt, absent="pysot")
    assert s.frames_counted == 100
    assert s.success_auc == pytest.approx(0.7 * 20 / 21)  # pysot's toolkit gives 66.7
    assert s.precision_20 == 1.0 and s.norm_precision == 1.0
    assert s.precision_curve[0] == 1.0  # an absent frame is a hit even at 0 px (distance -1)
    assert s.mean_iou == 1.0  # over the frames with a present target
    excluded = score_sequence("s", pred, gt)
    assert excluded.frames_counted == 70 and excluded.success_auc == pytest.approx(20 / 21)
    pooled = aggregate_frames([(pred, gt), (pred[:10], gt[:10])], absent="pysot")
    assert pooled.frames_counted == 110 and pooled.success_curve[0] == pytest.approx(80 / 110)


def test_miss_rule_counts_absent_frames_as_misses_everywhere() -> None:
    # pytracking's LaSOT scoring: 10 frames, 5 absent, a tracker exact where the target is visible
    gt = np.tile([50.0, 50.0, 40.0, 40.0], (10, 1))
    gt[5:] = np.nan
    pred = np.tile([50.0, 50.0, 40.0, 40.0], (10, 1))
    s = score_sequence("s", pred, gt, absent="miss")
    assert s.frames_counted == 10
    assert s.success_auc == pytest.approx(0.5 * 20 / 21)  # 47.6, as pytracking gives
    assert s.precision_20 == 0.5 and s.precision_curve[-1] == 0.5
    assert s.norm_precision == pytest.approx(0.5)
    assert s.mean_iou == 1.0


def test_absent_rules_agree_without_absent_frames() -> None:
    rng = np.random.default_rng(3)
    gt = np.column_stack([rng.uniform(0, 50, (30, 2)), rng.uniform(5, 30, (30, 2))])
    pred = gt + rng.normal(0, 5, gt.shape)
    a = score_sequence("s", pred, gt)
    for rule in ("pysot", "miss"):
        b = score_sequence("s", pred, gt, absent=rule)
        for curve in ("success_curve", "precision_curve", "norm_precision_curve"):
            np.testing.assert_array_equal(getattr(a, curve), getattr(b, curve))
    with pytest.raises(ValueError, match="absent-frame rule 'otb'"):
        score_sequence("s", pred, gt, absent="otb")


def test_all_absent_or_mismatched_input_is_an_error() -> None:
    with pytest.raises(ValueError, match="no frame"):
        score_sequence("s", np.zeros((2, 4)), np.array([NAN4, NAN4]))
    with pytest.raises(ValueError, match="2 predicted boxes for 3"):
        score_sequence("s", np.zeros((2, 4)), np.ones((3, 4)))
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        iou(np.zeros((2, 3)), np.zeros((2, 3)))


def test_sequence_mean_differs_from_frame_pooling() -> None:
    gt_long = np.array([[0, 0, 10, 10]] * 9, float)
    gt_short = np.array([[0, 0, 10, 10]], float)
    a = score_sequence("long", gt_long.copy(), gt_long)  # all perfect
    b = score_sequence("short", gt_short + SHIFT, gt_short)  # all missed
    mean = aggregate([a, b])
    pooled = aggregate_frames([(gt_long.copy(), gt_long), (gt_short + SHIFT, gt_short)])
    assert mean.precision_20 == pytest.approx(0.5)
    assert pooled.precision_20 == pytest.approx(0.9)
    assert mean.success_auc == pytest.approx(0.5 * 20 / 21)
    assert mean.sequences == 2 and mean.frames_counted == 10


def test_size_bias_is_the_median_log_area_ratio_on_target() -> None:
    gt = np.tile([100.0, 100.0, 40.0, 40.0], (5, 1))
    pred = gt.copy()
    pred[0, 2:] = [36.0, 36.0]  # 0.81 of the area, IoU 0.81
    pred[1, 2:] = [32.0, 32.0]  # 0.64
    pred[2, 2:] = [32.0, 32.0]
    pred[3] = [400.0, 400.0, 10.0, 10.0]  # off target: not counted, however small
    pred[4] = [400.0, 400.0, 10.0, 10.0]
    assert size_bias(pred, gt) == pytest.approx(math.log(0.64))
    assert score_sequence("s", pred, gt).size_bias == pytest.approx(math.log(0.64))
    assert math.isnan(size_bias(pred[3:], gt[3:]))
    assert size_bias(gt, gt) == 0.0


def test_per_attribute_groups_sequences() -> None:
    gt = np.array([[0, 0, 10, 10]] * 2, float)
    good = score_sequence("good", gt.copy(), gt)
    bad = score_sequence("bad", gt + SHIFT, gt)
    table = per_attribute([good, bad], {"good": ["SV", "LR"], "bad": ["SV"]})
    assert list(table) == ["LR", "SV"]
    assert table["LR"].precision_20 == 1.0 and table["LR"].sequences == 1
    assert table["SV"].precision_20 == 0.5 and table["SV"].sequences == 2


box = st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(0.5, 60), st.floats(0.5, 60)).map(
    lambda b: np.array([b], float)
)


@given(box, box)
def test_iou_is_symmetric_and_bounded(a: np.ndarray, b: np.ndarray) -> None:
    v = iou(a, b)[0]
    assert 0.0 <= v <= 1.0
    assert v == pytest.approx(iou(b, a)[0])
    assert iou(a, a)[0] == pytest.approx(1.0)
