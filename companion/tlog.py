"""MAVLink telemetry log (.tlog): each message as an 8-byte big-endian µs UNIX timestamp + its bytes."""

from __future__ import annotations

import logging
import struct
import threading
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


class TlogWriter:
    def __init__(self, path: str | Path, *, overwrite: bool = True) -> None:
        """``overwrite=False``: refuse (FileExistsError) to replace an existing log."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("wb" if overwrite else "xb")
        self._lock = threading.Lock()
        self.failed = False

    def write(self, msg: Any) -> None:
        try:
            buf = bytes(msg.get_msgbuf())
        except Exception:  # messages without a buffer (bad data) are not logged
            return
        with self._lock:
            if self._f.closed or self.failed:
                return
            try:
                self._f.write(struct.pack(">Q", int(time.time() * 1e6)) + buf)
            except OSError as exc:  # e.g. disk full: the log stops, the link does not
                self.failed = True
                log.error("telemetry log %s disabled: %s", self.path, exc)

    def close(self) -> None:
        with self._lock:
            try:
                self._f.close()
            except OSError as exc:
                log.error("telemetry log %s: close failed: %s", self.path, exc)
