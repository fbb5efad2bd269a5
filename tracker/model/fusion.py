"""Template–search fusion (spec §4): MPA cross-attention over templates (T-SiamTPN) or xcorr (SiamTPN)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .attention import CrossBlock
from .config import ModelConfig


class AttentionFusion(nn.Module):
    """Search tokens attend to the template memory through one MPA cross block.

    search (B, C, Hs, Ws), templates: list of T maps (B, C, Hz, Wz) in slot order → (B, C, Hs, Ws).
    ``concat``: channel concat → Hz·Wz tokens of T·C (the paper's model, tied to T slots);
    ``mean``/``sum``: element-wise over templates → C-dim tokens; ``tokens``: spatial concat →
    T·Hz·Wz tokens of C (variable template count; not in the paper).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.kind = cfg.fusion.kind
        self.num_templates = cfg.fusion.num_templates
        dim_kv = cfg.dim * self.num_templates if self.kind == "concat" else cfg.dim
        self.block = CrossBlock(cfg.dim, dim_kv, cfg.heads, 1, cfg.ffn_ratio, False, cfg.mpa_form)

    def memory(self, templates: list[Tensor]) -> Tensor:
        """The K/V memory tokens (B, L, Ckv) built from the template maps."""
        if self.kind == "concat":
            if len(templates) != self.num_templates:
                raise ValueError(
                    f"concat fusion needs exactly {self.num_templates} templates, got {len(templates)}"
                )
            z = torch.cat(templates, dim=1)
        elif self.kind == "mean":
            z = torch.stack(templates).mean(0)
        elif self.kind == "sum":
            z = torch.stack(templates).sum(0)
        else:
            return torch.cat([t.flatten(2) for t in templates], dim=2).transpose(1, 2)
        return z.flatten(2).transpose(1, 2)

    def forward(self, search: Tensor, templates: list[Tensor]) -> Tensor:
        b, c, h, w = search.shape
        x = self.block(search.flatten(2).transpose(1, 2), self.memory(templates))
        return x.transpose(1, 2).reshape(b, c, h, w)


class XCorrFusion(nn.Module):
    """Depth-wise cross-correlation (SiamTPN): search (B,C,H,W) ⋆ template (B,C,k,k) → (B,C,H,W).

    Padded k//2 before and (k-1)//2 after, so an even k (a 64 or 96 px template: k = 4, 6) keeps
    H×W too; a symmetric k//2 made it (H+1)×(W+1), and every frame failed in the tracker."""

    def forward(self, search: Tensor, templates: list[Tensor]) -> Tensor:
        kernel = templates[0]
        b, c, h, w = search.shape
        k = kernel.shape[-1]
        before, after = k // 2, (k - 1) // 2
        padded = F.pad(search.reshape(1, b * c, h, w), (before, after, before, after))
        out = F.conv2d(padded, kernel.reshape(b * c, 1, k, k), groups=b * c)
        return out.reshape(b, c, h, w)


def build_fusion(cfg: ModelConfig) -> nn.Module:
    return XCorrFusion() if cfg.fusion.kind == "xcorr" else AttentionFusion(cfg)
