"""MAVLink telemetry log (.tlog): each message as an 8-byte big-endian µs UNIX timestamp + its bytes.

Messages are stamped when they are sent or received and written by a thread of the log's own: the
setpoint streamer and the link's receive thread never wait on the disk (a slow SD card flush had
held setpoints back for 2.5 s, long enough for a false "link lost"). A disk too slow for the
traffic drops log records, counted and logged once, never messages on the link.
"""

from __future__ import annotations

import logging
import queue
import struct
import threading
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

QUEUE_RECORDS = 10_000  # ~20 s of a busy link's traffic
CLOSE_WAIT_S = 2.0


class TlogWriter:
    def __init__(self, path: str | Path, *, overwrite: bool = True) -> None:
        """``overwrite=False``: refuse (FileExistsError) to replace an existing log."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("wb" if overwrite else "xb")
        self._queue: queue.Queue[bytes | None] = queue.Queue(maxsize=QUEUE_RECORDS)
        self.failed = False
        self.dropped = 0  # records not logged: the disk fell behind
        self._closed = False
        self._thread = threading.Thread(target=self._drain, name="tlog", daemon=True)
        self._thread.start()

    def write(self, msg: Any) -> None:
        """Queue ``msg`` (stamped now) for the log; never blocks."""
        if self._closed or self.failed:
            return
        try:
            buf = bytes(msg.get_msgbuf())
        except Exception:  # messages without a buffer (bad data) are not logged
            return
        try:
            self._queue.put_nowait(struct.pack(">Q", int(time.time() * 1e6)) + buf)
        except queue.Full:
            self.dropped += 1
            if self.dropped == 1:
                log.warning("telemetry log %s: the disk is falling behind; records dropped", self.path)

    def _drain(self) -> None:
        while True:
            record = self._queue.get()
            if record is None:
                return
            records = [record]
            while len(records) < 256:  # a batch per write call
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    self._write(records)
                    return
                records.append(more)
            self._write(records)

    def _write(self, records: list[bytes]) -> None:
        if self.failed:
            return
        try:
            self._f.write(b"".join(records))
        except (OSError, ValueError) as exc:  # e.g. disk full: the log stops, the link does not
            self.failed = True
            log.error("telemetry log %s disabled: %s", self.path, exc)

    def close(self) -> None:
        """Write what is queued (waiting at most a few seconds for the disk), then close."""
        if self._closed:
            return
        self._closed = True
        try:
            self._queue.put(None, timeout=CLOSE_WAIT_S)
        except queue.Full:
            log.error("telemetry log %s: the disk did not keep up; the end of the log is lost", self.path)
        self._thread.join(timeout=CLOSE_WAIT_S)
        if self._thread.is_alive():
            log.error("telemetry log %s: still writing after %.0f s; left open", self.path, CLOSE_WAIT_S)
            return
        try:
            self._f.close()
        except OSError as exc:
            log.error("telemetry log %s: close failed: %s", self.path, exc)
        if self.dropped:
            log.warning("telemetry log %s: %d records dropped (disk too slow)", self.path, self.dropped)
