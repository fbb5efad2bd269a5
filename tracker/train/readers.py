"""Dataset readers (spec §9.5): LaSOT, GOT-10k, TrackingNet, COCO 2017 and the local layouts.

Local layouts (``../shared/train``): ``<seq>/video.mp4`` + ``groundtruth.txt`` (frames from the decoded
cache, see ``frame_cache``), ``<seq>/img/*.jpg`` + ``groundtruth.txt``, and
``det/<source>/<image>.jpg`` + ``.txt`` detection images (``x,y,w,h,class`` per object; each object
is a one-frame sample, like COCO).
"""

from __future__ import annotations

import configparser
import json
import logging
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tracker.files import natural_order
from tracker.train.frame_cache import cached_frame_count, decode_video
from tracker.train.sequences import (
    ListDataset,
    PatternFrames,
    TrainSequence,
    load_bgr,
    parse_box_lines,
    read_boxes,
    valid_boxes,
)

log = logging.getLogger(__name__)


def _read_flags(path: Path) -> np.ndarray:
    """0/1 flags written either one per line or as one comma-separated line."""
    text = path.read_text().replace(",", " ").split()
    return np.asarray([int(float(v)) for v in text], dtype=np.int64)


def _check_len(name: str, what: str, values: np.ndarray, n: int) -> None:
    if len(values) != n:
        raise ValueError(f"{name}: {what} has {len(values)} entries for {n} ground-truth lines")


def _keep(name: str, include: set[str] | None, exclude: set[str]) -> bool:
    return (include is None or name in include) and name not in exclude


def _check_named(root: Path, names: Iterable[str], include: set[str] | None, exclude: set[str]) -> None:
    """Every sequence an include or exclude list names must exist: a typo in ``exclude`` trained on
    the held-out validation sequences, one in ``include`` dropped a sequence without a word."""
    unknown = sorted(((include or set()) | exclude) - set(names))
    if unknown:
        raise ValueError(f"{root}: include/exclude name(s) {', '.join(unknown)} are not sequences there")


# ---------------------------------------------------------------- LaSOT


def lasot_test_names(root: Path) -> set[str]:
    """The test split (protocol II) a LaSOT download lists in ``root/testing_set.txt``, if it does."""
    listed = root / "testing_set.txt"
    return set(listed.read_text().split()) if listed.is_file() else set()


def read_lasot(root: Path, include: Iterable[str] | None = None, exclude: Iterable[str] = ()) -> ListDataset:
    """LaSOT: ``root/<class>/<class>-<id>/img/%08d.jpg`` + ``groundtruth.txt`` + occlusion flags.

    ``include`` is the split list (sequence names such as ``airplane-2``). When None: every sequence
    but the test split of ``root/testing_set.txt`` (the full download keeps the 280 test sequences
    in the same class folders, and the paper's preset trained on them). Visible = not fully
    occluded, not out of view, and a positive-size box.
    """
    inc = set(include) if include is not None else None
    exc = set(exclude)
    gts = sorted(root.glob("*/*/groundtruth.txt"))
    _check_named(root, (gt.parent.name for gt in gts), inc, exc)
    if inc is None and (test := lasot_test_names(root)):
        log.info("%s: the %d test sequences of testing_set.txt left out", root, len(test))
        exc |= test
    seqs: list[TrainSequence] = []
    for gt in gts:
        seq_dir = gt.parent
        if not _keep(seq_dir.name, inc, exc):
            continue
        boxes = read_boxes(gt)
        n = len(boxes)
        occ = _read_flags(seq_dir / "full_occlusion.txt")
        oov = _read_flags(seq_dir / "out_of_view.txt")
        _check_len(seq_dir.name, "full_occlusion.txt", occ, n)
        _check_len(seq_dir.name, "out_of_view.txt", oov, n)
        visible = (occ == 0) & (oov == 0) & valid_boxes(boxes)
        frames = PatternFrames(str(seq_dir / "img" / "{:08d}.jpg"), n, first=1)
        seqs.append(TrainSequence(seq_dir.name, frames, boxes, visible))
    return ListDataset("lasot", seqs)


# ---------------------------------------------------------------- GOT-10k


def read_got10k(
    root: Path,
    split_indices: Iterable[int] | None = None,
    exclude: Iterable[str] = (),
    include: Iterable[str] | None = None,
) -> ListDataset:
    """GOT-10k train: ``root/list.txt`` names, ``<name>/%08d.jpg``, ``groundtruth.txt``, labels.

    ``root`` is the ``train`` folder. ``split_indices`` are 0-based indices into ``list.txt`` (the
    ``vottrain`` / ``votval`` split files); all sequences when None. ``include`` / ``exclude``
    narrow that by name. Visible = not absent, cover > 0 and a positive-size box.
    """
    names = [n.strip() for n in (root / "list.txt").read_text().splitlines() if n.strip()]
    inc = set(include) if include is not None else None
    exc = set(exclude)
    _check_named(root, names, inc, exc)
    if split_indices is not None:
        idx = list(split_indices)
        bad = [i for i in idx if not 0 <= i < len(names)]
        if bad:
            raise ValueError(f"GOT-10k split indices out of range 0..{len(names) - 1}: {bad[:5]}")
        names = [names[i] for i in idx]
    seqs: list[TrainSequence] = []
    for name in names:
        if not _keep(name, inc, exc):
            continue
        seq_dir = root / name
        boxes = read_boxes(seq_dir / "groundtruth.txt")
        n = len(boxes)
        absent = _read_flags(seq_dir / "absence.label")
        cover = _read_flags(seq_dir / "cover.label")
        _check_len(name, "absence.label", absent, n)
        _check_len(name, "cover.label", cover, n)
        visible = (absent == 0) & (cover > 0) & valid_boxes(boxes)
        frames = PatternFrames(str(seq_dir / "{:08d}.jpg"), n, first=1)
        seqs.append(TrainSequence(name, frames, boxes, visible))
    return ListDataset("got10k", seqs)


def got10k_class(seq_dir: Path) -> str | None:
    """The ``object_class`` of a GOT-10k sequence from its ``meta_info.ini``, if present."""
    ini = seq_dir / "meta_info.ini"
    if not ini.is_file():
        return None
    parser = configparser.ConfigParser()
    parser.read_string(ini.read_text())
    for section in parser.sections():
        if "object_class" in parser[section]:
            return parser[section]["object_class"].strip()
    return None


def read_split_indices(path: Path) -> list[int]:
    """A split file of one integer per line (e.g. pytracking-style ``got10k_vot_train_split.txt``)."""
    return [int(v) for v in path.read_text().split()]


# ---------------------------------------------------------------- TrackingNet


def read_trackingnet(
    root: Path,
    chunks: Iterable[int] = range(12),
    exclude: Iterable[str] = (),
    include: Iterable[str] | None = None,
) -> ListDataset:
    """TrackingNet: ``TRAIN_k/anno/<vid>.txt`` + ``TRAIN_k/frames/<vid>/<i>.jpg`` (0-based).

    Every chunk named must be there (a chunk not unpacked was skipped without a word). Visible = a
    positive-size box.
    """
    inc = set(include) if include is not None else None
    exc = set(exclude)
    annos: list[tuple[Path, Path]] = []
    for k in chunks:
        chunk = root / f"TRAIN_{k}"
        if not (chunk / "anno").is_dir():
            raise FileNotFoundError(f"TrackingNet: no {chunk / 'anno'} (chunk {k} not unpacked?)")
        annos += [(chunk, anno) for anno in sorted((chunk / "anno").glob("*.txt"))]
    _check_named(root, (anno.stem for _, anno in annos), inc, exc)
    seqs: list[TrainSequence] = []
    for chunk, anno in annos:
        vid = anno.stem
        if not _keep(vid, inc, exc):
            continue
        boxes = read_boxes(anno)
        frames = PatternFrames(str(chunk / "frames" / vid / "{}.jpg"), len(boxes), first=0)
        seqs.append(TrainSequence(vid, frames, boxes, valid_boxes(boxes)))
    return ListDataset("trackingnet", seqs)


# ---------------------------------------------------------------- COCO 2017


@dataclass(frozen=True, eq=False)
class ImageBoxDataset:
    """Still images with boxes; every box is a one-frame sequence (COCO, detection images)."""

    name: str
    image_paths: list[str]
    image_index: np.ndarray
    boxes_px: np.ndarray

    def __post_init__(self) -> None:
        order = np.argsort(self.image_index, kind="stable")
        starts = np.searchsorted(self.image_index[order], np.arange(len(self.image_paths) + 1))
        object.__setattr__(self, "_order", order)
        object.__setattr__(self, "_starts", starts)

    def __len__(self) -> int:
        return len(self.image_index)

    def sequence(self, index: int) -> TrainSequence:
        box = self.boxes_px[index : index + 1]
        slot = int(self.image_index[index])
        same = self._order[self._starts[slot] : self._starts[slot + 1]]  # type: ignore[attr-defined]
        others = self.boxes_px[same[same != index]]
        return TrainSequence(
            f"{self.name}:{index}",
            [self.image_paths[slot]],
            box,
            valid_boxes(box),
            is_image=True,
            others_px=others,
            group=self.image_paths[slot],
        )


def read_coco(root: Path, split: str = "train2017") -> ImageBoxDataset:
    """COCO 2017: ``annotations/instances_<split>.json`` + images under ``images/<split>/`` or ``<split>/``.

    Every non-crowd annotation with a positive-size box becomes a one-frame sample. The JSON is read
    with the standard library; pycocotools is not needed for boxes.
    """
    ann_file = root / "annotations" / f"instances_{split}.json"
    data = json.loads(ann_file.read_text())
    img_dir = root / "images" / split
    if not img_dir.is_dir():
        img_dir = root / split
    id_to_slot: dict[int, int] = {}
    paths: list[str] = []
    for img in data["images"]:
        id_to_slot[int(img["id"])] = len(paths)
        paths.append(str(img_dir / img["file_name"]))
    slots: list[int] = []
    boxes: list[list[float]] = []
    for ann in data["annotations"]:
        x, y, w, h = (float(v) for v in ann["bbox"])
        if ann.get("iscrowd", 0) or w <= 0 or h <= 0:
            continue
        slots.append(id_to_slot[int(ann["image_id"])])
        boxes.append([x, y, w, h])
    return ImageBoxDataset(
        "coco",
        paths,
        np.asarray(slots, dtype=np.int64),
        np.asarray(boxes, dtype=np.float64).reshape(-1, 4),
    )


@dataclass(frozen=True)
class RandomBoxViews:
    """Random boxes on the frames of video sequences, each a one-frame sample like a COCO box.

    Beyond the spec. With few training sequences the network learns what the training targets look
    like instead of matching its templates: on held-out frames it scored the target's own frame,
    cropped at the template's box, below 0.5 in 29 % of cases. A box anywhere (a patch of road, a
    roof, half a car) has no class to learn, only its own appearance to find again.

    Sequence ``k`` is frame ``k // boxes_per_frame`` of the flattened sources with a box drawn from
    ``numpy.random.default_rng([RANDOM_BOX_SALT, k])``: side log-uniform in [``min_side_px``,
    ``max_side_frac`` × the frame's shorter side], aspect log-uniform up to ``max_aspect``, wholly
    inside the frame. The same index always gives the same box, as the samples require.
    """

    name: str
    frames: list[str]
    frame_sizes: np.ndarray  # (F, 2) width, height
    # the group of each frame's video: a view is no "other target" for its own video's samples
    # (its crops of the video's frames had been labelled background with the target in them)
    groups: list[str]
    boxes_per_frame: int = 16
    min_side_px: float = 16.0
    max_side_frac: float = 0.3
    max_aspect: float = 3.0

    def __len__(self) -> int:
        return len(self.frames) * self.boxes_per_frame

    def sequence(self, index: int) -> TrainSequence:
        slot = index // self.boxes_per_frame
        w_img, h_img = (float(v) for v in self.frame_sizes[slot])
        rng = np.random.default_rng([RANDOM_BOX_SALT, index])
        hi = max(self.min_side_px, self.max_side_frac * min(w_img, h_img))
        side = float(np.exp(rng.uniform(np.log(self.min_side_px), np.log(hi))))
        aspect = float(np.exp(rng.uniform(-np.log(self.max_aspect), np.log(self.max_aspect))))
        w = min(side * np.sqrt(aspect), w_img)
        h = min(side / np.sqrt(aspect), h_img)
        x = float(rng.uniform(0.0, w_img - w))
        y = float(rng.uniform(0.0, h_img - h))
        box = np.array([[x, y, w, h]], dtype=np.float64)
        return TrainSequence(
            f"{self.name}:{index}",
            [self.frames[slot]],
            box,
            valid_boxes(box),
            is_image=True,
            group=self.groups[slot],
        )


RANDOM_BOX_SALT = 0x52424F58  # keeps the box draws apart from the samples' own streams


def random_box_views(videos: ListDataset) -> RandomBoxViews:
    """:class:`RandomBoxViews` on every frame of ``videos`` (frame sizes read once per sequence)."""
    frames: list[str] = []
    sizes: list[tuple[int, int]] = []
    groups: list[str] = []
    for i in range(len(videos)):
        seq = videos.sequence(i)
        if len(seq) == 0:
            continue
        first = load_bgr(seq.frames[0])
        frames.extend(seq.frames)
        sizes.extend([(first.shape[1], first.shape[0])] * len(seq))
        groups.extend([seq.group] * len(seq))
    return RandomBoxViews("random-boxes", frames, np.asarray(sizes, dtype=np.float64).reshape(-1, 2), groups)


# ---------------------------------------------------------------- local layouts (../shared/train)

LOCAL_INDEX = "index.json"


def read_source_videos(root: Path) -> dict[str, str]:
    """Sequence name → its source video, ``<dataset>:<source_path>`` from ``root/index.json`` (see
    ``../shared/train/README.md``): UAV123's ranges of one video (``person12_1``, ``person12_2``) share
    one, with one target. Empty without an index: each sequence is then a group of its own."""
    index = root / LOCAL_INDEX
    if not index.is_file():
        return {}
    return {
        e["name"]: f"{e['dataset']}:{e['source_path']}"
        for e in json.loads(index.read_text())
        if e.get("type") == "sot" and e.get("source_path")
    }


def _source_ids(entry: dict[str, Any]) -> set[str]:
    """Where an index entry's frames come from: its ``repo:path`` and the copies it lists."""
    ids = {f"{entry.get('source_repo')}:{entry.get('source_path')}"}
    ids.update(str(c).split(" ")[0] for c in entry.get("identical_frames_also_in", ()))
    return ids


def _source_range(entry: dict[str, Any]) -> tuple[int, int] | None:
    """``source_frames: '000139.jpg .. 000665.jpg'`` (or ``img000001.jpg ..``) → (139, 665)."""
    if not entry.get("source_frames"):
        return None  # a still image (a detection source): no frame range
    numbers = [re.search(r"(\d+)\D*$", Path(x.strip()).stem) for x in str(entry["source_frames"]).split("..")]
    if len(numbers) != 2 or not all(numbers):
        log.warning(
            "%s: source_frames %r not understood: not compared with the evaluation sets",
            entry.get("name"),
            entry.get("source_frames"),
        )
        return None
    first, last = (int(m.group(1)) for m in numbers if m)
    return first, last


def frames_shared_with(root: Path, other: Path) -> dict[str, set[int]]:
    """Sequence name in ``root`` → its frames (0-based) whose source frame is also a frame of a
    sequence in ``other``, from both folders' ``index.json`` (UAV123's ranges of one video share
    their boundary frame: ``car16_2`` starts on the last frame of the dev clip ``car16_1``)."""

    def entries(folder: Path) -> list[dict[str, Any]]:
        index = folder / LOCAL_INDEX
        return [e for e in json.loads(index.read_text()) if e.get("source_path")] if index.is_file() else []

    theirs = [(_source_ids(e), _source_range(e)) for e in entries(other)]
    shared: dict[str, set[int]] = {}
    for e in entries(root):
        mine = _source_range(e)
        if mine is None:
            continue
        ids = _source_ids(e)
        for other_ids, span in theirs:
            if span is None or not ids & other_ids:
                continue
            lo, hi = max(mine[0], span[0]), min(mine[1], span[1])
            if lo <= hi:
                shared.setdefault(e["name"], set()).update(range(lo - mine[0], hi - mine[0] + 1))
    return shared


def read_local_videos(
    root: Path,
    cache_root: Path,
    include: Iterable[str] | None = None,
    exclude: Iterable[str] = (),
    decode_missing: bool = True,
) -> ListDataset:
    """``<seq>/video.mp4`` + ``groundtruth.txt``; frames come from ``cache_root/<seq>/%06d.jpg``.

    A missing cache is decoded once (``decode_missing``); a frame count that disagrees with the
    ground truth is an error. Visible = a finite, positive-size box (``NaN`` lines = absent).
    Groups: the source videos of ``root/index.json`` (:func:`read_source_videos`).
    """
    inc = set(include) if include is not None else None
    exc = set(exclude)
    groups = read_source_videos(root)
    seqs: list[TrainSequence] = []
    videos = sorted(root.glob("*/video.mp4"))
    _check_named(root, (v.parent.name for v in videos), inc, exc)
    for video in videos:
        name = video.parent.name
        if not _keep(name, inc, exc):
            continue
        boxes = read_boxes(video.parent / "groundtruth.txt")
        cache_dir = cache_root / name
        # decode_video checks the cache first, and decodes only what is missing, broken or stale
        count = decode_video(video, cache_dir) if decode_missing else cached_frame_count(cache_dir, video)
        if count is None:
            raise FileNotFoundError(f"no frame cache for {name} in {cache_root}")
        if count != len(boxes):
            raise ValueError(f"{name}: {count} decoded frames but {len(boxes)} ground-truth lines")
        frames = PatternFrames(str(cache_dir / "{:06d}.jpg"), count, first=1)
        seqs.append(TrainSequence(name, frames, boxes, valid_boxes(boxes), group=groups.get(name, "")))
    return ListDataset("local-video", seqs)


def read_local_images(
    root: Path, include: Iterable[str] | None = None, exclude: Iterable[str] = ()
) -> ListDataset:
    """``<seq>/img/*.jpg`` + ``<seq>/groundtruth.txt`` (frames in natural name order; groups as in
    :func:`read_local_videos`)."""
    inc = set(include) if include is not None else None
    exc = set(exclude)
    groups = read_source_videos(root)
    seqs: list[TrainSequence] = []
    annotated = sorted(root.glob("*/groundtruth.txt"))
    _check_named(root, (gt.parent.name for gt in annotated), inc, exc)
    for gt in annotated:
        seq_dir = gt.parent
        if not (seq_dir / "img").is_dir() or not _keep(seq_dir.name, inc, exc):
            continue
        # in natural order, as the eval reader: as text, 10.jpg came before 2.jpg and took its box
        frames = [str(p) for p in sorted((seq_dir / "img").glob("*.jpg"), key=natural_order)]
        boxes = read_boxes(gt)
        if len(frames) != len(boxes):
            raise ValueError(f"{seq_dir.name}: {len(frames)} images but {len(boxes)} ground-truth lines")
        name = seq_dir.name
        seqs.append(TrainSequence(name, frames, boxes, valid_boxes(boxes), group=groups.get(name, "")))
    return ListDataset("local-img", seqs)


def read_detection_images(root: Path, min_side_px: float = 2.0) -> ImageBoxDataset:
    """``<root>/<source>/<image>.jpg`` + ``<image>.txt`` with ``x,y,w,h,class`` per object.

    Boxes with a side under ``min_side_px`` are dropped: they cannot make a template crop.
    """
    paths: list[str] = []
    slots: list[int] = []
    boxes: list[np.ndarray] = []
    for label in sorted(root.glob("*/*.txt")):
        image = label.with_suffix(".jpg")
        if not image.is_file():
            raise FileNotFoundError(f"{label}: no image {image.name} beside it")
        b = parse_box_lines(label.read_text(), str(label))
        keep = valid_boxes(b) & (b[:, 2] >= min_side_px) & (b[:, 3] >= min_side_px)
        b = b[keep]
        slots.extend([len(paths)] * len(b))
        paths.append(str(image))
        boxes.append(b)
    all_boxes = np.concatenate(boxes) if boxes else np.zeros((0, 4))
    return ImageBoxDataset("local-det", paths, np.asarray(slots, dtype=np.int64), all_boxes)
