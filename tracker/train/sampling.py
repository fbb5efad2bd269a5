"""Frame samplers (spec §9.3): ``trident_pro`` (T-SiamTPN) and ``causal`` (SiamTPN), dataset mixing.

Every draw takes an explicit ``numpy.random.Generator``; the training data derive it from the sample's
global index, so a sample is a pure function of (seed, index) and resuming needs no sampler state
beyond the step counter.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tracker.train.sequences import TrackingDataset, TrainSequence

MIN_SEQUENCE_FRAMES = 20


@dataclass(frozen=True)
class FrameDraw:
    """Frame indices of one sample: templates in slot order, then the search frame(s)."""

    template_ids: tuple[int, ...]
    search_ids: tuple[int, ...]


def _uniform_visible(rng: np.random.Generator, visible: np.ndarray, lo: int, hi: int) -> int | None:
    """A uniform visible index in [lo, hi) clamped to the sequence, or None when there is none."""
    lo, hi = max(lo, 0), min(hi, len(visible))
    if hi <= lo:
        return None
    idx = np.flatnonzero(visible[lo:hi])
    if len(idx) == 0:
        return None
    return lo + int(idx[rng.integers(len(idx))])


@dataclass(frozen=True)
class TridentProSampler:
    """Static template + dynamic templates near the search frame (T-SiamTPN, ``trident_pro``).

    The static template t0 and the search frame s are independent uniform visible frames; each
    dynamic template is uniform in ``[s − gap, s)`` when t0 < s, else in ``[s, s + gap)``, and may be
    an invisible frame. Slots: [t0, d1..dM]. With ``num_search`` > 1 (template crops shared by
    several searches) the extra search frames are further uniform visible frames, and the dynamic
    templates are placed relative to the first one only.
    """

    gaps: tuple[int, ...] = (150, 150, 150, 150)
    num_search: int = 1

    @property
    def num_templates(self) -> int:
        return 1 + len(self.gaps)

    def draw(self, rng: np.random.Generator, seq: TrainSequence, max_tries: int = 100) -> FrameDraw | None:
        if seq.is_image:
            return FrameDraw((0,) * self.num_templates, (0,) * self.num_search)
        n = len(seq)
        for _ in range(max_tries):
            t0 = _uniform_visible(rng, seq.visible, 0, n)
            searches = [_uniform_visible(rng, seq.visible, 0, n) for _ in range(self.num_search)]
            if t0 is None or any(s is None for s in searches):
                return None
            s = int(searches[0])  # type: ignore[arg-type]
            dyn: list[int] = []
            for gap in self.gaps:
                lo, hi = (s - gap, s) if t0 < s else (s, s + gap)
                lo, hi = max(lo, 0), min(hi, n)
                if hi <= lo:
                    break
                dyn.append(int(rng.integers(lo, hi)))
            if len(dyn) == len(self.gaps):
                return FrameDraw((t0, *dyn), tuple(int(v) for v in searches))  # type: ignore[arg-type]
        return None


@dataclass(frozen=True)
class CausalSampler:
    """SiamTPN: one template t, one search frame in ``[t+1, t+max_gap+δ)`` (δ += 5 per failure)."""

    max_gap: int = 200
    num_search: int = 1

    @property
    def num_templates(self) -> int:
        return 1

    def draw(self, rng: np.random.Generator, seq: TrainSequence, max_tries: int = 100) -> FrameDraw | None:
        if seq.is_image:
            return FrameDraw((0,), (0,) * self.num_search)
        n = len(seq)
        extra = 0
        for _ in range(max_tries):
            t = _uniform_visible(rng, seq.visible, 0, n)
            if t is None:
                return None
            searches = [
                _uniform_visible(rng, seq.visible, t + 1, t + self.max_gap + extra)
                for _ in range(self.num_search)
            ]
            if all(s is not None for s in searches):
                return FrameDraw((t,), tuple(int(s) for s in searches))  # type: ignore[arg-type]
            extra += 5
        return None


FrameSampler = TridentProSampler | CausalSampler


def build_sampler(name: str, num_templates: int, max_gap: int, num_search: int = 1) -> FrameSampler:
    if name == "trident_pro":
        if num_templates < 1:
            raise ValueError(f"trident_pro needs at least one template, got {num_templates}")
        return TridentProSampler(gaps=(max_gap,) * (num_templates - 1), num_search=num_search)
    if name == "causal":
        if num_templates != 1:
            raise ValueError(f"the causal sampler draws one template, not {num_templates}")
        return CausalSampler(max_gap=max_gap, num_search=num_search)
    raise ValueError(f"unknown sampler {name!r} (expected 'trident_pro' or 'causal')")


@dataclass(frozen=True, eq=False)
class DatasetMix:
    """Pick a dataset with probability ∝ its ratio, then a uniform sequence (spec §9.3)."""

    datasets: Sequence[TrackingDataset]
    ratios: Sequence[float]

    def __post_init__(self) -> None:
        if len(self.datasets) != len(self.ratios) or not self.datasets:
            raise ValueError("need one ratio per dataset and at least one dataset")
        if any(r < 0 for r in self.ratios) or sum(self.ratios) <= 0:
            raise ValueError(f"ratios must be non-negative with a positive sum, got {list(self.ratios)}")
        for ds, r in zip(self.datasets, self.ratios):
            if r > 0 and len(ds) == 0:
                raise ValueError(f"dataset {ds.name} has no sequences")

    @property
    def probabilities(self) -> np.ndarray:
        p = np.asarray(self.ratios, dtype=np.float64)
        return p / p.sum()

    def pick(self, rng: np.random.Generator, min_visible: int) -> TrainSequence:
        """A sequence with more than ``min_visible`` visible frames and at least 20 frames.

        The dataset is chosen once; only the sequence is re-drawn, so the ratios hold exactly.
        """
        ds = self.datasets[int(rng.choice(len(self.datasets), p=self.probabilities))]
        for _ in range(10_000):
            seq = ds.sequence(int(rng.integers(len(ds))))
            if seq.is_image:
                if bool(seq.visible[0]):
                    return seq
                continue
            if len(seq) >= MIN_SEQUENCE_FRAMES and int(seq.visible.sum()) > min_visible:
                return seq
        raise RuntimeError(f"no sequence of {ds.name} satisfies the sampling rule after 10,000 draws")
