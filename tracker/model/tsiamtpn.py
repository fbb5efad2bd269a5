"""The Siamese tracker network: shared backbone + TPN per branch, fusion, head."""

from __future__ import annotations

from torch import Tensor, nn

from .backbones import build_backbone
from .config import ModelConfig
from .fusion import build_fusion
from .head import ConvHead
from .tpn import TPN, Bottleneck


class TSiamTPN(nn.Module):
    """T-SiamTPN (or SiamTPN, by config).

    The template branch and the per-frame path are separate so a tracker encodes each template once
    (:meth:`encode_template`) and a tracked frame costs only the search branch, fusion and head
    (:meth:`track`).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        b = cfg.backbone
        self.backbone = build_backbone(b.name, b.frozen_bn, b.pretrained)
        self.bottleneck = Bottleneck(cfg.dim, self.backbone.out_channels)
        self.tpn = TPN(cfg)
        self.fusion = build_fusion(cfg)
        self.head = ConvHead(cfg.dim, cfg.head.hidden, cfg.head.cls_out)

    def features(self, img: Tensor) -> Tensor:
        """(B, 3, H, W) normalised RGB → TPN output (B, C, H/16, W/16)."""
        return self.tpn(self.bottleneck(self.backbone(img)))

    def encode_template(self, z: Tensor) -> Tensor:
        """(B, 3, 80, 80) template crop → cached template feature (B, 192, 5, 5)."""
        return self.features(z)

    def track(self, x: Tensor, templates: list[Tensor]) -> tuple[Tensor, Tensor]:
        """Search crop (B, 3, 320, 320) and template features in slot order [static, dyn oldest..newest]
        → cls logits (B, cls_out, 20, 20), ltrb (B, 4, 20, 20)."""
        fused = self.fusion(self.features(x), templates)
        cls, ltrb = self.head(fused)
        return cls, ltrb

    def track_with_hidden(self, x: Tensor, templates: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """As :meth:`track`, plus the head's hidden classification map (B, hidden, 20, 20)."""
        return self.head.forward_with_hidden(self.fusion(self.features(x), templates))

    def forward(self, templates: Tensor, search: Tensor) -> tuple[Tensor, Tensor]:
        """Training forward: templates (B, T, 3, 80, 80), search (B, 3, 320, 320) → (cls, ltrb)."""
        b, t = templates.shape[:2]
        z = self.features(templates.flatten(0, 1))
        z = z.view(b, t, *z.shape[1:])
        return self.track(search, list(z.unbind(1)))
