"""MAVLink telemetry log (.tlog): each message as an 8-byte big-endian µs UNIX timestamp + its bytes."""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path
from typing import Any


class TlogWriter:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("wb")
        self._lock = threading.Lock()

    def write(self, msg: Any) -> None:
        try:
            buf = bytes(msg.get_msgbuf())
        except Exception:  # messages without a buffer (bad data) are not logged
            return
        with self._lock:
            if not self._f.closed:
                self._f.write(struct.pack(">Q", int(time.time() * 1e6)) + buf)

    def close(self) -> None:
        with self._lock:
            self._f.close()
