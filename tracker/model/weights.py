"""Model weights as safetensors files (never pickle), with the config inside and SHA-256 checks.

A shipped model is ``tracker/weights/<name>.safetensors`` plus its model card ``<name>.md``, whose
``SHA-256:`` line must match the file. ``tracker/weights/DEFAULT`` names the default model. Any other
weights file is checked the same way when its card ``<stem>.md`` sits beside it (``tracker.weights=FILE``,
``--weights``); without a card it loads with a warning that it is unverified.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save_file

from .config import ModelConfig, model_config_from_dict, model_config_to_dict
from .tsiamtpn import TSiamTPN

logger = logging.getLogger(__name__)

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
_SHA_LINE = re.compile(r"SHA-256[^0-9a-fA-F]*([0-9a-fA-F]{64})")


class WeightsError(ValueError):
    """A weights file does not match its model card or expected SHA-256, or its card is unusable."""


def sha256_of(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def card_sha256(card: str | Path) -> str:
    """The SHA-256 written in a model card (a line containing ``SHA-256`` and 64 hex digits)."""
    try:
        m = _SHA_LINE.search(Path(card).read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:  # a clear refusal, not a traceback at start-up
        raise WeightsError(f"model card {card} is not UTF-8 text: {exc.reason}") from exc
    if not m:
        raise WeightsError(f"model card {card} has no 'SHA-256: <hex>' line")
    return m.group(1).lower()


def save_weights(
    model: TSiamTPN, path: str | Path, dtype: torch.dtype = torch.float16, extra: dict[str, str] | None = None
) -> str:
    """Write the model's state (floating tensors cast to ``dtype``) and config; returns the SHA-256.

    Refuses (``WeightsError``, nothing written) a tensor that is not finite, or that the cast makes
    infinite (beyond fp16's ±65504): the file would load and pass its SHA check, and track nothing.
    The file appears whole or not at all (written beside it, then renamed)."""
    state = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        if v.is_floating_point():
            if not bool(torch.isfinite(v).all()):
                raise WeightsError(f"{k} holds non-finite values: not saved")
            cast = v.to(dtype)
            if not bool(torch.isfinite(cast).all()):
                largest = v.abs().max().item()
                raise WeightsError(f"{k} has values beyond {dtype}'s range (up to {largest:.4g}): not saved")
            v = cast
        state[k] = v.contiguous()
    # The saved weights already contain the backbone: rebuilding must not load ImageNet weights again.
    cfg = dataclasses.replace(model.cfg, backbone=dataclasses.replace(model.cfg.backbone, pretrained=None))
    meta = {"config": json.dumps(model_config_to_dict(cfg)), **(extra or {})}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    try:
        save_file(state, str(partial), metadata=meta)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return sha256_of(path)


def _read_safetensors(data: bytes, path: str | Path) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    """Metadata and tensors of a safetensors file's bytes (header: 8-byte length, then JSON)."""
    try:
        # safetensors' own parser first: it bounds the header's nesting, which Python's json does
        # not (a header of "[" × 200000 raised RecursionError)
        tensors = load_safetensors(data)
        size = int.from_bytes(data[:8], "little")
        header = json.loads(data[8 : 8 + size])
    except (ValueError, RecursionError, SafetensorError) as exc:  # json's errors are ValueErrors
        raise WeightsError(f"{path} is not a safetensors weights file: {exc}") from exc
    metadata = header.get("__metadata__") if isinstance(header, dict) else None
    return metadata or {}, tensors


def expected_sha256(path: str | Path) -> str | None:
    """The SHA-256 the model card ``<stem>.md`` beside ``path`` gives, or None when there is no card.

    A card without a ``SHA-256:`` line is an error, as for the shipped model: a card that vouches
    for nothing must not look like a check that passed.
    """
    card = Path(path).with_suffix(".md")
    if not card.is_file():
        return None
    return card_sha256(card)


def load_model(path: str | Path, sha256: str | None = None) -> tuple[TSiamTPN, ModelConfig]:
    """Rebuild the network from a weights file's own config and load it (strict, eval mode).

    The file's SHA-256 must match ``sha256`` when given, else the card beside the file when there is
    one; with neither it loads, logged as unverified. The file is read once: the bytes checked are
    the bytes loaded, even if the file is replaced meanwhile.
    """
    card = Path(path).with_suffix(".md")
    expected = sha256.lower() if sha256 is not None else expected_sha256(path)
    data = Path(path).read_bytes()
    actual = hashlib.sha256(data).hexdigest()
    if expected is None:
        logger.warning(
            "%s: no model card %s beside it: these weights are UNVERIFIED (SHA-256 %s)",
            path,
            card.name,
            actual,
        )
    elif actual != expected:
        of_card = f" of its model card {card}" if sha256 is None else ""
        raise WeightsError(f"{path}: SHA-256 {actual} does not match the expected {expected}{of_card}")
    elif sha256 is None:
        logger.info("%s: SHA-256 matches its model card %s", path, card.name)
    metadata, tensors = _read_safetensors(data, path)
    if "config" not in metadata:
        raise WeightsError(f"{path} carries no model config in its metadata")
    try:
        cfg = model_config_from_dict(json.loads(metadata["config"]))
    except (ValueError, RecursionError) as exc:  # json's errors and ConfigError are ValueErrors
        raise WeightsError(f"{path}: the model config in its metadata is unusable: {exc}") from exc
    # The file's tensors replace every weight, so an ImageNet checkpoint named there is not loaded.
    structure = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, pretrained=None))
    state = _checked_state(tensors, structure, path)
    model = TSiamTPN(structure)
    model.load_state_dict(state, strict=True)
    return model.eval(), cfg


def _few(items: list[str], n: int = 3) -> str:
    return ", ".join(items[:n]) + (f" (+{len(items) - n} more)" if len(items) > n else "")


def _checked_state(
    tensors: dict[str, torch.Tensor], cfg: ModelConfig, path: str | Path
) -> dict[str, torch.Tensor]:
    """The file's tensors cast to the network's dtypes, once they fit ``cfg``'s network exactly.

    Compared against the network built on the meta device (no memory): a small file whose config
    claims a huge network is refused before that network is allocated."""
    with torch.device("meta"):
        ref = TSiamTPN(cfg).state_dict()
    missing = sorted(ref.keys() - tensors.keys())
    unexpected = sorted(tensors.keys() - ref.keys())
    wrong, state = [], {}
    for k, t in tensors.items():
        if k not in ref:
            continue
        r = ref[k]
        if t.shape != r.shape or t.is_floating_point() != r.is_floating_point():
            # an integer tensor cast into a float weight (or back) would load as other numbers
            wrong.append(f"{k} {t.dtype} {tuple(t.shape)} (network: {r.dtype} {tuple(r.shape)})")
        else:
            state[k] = t.to(r.dtype)
    problems = [
        f"{what} {_few(keys)}"
        for what, keys in (("missing", missing), ("unexpected", unexpected), ("mismatched", wrong))
        if keys
    ]
    if problems:
        raise WeightsError(f"{path}: its tensors do not fit its model config: {'; '.join(problems)}")
    # save_weights refuses these too: such weights would load, pass their SHA check and track nothing
    non_finite = sorted(
        k for k, t in state.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())
    )
    if non_finite:
        raise WeightsError(f"{path}: tensors hold non-finite values: {_few(non_finite)}")
    return state


def default_model_path() -> Path | None:
    """The shipped default weights named in ``tracker/weights/DEFAULT``, or None if none ship."""
    pointer = WEIGHTS_DIR / "DEFAULT"
    if not pointer.is_file():
        return None
    name = pointer.read_text(encoding="utf-8").strip()
    path = WEIGHTS_DIR / f"{name}.safetensors"
    if not path.is_file():
        raise FileNotFoundError(f"tracker/weights/DEFAULT names {name!r} but {path} is missing")
    return path


def load_default_model() -> tuple[TSiamTPN, ModelConfig]:
    """The shipped default model, SHA-256 checked against its card; random init if none ships."""
    path = default_model_path()
    if path is None:
        logger.warning("no shipped weights (tracker/weights/DEFAULT missing): using an UNTRAINED network")
        cfg = ModelConfig()
        return TSiamTPN(cfg).eval(), cfg
    return load_model(path, card_sha256(path.with_suffix(".md")))
