"""Parameter and multiply-accumulate counts per part (what `tsiamtpn info` reports).

MACs are counted by forward hooks on convolutions, linear layers, the attention matmuls and the
xcorr; normalisation, activations and pooling are not counted (as fvcore counts papers' "FLOPs").
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import torch
from torch import nn

from .attention import PoolingAttention
from .fusion import XCorrFusion
from .tsiamtpn import TSiamTPN

PARTS = ("backbone", "bottleneck", "tpn", "fusion", "head")


def parameter_counts(model: TSiamTPN) -> dict[str, int]:
    counts = {part: sum(p.numel() for p in getattr(model, part).parameters()) for part in PARTS}
    counts["total"] = sum(p.numel() for p in model.parameters())
    counts["trainable"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return counts


def _module_macs(module: nn.Module, inputs: tuple[Any, ...], output: Any) -> int:
    if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
        k = module.kernel_size[0] * module.kernel_size[1]
        if isinstance(module, nn.Conv2d):
            return output.numel() * (module.in_channels // module.groups) * k
        return inputs[0].numel() * (module.out_channels // module.groups) * k
    if isinstance(module, nn.Linear):
        return output.numel() * module.in_features
    if isinstance(module, PoolingAttention):
        q_in, kv_in = inputs
        b, n, c = q_in.shape
        n_kv = kv_in.shape[1] if module.ratio == 1 else (int(kv_in.shape[1] ** 0.5) // module.ratio) ** 2
        return 2 * b * n * n_kv * c  # Q·Kᵀ and A·V
    if isinstance(module, XCorrFusion):
        _, templates = inputs
        k = templates[0].shape[-1]
        return output.numel() * k * k
    return 0


def count_macs(model: TSiamTPN, fn: Any, *args: Any) -> tuple[dict[str, int], Any]:
    """Run ``fn(*args)`` under hooks; returns MACs per top-level part and ``total``, and fn's output."""
    totals: dict[str, int] = defaultdict(int)
    handles = []
    for part in PARTS:
        for m in getattr(model, part).modules():

            def hook(mod: nn.Module, inp: tuple[Any, ...], out: Any, part: str = part) -> None:
                totals[part] += _module_macs(mod, inp, out)

            handles.append(m.register_forward_hook(hook))
    try:
        with torch.no_grad():
            output = fn(*args)
    finally:
        for h in handles:
            h.remove()
    result = {part: totals.get(part, 0) for part in PARTS}
    result["total"] = sum(result.values())
    return result, output


def model_info(
    model: TSiamTPN, template_size: int | None = None, search_size: int | None = None
) -> dict[str, Any]:
    """Parameter counts, MACs per tracked frame and per template encoding, and tensor shapes."""
    cfg = model.cfg
    tz = template_size or cfg.template_size
    sx = search_size or cfg.search_size
    model = model.eval()
    z = torch.zeros(1, 3, tz, tz)
    x = torch.zeros(1, 3, sx, sx)
    per_template, feat = count_macs(model, model.encode_template, z)
    per_frame, (cls, ltrb) = count_macs(model, model.track, x, [feat] * cfg.fusion.num_templates)
    params = parameter_counts(model)
    return {
        "name": cfg.name,
        "backbone": cfg.backbone.name,
        "fusion": cfg.fusion.kind,
        "num_templates": cfg.fusion.num_templates,
        "params_total": params["total"],
        "params_trainable": params["trainable"],
        "params": params,
        "macs_per_frame": per_frame["total"],
        "macs_per_frame_parts": per_frame,
        "macs_per_template": per_template["total"],
        "shapes": {
            "template_input": list(z.shape),
            "template_feature": list(feat.shape),
            "search_input": list(x.shape),
            "cls": list(cls.shape),
            "ltrb": list(ltrb.shape),
        },
    }
