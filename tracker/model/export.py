"""ONNX export: one graph for template encoding, one for the per-frame path."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from .tsiamtpn import TSiamTPN

OPSET = 17


class _TemplateGraph(nn.Module):
    def __init__(self, model: TSiamTPN) -> None:
        super().__init__()
        self.model = model

    def forward(self, z: Tensor) -> Tensor:
        return self.model.encode_template(z)


class _FrameGraph(nn.Module):
    def __init__(self, model: TSiamTPN) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: Tensor, *templates: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return self.model.track_with_hidden(x, list(templates))


def template_input_names(model: TSiamTPN) -> list[str]:
    return [f"template_{i}" for i in range(model.cfg.fusion.num_templates)]


def export_onnx(model: TSiamTPN, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``template.onnx`` (z (1,3,Tz,Tz) → feat) and ``frame.onnx`` (x, template_0..N-1 →
    cls, ltrb, cls_hidden) for batch 1; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = model.cfg
    model = model.eval()
    z = torch.zeros(1, 3, cfg.template_size, cfg.template_size)
    x = torch.zeros(1, 3, cfg.search_size, cfg.search_size)
    with torch.no_grad():
        feat = model.encode_template(z)
    feats = tuple(feat.clone() for _ in range(cfg.fusion.num_templates))
    tpath, fpath = out / "template.onnx", out / "frame.onnx"
    torch.onnx.export(
        _TemplateGraph(model).eval(), (z,), str(tpath), input_names=["z"], output_names=["feat"],
        opset_version=OPSET, dynamo=False,
    )  # fmt: skip
    torch.onnx.export(
        _FrameGraph(model).eval(), (x, *feats), str(fpath), input_names=["x", *template_input_names(model)],
        output_names=["cls", "ltrb", "cls_hidden"], opset_version=OPSET, dynamo=False,
    )  # fmt: skip
    return tpath, fpath
