"""What a set of weights was trained on, carried from checkpoint to checkpoint to exported file.

Each checkpoint records the dataset roots of its own run and of every run it started from
(``init.checkpoint``), so a run refuses starting weights that saw a forbidden folder (the dev
clips) even when its own preset's data is clean.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from tracker.train.config import DatasetConfig, resolve_path
from tracker.train.data import forbidden_folders, overlaps

log = logging.getLogger(__name__)

LINEAGE_KEY = "data_roots"  # in a checkpoint's state and in exported weights' metadata
# recorded for an ancestor whose data is not known (weights from before the record): it stays in
# every descendant's record, so "unknown" never turns into "clean" a generation later
UNKNOWN_ROOT = "<unknown: weights without a data record>"


def _resolved(root: str) -> str:
    """A dataset root as recorded: ``{shared}`` filled in, absolute, links resolved."""
    return str(resolve_path(root).resolve())


def dataset_roots(datasets: Iterable[DatasetConfig]) -> list[str]:
    """The resolved roots of a run's training datasets (validation data is not trained on)."""
    return sorted({_resolved(d.root) for d in datasets})


def roots_of_checkpoint(state: dict[str, Any]) -> list[str] | None:
    """The roots a checkpoint's weights were trained on; for a checkpoint older than the record,
    its own run's (what its runs before it trained on is then unknown); None when it has neither."""
    if LINEAGE_KEY in state:
        return [str(r) for r in state[LINEAGE_KEY]]
    datasets = (state.get("config") or {}).get("data", {}).get("datasets")
    if not datasets:
        return None
    log.info("checkpoint without a data record: only its own run's datasets are checked")
    own = {_resolved(str(d["root"])) for d in datasets}
    return sorted({*own, UNKNOWN_ROOT})  # what its runs before it trained on is not known


def roots_of_weights(path: Path) -> list[str] | None:
    """The roots recorded in exported weights' metadata, or None (weights exported before the record)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if LINEAGE_KEY not in meta:
        return None
    roots = json.loads(meta[LINEAGE_KEY])
    if not isinstance(roots, list):
        raise ValueError(f"{path}: metadata {LINEAGE_KEY!r} is not a list")
    return [str(r) for r in roots]


def check_lineage(source: Path, roots: Sequence[str], forbidden: Sequence[str]) -> None:
    """Refuse weights from ``source`` trained on a root inside, equal to, or holding a forbidden folder."""
    folders = forbidden_folders(forbidden)
    if UNKNOWN_ROOT in roots:
        log.warning(
            "%s descends from weights without a data record: part of its lineage is unchecked", source
        )
    for root in roots:
        if root == UNKNOWN_ROOT:
            continue
        r = Path(root).resolve()
        for fr in folders:
            if overlaps(r, fr):
                raise ValueError(
                    f"init.checkpoint {source} was trained on {root}, which is or holds the forbidden "
                    f"folder {fr}: the evaluation clips are never trained on, not even by an earlier run"
                )
