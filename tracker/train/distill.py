"""Distil a ShuffleNetV2 backbone from the ImageNet MobileNetV2 on training-frame crops.

No ImageNet ShuffleNetV2 checkpoint is available offline; this gives the paper's backbone a start
better than random init. The student learns to predict the teacher's stride-8/16/32 feature maps
(each standardised per channel) through 1×1 adapters, on search crops drawn by the training sampler
from the training data only. The result is a torchvision-keyed state dict, usable as
``backbone.pretrained: <file>`` for ``shufflenet_v2``.

    python -m tracker.train.distill --config configs/train/local.yaml --steps 3000 \
        --out runs/distill/shufflenet_v2_distilled.pth
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from tracker.model.backbones import MobileNetV2Backbone, ShuffleNetV2X1, imagenet_mobilenet_v2_path
from tracker.train.config import TrainConfig, load_train_config
from tracker.train.data import EPOCH_STRIDE, TrackingSamples, build_mix
from tracker.train.sampling import build_sampler

log = logging.getLogger(__name__)


class Adapters(nn.Module):
    """1×1 convs from the student's channels to the teacher's, one per pyramid level."""

    def __init__(self, student: tuple[int, ...], teacher: tuple[int, ...]) -> None:
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv2d(s, t, 1) for s, t in zip(student, teacher))

    def forward(self, feats: tuple[Tensor, ...]) -> list[Tensor]:
        return [c(f) for c, f in zip(self.convs, feats)]


def standardise(t: Tensor) -> Tensor:
    """Per-channel zero mean, unit variance over batch and space (the target's scale, not its size)."""
    mean = t.mean(dim=(0, 2, 3), keepdim=True)
    std = t.std(dim=(0, 2, 3), keepdim=True).clamp(min=1e-4)
    return (t - mean) / std


def distill_loss(student_out: list[Tensor], teacher_out: tuple[Tensor, ...]) -> Tensor:
    return sum(
        (F.mse_loss(s, standardise(t.float())) for s, t in zip(student_out, teacher_out)),
        start=torch.zeros(()),
    )


def crop_source(cfg: TrainConfig, crop_size: int) -> TrackingSamples:
    """Search crops (with the training jitter and augmentation) from the training datasets only."""
    mix = build_mix(cfg.data.datasets, cfg.data.forbidden_roots)
    sampler = build_sampler("causal", 1, cfg.data.max_gap)
    return TrackingSamples(mix, sampler, cfg, fixed_sizes=(32, crop_size))


def distil(
    cfg: TrainConfig,
    out: Path,
    steps: int,
    batch_size: int = 16,
    crop_size: int = 192,
    lr: float = 1e-3,
    teacher_weights: Path | None = None,
) -> list[float]:
    """Train the student for ``steps`` steps, save its state dict to ``out``; returns the losses."""
    teacher = MobileNetV2Backbone(frozen_bn=True)
    teacher.load_checkpoint(teacher_weights or imagenet_mobilenet_v2_path())
    teacher.eval().requires_grad_(False)
    student = ShuffleNetV2X1(frozen_bn=False).train()
    adapters = Adapters(student.out_channels, teacher.out_channels)
    params = [*student.parameters(), *adapters.parameters()]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(steps, 1))
    source = crop_source(cfg, crop_size)
    losses: list[float] = []
    # Index space apart from training (epoch 2**19) so these crops never alias a training sample.
    base = (1 << 19) * EPOCH_STRIDE
    t0 = time.monotonic()
    with tqdm(total=steps, unit="step", mininterval=5.0) as bar:
        for step in range(steps):
            items = [source[base + step * batch_size + i] for i in range(batch_size)]
            x = torch.from_numpy(np.concatenate([it.search for it in items]))  # (B, 3, S, S)
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                target = teacher(x)
            loss = distill_loss(adapters(student(x)), target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
            bar.update(1)
            bar.set_postfix(
                loss=f"{losses[-1]:.3f}", img_s=f"{(step + 1) * batch_size / (time.monotonic() - t0):.1f}"
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(student.state_dict(), out)
    log.info(
        "distilled ShuffleNetV2 (%d steps, final loss %.4f) → %s", steps, losses[-1] if losses else 0, out
    )
    return losses


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Distil ShuffleNetV2 from the ImageNet MobileNetV2.")
    p.add_argument("--config", type=Path, required=True, help="training preset (its datasets are used)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--crop-size", type=int, default=192)
    p.add_argument("--lr", type=float, default=1e-3)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    cfg = load_train_config(args.config)
    if cfg.runtime.threads > 0:
        torch.set_num_threads(cfg.runtime.threads)
    distil(cfg, args.out, args.steps, args.batch_size, args.crop_size, args.lr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
