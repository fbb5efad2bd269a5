"""Self-match probe: how the network scores a target against its own template.

Every ``every`` frames the target's template is cut from frame t at its ground-truth box, and the
network scores the search crop around the ground truth of frame t + gap (gap 0: the very frame the
template came from). The probe reads the best score at a grid point inside the target's box (on)
and the best one away from it, beyond twice the box (off: other objects, background).
A network that matches its templates scores near 1 wherever the target is visible; one that learnt
what its training targets look like scores them near 1 and unseen targets low, whatever the
template says (the shipped model: 0.95 on its training sequences, 0.62 on held-out ones at gap 0).
It needs no tracking run, so it takes a minute where a TRE evaluation takes several.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass

import numpy as np

from tracker.eval.metrics import present_mask
from tracker.eval.sequences import Sequence
from tracker.runtime.backend import Feature, InferenceBackend
from tracker.runtime.config import TrackerConfig
from tracker.runtime.crops import crop_image, normalize


@dataclass(frozen=True)
class SelfMatch:
    """Probe scores of one sequence, per gap: one value per probed frame pair, on and off the target."""

    sequence: str
    scores: dict[int, np.ndarray]
    off: dict[int, np.ndarray]


def self_match(
    backend: InferenceBackend,
    config: TrackerConfig,
    sequence: Sequence,
    every: int = 15,
    gaps: SequenceABC[int] = (0, 3, 10),
) -> SelfMatch:
    """Probe ``sequence`` (see the module doc); frames where the target is absent are skipped."""
    if every < 1:
        raise ValueError(f"every must be ≥ 1, got {every}")
    if not gaps or min(gaps) < 0:
        raise ValueError(f"gaps must be non-negative, got {list(gaps)}")
    gt = sequence.gt
    visible = present_mask(gt)
    reach = max(gaps)
    templates: deque[tuple[int, Feature]] = deque()
    scores: dict[int, list[float]] = {g: [] for g in gaps}
    off: dict[int, list[float]] = {g: [] for g in gaps}
    n = backend.search_size // 16
    factor = config.crops.search_factor
    for j, frame in enumerate(sequence.frames):
        if j % every == 0 and visible[j]:
            crop, _ = crop_image(frame, _box(gt[j]), config.crops.template_factor, backend.template_size)
            templates.append((j, backend.encode_template(normalize(crop))))
        while templates and templates[0][0] < j - reach:
            templates.popleft()
        if not visible[j]:
            continue
        pairs = [(t, feat) for t, feat in templates if j - t in scores]
        if not pairs:
            continue
        box = _box(gt[j])
        crop, _ = crop_image(frame, box, factor, backend.search_size)
        search = normalize(crop)
        inside = _inside_box(n, box, factor)
        away = ~_inside_box(n, box, factor / 2.0)
        for t, feat in pairs:
            score, _ = backend.track(search, [feat] * backend.num_templates)
            p = np.asarray(score, dtype=np.float64)
            scores[j - t].append(float(p[inside].max()))
            off[j - t].append(float(p[away].max()) if away.any() else float("nan"))
    return SelfMatch(
        sequence.name,
        {g: np.asarray(v) for g, v in scores.items()},
        {g: np.asarray(v) for g, v in off.items()},
    )


def summary_rows(results: list[SelfMatch], threshold: float = 0.5) -> list[dict[str, object]]:
    """One row per sequence and one for all: per gap the mean score on the target, the share of it
    above ``threshold``, the mean score off the target and the share of pairs where on beats off."""
    rows: list[dict[str, object]] = []
    gaps = sorted({g for r in results for g in r.scores})
    for name, parts in [*((r.sequence, [r]) for r in results), ("all", results)]:
        row: dict[str, object] = {"sequence": name}
        for g in gaps:
            values = np.concatenate([r.scores[g] for r in parts if g in r.scores] or [np.zeros(0)])
            away = np.concatenate([r.off[g] for r in parts if g in r.off] or [np.zeros(0)])
            row[f"gap{g}_mean"] = float(values.mean()) if values.size else float("nan")
            row[f"gap{g}_above"] = float((values > threshold).mean()) if values.size else float("nan")
            row[f"gap{g}_off_mean"] = float(np.nanmean(away)) if np.isfinite(away).any() else float("nan")
            paired = np.isfinite(away)
            row[f"gap{g}_wins"] = (
                float((values[paired] > away[paired]).mean()) if paired.any() else float("nan")
            )
            row[f"gap{g}_count"] = int(values.size)
        rows.append(row)
    return rows


def _inside_box(n: int, box: tuple[float, float, float, float], factor: float) -> np.ndarray:
    """(n·n,) mask of the grid points inside ``box`` in a crop centred on it at ``factor``; the
    four central points when none is (a box narrower than a grid step)."""
    side = np.sqrt(box[2] * box[3])
    half_w, half_h = 0.5 * box[2] / side / factor, 0.5 * box[3] / side / factor  # crop units
    c = (np.arange(n) + 0.5) / n - 0.5
    mask = (np.abs(c)[:, None] <= half_h) & (np.abs(c)[None, :] <= half_w)
    if not mask.any():
        mask[(n - 1) // 2 : n // 2 + 1, (n - 1) // 2 : n // 2 + 1] = True
    return mask.reshape(-1)


def _box(row: np.ndarray) -> tuple[float, float, float, float]:
    x, y, w, h = (float(v) for v in row)
    return (x, y, w, h)
