"""Pooling Attention (PA), its transformer blocks, and MPA modulation (spec §2, §6).

Tokens are row-major flattened maps ``(B, H·W, C)``; key/value sources are square maps.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def tokens_to_map(x: Tensor) -> Tensor:
    """(B, L, C) → (B, C, S, S) with S = floor(sqrt(L)) (square-map assumption of the reference)."""
    b, n, c = x.shape
    s = math.isqrt(n)
    return x[:, : s * s].transpose(1, 2).reshape(b, c, s, s)


class PoolingAttention(nn.Module):
    """Multi-head attention whose keys/values come from an average-pooled source.

    q_in (B, N, Cq), kv_in (B, L, Ckv) → (B, N, Cq). With ``ratio`` R > 1 the source is reshaped to a
    square map, average-pooled R×R (floor), mixed by a 1×1 conv ``sr``, then LayerNorm + GELU.
    """

    def __init__(self, dim: int, dim_kv: int, heads: int, ratio: int, qkv_bias: bool) -> None:
        super().__init__()
        self.heads = heads
        self.ratio = ratio
        self.q = nn.Linear(dim, dim, bias=qkv_bias)
        self.kv = nn.Linear(dim_kv, 2 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)
        if ratio > 1:
            self.pool = nn.AvgPool2d(ratio, ratio)
            self.sr = nn.Conv2d(dim_kv, dim_kv, 1)
            self.norm = nn.LayerNorm(dim_kv)
            self.act = nn.GELU()

    def pooled(self, kv_in: Tensor) -> Tensor:
        """The key/value tokens after pooling: (B, L', Ckv)."""
        if self.ratio == 1:
            return kv_in
        y = self.sr(self.pool(tokens_to_map(kv_in))).flatten(2).transpose(1, 2)
        return self.act(self.norm(y))

    def forward(self, q_in: Tensor, kv_in: Tensor) -> Tensor:
        b, n, c = q_in.shape
        kv = self.pooled(kv_in)
        d = c // self.heads
        q = self.q(q_in).view(b, n, self.heads, d).transpose(1, 2)
        k, v = self.kv(kv).view(b, kv.shape[1], 2, self.heads, d).permute(2, 0, 3, 1, 4).unbind(0)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class FeedForward(nn.Sequential):
    """Linear(C→rC) → GELU → Linear(rC→C)."""

    def __init__(self, dim: int, ratio: int) -> None:
        super().__init__(nn.Linear(dim, dim * ratio), nn.GELU(), nn.Linear(dim * ratio, dim))


class Modulation(nn.Module):
    """HiFT's modulation layer (MPA): re-weights the query map with the attention output.

    x, y (B, C, H, W) → ``x + γ·(z⊙w)⊙x`` (form ``hift``, the authors' code) or ``x + γ·(z⊙w)``
    (form ``paper``, eq. 6), with ``z = ConvT1×1(cat(x, y))`` and ``w = W2·Drop(ReLU(W1·GAP(y)))``.
    γ starts at 0, so a fresh block passes ``x`` through unchanged.
    """

    def __init__(self, dim: int, form: Literal["hift", "paper"] = "hift") -> None:
        super().__init__()
        self.form = form
        self.mix = nn.ConvTranspose2d(2 * dim, dim, 1)
        self.fc1 = nn.Conv2d(dim, dim // 6, 1, bias=False)
        self.fc2 = nn.Conv2d(dim // 6, dim, 1, bias=False)
        self.drop = nn.Dropout(0.5)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        z = self.mix(torch.cat((x, y), dim=1))
        w = self.fc2(self.drop(F.relu(self.fc1(y.mean(dim=(2, 3), keepdim=True)))))
        mod = z * w
        if self.form == "hift":
            mod = mod * x
        return x + self.gamma * mod


class SelfBlock(nn.Module):
    """Pre-norm PA self block (PAB): ``x += Attn(LN1 x, LN1 x); x += FFN(LN2 x)``. (B,N,C) → (B,N,C)."""

    def __init__(self, dim: int, heads: int, ratio: int, ffn_ratio: int, qkv_bias: bool) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = PoolingAttention(dim, dim, heads, ratio, qkv_bias)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_ratio)

    def forward(self, x: Tensor) -> Tensor:
        n = self.norm1(x)
        x = x + self.attn(n, n)
        return x + self.ffn(self.norm2(x))


class CrossBlock(nn.Module):
    """Pre-norm PA cross block, optionally with MPA modulation in place of the attention residual.

    x (B, N, C) square query map, y (B, L, Ckv) → (B, N, C). Plain: ``x += Attn(LN1 x, LN3 y)``;
    MPA: ``x = Modulation(x, Attn(LN1 x, LN3 y))``; then ``x += FFN(LN2 x)``.
    """

    def __init__(
        self,
        dim: int,
        dim_kv: int,
        heads: int,
        ratio: int,
        ffn_ratio: int,
        qkv_bias: bool,
        modulation: Literal["hift", "paper"] | None,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim_kv)
        self.attn = PoolingAttention(dim, dim_kv, heads, ratio, qkv_bias)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_ratio)
        self.modulation = Modulation(dim, modulation) if modulation else None

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        a = self.attn(self.norm1(x), self.norm3(y))
        if self.modulation is None:
            x = x + a
        else:
            x = self.modulation(tokens_to_map(x), tokens_to_map(a)).flatten(2).transpose(1, 2)
        return x + self.ffn(self.norm2(x))
