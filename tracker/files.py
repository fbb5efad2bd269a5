"""Files: writing them so that a crash or a power cut leaves the old version or the new one, whole;
and the order and numbers of numbered frame files."""

from __future__ import annotations

import os
import re
from pathlib import Path


def natural_order(path: Path) -> list[tuple[int, str]]:
    """Sort key reading runs of digits as numbers: ``2.jpg`` before ``10.jpg`` (as text, after it)."""
    return [(int(part), "") if part.isdigit() else (-1, part) for part in re.split(r"(\d+)", path.name)]


def frame_number(path: Path) -> int | None:
    """The last run of digits in a file's stem (``img_000042.jpg``: 42), None without one."""
    digits = re.findall(r"\d+", path.stem)
    return int(digits[-1]) if digits else None


def durable_replace(src: Path, dst: Path) -> None:
    """``os.replace(src, dst)`` with ``src``'s data on disk first and the rename itself synced: a
    rename can reach the disk before the data, leaving an empty or cut-short file under ``dst``."""
    with open(src, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(src, dst)
    fsync_dir(dst.parent)


def fsync_dir(folder: Path) -> None:
    """Sync a folder's entries (a rename or a new file in it) to disk."""
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
