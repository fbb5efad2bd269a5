"""Readers for the test-set layouts the toolkit understands.

Each reader returns a list of :class:`Sequence` (ground truth loaded, frames decoded lazily).

- ``clips``: ``<seq>/img/*.jpg`` + ``<seq>/groundtruth.txt`` (``../shared/clips``; attributes from
  ``index.json``).
- ``video``: ``<seq>/video.mp4`` + ``<seq>/groundtruth.txt`` (``../shared/train``).
- ``otb`` / ``dtb70``: ``<Seq>/img/*.jpg`` + ``<Seq>/groundtruth_rect[.N].txt``.
- ``uav123`` / ``uav123_10fps`` / ``uav20l``: ``anno/<SET>/<seq>.txt`` (+ ``att/``) and
  ``data_seq/<SET>/<video>/``.
- ``uavdt``: ``anno/<seq>_gt.txt`` (+ ``anno/att/<seq>_att.txt``) and ``data_seq/<seq>/`` or ``<seq>/``.
- ``uavtrack112`` / ``uavtrack112l``: ``anno/<seq>.txt`` (``anno_l/`` for L) and ``data_seq/<seq>/``.
- ``lasot``: ``[<class>/]<class>-<n>/img/*.jpg`` + ``groundtruth.txt``, ``full_occlusion.txt``,
  ``out_of_view.txt``.
- ``got10k``: ``[val/]<seq>/*.jpg`` + ``groundtruth.txt`` + ``absence.label`` (+ ``list.txt``).
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracker.eval.sequences import (
    ImageFrames,
    Sequence,
    VideoFrames,
    check_consecutive,
    match_frames,
    read_boxes,
    read_flags,
    video_frame_count,
    with_absent,
)
from tracker.files import frame_number, natural_order

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")

# Attribute order of the per-sequence flag files (UAV123 ``att/*.txt``, UAVDT ``*_att.txt``).
UAV123_ATTRIBUTES = ("SV", "ARC", "LR", "FM", "FOC", "POC", "OV", "BC", "IV", "VC", "CM", "SOB")
UAVDT_ATTRIBUTES = ("BC", "CM", "OM", "SO", "IV", "OB", "SV", "LT", "LO")

# OTB-100 as downloaded holds as many images as annotation rows, except in these folders.
# David: the annotation covers images 300..770 (got10k and pytracking agree); the extra trailing
# images of Football1, Freeman3, Freeman4 and Diving are dropped by match_frames. (BlurCar1/3/4 start
# at frame 247/3/18 in configSeqs, but their image files are already numbered from there.)
OTB_FIRST_IMAGE = {"David": 300}
# Tiger1 (354 images, 354 rows): pytracking's OTB list drops the first 5 of both (its initOmit).
OTB_INIT_OMIT = {"Tiger1": 5}


def list_images(folder: Path) -> list[Path]:
    """Image files of a folder in frame-number order (zero-padded or not)."""
    if not folder.is_dir():
        raise FileNotFoundError(f"frame folder {folder} does not exist")
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=natural_order)


def _subdirs(root: Path) -> list[Path]:
    return sorted(p for p in root.iterdir() if p.is_dir())


def read_attributes(path: Path) -> dict[str, tuple[str, ...]]:
    """Per-sequence attribute codes from JSON: ``{"seq": ["SV", ...]}`` or a list of
    ``{"name": ..., "attributes": [...]}`` entries (the ``index.json`` of ``../shared``)."""
    data = json.loads(path.read_text())
    if isinstance(data, dict):
        items = list(data.items())
    elif isinstance(data, list):
        items = [(e["name"], e.get("attributes") or ()) for e in data if isinstance(e, dict) and "name" in e]
    else:
        raise ValueError(f"{path}: expected an object or a list of sequence entries")
    out = {}
    for name, codes in items:
        if isinstance(codes, str) or not all(isinstance(c, str) for c in codes):
            raise ValueError(f"{path}: attributes of {name!r} must be a list of codes")
        out[str(name)] = tuple(codes)
    return out


def _index_attributes(root: Path) -> dict[str, tuple[str, ...]]:
    path = root / "index.json"
    return read_attributes(path) if path.is_file() else {}


def _flag_attributes(path: Path, names: tuple[str, ...]) -> tuple[str, ...]:
    if not path.is_file():
        return ()
    flags = read_flags(path)
    if len(flags) != len(names):
        log.warning("%s: %d attribute flags, expected %d; attributes ignored", path, len(flags), len(names))
        return ()
    return tuple(n for n, f in zip(names, flags) if f)


def read_clips(root: Path) -> list[Sequence]:
    attrs = _index_attributes(root)
    seqs = []
    for d in _subdirs(root):
        gt_path = d / "groundtruth.txt"
        if not (d / "img").is_dir() or not gt_path.is_file():
            continue
        gt = read_boxes(gt_path)
        frames = ImageFrames(match_frames(d.name, list_images(d / "img"), gt))
        seqs.append(Sequence(d.name, frames, gt, attrs.get(d.name, ())))
    return seqs


def read_videos(root: Path) -> list[Sequence]:
    attrs = _index_attributes(root)
    seqs = []
    for d in _subdirs(root):
        video, gt_path = d / "video.mp4", d / "groundtruth.txt"
        if not video.is_file() or not gt_path.is_file():
            continue
        gt = read_boxes(gt_path)
        n = video_frame_count(video)
        if n < len(gt):
            raise ValueError(f"{d.name}: video has {n} frames but {len(gt)} ground-truth rows")
        seqs.append(Sequence(d.name, VideoFrames(video, len(gt)), gt, attrs.get(d.name, ())))
    return seqs


def _otb_sequence(
    folder: str, name: str, images: list[Path], gt: np.ndarray
) -> tuple[list[Path], np.ndarray]:
    """Images and rows of one OTB sequence, paired; decided by the counts, so a folder that is
    already trimmed (as many images as rows) is taken as it is."""
    omit = OTB_INIT_OMIT.get(folder, 0)
    if omit and len(images) == len(gt) > omit:
        log.info("%s: first %d images and rows omitted (pytracking's initOmit)", name, omit)
        return images[omit:], gt[omit:]
    first = OTB_FIRST_IMAGE.get(folder, 1)
    if first > 1 and len(images) > len(gt):
        if len(images) < first - 1 + len(gt):
            raise ValueError(
                f"{name}: {len(gt)} rows from image {first} on need {first - 1 + len(gt)} images, "
                f"the folder holds {len(images)}"
            )
        log.info("%s: annotation starts at image %d of %d", name, first, len(images))
        images = images[first - 1 :]
    return match_frames(name, images, gt), gt


def read_otb(root: Path) -> list[Sequence]:
    """OTB-100 / DTB70: ``groundtruth_rect.N.txt`` makes sequence ``<Seq>-N`` (Jogging-1, Skating2-2).
    Empty annotation files (OTB-100's Human4 ships an empty ``groundtruth_rect.1.txt``) are skipped
    with a warning; a sequence whose images and rows cannot be paired stops the load with its name."""
    attrs = _index_attributes(root)
    seqs = []
    for d in _subdirs(root):
        img_dir = d / "img"
        if not img_dir.is_dir():
            continue
        gt_files = sorted(d.glob("groundtruth_rect*.txt"))
        if not gt_files:
            continue
        images = list_images(img_dir)
        for gt_path in gt_files:
            m = re.fullmatch(r"groundtruth_rect\.(\d+)\.txt", gt_path.name)
            name = f"{d.name}-{m.group(1)}" if m else d.name
            if not gt_path.read_text().strip():
                log.warning("%s: %s is empty, sequence %s skipped", d.name, gt_path.name, name)
                continue
            paths, gt = _otb_sequence(d.name, name, images, read_boxes(gt_path))
            seqs.append(Sequence(name, ImageFrames(paths), gt, attrs.get(name, ())))
    return seqs


@dataclass(frozen=True)
class FrameRange:
    """1-based inclusive frame range of a sub-sequence inside its video folder."""

    folder: str
    start_frame: int
    end_frame: int


_CONFIG_ENTRY = re.compile(
    r"'name'\s*,\s*'(?P<name>[^']+)'\s*,\s*'path'\s*,\s*'(?P<path>[^']+)'\s*,"
    r"\s*'startFrame'\s*,\s*(?P<start>\d+)\s*,\s*'endFrame'\s*,\s*(?P<end>\d+)"
)


def parse_config_seqs(path: Path) -> dict[str, FrameRange]:
    """Frame ranges from a UAV123 / OTB toolkit ``configSeqs.m`` (``struct('name',..,'path',..)``)."""
    ranges = {}
    for m in _CONFIG_ENTRY.finditer(path.read_text(errors="replace")):
        folder = [p for p in re.split(r"[\\/]+", m["path"]) if p][-1]
        ranges[m["name"]] = FrameRange(folder, int(m["start"]), int(m["end"]))
    return ranges


def _infer_ranges(
    names: Iterable[str], lengths: dict[str, int], videos: dict[str, int]
) -> dict[str, FrameRange]:
    """Frame ranges of ``<video>_<k>`` sub-sequences when no configSeqs.m is at hand.

    Works when the parts tile the video: back to back, or sharing their boundary frame (the
    UAV123@10fps split). Anything else is ambiguous and raises.
    """
    groups: dict[str, list[tuple[int, str]]] = {}
    ranges = {}
    for name in names:
        if name in videos:
            ranges[name] = FrameRange(name, 1, lengths[name])
            continue
        m = re.fullmatch(r"(.+)_(\d+)", name)
        if not m or m.group(1) not in videos:
            raise FileNotFoundError(f"no frame folder for sequence {name!r}")
        groups.setdefault(m.group(1), []).append((int(m.group(2)), name))
    for video, parts in groups.items():
        parts.sort()
        total = sum(lengths[n] for _, n in parts)
        shared = total - (len(parts) - 1) == videos[video]
        if total != videos[video] and not shared:
            raise ValueError(
                f"cannot place the sub-sequences of {video!r} ({total} annotated frames, "
                f"{videos[video]} images): put the toolkit's configSeqs.m under the dataset root"
            )
        start = 1
        for _, name in parts:
            ranges[name] = FrameRange(video, start, start + lengths[name] - 1)
            start += lengths[name] - (1 if shared else 0)
    return ranges


def _find_config_seqs(root: Path) -> Path | None:
    for pattern in ("configSeqs*.m", "*/configSeqs*.m"):
        hits = sorted(root.glob(pattern))
        if hits:
            return hits[0]
    return None


def read_uav123(root: Path, subset: str = "UAV123") -> list[Sequence]:
    """UAV123 (``subset='UAV123'``), UAV123@10fps (``'UAV123_10fps'``) or UAV20L (``'UAV20L'``)."""
    anno_dir = root / "anno" / subset
    data_dir = root / "data_seq" / ("UAV123" if subset == "UAV20L" else subset)
    if not anno_dir.is_dir() or not data_dir.is_dir():
        raise FileNotFoundError(f"{root}: expected anno/{subset}/ and {data_dir.relative_to(root)}/")
    gts = {p.stem: read_boxes(p) for p in sorted(anno_dir.glob("*.txt"))}
    config = _find_config_seqs(root)
    if config is not None:
        ranges = parse_config_seqs(config)
        missing = [n for n in gts if n not in ranges]
        if missing:
            raise ValueError(f"{config}: no frame range for {', '.join(missing[:5])}")
    else:
        videos = {d.name: len(list_images(d)) for d in _subdirs(data_dir)}
        ranges = _infer_ranges(gts, {n: len(g) for n, g in gts.items()}, videos)
    seqs = []
    for name, gt in gts.items():
        r = ranges[name]
        images = list_images(data_dir / r.folder)[r.start_frame - 1 : r.end_frame]
        check_consecutive(name, images)
        if images and frame_number(images[0]) not in (None, r.start_frame):
            raise ValueError(
                f"{name}: frame {r.start_frame} is missing (the range starts at {images[0].name})"
            )
        if len(images) != len(gt):
            raise ValueError(
                f"{name}: frames {r.start_frame}-{r.end_frame} give {len(images)} images for {len(gt)} rows"
            )
        attrs = _flag_attributes(anno_dir / "att" / f"{name}.txt", UAV123_ATTRIBUTES)
        seqs.append(Sequence(name, ImageFrames(images), gt, attrs))
    return seqs


def _frame_dir(root: Path, name: str, candidates: tuple[str, ...]) -> Path:
    for c in candidates:
        d = root / c / name if c else root / name
        if d.is_dir():
            return d
    raise FileNotFoundError(f"no frame folder for sequence {name!r} under {root}")


def read_uavdt(root: Path) -> list[Sequence]:
    anno_dir = root / "anno"
    if not anno_dir.is_dir():
        raise FileNotFoundError(f"{root}: expected anno/<seq>_gt.txt files")
    seqs = []
    for gt_path in sorted(anno_dir.glob("*_gt.txt")):
        name = gt_path.name[: -len("_gt.txt")]
        gt = read_boxes(gt_path)
        d = _frame_dir(root, name, ("data_seq", "UAV-benchmark-S", ""))
        attrs = _flag_attributes(anno_dir / "att" / f"{name}_att.txt", UAVDT_ATTRIBUTES)
        seqs.append(Sequence(name, ImageFrames(match_frames(name, list_images(d), gt)), gt, attrs))
    return seqs


def read_uavtrack112(root: Path, long_term: bool = False) -> list[Sequence]:
    """UAVTrack112 (``anno/``) or UAVTrack112_L (``anno_l/`` when present). Attribute flags in
    ``<anno>/att/<seq>.txt`` are named ``A1..An`` (the files carry no names)."""
    anno_dir = root / "anno_l" if long_term and (root / "anno_l").is_dir() else root / "anno"
    if not anno_dir.is_dir():
        raise FileNotFoundError(f"{root}: expected anno/<seq>.txt files")
    seqs = []
    for gt_path in sorted(anno_dir.glob("*.txt")):
        name = gt_path.stem
        gt = read_boxes(gt_path)
        d = _frame_dir(root, name, ("data_seq", ""))
        att = anno_dir / "att" / f"{name}.txt"
        attrs: tuple[str, ...] = ()
        if att.is_file():
            attrs = tuple(f"A{i + 1}" for i, f in enumerate(read_flags(att)) if f)
        seqs.append(Sequence(name, ImageFrames(match_frames(name, list_images(d), gt)), gt, attrs))
    return seqs


def _lasot_dirs(root: Path) -> list[Path]:
    flat = [d for d in _subdirs(root) if (d / "img").is_dir()]
    nested = [s for d in _subdirs(root) for s in _subdirs(d) if (s / "img").is_dir()]
    return flat + nested


def read_lasot(root: Path) -> list[Sequence]:
    """LaSOT; frames flagged fully occluded or out of view count as absent. ``testing_set.txt``
    at the root, when present, limits the list to the test split."""
    dirs = _lasot_dirs(root)
    split = root / "testing_set.txt"
    if split.is_file():
        wanted = set(split.read_text().split())
        dirs = [d for d in dirs if d.name in wanted]
    seqs = []
    for d in dirs:
        gt = read_boxes(d / "groundtruth.txt")
        absent = np.zeros(len(gt), dtype=bool)
        for flag_file in ("full_occlusion.txt", "out_of_view.txt"):
            if (d / flag_file).is_file():
                flags = read_flags(d / flag_file)
                if len(flags) != len(gt):  # the training reader's check: a count off is a broken file
                    raise ValueError(f"{d.name}: {flag_file} has {len(flags)} flags for {len(gt)} boxes")
                absent |= flags
        gt = with_absent(gt, absent, d.name)
        seqs.append(Sequence(d.name, ImageFrames(match_frames(d.name, list_images(d / "img"), gt)), gt))
    return seqs


def read_got10k(root: Path) -> list[Sequence]:
    """GOT-10k val; ``absence.label`` marks absent frames; ``list.txt`` gives the order."""
    if (root / "val").is_dir():
        root = root / "val"
    listing = root / "list.txt"
    if listing.is_file():
        dirs = [root / n for n in listing.read_text().split()]
    else:
        dirs = [d for d in _subdirs(root) if (d / "groundtruth.txt").is_file()]
    seqs = []
    for d in dirs:
        gt = read_boxes(d / "groundtruth.txt")
        if (d / "absence.label").is_file():
            gt = with_absent(gt, read_flags(d / "absence.label"), d.name)
        seqs.append(Sequence(d.name, ImageFrames(match_frames(d.name, list_images(d), gt)), gt))
    return seqs


READERS: dict[str, Callable[[Path], list[Sequence]]] = {
    "clips": read_clips,
    "video": read_videos,
    "otb": read_otb,
    "dtb70": read_otb,
    "uav123": read_uav123,
    "uav123_10fps": lambda root: read_uav123(root, "UAV123_10fps"),
    "uav20l": lambda root: read_uav123(root, "UAV20L"),
    "uavdt": read_uavdt,
    "uavtrack112": read_uavtrack112,
    "uavtrack112l": lambda root: read_uavtrack112(root, long_term=True),
    "lasot": read_lasot,
    "got10k": read_got10k,
}
FORMATS = ("auto", *READERS)


def detect_format(root: Path) -> str:
    """Guess the layout of ``root`` from the files that mark each format."""
    anno = root / "anno"
    if (anno / "UAV123").is_dir() and (root / "data_seq").is_dir():
        return "uav123"
    if (anno / "UAV123_10fps").is_dir():
        return "uav123_10fps"
    if (anno / "UAV20L").is_dir():
        return "uav20l"
    if anno.is_dir() and any(anno.glob("*_gt.txt")):
        return "uavdt"
    if anno.is_dir() and (root / "data_seq").is_dir():
        return "uavtrack112"
    subdirs = _subdirs(root)
    if (root / "val").is_dir() or any((d / "absence.label").is_file() for d in subdirs):
        return "got10k"
    if any((d / "video.mp4").is_file() and (d / "groundtruth.txt").is_file() for d in subdirs):
        return "video"
    if any((d / "img").is_dir() and (d / "groundtruth.txt").is_file() for d in subdirs):
        return "lasot" if any((d / "full_occlusion.txt").is_file() for d in subdirs) else "clips"
    if any((d / "img").is_dir() and any(d.glob("groundtruth_rect*.txt")) for d in subdirs):
        return "otb"
    if any((s / "full_occlusion.txt").is_file() for d in subdirs for s in _subdirs(d)):
        return "lasot"
    raise ValueError(f"cannot tell the dataset layout of {root}; pass --format (one of {', '.join(READERS)})")


def load_sequences(root: Path, fmt: str = "auto", names: Iterable[str] | None = None) -> list[Sequence]:
    """All sequences under ``root`` in layout ``fmt``; ``names`` keeps only those sequences."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root {root} is not a folder")
    if fmt == "auto":
        fmt = detect_format(root)
        log.info("%s: detected format %s", root, fmt)
        if fmt == "otb":  # the eval's preset follows the format: otb100's settings are not DTB70's
            log.warning("%s: OTB and DTB70 share a layout: read as OTB; pass --format dtb70 for DTB70", root)
    if fmt not in READERS:
        raise ValueError(f"unknown format {fmt!r}; choose from {', '.join(FORMATS)}")
    seqs = READERS[fmt](root)
    if names is not None:
        wanted = list(names)
        by_name = {s.name: s for s in seqs}
        unknown = [n for n in wanted if n not in by_name]
        if unknown:
            raise ValueError(f"sequences not in {root}: {', '.join(unknown)}")
        repeated = sorted({n for n in wanted if wanted.count(n) > 1})
        if repeated:  # it would weigh twice in the overall score while the report lists it once
            raise ValueError(f"sequences named more than once: {', '.join(repeated)}")
        seqs = [by_name[n] for n in wanted]
    if not seqs:
        raise ValueError(f"no sequences found under {root} (format {fmt})")
    return seqs
