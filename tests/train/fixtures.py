"""Tiny datasets in every supported layout, written by the tests into a temporary folder.

Frames show a bright square moving over a textured background; boxes are exact.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np


def moving_square_frames(n: int, size: tuple[int, int] = (96, 128), seed: int = 0) -> tuple[list, np.ndarray]:
    """``n`` RGB frames (H×W = size) and their (n, 4) x, y, w, h boxes."""
    rng = np.random.default_rng(seed)
    h, w = size
    background = rng.integers(0, 120, size=(h, w, 3), dtype=np.uint8)
    frames, boxes = [], []
    for i in range(n):
        bw, bh = 20 + (i % 5), 16 + (i % 3)
        x = 10 + (i * 3) % (w - bw - 20)
        y = 8 + (i * 2) % (h - bh - 16)
        img = background.copy()
        img[y : y + bh, x : x + bw] = (230, 200 - 5 * (i % 7), 40)
        frames.append(img)
        boxes.append([x, y, bw, bh])
    return frames, np.asarray(boxes, dtype=np.float64)


def _write_jpg(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])


def _box_lines(boxes: np.ndarray, sep: str = ",") -> str:
    rows = []
    for b in boxes:
        rows.append("NaN,NaN,NaN,NaN" if not np.isfinite(b).all() else sep.join(f"{v:.2f}" for v in b))
    return "\n".join(rows) + "\n"


def write_lasot(root: Path, n: int = 12) -> Path:
    """``root/cat/cat-1`` with frame 3 fully occluded and frame 5 out of view."""
    seq = root / "cat" / "cat-1"
    frames, boxes = moving_square_frames(n)
    for i, f in enumerate(frames):
        _write_jpg(seq / "img" / f"{i + 1:08d}.jpg", f)
    (seq / "groundtruth.txt").write_text(_box_lines(boxes))
    occ = ["0"] * n
    occ[3] = "1"
    oov = ["0"] * n
    oov[5] = "1"
    (seq / "full_occlusion.txt").write_text(",".join(occ) + "\n")
    (seq / "out_of_view.txt").write_text(",".join(oov) + "\n")
    return root


def write_got10k(root: Path, n: int = 10) -> Path:
    """``root`` = GOT-10k ``train`` folder with two sequences; frame 2 absent, frame 4 cover 0."""
    names = ["GOT-10k_Train_000001", "GOT-10k_Train_000002"]
    (root).mkdir(parents=True, exist_ok=True)
    (root / "list.txt").write_text("\n".join(names) + "\n")
    for k, name in enumerate(names):
        frames, boxes = moving_square_frames(n, seed=k)
        seq = root / name
        for i, f in enumerate(frames):
            _write_jpg(seq / f"{i + 1:08d}.jpg", f)
        (seq / "groundtruth.txt").write_text(_box_lines(boxes))
        absence = ["0"] * n
        absence[2] = "1"
        cover = ["8"] * n
        cover[4] = "0"
        (seq / "absence.label").write_text("\n".join(absence) + "\n")
        (seq / "cover.label").write_text("\n".join(cover) + "\n")
        (seq / "meta_info.ini").write_text("[METAINFO]\nurl: x\nobject_class: square\n")
    return root


def write_trackingnet(root: Path, n: int = 8) -> Path:
    """``TRAIN_0/anno/vidA.txt`` + ``TRAIN_0/frames/vidA/<i>.jpg`` (0-based); frame 1 has w = 0."""
    frames, boxes = moving_square_frames(n)
    boxes[1, 2] = 0.0
    for i, f in enumerate(frames):
        _write_jpg(root / "TRAIN_0" / "frames" / "vidA" / f"{i}.jpg", f)
    (root / "TRAIN_0" / "anno").mkdir(parents=True, exist_ok=True)
    (root / "TRAIN_0" / "anno" / "vidA.txt").write_text(_box_lines(boxes))
    return root


def write_coco(root: Path) -> Path:
    """Two images, three annotations, one of them crowd (skipped)."""
    frames, _ = moving_square_frames(2)
    img_dir = root / "images" / "train2017"
    for i, f in enumerate(frames):
        _write_jpg(img_dir / f"{i + 1:012d}.jpg", f)
    data = {
        "images": [{"id": 1, "file_name": f"{1:012d}.jpg"}, {"id": 2, "file_name": f"{2:012d}.jpg"}],
        "annotations": [
            {"id": 1, "image_id": 1, "bbox": [10, 8, 20, 16], "iscrowd": 0},
            {"id": 2, "image_id": 2, "bbox": [13, 10, 21, 17], "iscrowd": 0},
            {"id": 3, "image_id": 2, "bbox": [0, 0, 50, 50], "iscrowd": 1},
        ],
    }
    (root / "annotations").mkdir(parents=True, exist_ok=True)
    (root / "annotations" / "instances_train2017.json").write_text(json.dumps(data))
    return root


def write_local_video(root: Path, name: str = "clipA", n: int = 24, nan_at: int | None = 6) -> np.ndarray:
    """``root/<name>/video.mp4`` + ``groundtruth.txt`` (one NaN line); returns the boxes."""
    frames, boxes = moving_square_frames(n)
    if nan_at is not None:
        boxes[nan_at] = np.nan
    seq = root / name
    seq.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(seq / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    (seq / "groundtruth.txt").write_text(_box_lines(boxes))
    return boxes


def write_local_images(root: Path, names: tuple[str, ...] = ("seqA", "seqB"), n: int = 30) -> Path:
    """``root/<name>/img/%06d.jpg`` + ``groundtruth.txt`` per sequence."""
    for k, name in enumerate(names):
        frames, boxes = moving_square_frames(n, seed=k)
        for i, f in enumerate(frames):
            _write_jpg(root / name / "img" / f"{i + 1:06d}.jpg", f)
        (root / name / "groundtruth.txt").write_text(_box_lines(boxes))
    return root


def write_detection(root: Path) -> Path:
    """``root/SRC/img1.jpg`` + ``img1.txt`` with three boxes (one too small to use)."""
    frames, _ = moving_square_frames(1, size=(120, 160))
    _write_jpg(root / "SRC" / "img1.jpg", frames[0])
    (root / "SRC" / "img1.txt").write_text("10,8,20,16,ship\n50,40,30,12,harbor\n70,70,1,1,ship\n")
    return root


def write_index(root: Path, sources: dict[str, str], dataset: str = "UAV123@10fps") -> Path:
    """``root/index.json`` as in ``../shared/train``: one ``sot`` entry per sequence, named with its
    source video's path (ranges of one video share it), and one ``det`` entry (no source video)."""
    entries: list[dict[str, object]] = [
        {"name": name, "type": "sot", "dataset": dataset, "source_path": path}
        for name, path in sources.items()
    ]
    entries.append(
        {"name": "P0001", "type": "det", "dataset": "DOTA", "source_path": "example/images/P0001.png"}
    )
    path = root / "index.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(entries))
    return path
