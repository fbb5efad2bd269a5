"""Transformer Pyramid Network (spec §3): P3 queries attend to P2, P3 and P4."""

from __future__ import annotations

import math
from typing import Literal

from torch import Tensor, nn

from .attention import CrossBlock, SelfBlock
from .config import ModelConfig


class TPNBlock(nn.Module):
    """One TPN block: ``F = self1(P3) + c4(P3, P4) + c2(P3, P2); F = self3(self2(F))``.

    All token tensors (B, L, C); returns the new P3 tokens (B, N3, C).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        t = cfg.tpn
        mod: Literal["hift", "paper"] | None = cfg.mpa_form if t.mpa_cross else None
        d, h, r = cfg.dim, cfg.heads, cfg.ffn_ratio
        self.reuse_self1 = t.reuse_self1
        self.self1 = SelfBlock(d, h, t.self_ratio, r, t.qkv_bias)
        self.self2 = SelfBlock(d, h, t.self_ratio, r, t.qkv_bias)
        self.self3 = SelfBlock(d, h, t.self_ratio, r, t.qkv_bias)
        self.c4 = CrossBlock(d, d, h, t.p4_ratio, r, t.qkv_bias, mod)
        self.c2 = CrossBlock(d, d, h, t.p2_ratio, r, t.qkv_bias, mod)

    def forward(self, p2: Tensor, p3: Tensor, p4: Tensor) -> Tensor:
        # Each term carries its own residual, so F holds 3·P3 plus updates: faithful to the reference.
        f = self.self1(p3) + self.c4(p3, p4) + self.c2(p3, p2)
        if self.reuse_self1:
            return self.self1(self.self1(f))
        return self.self3(self.self2(f))


class Bottleneck(nn.Module):
    """1×1 convs bringing the three backbone maps to C channels: (s8, s16, s32) → P2', P3', P4'."""

    def __init__(self, dim: int, in_channels: tuple[int, int, int]) -> None:
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv2d(c, dim, 1) for c in in_channels)
        self.apply(init_tpn_weights)

    def forward(self, feats: tuple[Tensor, Tensor, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        p2, p3, p4 = (conv(f) for conv, f in zip(self.convs, feats))
        return p2, p3, p4


class TPN(nn.Module):
    """``blocks`` TPN blocks; P3 is the query level, P2/P4 stay fixed memories.

    (P2', P3', P4') maps (B, C, ·, ·) → P3 map (B, C, H3, W3).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(TPNBlock(cfg) for _ in range(cfg.tpn.blocks))
        self.apply(init_tpn_weights)

    def forward(self, feats: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        p2, p3, p4 = (f.flatten(2).transpose(1, 2) for f in feats)
        h3, w3 = feats[1].shape[-2:]
        for block in self.blocks:
            p3 = block(p2, p3, p4)
        return p3.transpose(1, 2).reshape(p3.shape[0], p3.shape[2], h3, w3)


def init_tpn_weights(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)
    elif type(m) is nn.Conv2d:
        fan_out = m.kernel_size[0] * m.kernel_size[1] * m.out_channels // m.groups
        nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / fan_out))
        if m.bias is not None:
            nn.init.zeros_(m.bias)
