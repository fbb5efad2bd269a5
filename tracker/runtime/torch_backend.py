"""Eager PyTorch backend: fp32, or bf16 autocast on CPUs with native bf16 (AVX-512-BF16 / AMX).

Runs under ``torch.inference_mode`` with channels-last activations; ``compile=True`` wraps the
per-frame path in ``torch.compile`` (needs a C++ compiler; the first frames are slow). Template
features are cached as fp32 tensors whatever the precision.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from tracker.runtime.backend import (
    InferenceBackend,
    cpu_has_bf16,
    final_classifier,
    foreground_probability,
    hidden_rows,
    ltrb_rows,
)

log = logging.getLogger(__name__)


class TorchBackend(InferenceBackend):
    """``model.encode_template`` / ``model.track`` of a ``tracker.model`` network, batch 1.

    ``threads`` sets torch's intra-op thread count, which is process-wide in PyTorch.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        precision: str = "fp32",
        threads: int = 1,
        channels_last: bool = True,
        compile: bool = False,
    ) -> None:
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"torch backend precision must be 'fp32' or 'bf16', got {precision!r}")
        if precision == "bf16" and not cpu_has_bf16():
            log.warning("this CPU has no native bf16; bf16 autocast will be emulated and slow")
        cfg: Any = model.cfg
        self.name = "torch-bf16" if precision == "bf16" else "torch"
        self.template_size = cfg.template_size
        self.search_size = cfg.search_size
        self.num_templates = cfg.fusion.num_templates
        self.precision = precision
        self.threads = threads
        torch.set_num_threads(threads)
        self.model = model.eval()
        self._format = torch.channels_last if channels_last else torch.contiguous_format
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        track: Callable[..., Any] = self.model.track_with_hidden  # type: ignore[assignment]
        self._track = torch.compile(track, dynamic=False) if compile else track
        self._classifier = final_classifier(self.model)

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        if self.precision == "bf16":
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _tensor(self, arr: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(arr))[None].contiguous(memory_format=self._format)

    def encode_template(self, crop_norm: np.ndarray) -> torch.Tensor:
        self.check_template(crop_norm)
        with torch.inference_mode(), self._autocast():
            feat = self.model.encode_template(self._tensor(crop_norm))  # type: ignore[operator]
        return feat.float().contiguous()

    def _run(self, search_norm: np.ndarray, feats: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        self.check_search(search_norm, feats)
        with torch.inference_mode(), self._autocast():
            return tuple(self._track(self._tensor(search_norm), list(feats)))

    def track(self, search_norm: np.ndarray, feats: Sequence[torch.Tensor]) -> tuple[np.ndarray, np.ndarray]:
        cls, ltrb, _ = self._run(search_norm, feats)
        return foreground_probability(cls.float().numpy()), ltrb_rows(ltrb.float().numpy())

    def classifier(self) -> tuple[np.ndarray, float] | None:
        return self._classifier

    def track_features(
        self, search_norm: np.ndarray, feats: Sequence[torch.Tensor]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cls, ltrb, hidden = self._run(search_norm, feats)
        score = foreground_probability(cls.float().numpy())
        return score, ltrb_rows(ltrb.float().numpy()), hidden_rows(hidden.float().numpy())
