"""Writing files so that a crash or a power cut leaves the old version or the new one, whole."""

from __future__ import annotations

import os
from pathlib import Path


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
