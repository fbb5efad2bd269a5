"""The training loop (spec §9.6): AdamW, StepLR, gradient clipping, AMP, DDP, checkpoints, resume.

A resumed run continues the same loss curve: checkpoints hold model, optimizer, scheduler, the torch
RNG (dropout) and the position in the epoch; the data are a function of the sample index
(``tracker.train.data``), so no other sampler state exists.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import os
import pickle
import signal
import time
from pathlib import Path
from types import FrameType
from typing import Any

import torch
import torch.distributed as dist
import yaml
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from tracker.config_schema import load_yaml_file
from tracker.files import durable_replace
from tracker.model import ModelConfig, TSiamTPN, build_model, model_config_from_dict
from tracker.model.decode import foreground_score, ltrb_to_xyxy
from tracker.train.config import (
    InitConfig,
    PhaseConfig,
    TrainConfig,
    TrainConfigError,
    config_to_dict,
    resolve_path,
)
from tracker.train.data import (
    EPOCH_STRIDE,
    VAL_EPOCH,
    EpochBatches,
    TrackingSamples,
    build_samples,
    build_val_samples,
    collate,
)
from tracker.train.hardware import describe_hardware
from tracker.train.labels import GridLabels, build_labels
from tracker.train.lineage import (
    LINEAGE_KEY,
    UNKNOWN_ROOT,
    check_lineage,
    dataset_roots,
    roots_of_checkpoint,
    roots_of_weights,
)
from tracker.train.losses import LossTerms, LossWeights, tracking_loss

log = logging.getLogger(__name__)

CHECKPOINT = "last.pt"
BEST = "best.pt"
MAX_SKIPPED_STEPS = 10  # non-finite gradients in a row that stop a run


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def model_config_for(cfg: TrainConfig) -> ModelConfig:
    """The model config file named by the training config, with ``model_overrides`` applied.

    The crop factors are the ones the samples are cut with (``augment``): they travel with the
    weights, and the runtime rescales boxes when it crops with another factor.
    """
    data = load_yaml_file(resolve_path(cfg.model), TrainConfigError) or {}
    aug = cfg.augment
    crop_factors = {"template_factor": aug.template_factor, "search_factor": aug.search_factor}
    return model_config_from_dict(_merge(_merge(data, cfg.model_overrides), crop_factors))


class TrainForward(nn.Module):
    """Training forward with template features shared by ``k`` consecutive search crops.

    templates (B, T, 3, St, St), search (B·k, 3, Ss, Ss) → (cls, ltrb) for the B·k searches. With
    k = 1 this is the model's own forward. One module, so DDP sees a single forward call.
    """

    def __init__(self, model: TSiamTPN, k: int, channels_last: bool) -> None:
        super().__init__()
        self.model = model
        self.k = k
        self.channels_last = channels_last

    def forward(self, templates: Tensor, search: Tensor) -> tuple[Tensor, Tensor]:
        b, t = templates.shape[:2]
        z_in = templates.flatten(0, 1)
        if self.channels_last:
            z_in = z_in.contiguous(memory_format=torch.channels_last)
            search = search.contiguous(memory_format=torch.channels_last)
        z = self.model.features(z_in)
        z = z.view(b, t, *z.shape[1:])
        if self.k > 1:
            z = z.repeat_interleave(self.k, dim=0)
        return self.model.track(search, list(z.unbind(1)))


@dataclasses.dataclass(frozen=True)
class StepRecord:
    """Scalars of one optimisation step."""

    step: int
    epoch: int
    samples: int
    loss: float
    cls: float
    giou: float
    l1: float
    lr: float


def on_off_target_scores(score: Tensor, labels: GridLabels) -> tuple[Tensor, Tensor]:
    """Per sample (B,): the best score at a positive point and outside the target's box; NaN where
    a sample has no such point (no target in the crop, or a box covering it all)."""
    nan = torch.full_like(score, float("nan"))
    on = torch.where(labels.cls > 0, score, nan)
    off = torch.where(labels.reg_mask, nan, score)
    return _nanmax(on), _nanmax(off)


def _nanmax(x: Tensor) -> Tensor:
    filled = torch.where(x.isnan(), torch.full_like(x, -1.0), x).amax(dim=1)
    return torch.where(filled < 0, torch.full_like(filled, float("nan")), filled)


class CsvLog:
    """Append-only CSV of scalars; on resume rows past the restored step are dropped."""

    def __init__(self, path: Path, fields: list[str], keep_upto_step: int | None) -> None:
        self.path = path
        self.fields = fields
        rows: list[dict[str, str]] = []
        if keep_upto_step is not None and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= keep_upto_step]
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            w.writerows(rows)

    def write(self, row: dict[str, Any]) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields).writerow(row)


def _tensorboard(out_dir: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out_dir / "tb"))


def _ignore_stop_signals(_worker_id: int) -> None:
    """Data workers leave SIGTERM/SIGINT to the main process: a signal to the whole process group
    (``kill -- -PGID``, Ctrl-C, a service stop) must reach the checkpoint, not kill a worker and
    with it the run."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class Trainer:
    """Train a model from a :class:`TrainConfig`; outputs (checkpoints, CSV) go to ``out_dir``."""

    def __init__(self, cfg: TrainConfig, out_dir: Path | None = None, resume: bool = False) -> None:
        self.cfg = cfg
        self.out_dir = Path(out_dir) if out_dir is not None else resolve_path(cfg.output.dir)
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        self.device = self._setup_device()
        self.rank = dist.get_rank() if self.distributed else 0
        self.world = dist.get_world_size() if self.distributed else 1
        self.is_main = self.rank == 0
        rt = cfg.runtime
        if rt.threads > 0:
            torch.set_num_threads(rt.threads)
        if self.device.type == "cuda":
            torch.backends.cudnn.benchmark = True

        # one model on every rank (the start-of-run validation runs before DDP broadcasts rank 0's),
        # then a stream of random numbers of each rank's own
        torch.manual_seed(rt.seed)
        self.model_cfg = model_config_for(cfg)
        model = build_model(self.model_cfg)
        if self.rank:
            torch.manual_seed(rt.seed + self.rank)
        if rt.channels_last:
            model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.model = model.to(self.device)
        self.optimizer = torch.optim.AdamW(
            self._param_groups(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay
        )
        self.scheduler = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=cfg.optim.lr_drop_epoch, gamma=cfg.optim.lr_drop_gamma
        )
        self.amp_dtype = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}[rt.amp]
        if self.amp_dtype is torch.float16 and self.device.type != "cuda":
            raise ValueError("fp16 autocast needs CUDA; use amp: bf16 on CPUs")
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.amp_dtype is torch.float16)
        self.skipped_steps = 0  # consecutive steps skipped for a non-finite gradient
        self.weights = LossWeights(cfg.optim.cls_weight, cfg.optim.giou_weight, cfg.optim.l1_weight)

        self.epoch = 0
        self.step_in_epoch = 0
        self.global_step = 0
        self.samples_seen = 0
        self.train_seconds = 0.0
        self.wall_seconds = 0.0
        self.best_val_iou = -math.inf
        # what these weights were trained on: this run's data and that of the runs it started from
        self.data_roots = dataset_roots(cfg.data.datasets)
        self._phase: PhaseConfig | None = None
        self._forward: nn.Module | None = None
        self._stop_signal: int | None = None

        k = cfg.data.searches_per_template
        self.samples: TrackingSamples = build_samples(cfg, self.model_cfg.fusion.num_templates)
        # Validation (and with it best.pt) at the crop sizes the run ends at, which the exported
        # weights carry (`export.trained_crop_sizes`), not the model file's: a preset may train at others.
        end = cfg.phase_at(cfg.epochs - 1)
        self.val_samples = build_val_samples(
            cfg, self.model_cfg.fusion.num_templates, end.template_size, end.search_size
        )
        self.k = k
        if self.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            # `kill -TERM $(cat <out>/train.pid)` checkpoints and stops the run.
            (self.out_dir / "train.pid").write_text(f"{os.getpid()}\n")
            with open(self.out_dir / "config.yaml", "w") as f:
                yaml.safe_dump(config_to_dict(cfg), f, sort_keys=False)
        restored = self.load_checkpoint(self.out_dir / CHECKPOINT) if resume else False
        if not restored:
            self._initialise(cfg.init)
        keep = self.global_step if restored else None
        self.train_csv: CsvLog | None = None
        self.val_csv: CsvLog | None = None
        self.tb = None
        if self.is_main:
            self.train_csv = CsvLog(
                self.out_dir / "train.csv",
                [*(f.name for f in dataclasses.fields(StepRecord)), "samples_per_s", "train_s"],
                keep,
            )
            self.val_csv = CsvLog(
                self.out_dir / "val.csv",
                ["step", "epoch", "samples", "loss", "iou", "sr50", "iou_swapped", "score_on", "score_off"],
                keep,
            )
            self.tb = _tensorboard(self.out_dir)

    # ------------------------------------------------------------------ setup

    def _setup_device(self) -> torch.device:
        want = self.cfg.runtime.device
        if self.distributed:
            local_rank = int(os.environ.get("LOCAL_RANK", "0"))
            use_cuda = want != "cpu" and torch.cuda.is_available()
            if not dist.is_initialized():
                dist.init_process_group("nccl" if use_cuda else "gloo")
            if use_cuda:
                torch.cuda.set_device(local_rank)
                return torch.device("cuda", local_rank)
            return torch.device("cpu")
        if want == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(want)

    def _param_groups(self) -> list[dict[str, Any]]:
        """Backbone at ``backbone_lr_scale`` (stem excluded: frozen), MPA gates γ at ``gate_lr_scale``
        (no weight decay), the rest at the base LR. Each group records its parameter names."""
        frozen = self.model.backbone.frozen_prefixes()
        groups: dict[str, list[tuple[str, nn.Parameter]]] = {"head": [], "backbone": [], "gates": []}
        for name, p in self.model.named_parameters():
            if name.startswith("backbone."):
                if not name[len("backbone.") :].startswith(frozen):
                    groups["backbone"].append((name, p))
            elif name.endswith("modulation.gamma"):
                groups["gates"].append((name, p))
            else:
                groups["head"].append((name, p))
        o = self.cfg.optim
        scale = {"head": 1.0, "backbone": o.backbone_lr_scale, "gates": o.gate_lr_scale}
        return [
            {
                "params": [p for _, p in members],
                "param_names": [n for n, _ in members],
                "lr": o.lr * scale[key],
                "name": key,
                **({"weight_decay": 0.0} if key == "gates" else {}),
            }
            for key, members in groups.items()
            if members
        ]

    def _load_optimizer(self, saved: dict[str, Any]) -> None:
        """Load optimizer state; after a change of parameter grouping start the moments afresh."""
        names = [g.get("param_names") for g in saved["param_groups"]]
        # The learning rates are the config's, like the schedule: a fine-tune preset resumed from
        # another run's checkpoint gets its own LRs (identical values when the config is unchanged).
        base = {g["name"]: g["lr"] for g in self._param_groups()}
        if names == [g["param_names"] for g in self.optimizer.param_groups]:
            self.optimizer.load_state_dict(saved)
        else:
            log.warning("parameter groups changed since the checkpoint: AdamW moments start afresh")
        drops = self.scheduler.last_epoch // self.cfg.optim.lr_drop_epoch
        for g in self.optimizer.param_groups:
            g["initial_lr"] = base[g["name"]]
            g["lr"] = base[g["name"]] * self.cfg.optim.lr_drop_gamma**drops

    def _apply_phase(self, phase: PhaseConfig) -> None:
        """Freeze or unfreeze the backbone (conv1 / stem always frozen) and rebuild the wrapper."""
        if self._phase is not None and self._phase == phase and self._forward is not None:
            return
        frozen = self.model.backbone.frozen_prefixes()
        for name, p in self.model.backbone.named_parameters():
            p.requires_grad_(not phase.freeze_backbone and not name.startswith(frozen))
        fwd: nn.Module = TrainForward(self.model, self.k, self.cfg.runtime.channels_last)
        if self.distributed:
            ids = [self.device.index] if self.device.type == "cuda" else None
            fwd = DistributedDataParallel(fwd, device_ids=ids)
        if self.cfg.runtime.compile:
            fwd = torch.compile(fwd)  # type: ignore[assignment]
        self._forward = fwd
        self._phase = phase
        if self.is_main:
            log.info(
                "phase from epoch %d: template %d, search %d, batch %d, backbone %s",
                phase.start_epoch,
                phase.template_size,
                phase.search_size,
                phase.batch_size,
                "frozen" if phase.freeze_backbone else "trained",
            )

    def _train_mode(self) -> None:
        self.model.train()
        backbone = self.model.backbone
        if self._phase is not None and self._phase.freeze_backbone:
            backbone.eval()  # a frozen backbone keeps its BN statistics
        else:  # and the always-frozen stem its own (with frozen_bn false they had drifted)
            for name, module in backbone.named_modules():
                if name and f"{name}.".startswith(backbone.frozen_prefixes()):
                    module.eval()

    def _autocast(self) -> Any:
        return torch.autocast(
            self.device.type, dtype=self.amp_dtype or torch.float32, enabled=self.amp_dtype is not None
        )

    # ------------------------------------------------------------------ steps

    def _to_device(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        nb = self.device.type == "cuda"
        return {k: v.to(self.device, non_blocking=nb) for k, v in batch.items()}

    def train_step(self, batch: dict[str, Tensor]) -> LossTerms:
        assert self._forward is not None
        b = self._to_device(batch)
        with self._autocast():
            cls, ltrb = self._forward(b["templates"], b["search"])
        labels = build_labels(b["search_box"].float(), cls.shape[-1])
        terms = tracking_loss(cls, ltrb, labels, self.weights)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(terms.total).backward()
        self.scaler.unscale_(self.optimizer)
        norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.optim.grad_clip)
        # Clipping spreads one non-finite gradient over every parameter and AdamW would step on
        # it: the weights (and the next checkpoint) all NaN. Such a step is skipped (fp16's scaler
        # skips it itself, and lowers its scale), and a run of them stops the run. The norm is of
        # the all-reduced gradients: every rank decides alike.
        if not bool(torch.isfinite(norm)):
            # an fp16 scale still finding its level overflows a few steps in a row by design
            if not self.scaler.is_enabled() or self.scaler.get_scale() < 1.0:
                self.skipped_steps += 1
            log.warning("step %d: non-finite gradient norm, step skipped", self.global_step)
            if self.skipped_steps >= MAX_SKIPPED_STEPS:
                raise FloatingPointError(
                    f"{MAX_SKIPPED_STEPS} steps in a row with non-finite gradients (step {self.global_step})"
                )
            if self.scaler.is_enabled():
                self.scaler.step(self.optimizer)  # skipped, and the scale lowered
                self.scaler.update()
            return terms
        self.skipped_steps = 0
        self.scaler.step(self.optimizer)
        self.scaler.update()
        return terms

    @torch.no_grad()
    def validate(self) -> dict[str, float] | None:
        """Mean loss, mean IoU of the top-scoring box, its success rate at IoU 0.5, and the mean IoU
        with every sample's templates swapped for another's (``iou_swapped``): the gap between the
        two is how much the network relies on its templates rather than on saliency.

        ``score_on`` / ``score_off``: the mean over samples of the best score at a positive point
        (near the target's centre) and outside the target's box. A network that knows its training
        targets by sight rather than by their templates scores held-out targets low: the shipped
        model scored a held-out target's own frame below 0.5 in 29 % of cases, a training one in 2 %.
        """
        if self.val_samples is None:
            return None
        self.model.eval()
        n, bs = self.cfg.val.samples, self.cfg.val.batch_size
        fwd = TrainForward(self.model, 1, self.cfg.runtime.channels_last)
        tot_loss, ious, swapped = 0.0, [], []
        on_scores, off_scores = [], []
        base = VAL_EPOCH * EPOCH_STRIDE

        def top_box(templates: Tensor, search: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
            """The top-scoring box (xyxy), the head's outputs and the foreground score."""
            with self._autocast():
                cls, ltrb = fwd(templates, search)
            score = foreground_score(cls.float())
            boxes = ltrb_to_xyxy(ltrb.float())
            return boxes[torch.arange(len(search)), score.argmax(dim=1)], cls, ltrb, score

        for start in range(self.rank * bs, n, bs * self.world):
            items = [self.val_samples[base + i] for i in range(start, min(start + bs, n))]
            b = self._to_device(collate(items))
            top, cls, ltrb, score = top_box(b["templates"], b["search"])
            # The grid of the crops validated (the run's last phase), as in `train_step`.
            labels = build_labels(b["search_box"].float(), cls.shape[-1])
            iou = _iou(top, labels.gt_xyxy)
            on, off = on_off_target_scores(score, labels)
            on_scores.append(on)
            off_scores.append(off)
            terms = tracking_loss(cls, ltrb, labels, self.weights)
            tot_loss += terms.total.item() * len(items)
            ious.append(iou)
            if len(items) > 1:
                swapped.append(_iou(top_box(b["templates"].roll(1, 0), b["search"])[0], labels.gt_xyxy))
        iou = torch.cat(ious) if ious else torch.zeros(0)
        iou_sw = torch.cat(swapped) if swapped else torch.zeros(0)
        on_t = torch.cat(on_scores) if on_scores else torch.zeros(0)
        off_t = torch.cat(off_scores) if off_scores else torch.zeros(0)
        stats = torch.tensor(
            [
                tot_loss,
                float(iou.sum()),
                float((iou > 0.5).sum()),
                float(len(iou)),
                float(iou_sw.sum()),
                float(len(iou_sw)),
                float(on_t.nansum()),
                float((~on_t.isnan()).sum()),
                float(off_t.nansum()),
                float((~off_t.isnan()).sum()),
            ]
        )
        if self.distributed:
            stats = stats.to(self.device)
            dist.all_reduce(stats)
            stats = stats.cpu()
        count = max(float(stats[3]), 1.0)
        self._train_mode()
        return {
            "loss": float(stats[0]) / count,
            "iou": float(stats[1]) / count,
            "sr50": float(stats[2]) / count,
            "iou_swapped": float(stats[4]) / max(float(stats[5]), 1.0),
            "score_on": float(stats[6]) / max(float(stats[7]), 1.0),
            "score_off": float(stats[8]) / max(float(stats[9]), 1.0),
        }

    # ------------------------------------------------------------------ checkpoints

    def _state(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "epoch": self.epoch,
            "step_in_epoch": self.step_in_epoch,
            "world": self.world,  # a step's items depend on it
            "global_step": self.global_step,
            "samples_seen": self.samples_seen,
            "train_seconds": self.train_seconds,
            "wall_seconds": self.wall_seconds,
            "best_val_iou": self.best_val_iou,
            LINEAGE_KEY: self.data_roots,
            "torch_rng": torch.get_rng_state(),
            # this process's device only: another machine (or CUDA_VISIBLE_DEVICES) may have fewer
            "cuda_rng": [self._cuda_rng()] if self.device.type == "cuda" else [],
            "config": config_to_dict(self.cfg),
            "model_config": dataclasses.asdict(self.model_cfg),
            "hardware": describe_hardware(self.device, self.world),
        }

    def save_checkpoint(self, name: str = CHECKPOINT) -> Path | None:
        path = self.out_dir / name
        if self.distributed:
            # Each rank keeps its own dropout RNG; only rank 0 writes the shared state.
            rng_dir = self.out_dir / "rng"
            rng_dir.mkdir(parents=True, exist_ok=True)
            own = rng_dir / f"rank{self.rank}.pt"
            rng = {"torch_rng": torch.get_rng_state(), "global_step": self.global_step}
            if self.device.type == "cuda":
                rng["cuda_rng"] = self._cuda_rng()
            torch.save(rng, own.with_suffix(".tmp"))
            durable_replace(own.with_suffix(".tmp"), own)
        if not self.is_main:
            return None
        tmp = path.with_suffix(".tmp")
        torch.save(self._state(), tmp)
        durable_replace(tmp, path)  # a crash or a power cut mid-write never leaves a broken checkpoint
        log.info(
            "checkpoint %s (epoch %d, step %d, %d samples)",
            path,
            self.epoch,
            self.global_step,
            self.samples_seen,
        )
        return path

    def _initialise(self, init: InitConfig) -> None:
        """A fresh run's starting weights: an earlier checkpoint's model, and the fusion gate γ."""
        if init.checkpoint:
            path = resolve_path(init.checkpoint)
            if path.suffix == ".safetensors":  # shipped weights (fp16): through the model loader
                from tracker.model.weights import load_model

                parent_roots = roots_of_weights(path)
                saved = {k: v.float() for k, v in load_model(path)[0].state_dict().items()}
            else:
                state = torch.load(path, map_location=self.device, weights_only=False)
                parent_roots = roots_of_checkpoint(state) if "model" in state else None
                saved = state.get("model", state)
            if parent_roots is None:
                log.warning("%s records no training data: its lineage cannot be checked", path)
                parent_roots = [UNKNOWN_ROOT]
            check_lineage(path, parent_roots, self.cfg.data.forbidden_roots)
            self.data_roots = sorted({*self.data_roots, *parent_roots})
            if init.partial:
                own = self.model.state_dict()
                saved = {k: v for k, v in saved.items() if k in own and own[k].shape == v.shape}
                log.info(
                    "from %s: %d tensors taken, %d keep their init", path, len(saved), len(own) - len(saved)
                )
                saved = {**own, **saved}
            self.model.load_state_dict(saved)
            log.info("model weights from %s", path)
        if init.fusion_gate is not None:
            modulation = getattr(getattr(self.model.fusion, "block", None), "modulation", None)
            if modulation is None:
                raise ValueError("init.fusion_gate needs a fusion with an MPA gate (T-SiamTPN)")
            with torch.no_grad():
                modulation.gamma.fill_(init.fusion_gate)
            log.info("fusion gate γ set to %g", init.fusion_gate)

    def load_checkpoint(self, path: Path) -> bool:
        if not path.is_file():
            log.info("no checkpoint at %s: starting fresh", path)
            return False
        try:
            state = torch.load(path, map_location=self.device, weights_only=False)
        except (EOFError, RuntimeError, OSError, ValueError, pickle.UnpicklingError) as exc:
            raise RuntimeError(
                f"checkpoint {path} cannot be read ({exc}): resume from another one in "
                f"{path.parent} (epochNNNN.pt, best.pt) copied to {path.name}, or start afresh "
                "in another output folder"
            ) from exc
        self.model.load_state_dict(state["model"])
        self.scheduler.load_state_dict(state["scheduler"])
        # The schedule is the config's: a preset edited between runs moves the LR drop of a resumed run.
        self.scheduler.step_size = self.cfg.optim.lr_drop_epoch
        self.scheduler.gamma = self.cfg.optim.lr_drop_gamma
        self._load_optimizer(state["optimizer"])
        self.scheduler.base_lrs = [g["initial_lr"] for g in self.optimizer.param_groups]
        if state["scaler"] and self.scaler.is_enabled():
            self.scaler.load_state_dict(state["scaler"])
        elif self.scaler.is_enabled():  # from a bf16/fp32 run: a disabled scaler saves nothing
            log.info("resumed without a loss scale (the run was not fp16): the scaler starts afresh")
        self.epoch = int(state["epoch"])
        self.step_in_epoch = self._step_for_world(
            int(state["step_in_epoch"]), int(state.get("world", self.world))
        )
        self.global_step = int(state["global_step"])
        self.samples_seen = int(state["samples_seen"])
        self.train_seconds = float(state["train_seconds"])
        self.wall_seconds = float(state.get("wall_seconds", state["train_seconds"]))
        self.best_val_iou = float(state["best_val_iou"])
        self.data_roots = sorted({*self.data_roots, *(roots_of_checkpoint(state) or [])})
        torch.set_rng_state(state["torch_rng"].cpu())
        if state["cuda_rng"] and self.device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda_rng"][0].cpu(), self.device)
        if self.distributed:
            self._restore_rank_rng(path)
        if state.get("config") != config_to_dict(self.cfg):
            log.warning("resuming %s with a changed training config", path)
        log.info(
            "resumed %s: epoch %d, step %d, %d samples", path, self.epoch, self.global_step, self.samples_seen
        )
        return True

    def _step_for_world(self, step: int, saved_world: int) -> int:
        """The step of this epoch to resume at when the run saved with ``saved_world`` ranks: step j
        covers items [j·B·W, (j+1)·B·W), so the same step number on another world size skipped or
        repeated a block of the epoch's samples."""
        if saved_world == self.world:
            return step
        consumed = step * saved_world  # in per-rank batches
        resumed = consumed // self.world
        if consumed % self.world:
            log.warning(
                "resumed on %d ranks from a run on %d: the epoch goes on a part of a step back "
                "(some of its samples seen twice)",
                self.world,
                saved_world,
            )
        else:
            log.info(
                "resumed on %d ranks from a run on %d: step %d of the epoch", self.world, saved_world, resumed
            )
        return resumed

    def _cuda_rng(self) -> Tensor:
        return torch.cuda.get_rng_state(self.device)

    def _restore_rank_rng(self, path: Path) -> None:
        """This rank's own RNG, saved beside the checkpoint at the same step (else left as seeded,
        with a warning: the resumed loss curve then differs from an uninterrupted one)."""
        rank_rng = self.out_dir / "rng" / f"rank{self.rank}.pt"
        try:
            rng = torch.load(rank_rng, weights_only=False)
        except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
            log.warning("rank %d: no usable RNG state beside %s (%s): seeded afresh", self.rank, path, exc)
            return
        if rng.get("global_step") != self.global_step:
            log.warning(
                "rank %d: RNG state of step %s beside a checkpoint of step %d: seeded afresh",
                self.rank,
                rng.get("global_step"),
                self.global_step,
            )
            return
        torch.set_rng_state(rng["torch_rng"])
        if "cuda_rng" in rng and self.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda_rng"].cpu(), self.device)

    def _agree(self, stop: bool, due: bool) -> tuple[bool, bool]:
        """Whether to stop and whether to checkpoint, the same on every rank: a SIGTERM to one rank
        (``kill $(cat train.pid)`` reaches rank 0 only) or a checkpoint timer running a little
        ahead on one of them stopped or saved that rank alone, and the others hung or died in the
        next step's all-reduce."""
        if not self.distributed:
            return stop, due
        flags = torch.tensor([float(stop), float(due)], device=self.device)
        dist.all_reduce(flags, op=dist.ReduceOp.MAX)
        return bool(flags[0] > 0), bool(flags[1] > 0)

    # ------------------------------------------------------------------ loop

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self._stop_signal = signum

    def _steps_in_epoch(self, phase: PhaseConfig) -> int:
        return math.ceil(self.cfg.samples_per_epoch / (phase.batch_size * self.world))

    def _total_samples(self) -> int:
        """Samples of the whole schedule (steps round each epoch up to whole batches)."""
        return sum(
            self._steps_in_epoch(p) * p.batch_size * self.world
            for p in (self.cfg.phase_at(e) for e in range(self.cfg.epochs))
        )

    def run(self, max_steps: int | None = None) -> list[float]:
        """Train until the last epoch, ``max_steps`` more steps, or SIGTERM/SIGINT (checkpointed).

        Returns the total loss of every step taken in this call.
        """
        cfg = self.cfg
        old_handlers = {}
        if _in_main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                old_handlers[sig] = signal.signal(sig, self._on_signal)
        losses: list[float] = []
        last_ckpt = time.monotonic()
        wall_mark = time.monotonic()
        bar = tqdm(
            total=self._total_samples(),
            initial=min(self.samples_seen, self._total_samples()),
            unit="sample",
            disable=not self.is_main,
            mininterval=5.0,
            dynamic_ncols=True,
        )
        if cfg.val.at_start and self.global_step == 0:
            # The starting point of a fine-tune on the same samples; `best.pt` must beat it.
            val = self.validate()
            if val is not None:
                self._record_val(val, -1)
                self.best_val_iou = val["iou"]
        try:
            # --max-steps 0: the start-of-run validation alone (a step had been taken)
            if max_steps is not None and max_steps <= 0:
                return losses
            while self.epoch < cfg.epochs:
                phase = cfg.phase_at(self.epoch)
                self._apply_phase(phase)
                self._train_mode()
                steps = self._steps_in_epoch(phase)
                batches = EpochBatches(
                    self.epoch, steps, phase.batch_size // self.k, self.rank, self.world, self.step_in_epoch
                )
                loader = DataLoader(
                    self.samples,
                    batch_sampler=batches,
                    num_workers=cfg.runtime.num_workers,
                    collate_fn=collate,
                    pin_memory=self.device.type == "cuda",
                    generator=torch.Generator().manual_seed(cfg.runtime.seed + self.epoch),
                    prefetch_factor=4 if cfg.runtime.num_workers > 0 else None,
                    worker_init_fn=_ignore_stop_signals,
                )
                window_t, window_n = time.monotonic(), 0
                for batch in loader:
                    t0 = time.monotonic()
                    terms = self.train_step(batch)
                    # A non-finite loss is no reason to stop this rank alone (the others would wait
                    # in the next all-reduce for ever): its gradient is non-finite on every rank
                    # after the all-reduce, so every rank skipped the step, and a run of such steps
                    # stops all of them together (train_step).
                    loss = terms.total.item()
                    losses.append(loss)
                    n = phase.batch_size * self.world
                    self.step_in_epoch += 1
                    self.global_step += 1
                    self.samples_seen += n
                    now = time.monotonic()
                    self.train_seconds += now - t0  # the step alone
                    self.wall_seconds += now - wall_mark  # with data waits, validation, checkpoints
                    wall_mark = now
                    window_n += n
                    bar.update(n)
                    if self.global_step % cfg.output.log_every_steps == 0 or self.step_in_epoch == steps:
                        rate = window_n / max(time.monotonic() - window_t, 1e-9)
                        self._log_step(terms, rate)
                        bar.set_postfix(loss=f"{loss:.3f}", sps=f"{rate:.2f}", ep=self.epoch)
                        window_t, window_n = time.monotonic(), 0
                    stop, due = self._agree(
                        self._stop_signal is not None,
                        time.monotonic() - last_ckpt > cfg.output.checkpoint_minutes * 60,
                    )
                    if stop or due:
                        self.save_checkpoint()
                        last_ckpt = time.monotonic()
                    if stop:
                        log.info("signal %s: checkpointed, stopping", self._stop_signal or "on another rank")
                        return losses
                    if max_steps is not None and len(losses) >= max_steps:
                        return losses
                self._end_epoch()  # checkpointed
                last_ckpt = time.monotonic()
                if self._agree(self._stop_signal is not None, False)[0]:
                    # a signal during the epoch's validation: stop now, not a step into the next epoch
                    log.info("signal %s: checkpointed, stopping", self._stop_signal or "on another rank")
                    return losses
            return losses
        finally:
            bar.close()
            for sig, h in old_handlers.items():
                signal.signal(sig, h)

    def _end_epoch(self) -> None:
        cfg = self.cfg
        self.scheduler.step()
        finished = self.epoch
        self.epoch += 1
        self.step_in_epoch = 0
        every = cfg.val.every_epochs
        val = self.validate() if every > 0 and (finished + 1) % every == 0 else None
        if val is not None:
            self._record_val(val, finished)
        improved = val is not None and val["iou"] > self.best_val_iou
        if improved:
            self.best_val_iou = val["iou"]  # type: ignore[index]
        if improved:
            # best first: a kill between the two writes must not leave a last.pt whose recorded
            # best_val_iou no later epoch can beat, over a best.pt of older weights
            self.save_checkpoint(BEST)
        self.save_checkpoint()
        keep = cfg.output.keep_every_epochs
        if keep > 0 and self.epoch % keep == 0:
            self.save_checkpoint(f"epoch{self.epoch:04d}.pt")

    def _record_val(self, val: dict[str, float], epoch: int) -> None:
        """Log and write one validation row (``epoch`` −1: the starting weights)."""
        if not self.is_main:
            return
        log.info(
            "val %s: loss %.4f, IoU %.4f, SR50 %.3f, IoU with swapped templates %.4f, "
            "score on / off target %.3f / %.3f",
            "of the starting weights" if epoch < 0 else f"after epoch {epoch}",
            val["loss"],
            val["iou"],
            val["sr50"],
            val["iou_swapped"],
            val["score_on"],
            val["score_off"],
        )
        assert self.val_csv is not None
        self.val_csv.write({"step": self.global_step, "epoch": epoch, "samples": self.samples_seen, **val})
        if self.tb is not None:
            for k, v in val.items():
                self.tb.add_scalar(f"val/{k}", v, self.samples_seen)

    def _log_step(self, terms: LossTerms, rate: float) -> None:
        if not self.is_main or self.train_csv is None:
            return
        rec = StepRecord(
            step=self.global_step,
            epoch=self.epoch,
            samples=self.samples_seen,
            loss=terms.total.item(),
            cls=terms.cls.item(),
            giou=terms.giou.item(),
            l1=terms.l1.item(),
            lr=float(self.optimizer.param_groups[0]["lr"]),
        )
        row = {
            **dataclasses.asdict(rec),
            "samples_per_s": round(rate, 3),
            "train_s": round(self.train_seconds, 1),
        }
        self.train_csv.write(row)
        if self.tb is not None:
            for k in ("loss", "cls", "giou", "l1", "lr"):
                self.tb.add_scalar(f"train/{k}", row[k], self.samples_seen)


def _iou(a: Tensor, b: Tensor) -> Tensor:
    lt = torch.maximum(a[:, :2], b[:, :2])
    rb = torch.minimum(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(dim=1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(dim=1)
    return inter / (area_a + area_b - inter).clamp(min=1e-7)


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
