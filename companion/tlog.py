"""MAVLink telemetry log (.tlog): each message as an 8-byte big-endian µs UNIX timestamp + its bytes.

Messages are stamped when they are sent or received and written by a thread of the log's own: the
setpoint streamer and the link's receive thread never wait on the disk (a slow SD card flush had
held setpoints back for 2.5 s, long enough for a false "link lost"). A disk too slow for the
traffic drops log records, counted and logged once, never messages on the link.
"""

from __future__ import annotations

import logging
import struct
import time
from pathlib import Path
from typing import Any

from companion.queued_writer import QueuedWriter

log = logging.getLogger(__name__)

QUEUE_RECORDS = 10_000  # ~20 s of a busy link's traffic
CLOSE_WAIT_S = 2.0


class TlogWriter:
    def __init__(self, path: str | Path, *, overwrite: bool = True) -> None:
        """``overwrite=False``: refuse (FileExistsError) to replace an existing log."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("wb" if overwrite else "xb")
        self._writer: QueuedWriter[bytes] = QueuedWriter(
            f"telemetry log {self.path}", lambda records: self._f.write(b"".join(records)), QUEUE_RECORDS
        )

    @property
    def failed(self) -> bool:
        return self._writer.failed

    @property
    def dropped(self) -> int:
        """Records not logged: the disk fell behind."""
        return self._writer.dropped

    def write(self, msg: Any) -> None:
        """Queue ``msg`` (stamped now) for the log; never blocks."""
        if self._writer.failed:
            return
        try:
            buf = bytes(msg.get_msgbuf())
        except Exception:  # messages without a buffer (bad data) are not logged
            return
        self._writer.put(struct.pack(">Q", int(time.time() * 1e6)) + buf)

    def close(self) -> None:
        """Write what is queued (waiting at most a few seconds for the disk), then close."""
        self._writer.close_file(self._f, CLOSE_WAIT_S)
