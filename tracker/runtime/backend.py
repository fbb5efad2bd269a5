"""The inference-backend interface the tracker runs on, and the registry that builds backends.

A backend turns a normalised template crop into a cached feature (opaque to the tracker) and a
normalised search crop plus the cached features into a foreground probability and an ltrb box per
grid point. Names for :func:`make_backend`: ``torch`` (fp32 eager), ``torch-bf16`` (bf16 autocast),
``onnx`` (ONNX Runtime fp32), ``onnx-int8`` (ONNX Runtime, dynamic int8 quantisation), ``pixel``
(model-free normalised cross-correlation, for tests and simulation) and ``auto``.
"""

from __future__ import annotations

import abc
import copy
import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

Feature = Any  # a backend's cached template feature; only that backend reads it

BACKEND_NAMES = ("torch", "torch-bf16", "onnx", "onnx-int8", "pixel", "auto")


class InferenceBackend(abc.ABC):
    """Template encoder plus per-frame network behind one small interface.

    Inputs are float32 arrays 3×S×S, ImageNet-normalised RGB (``crops.normalize``). ``track``
    returns ``score`` (N,) foreground probabilities in [0, 1] and ``ltrb`` (N, 4) ≥ 0 distances in
    normalised search-crop units, N = (search_size/16)² grid points in row-major order.
    """

    name: str
    template_size: int
    search_size: int
    num_templates: int
    threads: int = 1

    @abc.abstractmethod
    def encode_template(self, crop_norm: np.ndarray) -> Feature:
        """Encode one normalised template crop (3 × template_size²)."""

    @abc.abstractmethod
    def track(self, search_norm: np.ndarray, feats: Sequence[Feature]) -> tuple[np.ndarray, np.ndarray]:
        """Score one normalised search crop against ``num_templates`` cached features.

        ``feats`` is in slot order [static, dyn_1 (oldest) .. dyn_M (newest)].
        """

    def classifier(self) -> tuple[np.ndarray, float] | None:
        """The network's final classification layer over :meth:`track_features`' hidden features:
        weights (C,) and bias of the sigmoid logit; ``None`` where the backend cannot expose it
        (no hidden features, or a 2-way softmax head)."""
        return None

    def track_features(
        self, search_norm: np.ndarray, feats: Sequence[Feature]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`track`, plus the hidden features (N, C) the final classification layer reads,
        one row per grid point; only where :meth:`classifier` is not ``None``."""
        raise NotImplementedError(f"backend {self.name} has no classifier features")

    def check_template(self, crop_norm: np.ndarray) -> None:
        _check_input(crop_norm, self.template_size, "template")

    def check_search(self, search_norm: np.ndarray, feats: Sequence[Feature]) -> None:
        _check_input(search_norm, self.search_size, "search")
        if len(feats) != self.num_templates:
            raise ValueError(
                f"{self.name}: expected {self.num_templates} template features, got {len(feats)}"
            )


def _check_input(x: np.ndarray, size: int, what: str) -> None:
    if x.shape != (3, size, size) or x.dtype != np.float32:
        raise ValueError(f"{what} input must be float32 (3, {size}, {size}), got {x.dtype} {x.shape}")


def sigmoid(z: np.ndarray) -> np.ndarray:
    """Logistic function without overflow for any finite ``z``; NaN where ``z`` is not finite (an
    infinite logit is a broken network, not certainty: it must read as a miss, never as 1.0)."""
    # exp of −|z| never overflows; the two branches are the same sigmoid.
    e = np.exp(-np.abs(z))
    return np.where(np.isfinite(z), np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e)), np.nan)


def foreground_probability(cls_logits: np.ndarray) -> np.ndarray:
    """Head logits (1, C, n, n) → (n·n,) probabilities: sigmoid for C = 1, softmax[1] for C = 2
    (the sigmoid of the logit difference)."""
    logits = np.asarray(cls_logits, dtype=np.float64)
    if logits.ndim != 4 or logits.shape[0] != 1 or logits.shape[1] not in (1, 2):
        raise ValueError(f"classification logits must be (1, 1|2, n, n), got {logits.shape}")
    if logits.shape[1] == 1:
        return sigmoid(logits[0, 0].reshape(-1))
    return sigmoid((logits[0, 1] - logits[0, 0]).reshape(-1))


def ltrb_rows(ltrb_map: np.ndarray) -> np.ndarray:
    """Head box map (1, 4, n, n) → (n·n, 4) rows in row-major grid order."""
    arr = np.asarray(ltrb_map, dtype=np.float64)
    if arr.ndim != 4 or arr.shape[:2] != (1, 4):
        raise ValueError(f"box map must be (1, 4, n, n), got {arr.shape}")
    return arr[0].reshape(4, -1).T


def hidden_rows(hidden_map: np.ndarray) -> np.ndarray:
    """Hidden classification map (1, C, n, n) → (n·n, C) float32 rows in row-major grid order."""
    arr = np.asarray(hidden_map, dtype=np.float32)
    if arr.ndim != 4 or arr.shape[0] != 1:
        raise ValueError(f"hidden map must be (1, C, n, n), got {arr.shape}")
    return np.ascontiguousarray(arr[0].reshape(arr.shape[1], -1).T)


def final_classifier(model: Any) -> tuple[np.ndarray, float] | None:
    """A ``tracker.model`` network's final classification layer as (weights (C,), bias), or
    ``None`` for a 2-way softmax head."""
    final = model.head.cls[-1]
    if final.out_channels != 1:
        return None
    w = final.weight.detach().float().cpu().numpy().reshape(-1)
    return w.astype(np.float64), float(final.bias.detach().float().cpu().item())


def cpu_has_bf16() -> bool:
    """True where the CPU has native bf16 arithmetic (AVX-512-BF16 or AMX)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            flags = next((line for line in fh if line.startswith("flags")), "")
    except OSError:
        return False
    return any(f in flags.split() for f in ("avx512_bf16", "amx_bf16"))


def at_input_sizes(model: Any, template_size: int, search_size: int) -> Any:
    """The same network (shared weights) fed ``template_size`` / ``search_size`` crops.

    The network is fully convolutional and its attention has no positional table, so only the
    crop resolution changes; the model's config records it (the ONNX export cache is keyed by it).
    """
    if (model.cfg.template_size, model.cfg.search_size) == (template_size, search_size):
        return model
    resized = copy.copy(model)
    resized.cfg = dataclasses.replace(model.cfg, template_size=template_size, search_size=search_size)
    return resized


def make_backend(
    name: str,
    model: Any = None,
    threads: int = 1,
    cache_dir: str | Path | None = None,
    input_sizes: tuple[int, int] | None = None,
    **options: Any,
) -> InferenceBackend:
    """Build a backend by name (see module doc); ``threads`` = intra-op threads.

    ``model`` is the ``torch.nn.Module`` from ``tracker.model.build_model`` (unused by ``pixel``),
    run at ``input_sizes`` (template, search) when given (a tracker config's ``network.sizes``).
    ``cache_dir`` is where the ONNX backends keep exported graphs (others ignore it). ``options``
    go to the backend's constructor (``compile``, ``channels_last`` for torch; ``spinning`` for ONNX).
    """
    if name not in BACKEND_NAMES:
        raise ValueError(f"unknown backend {name!r}; choose one of {', '.join(BACKEND_NAMES)}")
    if threads < 1:
        raise ValueError(f"threads must be ≥ 1, got {threads}")
    if name == "auto":
        name = auto_backend_name()
        log.info("backend auto → %s", name)
    if name == "pixel":
        from tracker.runtime.pixel_backend import PixelCorrelationBackend

        if input_sizes is not None:
            options = {"template_size": input_sizes[0], "search_size": input_sizes[1], **options}
        return PixelCorrelationBackend(**options)
    if model is None:
        raise ValueError(f"backend {name!r} needs a model")
    if input_sizes is not None:
        model = at_input_sizes(model, *input_sizes)
    if name in ("torch", "torch-bf16"):
        from tracker.runtime.torch_backend import TorchBackend

        precision = "bf16" if name == "torch-bf16" else "fp32"
        return TorchBackend(model, precision=precision, threads=threads, **options)
    from tracker.runtime.onnx_backend import OnnxBackend

    precision = "int8" if name == "onnx-int8" else "fp32"
    return OnnxBackend(model, precision=precision, threads=threads, cache_dir=cache_dir, **options)


def resolved_backend_name(name: str) -> str:
    """The backend ``name`` runs as: ``auto`` is :func:`auto_backend_name`, others themselves."""
    return auto_backend_name() if name == "auto" else name


def auto_backend_name() -> str:
    """The fastest backend on this machine, by the measured order (see tracker/runtime/README.md)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return "torch-bf16" if cpu_has_bf16() else "torch"
    return "onnx-int8"
