"""Typed training configuration, loaded from YAML (``configs/train/<preset>.yaml``).

Relative paths are taken from the working directory; a path starting with ``{shared}`` is resolved
against ``$TSIAMTPN_SHARED`` or ``../shared`` beside the repository.
"""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from tracker.config_schema import apply_overrides, build_dataclass, load_yaml_file

REPO_ROOT = Path(__file__).resolve().parents[2]

DatasetKind = Literal[
    "lasot", "got10k", "trackingnet", "coco", "local_video", "local_img", "local_det", "local_video_boxes"
]
# the kinds made of named sequences (include/exclude apply); coco and local_det are still images
SEQUENCE_KINDS = ("lasot", "got10k", "trackingnet", "local_video", "local_video_boxes", "local_img")
SamplerName = Literal["trident_pro", "causal"]
AmpMode = Literal["none", "bf16", "fp16"]


class TrainConfigError(ValueError):
    """A training configuration value is missing, unknown or out of range."""


@dataclass(frozen=True)
class DatasetConfig:
    """One training source. ``include``/``exclude`` are sequence names; ``split_file`` a GOT-10k
    index file; ``cache`` the frame cache of ``local_video``; ``chunks`` TrackingNet's TRAIN_k.
    ``local_video_boxes``: the ``local_video`` frames with random boxes instead of the targets
    (``tracker.train.readers.RandomBoxViews``)."""

    kind: DatasetKind
    root: str
    ratio: float = 1.0
    include: list[str] | None = None
    exclude: list[str] = field(default_factory=list)
    split_file: str | None = None
    cache: str = "runs/cache"
    chunks: list[int] = field(default_factory=lambda: list(range(12)))

    def __post_init__(self) -> None:
        # a field the kind does not read was ignored without a word (a validation entry narrowed
        # with include validated on the whole training list)
        unread = [
            name
            for name, is_set, kinds in (
                ("include", self.include is not None, SEQUENCE_KINDS),
                ("exclude", bool(self.exclude), SEQUENCE_KINDS),
                ("split_file", self.split_file is not None, ("got10k",)),
                ("chunks", self.chunks != list(range(12)), ("trackingnet",)),
            )
            if is_set and self.kind not in kinds
        ]
        if unread:
            raise TrainConfigError(f"data.datasets ({self.kind}): {', '.join(unread)} not read for this kind")


@dataclass(frozen=True)
class DataConfig:
    datasets: list[DatasetConfig]
    sampler: SamplerName = "trident_pro"
    max_gap: int = 150
    searches_per_template: int = 1
    # Folders never trained on. The evaluation clips (data.EVALUATION_SETS) are always added,
    # whatever a preset lists, and so are the frames other folders share with them.
    forbidden_roots: list[str] = field(default_factory=lambda: ["{shared}/clips"])
    # Share of search crops centred away from the target (on another sequence's target, a look-alike
    # of the same still image, or a random place; labelled with the target's box if it is still in
    # the crop, else all background). Not in the spec (0): with few sequences the network otherwise
    # learns to box the salient object near the crop centre and ignores its templates.
    distractor_prob: float = 0.0
    # Share of search crops with another sequence's target pasted beside ours (its pixels from its
    # own frame, about our target's size, feathered edges; the label stays ours). Not in the spec
    # (0): with both a known object and ours in the crop only the templates say which one to box,
    # where the tracker is lost to look-alikes.
    paste_prob: float = 0.0


@dataclass(frozen=True)
class ValConfig:
    """Held-out validation: ``samples`` fixed draws every ``every_epochs`` epochs (0 = never).

    The draws come from ``seed``, not the run's seed: runs validated on the same list see the same
    samples, so their validation rows compare. ``at_start``: a fresh run first validates its
    starting weights (row epoch −1), and ``best.pt`` is written only for an epoch that beats them."""

    datasets: list[DatasetConfig] = field(default_factory=list)
    samples: int = 256
    every_epochs: int = 1
    batch_size: int = 16
    seed: int = 0
    at_start: bool = False


@dataclass(frozen=True)
class AugmentConfig:
    template_factor: float = 1.5
    search_factor: float = 5.0
    scale_jitter: float = 0.25
    center_jitter: float = 4.5
    gray_prob: float = 0.05
    frame_flip_prob: float = 0.5
    crop_flip_prob: float = 0.5
    brightness_jitter: float = 0.2
    # The same random permutation of the colour channels on every crop of a sample (templates and
    # searches, off-target ones too): a red car may come out blue, so the network must match the
    # template rather than remember its training targets' colours. 0 = off (no random draw).
    channel_shuffle_prob: float = 0.0


@dataclass(frozen=True)
class PhaseConfig:
    """One stage of a curriculum, active from epoch ``start_epoch`` (0-based) on."""

    start_epoch: int = 0
    template_size: int = 80
    search_size: int = 320
    batch_size: int = 64
    freeze_backbone: bool = False


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4
    backbone_lr_scale: float = 0.1
    weight_decay: float = 1e-5
    lr_drop_epoch: int = 180
    lr_drop_gamma: float = 0.1
    grad_clip: float = 0.1
    # LR multiplier of the MPA gates γ (init 0): 1 is the paper; short schedules open them faster.
    gate_lr_scale: float = 1.0
    cls_weight: float = 5.0
    giou_weight: float = 2.0
    l1_weight: float = 2.0


@dataclass(frozen=True)
class InitConfig:
    """Where a fresh run starts (a resumed run takes everything from its checkpoint).

    ``checkpoint``: a training checkpoint (or shipped ``.safetensors`` weights) whose model weights
    are loaded (strictly; optimizer and schedule start afresh). With ``partial`` only the tensors
    whose name and shape match are taken (e.g. TPN, fusion and head of a MobileNetV2 model for a
    ShuffleNetV2 one); the rest keep their fresh init. ``fusion_gate``: the initial γ of the
    template–search fusion's MPA gate; ``None`` keeps the spec's 0. At 0 the template reaches the
    head only as γ grows, which on a short schedule it hardly does.
    """

    checkpoint: str | None = None
    partial: bool = False
    fusion_gate: float | None = None


@dataclass(frozen=True)
class RuntimeConfig:
    """``device``: auto | cpu | cuda | cuda:N; ``threads``: torch intra-op threads (0 = leave as is)."""

    device: str = "auto"
    amp: AmpMode = "bf16"
    threads: int = 0
    channels_last: bool = True
    compile: bool = False
    num_workers: int = 2
    seed: int = 40


@dataclass(frozen=True)
class OutputConfig:
    dir: str = "runs/train"
    checkpoint_minutes: float = 10.0
    log_every_steps: int = 10
    keep_every_epochs: int = 0


@dataclass(frozen=True)
class TrainConfig:
    name: str
    model: str
    data: DataConfig
    epochs: int = 300
    samples_per_epoch: int = 60_000
    model_overrides: dict[str, Any] = field(default_factory=dict)
    phases: list[PhaseConfig] = field(default_factory=lambda: [PhaseConfig()])
    val: ValConfig = field(default_factory=ValConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    init: InitConfig = field(default_factory=InitConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def __post_init__(self) -> None:
        checks = [
            ("epochs", self.epochs >= 1, "≥ 1"),
            ("samples_per_epoch", self.samples_per_epoch >= 1, "≥ 1"),
            ("phases", bool(self.phases) and self.phases[0].start_epoch == 0, "a list starting at epoch 0"),
            (
                "phases",
                all(a.start_epoch < b.start_epoch for a, b in zip(self.phases, self.phases[1:])),
                "in increasing start_epoch order",
            ),
            ("phases.batch_size", all(p.batch_size >= 1 for p in self.phases), "≥ 1"),
            (
                "phases.*_size",
                all(p.template_size % 16 == 0 and p.search_size % 16 == 0 for p in self.phases),
                "multiples of 16",
            ),
            ("data.datasets", bool(self.data.datasets), "non-empty"),
            ("data.max_gap", self.data.max_gap >= 1, "≥ 1"),
            ("data.searches_per_template", self.data.searches_per_template >= 1, "≥ 1"),
            ("data.distractor_prob", 0.0 <= self.data.distractor_prob < 1.0, "in [0, 1)"),
            ("data.paste_prob", 0.0 <= self.data.paste_prob <= 1.0, "in [0, 1]"),
            (
                "augment.*_prob",
                all(
                    0.0 <= v <= 1.0
                    for v in (
                        self.augment.gray_prob,
                        self.augment.frame_flip_prob,
                        self.augment.crop_flip_prob,
                        self.augment.channel_shuffle_prob,
                    )
                ),
                "in [0, 1]",
            ),
            (
                "phases.batch_size",
                self.data.searches_per_template < 1
                or all(p.batch_size % self.data.searches_per_template == 0 for p in self.phases),
                "a multiple of data.searches_per_template",
            ),
            (
                "model_overrides",
                not {"template_factor", "search_factor"} & set(self.model_overrides),
                "free of crop factors (set augment.template_factor / augment.search_factor)",
            ),
            (
                "phases.*_size",
                all(p.template_size > 0 and p.search_size > 0 for p in self.phases),
                "> 0",
            ),
            (
                "phases.start_epoch",
                self.phases[-1].start_epoch < self.epochs if self.phases else True,
                "< epochs",
            ),
            ("optim.lr", self.optim.lr > 0, "> 0"),
            # a negative scale is gradient ascent, a gamma of 0 ends learning at the drop
            ("optim.backbone_lr_scale", self.optim.backbone_lr_scale >= 0, "≥ 0"),
            ("optim.gate_lr_scale", self.optim.gate_lr_scale >= 0, "≥ 0"),
            ("optim.weight_decay", self.optim.weight_decay >= 0, "≥ 0"),
            ("optim.lr_drop_gamma", 0.0 < self.optim.lr_drop_gamma <= 1.0, "in (0, 1]"),
            (
                "optim.*_weight",
                all(w >= 0 for w in (self.optim.cls_weight, self.optim.giou_weight, self.optim.l1_weight)),
                "≥ 0",
            ),
            ("data.datasets.ratio", all(d.ratio >= 0 for d in self.data.datasets), "≥ 0"),
            (
                "data.datasets.ratio",
                any(d.ratio > 0 for d in self.data.datasets),
                "> 0 for one dataset at least",
            ),
            (
                "augment.*_factor",
                self.augment.template_factor > 0 and self.augment.search_factor > 0,
                "> 0",
            ),
            (
                "augment.*_jitter",
                all(
                    v >= 0
                    for v in (
                        self.augment.scale_jitter,
                        self.augment.center_jitter,
                        self.augment.brightness_jitter,
                    )
                ),
                "≥ 0",
            ),
            # torch.device("gpu") had failed only when training started
            (
                "runtime.device",
                re.fullmatch(r"auto|cpu|cuda(?::[0-9]+)?", self.runtime.device) is not None,
                "auto, cpu, cuda or cuda:N",
            ),
            ("runtime.seed", self.runtime.seed >= 0, "≥ 0"),
            ("val.seed", self.val.seed >= 0, "≥ 0"),
            ("val.samples", self.val.samples >= 0, "≥ 0 (0: no validation)"),
            ("optim.grad_clip", self.optim.grad_clip > 0, "> 0"),
            ("optim.lr_drop_epoch", self.optim.lr_drop_epoch >= 1, "≥ 1"),
            ("val.batch_size", self.val.batch_size >= 1, "≥ 1"),
            ("val.every_epochs", self.val.every_epochs >= 0, "≥ 0 (0: never)"),
            ("runtime.num_workers", self.runtime.num_workers >= 0, "≥ 0"),
            ("output.checkpoint_minutes", self.output.checkpoint_minutes > 0, "> 0"),
            ("output.log_every_steps", self.output.log_every_steps >= 1, "≥ 1"),
            ("output.keep_every_epochs", self.output.keep_every_epochs >= 0, "≥ 0"),
        ]
        for name, ok, allowed in checks:
            if not ok:
                raise TrainConfigError(f"train config: {name} must be {allowed}")

    def phase_at(self, epoch: int) -> PhaseConfig:
        """The curriculum phase active in ``epoch``."""
        return active_phase(self.phases, epoch)


def active_phase(phases: list[PhaseConfig], epoch: int) -> PhaseConfig:
    """The phase of ``phases`` active in ``epoch``: the last one started by then (else the first)."""
    active = phases[0]
    for p in phases:
        if p.start_epoch <= epoch:
            active = p
    return active


def shared_root() -> Path:
    return Path(os.environ.get("TSIAMTPN_SHARED", REPO_ROOT.parent / "shared"))


def resolve_path(value: str) -> Path:
    """``{shared}/x`` → the shared data folder; anything else as given (relative to the cwd)."""
    if value.startswith("{shared}"):
        return shared_root() / value[len("{shared}") :].lstrip("/")
    return Path(value)


def train_config_from_dict(data: dict[str, Any]) -> TrainConfig:
    return build_dataclass(TrainConfig, data, "train config", TrainConfigError)


def load_train_config(path: str | Path, overrides: list[str] | None = None) -> TrainConfig:
    """Read a training preset, apply ``[section.]option=value`` overrides (values as YAML:
    ``data.distractor_prob=0.5``, ``epochs=12``, ``phases=[{start_epoch: 0, ...}]``), validate."""
    data = load_yaml_file(path, TrainConfigError)
    if not isinstance(data, dict):
        raise TrainConfigError(f"{path}: expected a mapping at the top level")
    return train_config_from_dict(apply_overrides(data, overrides or [], TrainConfigError, top_level=True))


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
