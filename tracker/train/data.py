"""Training data as a map-style torch dataset keyed by global sample index.

Sample ``(epoch, k)`` is drawn with ``numpy.random.default_rng([seed, epoch, k])``: the data are a
pure function of the index, so workers, ranks and resumed runs all see the same samples without
carrying sampler state.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from tracker.train.config import REPO_ROOT, AugmentConfig, DatasetConfig, TrainConfig, resolve_path
from tracker.train.processing import (
    CropSpec,
    InvalidSampleError,
    jitter_box,
    make_sample,
    make_search_at,
    paste_patch,
    permute_channels,
    random_crop_box,
)
from tracker.train.readers import (
    frames_shared_with,
    random_box_views,
    read_coco,
    read_detection_images,
    read_got10k,
    read_lasot,
    read_local_images,
    read_local_videos,
    read_split_indices,
    read_trackingnet,
)
from tracker.train.sampling import DatasetMix, FrameSampler, build_sampler
from tracker.train.sequences import ListDataset, TrackingDataset, TrainSequence, load_bgr

log = logging.getLogger(__name__)

EPOCH_STRIDE = 1 << 32  # global index = epoch · EPOCH_STRIDE + k
VAL_EPOCH = (1 << 20) - 1  # the fixed validation draws live in their own "epoch"
MAX_REDRAWS = 100


# The evaluation clips, wherever the shared folder is said to be: added to any preset's own list.
EVALUATION_SETS = ("{shared}/clips", str(REPO_ROOT.parent / "shared" / "clips"))


def forbidden_folders(forbidden: Sequence[str]) -> list[Path]:
    """The configured forbidden folders plus the evaluation sets, resolved."""
    return [resolve_path(f).resolve() for f in (*EVALUATION_SETS, *forbidden)]


LINK_SCAN_DEPTH = 3  # root/sequence/img/frame.jpg, LaSOT's root/category/sequence/img


def _links_within(root: Path, depth: int) -> list[Path]:
    """The symbolic links (to files or folders) ``depth`` levels down from ``root``, not followed."""
    links: list[Path] = []
    level = [root]
    for _ in range(depth):
        below: list[Path] = []
        for folder in level:
            try:
                entries = list(os.scandir(folder))
            except OSError:
                continue
            for entry in entries:
                if entry.is_symlink():
                    links.append(Path(entry.path))
                elif entry.is_dir(follow_symlinks=False):
                    below.append(Path(entry.path))
        level = below
    return links


def overlaps(path: Path, folder: Path) -> bool:
    """Whether the resolved ``path`` is ``folder``, lies in it or holds it."""
    return path == folder or folder in path.parents or path in folder.parents


def check_not_forbidden(root: Path, forbidden: Sequence[str]) -> None:
    """Refuse a dataset root inside a forbidden folder (the evaluation clips are never trained on),
    one that holds one, or one with a symbolic link within :data:`LINK_SCAN_DEPTH` levels into one
    or to a folder holding one (a sequence folder, an image folder or single frames linked into the
    clips, or a link to the shared folder they lie in)."""
    folders = forbidden_folders(forbidden)
    r = root.resolve()
    for fr in folders:
        if overlaps(r, fr):
            raise ValueError(f"dataset root {root} lies in, or holds, the forbidden folder {fr}")
    if not root.is_dir():
        return
    for link in _links_within(root, LINK_SCAN_DEPTH):
        target = link.resolve()
        for fr in folders:
            if overlaps(target, fr):
                raise ValueError(f"dataset root {root} leads into the forbidden folder {fr} ({link})")


def without_shared_frames(dataset: ListDataset, root: Path, forbidden: Sequence[str]) -> ListDataset:
    """``dataset`` less the frames it shares with a forbidden folder (by source frame, from the
    folders' index.json): shared first or last frames are cut off, a sequence sharing others goes."""
    shared: dict[str, set[int]] = {}
    for folder in forbidden_folders(forbidden):
        for name, frames in frames_shared_with(root, folder).items():
            shared.setdefault(name, set()).update(frames)
    if not shared:
        return dataset
    kept = []
    for seq in dataset.sequences:
        drop = shared.get(seq.name)
        if not drop:
            kept.append(seq)
            continue
        n = len(seq)
        first = next((i for i in range(n) if i not in drop), n)
        last = next((i for i in range(n - 1, -1, -1) if i not in drop), -1)
        if first > last or drop & set(range(first, last + 1)):
            log.warning("%s: left out, it shares frames with an evaluation set inside its range", seq.name)
            continue
        log.info("%s: %d frame(s) shared with an evaluation set left out", seq.name, len(drop))
        cut = slice(first, last + 1)
        kept.append(
            dataclasses.replace(
                seq, frames=list(seq.frames[cut]), boxes_px=seq.boxes_px[cut], visible=seq.visible[cut]
            )
        )
    return ListDataset(dataset.name, kept)


def check_frames_present(kind: str, dataset: TrackingDataset) -> None:
    """The first frame of the first, middle and last sequence must be files: the annotations of a
    download whose frame archives were not unpacked (or a wrong layout) read fine, every draw from
    them then failed and was redrawn from the other datasets, the configured mix silently lost."""
    n = len(dataset)
    for i in sorted({0, n // 2, n - 1} if n else set()):
        frame = dataset.sequence(i).frames[0]
        if not Path(frame).is_file():
            raise FileNotFoundError(
                f"dataset {kind}: no frame {frame} (frames not unpacked, or another layout?)"
            )


def open_dataset(cfg: DatasetConfig, forbidden: Sequence[str] = ()) -> TrackingDataset:
    """Read one configured dataset."""
    root = resolve_path(cfg.root)
    check_not_forbidden(root, forbidden)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset {cfg.kind}: no folder {root}")
    public: TrackingDataset | None = None
    if cfg.kind == "lasot":
        public = read_lasot(root, cfg.include, cfg.exclude)
    elif cfg.kind == "got10k":
        split = read_split_indices(resolve_path(cfg.split_file)) if cfg.split_file else None
        public = read_got10k(root, split, cfg.exclude, cfg.include)
    elif cfg.kind == "trackingnet":
        public = read_trackingnet(root, cfg.chunks, cfg.exclude, cfg.include)
    elif cfg.kind == "coco":
        public = read_coco(root)
    if public is not None:
        check_frames_present(cfg.kind, public)
        return public
    if cfg.kind in ("local_video", "local_video_boxes"):
        videos = read_local_videos(root, resolve_path(cfg.cache), cfg.include, cfg.exclude)
        videos = without_shared_frames(videos, root, forbidden)
        return videos if cfg.kind == "local_video" else random_box_views(videos)
    if cfg.kind == "local_img":
        return without_shared_frames(read_local_images(root, cfg.include, cfg.exclude), root, forbidden)
    if cfg.kind == "local_det":
        return read_detection_images(root)
    raise ValueError(f"unknown dataset kind {cfg.kind!r}")


def crop_spec(aug: AugmentConfig, template_size: int, search_size: int) -> CropSpec:
    return CropSpec(
        template_size=template_size,
        search_size=search_size,
        template_factor=aug.template_factor,
        search_factor=aug.search_factor,
        scale_jitter=aug.scale_jitter,
        center_jitter=aug.center_jitter,
        gray_prob=aug.gray_prob,
        frame_flip_prob=aug.frame_flip_prob,
        crop_flip_prob=aug.crop_flip_prob,
        brightness_jitter=aug.brightness_jitter,
    )


@dataclass(frozen=True)
class SampleArrays:
    templates: np.ndarray
    search: np.ndarray
    search_box: np.ndarray


class TrackingSamples(Dataset):
    """``dataset[epoch · EPOCH_STRIDE + k]`` → one processed sample (crop sizes of that epoch's phase).

    Each item holds ``templates`` (T, 3, St, St), ``search`` (Ns, 3, Ss, Ss) and ``search_box``
    (Ns, 4), Ns = searches per template draw.
    """

    def __init__(
        self,
        mix: DatasetMix,
        sampler: FrameSampler,
        cfg: TrainConfig,
        brightness: bool = True,
        fixed_sizes: tuple[int, int] | None = None,
        distractor_prob: float = 0.0,
        paste_prob: float = 0.0,
        seed: int | None = None,
    ) -> None:
        self.mix = mix
        self.sampler = sampler
        self.cfg = cfg
        self.brightness = brightness
        self.fixed_sizes = fixed_sizes
        self.distractor_prob = distractor_prob
        self.paste_prob = paste_prob
        self.seed = cfg.runtime.seed if seed is None else seed

    def spec_for(self, epoch: int) -> CropSpec:
        if self.fixed_sizes is not None:
            t, s = self.fixed_sizes
        else:
            phase = self.cfg.phase_at(epoch)
            t, s = phase.template_size, phase.search_size
        return crop_spec(self.cfg.augment, t, s)

    def __len__(self) -> int:  # map-style datasets need one; indices are drawn by our own sampler
        return EPOCH_STRIDE * self.cfg.epochs

    def __getitem__(self, index: int) -> SampleArrays:
        epoch, k = divmod(int(index), EPOCH_STRIDE)
        rng = np.random.default_rng([self.seed, epoch, k])
        # Pastes draw from a stream of their own: the sample's other draws stay as without them.
        paste_rng = np.random.default_rng([self.seed, epoch, k, 1]) if self.paste_prob > 0 else None
        spec = self.spec_for(epoch)
        min_visible = 2 * (self.sampler.num_templates + 1)
        last_error: Exception | None = None
        for _ in range(MAX_REDRAWS):
            seq = self.mix.pick(rng, min_visible)
            draw = self.sampler.draw(rng, seq)
            if draw is None:
                continue
            load = _frame_loader(seq)
            try:
                s = make_sample(
                    rng,
                    load,
                    seq.box,
                    draw.template_ids,
                    draw.search_ids,
                    spec,
                    brightness=self.brightness,
                    search_edit=None if paste_rng is None else self._paster(paste_rng, seq, min_visible),
                    dynamic_box=_nearest_visible_box(seq),
                )
            except (InvalidSampleError, OSError, ValueError) as exc:
                last_error = exc
                continue
            templates, search, search_box = s.templates, s.search, s.search_box
            if self.distractor_prob > 0:
                search, search_box = search.copy(), search_box.copy()
                for j, sid in enumerate(draw.search_ids):
                    if rng.random() < self.distractor_prob:
                        search[j], search_box[j] = self._off_target_search(
                            rng, seq, load, sid, spec, min_visible
                        )
            shuffle = self.cfg.augment.channel_shuffle_prob
            # Photometric augmentation (`brightness`) is off for validation; so is this.
            if shuffle > 0 and self.brightness and rng.random() < shuffle:
                order = rng.permutation(3)
                templates, search = permute_channels(templates, order), permute_channels(search, order)
            return SampleArrays(templates, search, search_box)
        raise RuntimeError(f"sample {index}: no valid draw in {MAX_REDRAWS} tries (last: {last_error})")

    def _paster(
        self, rng: np.random.Generator, seq: TrainSequence, min_visible: int
    ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """A ``make_sample`` search edit pasting, on ``paste_prob`` of the crops, another
        sequence's target (its box's pixels in one of its visible frames) beside ours; draws from
        ``rng``, the sample's own paste stream."""

        def edit(crop: np.ndarray, box: np.ndarray) -> np.ndarray:
            if rng.random() >= self.paste_prob:
                return crop
            patch = self._other_target_patch(rng, seq, min_visible)
            return crop if patch is None else paste_patch(rng, crop, box, patch)

        return edit

    def _other_visible_frame(
        self, rng: np.random.Generator, seq: TrainSequence, min_visible: int
    ) -> tuple[TrainSequence, int] | None:
        """A sequence of the mix other than ``seq`` and one of its visible frames, or None when
        the draw lands on ``seq`` itself, on another range of its video (its group: our target
        again) or on a sequence without a visible frame. Another box of ``seq``'s own still image
        is drawn like any other sequence: its ``group`` tells the caller our target may be near."""
        other = self.mix.pick(rng, min_visible)
        ids = np.flatnonzero(other.visible)
        same_video = other.group == seq.group and not other.is_image
        if other.name == seq.name or same_video or len(ids) == 0:
            return None
        return other, int(rng.choice(ids))

    def _other_target_patch(
        self, rng: np.random.Generator, seq: TrainSequence, min_visible: int
    ) -> np.ndarray | None:
        """The pixels inside another sequence's box in a random visible frame (BGR), or None
        when the draw lands on this sequence's group or on a box under 4 px."""
        drawn = self._other_visible_frame(rng, seq, min_visible)
        if drawn is None or drawn[0].group == seq.group:  # a box of our image may hold our target
            return None
        other, i = drawn
        image = load_bgr(other.frames[i])
        x, y, w, h = other.box(i)
        x1, y1 = max(round(x), 0), max(round(y), 0)
        x2, y2 = min(round(x + w), image.shape[1]), min(round(y + h), image.shape[0])
        if x2 - x1 < 4 or y2 - y1 < 4:
            return None
        return image[y1:y2, x1:x2]

    def _off_target_search(
        self,
        rng: np.random.Generator,
        seq: TrainSequence,
        load: Callable[[int], np.ndarray],
        search_id: int,
        spec: CropSpec,
        min_visible: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """A search crop centred away from the target, in one of three ways (equally often):
        on another sequence's target (a salient object that is not ours: only the templates tell
        them apart); on another object of the same still image (a look-alike, e.g. the next car of
        a parking lot; other sequences' targets where the image has none or for videos); on a random
        place of the search frame. The label follows the target: its box when its centre lies in the
        crop, else empty; a first-way draw of another box of our own image is labelled so too.
        ``load`` is the sample's frame loader (frames already decoded are reused)."""
        last_error: Exception | None = None
        look_alikes = seq.others_px if seq.others_px is not None else np.zeros((0, 4))
        for _ in range(MAX_REDRAWS):
            kind = int(rng.integers(3))
            try:
                if kind == 2 or (kind == 1 and len(look_alikes)):
                    target, image = seq.box(search_id), load(search_id)
                    if kind == 1:
                        other_box = tuple(float(v) for v in look_alikes[int(rng.integers(len(look_alikes)))])
                        crop_box = jitter_box(rng, other_box, spec.scale_jitter, 0.0)  # type: ignore[arg-type]
                    else:
                        crop_box = random_crop_box(rng, image.shape, target, spec.scale_jitter)
                    return make_search_at(rng, image, crop_box, target, spec, self.brightness)
                drawn = self._other_visible_frame(rng, seq, min_visible)
                if drawn is None:
                    continue
                other, i = drawn
                crop_box = jitter_box(rng, other.box(i), spec.scale_jitter, spec.center_jitter)
                if other.group == seq.group:  # our own image: the target may be in the crop
                    target = seq.box(search_id)
                    return make_search_at(rng, load(search_id), crop_box, target, spec, self.brightness)
                return make_search_at(rng, load_bgr(other.frames[i]), crop_box, None, spec, self.brightness)
            except (InvalidSampleError, OSError, ValueError) as exc:
                last_error = exc
        raise RuntimeError(f"no target-off-centre search crop in {MAX_REDRAWS} tries (last: {last_error})")


def _nearest_visible_box(seq: TrainSequence) -> Callable[[int], tuple[float, float, float, float]]:
    """Where a dynamic template on an invisible frame of ``seq`` is cropped: at the box of the
    nearest visible frame, the target's last or next known place (its own frame's pixels)."""
    return lambda i: seq.box(seq.nearest_visible(i))


def _frame_loader(seq: TrainSequence) -> Callable[[int], np.ndarray]:
    """Frame ``i`` of ``seq`` as BGR, each decoded once per sample (the off-target crops reuse the
    search frame the sample already decoded)."""
    frames: dict[int, np.ndarray] = {}

    def load(i: int) -> np.ndarray:
        if i not in frames:
            frames[i] = load_bgr(seq.frames[i])
        return frames[i]

    return load


def collate(items: list[SampleArrays]) -> dict[str, torch.Tensor]:
    """Stack items: templates (B, T, 3, St, St), search (B·Ns, 3, Ss, Ss), search_box (B·Ns, 4)."""
    return {
        "templates": torch.from_numpy(np.stack([it.templates for it in items])),
        "search": torch.from_numpy(np.concatenate([it.search for it in items])),
        "search_box": torch.from_numpy(np.concatenate([it.search_box for it in items])),
    }


class EpochBatches(Sampler[list[int]]):
    """Batches of global indices for one epoch and one rank, from ``start_step`` on.

    Step ``j`` of the epoch covers items ``[j·B·W, (j+1)·B·W)``; rank ``r`` takes the slice
    ``[r·B, (r+1)·B)`` of it (B = items per rank and step, W = world size).
    """

    def __init__(self, epoch: int, steps: int, items_per_rank: int, rank: int, world: int, start_step: int):
        self.epoch = epoch
        self.steps = steps
        self.items = items_per_rank
        self.rank = rank
        self.world = world
        self.start_step = start_step

    def __len__(self) -> int:
        return max(self.steps - self.start_step, 0)

    def __iter__(self) -> Iterator[list[int]]:
        base = self.epoch * EPOCH_STRIDE
        for j in range(self.start_step, self.steps):
            first = (j * self.world + self.rank) * self.items
            yield [base + first + i for i in range(self.items)]


def build_mix(datasets: Sequence[DatasetConfig], forbidden: Sequence[str]) -> DatasetMix:
    opened = [open_dataset(d, forbidden) for d in datasets]
    for d, ds in zip(datasets, opened):
        log.info("dataset %s (%s): %d sequences, ratio %g", ds.name, d.root, len(ds), d.ratio)
    return DatasetMix(opened, [d.ratio for d in datasets])


def build_samples(cfg: TrainConfig, num_templates: int) -> TrackingSamples:
    mix = build_mix(cfg.data.datasets, cfg.data.forbidden_roots)
    sampler = build_sampler(cfg.data.sampler, num_templates, cfg.data.max_gap, cfg.data.searches_per_template)
    return TrackingSamples(
        mix, sampler, cfg, distractor_prob=cfg.data.distractor_prob, paste_prob=cfg.data.paste_prob
    )


def build_val_samples(
    cfg: TrainConfig, num_templates: int, template_size: int, search_size: int
) -> TrackingSamples | None:
    if not cfg.val.datasets or cfg.val.samples <= 0:
        return None
    mix = build_mix(cfg.val.datasets, cfg.data.forbidden_roots)
    sampler = build_sampler(cfg.data.sampler, num_templates, cfg.data.max_gap, 1)
    # Validation (spec §9.5): crop jitter and flips as in training, no brightness jitter.
    return TrackingSamples(
        mix, sampler, cfg, brightness=False, fixed_sizes=(template_size, search_size), seed=cfg.val.seed
    )
