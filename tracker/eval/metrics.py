"""One-pass evaluation (OPE) metrics on the OTB / UAV123 / LaSOT threshold grids.

Boxes are ``(x, y, w, h)`` rows in pixels. Ground-truth rows that are not finite or have no area mark
frames where the target is absent. The toolkits disagree on those frames, so the rule is a choice
(``absent``, one of :data:`ABSENT_RULES`):

- ``"exclude"`` (default): absent frames are left out of every metric, as GOT-10k's toolkit does
  (which also leaves out frame 1; here the first frame always counts).
- ``"pysot"``: every frame counts, as in pysot's OPE benchmark (used for the UAV123, UAV123@10fps,
  UAV20L, DTB70 and OTB figures of most papers): an absent frame is a miss in the success curve
  (IoU -1) and a hit at every threshold of both precision curves (distance -1).
- ``"miss"``: every frame counts and an absent frame is a miss in all three curves, as pytracking
  scores LaSOT (IoU -1, centre distance +inf): a tracker is never rewarded for a box on nothing.

Normalised precision (``norm_precision``) is the area under its curve over 0..0.5, as the LaSOT
and TrackingNet papers define it and as the peers' reference figures were measured; pysot and
pytracking print the curve's value at 0.2 instead, which is higher (4–9 points on our runs).

On sequences without absent frames both rules give the same numbers. A sequence's curves are
fractions of its counted frames; a dataset's curves are the mean of its sequences' curves (the
toolkits' convention, so long sequences do not outweigh short ones).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

# Threshold grids of the standard toolkits.
IOU_THRESHOLDS = np.linspace(0.0, 1.0, 21)  # 0:0.05:1, success counts IoU > t
CENTER_THRESHOLDS_PX = np.arange(0, 51, dtype=np.float64)  # 0..50 px, precision counts error <= t
NORM_THRESHOLDS = np.arange(0, 51, dtype=np.float64) / 100.0  # 0:0.01:0.5
PRECISION_AT_PX = 20.0

ABSENT_RULES = ("exclude", "pysot", "miss")


def _as_boxes(boxes: np.ndarray | Sequence[Sequence[float]], what: str) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"{what} must have shape (N, 4), got {arr.shape}")
    return arr


def present_mask(gt: np.ndarray) -> np.ndarray:
    """Frames whose ground truth shows the target: finite values and positive width and height."""
    gt = _as_boxes(gt, "ground truth")
    with np.errstate(invalid="ignore"):
        return np.all(np.isfinite(gt), axis=1) & (gt[:, 2] > 0) & (gt[:, 3] > 0)


def iou(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-row intersection over union of two (N, 4) box arrays; 0 where either box is invalid."""
    pred = _as_boxes(pred, "predictions")
    gt = _as_boxes(gt, "ground truth")
    if pred.shape != gt.shape:
        raise ValueError(f"predictions {pred.shape} and ground truth {gt.shape} differ in shape")
    with np.errstate(invalid="ignore"):
        x1 = np.maximum(pred[:, 0], gt[:, 0])
        y1 = np.maximum(pred[:, 1], gt[:, 1])
        x2 = np.minimum(pred[:, 0] + pred[:, 2], gt[:, 0] + gt[:, 2])
        y2 = np.minimum(pred[:, 1] + pred[:, 3], gt[:, 1] + gt[:, 3])
        inter = np.clip(x2 - x1, 0.0, None) * np.clip(y2 - y1, 0.0, None)
        union = pred[:, 2] * pred[:, 3] + gt[:, 2] * gt[:, 3] - inter
        out = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    valid = present_mask(pred) & present_mask(gt)
    return np.where(valid, np.clip(out, 0.0, 1.0), 0.0)


def _centers(boxes: np.ndarray) -> np.ndarray:
    return boxes[:, :2] + boxes[:, 2:] / 2.0


def center_error_px(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Euclidean distance between box centres, in pixels; +inf where the prediction is not finite."""
    pred = _as_boxes(pred, "predictions")
    gt = _as_boxes(gt, "ground truth")
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(_centers(pred) - _centers(gt), axis=1)
    return np.where(np.isfinite(err), err, np.inf)


def normalized_center_error(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Centre distance with each axis divided by the ground-truth size (TrackingNet / LaSOT)."""
    pred = _as_boxes(pred, "predictions")
    gt = _as_boxes(gt, "ground truth")
    with np.errstate(invalid="ignore", divide="ignore"):
        err = np.linalg.norm((_centers(pred) - _centers(gt)) / gt[:, 2:], axis=1)
    return np.where(np.isfinite(err), err, np.inf)


@dataclass(frozen=True, eq=False)
class SequenceScores:
    """Curves and summary numbers of one tracker on one sequence (fractions in [0, 1])."""

    name: str
    frames_counted: int  # frames in the curves' denominators (all frames under "pysot" and "miss")
    success_curve: np.ndarray  # over IOU_THRESHOLDS
    precision_curve: np.ndarray  # over CENTER_THRESHOLDS_PX
    norm_precision_curve: np.ndarray  # over NORM_THRESHOLDS
    mean_iou: float  # over the frames with a present target, whatever the absent rule
    # Median log(predicted area / true area) over frames on target (IoU > ON_TARGET_IOU): a box
    # convention the tracker keeps apart from the annotation's (0 = none; NaN: never on target).
    size_bias: float = float("nan")

    @property
    def success_auc(self) -> float:
        return float(np.mean(self.success_curve))

    @property
    def precision_20(self) -> float:
        return float(self.precision_curve[int(PRECISION_AT_PX)])

    @property
    def norm_precision(self) -> float:
        return float(np.mean(self.norm_precision_curve))


ON_TARGET_IOU = 0.3


def size_bias(pred: np.ndarray, gt: np.ndarray, ious: np.ndarray | None = None) -> float:
    """Median log area ratio of predicted to true boxes on the frames with IoU > ON_TARGET_IOU
    (``ious``: their IoUs when already computed)."""
    on = (iou(pred, gt) if ious is None else ious) > ON_TARGET_IOU
    if not on.any():
        return float("nan")
    return float(np.median(np.log((pred[on, 2] * pred[on, 3]) / (gt[on, 2] * gt[on, 3]))))


def score_sequence(name: str, pred: np.ndarray, gt: np.ndarray, absent: str = "exclude") -> SequenceScores:
    """Scores of one sequence; ``absent`` is the rule for frames where the ground truth marks the
    target absent (module docstring)."""
    if absent not in ABSENT_RULES:
        raise ValueError(f"unknown absent-frame rule {absent!r}; choose from {', '.join(ABSENT_RULES)}")
    pred = _as_boxes(pred, "predictions")
    gt = _as_boxes(gt, "ground truth")
    if len(pred) != len(gt):
        raise ValueError(f"{name}: {len(pred)} predicted boxes for {len(gt)} ground-truth frames")
    keep = present_mask(gt)
    if not keep.any():
        raise ValueError(f"{name}: no frame with a present target to score")
    p, g = pred[keep], gt[keep]
    ious = iou(p, g)
    err = center_error_px(p, g)
    nerr = normalized_center_error(p, g)
    success = (ious[None, :] > IOU_THRESHOLDS[:, None]).sum(axis=1)
    precision = (err[None, :] <= CENTER_THRESHOLDS_PX[:, None]).sum(axis=1)
    norm_precision = (nerr[None, :] <= NORM_THRESHOLDS[:, None]).sum(axis=1)
    n = int(keep.sum())
    if absent == "pysot":  # absent frames: no success, a precision hit at every threshold
        precision = precision + (len(gt) - n)
        norm_precision = norm_precision + (len(gt) - n)
        n = len(gt)
    elif absent == "miss":  # absent frames: counted, and a miss in every curve
        n = len(gt)
    return SequenceScores(
        name=name,
        frames_counted=n,
        success_curve=success / n,
        precision_curve=precision / n,
        norm_precision_curve=norm_precision / n,
        mean_iou=float(ious.mean()),
        size_bias=size_bias(p, g, ious),
    )


@dataclass(frozen=True, eq=False)
class AggregateScores:
    """Mean curves over a set of sequences and the summary numbers read off them."""

    sequences: int
    frames_counted: int
    success_curve: np.ndarray
    precision_curve: np.ndarray
    norm_precision_curve: np.ndarray

    @property
    def success_auc(self) -> float:
        return float(np.mean(self.success_curve))

    @property
    def precision_20(self) -> float:
        return float(self.precision_curve[int(PRECISION_AT_PX)])

    @property
    def norm_precision(self) -> float:
        return float(np.mean(self.norm_precision_curve))


def aggregate(scores: Sequence[SequenceScores]) -> AggregateScores:
    """Average the per-sequence curves (each sequence weighs the same)."""
    if not scores:
        raise ValueError("no sequence scores to aggregate")
    return AggregateScores(
        sequences=len(scores),
        frames_counted=sum(s.frames_counted for s in scores),
        success_curve=np.mean([s.success_curve for s in scores], axis=0),
        precision_curve=np.mean([s.precision_curve for s in scores], axis=0),
        norm_precision_curve=np.mean([s.norm_precision_curve for s in scores], axis=0),
    )


def aggregate_frames(
    pairs: Sequence[tuple[np.ndarray, np.ndarray]], absent: str = "exclude"
) -> AggregateScores:
    """Pool every counted frame of all sequences into one curve (each frame weighs the same)."""
    if not pairs:
        raise ValueError("no sequences to pool")
    pred = np.concatenate([_as_boxes(p, "predictions") for p, _ in pairs])
    gt = np.concatenate([_as_boxes(g, "ground truth") for _, g in pairs])
    pooled = score_sequence("pooled", pred, gt, absent)
    return AggregateScores(
        sequences=len(pairs),
        frames_counted=pooled.frames_counted,
        success_curve=pooled.success_curve,
        precision_curve=pooled.precision_curve,
        norm_precision_curve=pooled.norm_precision_curve,
    )


def per_attribute(
    scores: Sequence[SequenceScores], attributes: Mapping[str, Sequence[str]]
) -> dict[str, AggregateScores]:
    """Mean curves over the sequences carrying each attribute; sorted by attribute code."""
    groups: dict[str, list[SequenceScores]] = {}
    for s in scores:
        for code in attributes.get(s.name, ()):
            groups.setdefault(code, []).append(s)
    return {code: aggregate(groups[code]) for code in sorted(groups)}
