"""A bounded queue drained by a thread of its own: logs written off the control and link paths.

A slow SD card flush (seconds, on real cards) must never hold back a setpoint or a received
message: callers only queue; when the disk falls too far behind, records are dropped (counted,
logged once), never the work of the caller.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import IO, Any, Generic, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")
_END = object()


class QueuedWriter(Generic[T]):
    """Hands queued items, up to ``batch`` at a time, to ``write_batch`` on its own thread.

    ``write_batch`` raising ``OSError`` or ``ValueError`` (disk full, a closed file) disables the
    writer: ``failed`` is set and later items are dropped. ``what`` names the log in messages."""

    def __init__(
        self, what: str, write_batch: Callable[[list[T]], object], max_items: int, batch: int = 256
    ) -> None:
        self.what = what
        self._write_batch = write_batch
        self._queue: queue.Queue[object] = queue.Queue(maxsize=max_items)
        self._batch = batch
        self.failed = False
        self.dropped = 0  # items not written: the disk fell behind
        self._closed = False
        self._thread = threading.Thread(target=self._drain, name=f"writer {what}", daemon=True)
        self._thread.start()

    def put(self, item: T) -> None:
        """Queue ``item``; never blocks."""
        if self._closed or self.failed:
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1
            if self.dropped == 1:
                log.warning("%s: the disk is falling behind; records dropped", self.what)

    def _drain(self) -> None:
        while True:
            first = self._queue.get()
            if first is _END:
                return
            items = [first]
            end = False
            while len(items) < self._batch:
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is _END:
                    end = True
                    break
                items.append(more)
            self._write(items)  # type: ignore[arg-type]
            if end:
                return

    def _write(self, items: list[T]) -> None:
        if self.failed:
            return
        try:
            self._write_batch(items)
        except (OSError, ValueError) as exc:  # e.g. disk full: the log stops, its caller does not
            self.failed = True
            log.error("%s disabled: %s", self.what, exc)
        except Exception:  # e.g. cv2.error: the thread had died with the log not marked failed
            self.failed = True
            log.exception("%s disabled", self.what)

    def close(self, wait_s: float) -> bool:
        """Write what is queued, waiting at most ``wait_s`` for the disk; True when all was."""
        if self._closed:
            return not self._thread.is_alive()
        self._closed = True
        try:
            self._queue.put(_END, timeout=wait_s)
        except queue.Full:
            log.error("%s: the disk did not keep up; the end of the log is lost", self.what)
        self._thread.join(timeout=wait_s)
        if self._thread.is_alive():
            log.error("%s: still writing after %.0f s; left open", self.what, wait_s)
            return False
        if self.dropped:
            log.warning("%s: %d records dropped (disk too slow)", self.what, self.dropped)
        return True

    def close_file(self, f: IO[Any], wait_s: float) -> None:
        """:meth:`close`, then the file it wrote to (left open while still being written)."""
        if not self.close(wait_s):
            return
        try:
            f.close()
        except OSError as exc:
            log.error("%s: close failed: %s", self.what, exc)
