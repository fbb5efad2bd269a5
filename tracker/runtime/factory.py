"""One call from names to a ready tracker: preset + backend + threads (+ optional weights file)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from tracker.runtime.backend import make_backend
from tracker.runtime.config import TrackerConfig, load_tracker_config
from tracker.runtime.tracker import TSiamTPNTracker

log = logging.getLogger(__name__)


def build_tracker(
    preset: str | Path | TrackerConfig = "follow",
    backend: str = "auto",
    threads: int = 1,
    weights: str | Path | None = None,
    cache_dir: str | Path | None = None,
) -> TSiamTPNTracker:
    """A :class:`TSiamTPNTracker` on ``backend``; the network comes from ``weights`` (safetensors
    with its config inside) or the shipped default model. The ``pixel`` backend loads no network."""
    cfg = preset if isinstance(preset, TrackerConfig) else load_tracker_config(preset)
    model = None
    if backend != "pixel":
        from tracker.model.weights import load_default_model, load_model

        model = load_model(weights)[0] if weights is not None else load_default_model()[0]
    return tracker_on(model, cfg, backend, threads, cache_dir)


def tracker_on(
    model: Any,
    cfg: TrackerConfig,
    backend: str = "auto",
    threads: int = 1,
    cache_dir: str | Path | None = None,
) -> TSiamTPNTracker:
    """A :class:`TSiamTPNTracker` running ``model`` (``None`` for ``pixel``) on ``backend`` with
    ``cfg``, at the crop sizes its ``network`` section sets; boxes of crops taken with another
    search factor than the model's are rescaled (see :class:`TSiamTPNTracker`)."""
    # The pixel backend has no training context of its own: it matches at the crops' geometry.
    geometry = (
        {"template_factor": cfg.crops.template_factor, "search_factor": cfg.crops.search_factor}
        if backend == "pixel"
        else {}
    )
    return TSiamTPNTracker(
        make_backend(backend, model, threads, cache_dir=cache_dir, input_sizes=cfg.network.sizes, **geometry),
        cfg,
        trained_search_factor=None if model is None else model.cfg.search_factor,
    )
