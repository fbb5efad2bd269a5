"""An extra MAVLink endpoint (local CLI, direct GCS link) served by the camera component."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from companion.link.pymavlink_link import Sender, open_connection, readable
from companion.security import SigningSetup
from companion.tlog import TlogWriter

log = logging.getLogger(__name__)


class OperatorEndpoint:
    def __init__(
        self,
        url: str,
        sysid: int,
        compid: int,
        on_message: Callable[[Any, Sender], None],
        tlog: TlogWriter | None = None,
        signing: SigningSetup | None = None,
    ) -> None:
        self.url = url
        self._conn = open_connection(url, 57600, sysid, compid)
        self.sender = Sender(self._conn, threading.Lock(), sysid, compid, tlog)
        if signing is not None:
            signing.apply_to_connection(self._conn)
            signing.apply_to_encoder(self.sender.mav)
        self._on_message = on_message
        self._tlog = tlog
        self._signing = signing
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="operator-rx", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.1)
            except OSError as exc:
                log.debug("operator endpoint receive failed: %s", exc)
                self._stop.wait(0.1)
                continue
            if not readable(msg, self._signing):
                continue
            if self._tlog is not None:
                self._tlog.write(msg)
            try:
                self._on_message(msg, self.sender)
            except Exception:
                log.exception("error handling operator message %s", msg.get_type())

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        self._conn.close()
