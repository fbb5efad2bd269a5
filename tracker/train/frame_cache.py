"""Decode each training video once into a folder of JPEG frames (``<cache>/<seq>/%06d.jpg``).

Sampling reads a handful of frames per sample from all over a sequence; seeking in H.264 for each of
them would cost far more than the training step, so the videos are decoded once up front.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import logging
import os
import shutil
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
from tqdm import tqdm

from tracker.files import durable_replace, fsync_dir

log = logging.getLogger(__name__)

DONE_MARKER = ".complete"
JPEG_QUALITY = 95


def frame_path(cache_dir: Path, index: int) -> Path:
    """Path of 0-based frame ``index`` in a sequence's cache folder."""
    return cache_dir / f"{index + 1:06d}.jpg"


def _video_stamp(video: Path) -> tuple[str, str, str]:
    """Size, modification time and path of ``video``, as its cache's marker records them."""
    st = video.stat()
    return str(st.st_size), str(st.st_mtime_ns), str(video.resolve())


def cached_frame_count(cache_dir: Path, video: Path | None = None) -> int | None:
    """Number of frames of a completed cache folder, or None when it is missing, partial (a marker
    cut short, a frame missing or empty) or stale (decoded from another or an older ``video``, where
    the marker records it): the caller then decodes it again. A folder decoded from another video
    that is still there is an error: two datasets with a sequence of one name share a cache (each
    had decoded its own over the other's, and one trained on the other's frames)."""
    marker = cache_dir / DONE_MARKER
    try:
        fields = marker.read_text().strip().split(" ", 3)
        n = int(fields[0])
    except (OSError, ValueError, IndexError):
        return None
    if video is not None:
        size, mtime, path = _video_stamp(video)
        if fields[1:3] != [size, mtime]:
            recorded = fields[3] if len(fields) > 3 else ""
            if recorded and recorded != path and Path(recorded).is_file():
                raise ValueError(
                    f"frame cache {cache_dir} holds the frames of {recorded}, not of {video}: give "
                    "datasets with sequences of the same name caches of their own"
                )
            return None  # an older video: decode again (the same one by another path is kept)
    for i in range(n):
        try:
            if frame_path(cache_dir, i).stat().st_size == 0:
                return None
        except OSError:
            return None
    return n


@contextlib.contextmanager
def _exclusive(cache_dir: Path) -> Iterator[None]:
    """An exclusive lock on ``cache_dir`` among processes (a ``.lock`` file beside it)."""
    lock = cache_dir.with_name(cache_dir.name + ".lock")
    with open(lock, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _cache_file(name: str) -> bool:
    """A file a cache folder holds: frames, the marker and its temporary."""
    return name.endswith(".jpg") or name in (DONE_MARKER, f"{DONE_MARKER}.tmp")


def decode_video(video: Path, cache_dir: Path) -> int:
    """Decode ``video`` into ``cache_dir`` unless a complete cache is there; returns the frame count.

    Several processes may ask at once (the ranks of a torchrun job, two runs on one cache): one
    decodes under a lock while the others wait and then find it done. The frames are decoded into a
    folder of the process's own and moved into place whole, so a job reading a stale cache never
    reads a frame half rewritten. A folder holding anything but frames is refused, never replaced
    (a cache pointed at the dataset itself would lose its videos)."""
    done = cached_frame_count(cache_dir, video)
    if done is not None:
        return done
    cache_dir.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(cache_dir):
        done = cached_frame_count(cache_dir, video)
        if done is not None:
            return done  # decoded by another process while this one waited
        if cache_dir.is_dir():
            foreign = sorted(p.name for p in cache_dir.iterdir() if not _cache_file(p.name))
            if foreign:
                raise OSError(
                    f"frame cache folder {cache_dir} holds other files ({', '.join(foreign[:3])}): "
                    "give the dataset's cache a folder of its own"
                )
        # what a process killed mid-decode left (under the lock no one else is decoding this one)
        scratch = (f"{cache_dir.name}.decoding-", f"{cache_dir.name}.stale-")
        for leftover in cache_dir.parent.iterdir():
            if leftover.name.startswith(scratch) and leftover.is_dir():
                shutil.rmtree(leftover, ignore_errors=True)
        staging = cache_dir.with_name(f"{cache_dir.name}.decoding-{os.getpid()}")
        try:
            n = _decode_into(video, staging)
            if cache_dir.exists():
                stale = cache_dir.with_name(f"{cache_dir.name}.stale-{os.getpid()}")  # cleared above
                os.replace(cache_dir, stale)  # open files of it stay readable
                os.replace(staging, cache_dir)
                shutil.rmtree(stale, ignore_errors=True)
            else:
                os.replace(staging, cache_dir)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        fsync_dir(cache_dir.parent)
    return n


def _decode_into(video: Path, cache_dir: Path) -> int:
    """Every frame of ``video`` into the new folder ``cache_dir``, then its completion marker."""
    cache_dir.mkdir(parents=True)
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise OSError(f"cannot open video {video}")
    n = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if not cv2.imwrite(
                str(frame_path(cache_dir, n)), frame, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
            ):
                raise OSError(f"cannot write frame {n} of {video} to {cache_dir}")
            n += 1
    finally:
        cap.release()
    if n == 0:
        raise OSError(f"no frame decoded from {video}")
    # The marker is written last, after the frames are on disk, and whole (a rename), so that an
    # interrupted decode or a power cut is redone, not trusted.
    for i in range(n):
        fd = os.open(frame_path(cache_dir, i), os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    tmp = cache_dir / f"{DONE_MARKER}.tmp"
    tmp.write_text(" ".join((str(n), *_video_stamp(video))) + "\n")
    durable_replace(tmp, cache_dir / DONE_MARKER)
    return n


def build_cache(root: Path, cache_root: Path, workers: int = 1) -> dict[str, int]:
    """Decode every ``<root>/<seq>/video.mp4``, ``workers`` videos at a time (OpenCV decodes and
    encodes outside the GIL); returns frames per sequence name."""
    if workers < 1:
        raise ValueError(f"workers must be ≥ 1, got {workers}")
    videos = sorted(root.glob("*/video.mp4"))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        done = pool.map(lambda v: decode_video(v, cache_root / v.parent.name), videos)
        counts = {
            v.parent.name: n
            for v, n in zip(videos, tqdm(done, total=len(videos), desc="decode videos", unit="video"))
        }
    log.info("frame cache %s: %d sequences, %d frames", cache_root, len(counts), sum(counts.values()))
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Decode training videos into a JPEG frame cache.")
    parser.add_argument("root", type=Path, help="folder of <seq>/video.mp4")
    parser.add_argument("cache", type=Path, help="cache folder (e.g. runs/cache)")
    parser.add_argument("--workers", type=int, default=1, help="videos decoded at a time (default 1)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    build_cache(args.root, args.cache, args.workers)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
