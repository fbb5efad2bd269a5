"""Anchor-free prediction head (spec §5): classification and ltrb box towers on the fused map."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


def conv_tower(dim: int, hidden: int, out: int) -> nn.Sequential:
    """Conv3×3(dim→hidden)+BN+ReLU, Conv3×3(hidden→hidden)+BN+ReLU, Conv1×1(hidden→out)."""
    return nn.Sequential(
        nn.Conv2d(dim, hidden, 3, padding=1),
        nn.BatchNorm2d(hidden),
        nn.ReLU(inplace=True),
        nn.Conv2d(hidden, hidden, 3, padding=1),
        nn.BatchNorm2d(hidden),
        nn.ReLU(inplace=True),
        nn.Conv2d(hidden, out, 1),
    )


class ConvHead(nn.Module):
    """(B, C, S, S) → cls logits (B, cls_out, S, S), ltrb (B, 4, S, S) ≥ 0 in crop-normalised units."""

    def __init__(self, dim: int, hidden: int, cls_out: int) -> None:
        super().__init__()
        self.cls = conv_tower(dim, hidden, cls_out)
        self.box = conv_tower(dim, hidden, 4)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return self.cls(x), F.relu(self.box(x))

    def forward_with_hidden(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """As :meth:`forward`, plus the classification tower's last hidden map (B, hidden, S, S),
        which its final 1×1 convolution turns into the logits: a tracker can refit that layer."""
        hidden = self.cls[:-1](x)
        return self.cls[-1](hidden), F.relu(self.box(x)), hidden
