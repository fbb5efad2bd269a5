"""Operator client: what ``companion track|point|stop|status|snapshot`` speak to the daemon (MAVLink)."""

from __future__ import annotations

import logging
import math
import os
import secrets
import shutil
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink import mavutil

import companion.link  # noqa: F401  (selects MAVLink 2 in mavutil)
from companion.operator import (
    IN_PROGRESS,
    MAV_CMD_CAMERA_STOP_TRACKING,
    MAV_CMD_CAMERA_TRACK_POINT,
    MAV_CMD_CAMERA_TRACK_RECTANGLE,
    MAV_CMD_IMAGE_START_CAPTURE,
    MAV_CMD_REQUEST_MESSAGE,
    MSG_CAMERA_INFORMATION,
    MSG_CAMERA_TRACKING_IMAGE_STATUS,
)
from companion.security import SigningSetup

log = logging.getLogger(__name__)

IMAGE_SIGNATURES = (b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n")  # JPEG, PNG
# A command is sent again at most this long after the last copy: the daemon takes a copy for a
# repeat (answered, not redone) only within 5 s of the last (RecentCommands.ttl_s); a resend 6 s
# later (``--timeout 18``) ran the selection again.
RESEND_MAX_S = 1.5

RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}


class ClientError(RuntimeError):
    pass


PEER_SCHEMES = ("udpout", "udpbcast", "tcp", "mcast")  # pymavlink URLs that talk to a listener


def client_url(operator_url: str) -> str:
    """The daemon listens with ``udpin:HOST:PORT``; the client talks to it with ``udpout:HOST:PORT``
    (a bare ``HOST:PORT`` too: listening there would bind the daemon's own port)."""
    # what the daemon listens on (pymavlink's udp: is udpin:; tcpin: listens): its peer's URL
    for listening in ("udpin:", "udp:"):
        if operator_url.startswith(listening) and not operator_url.startswith(listening + "//"):
            operator_url = operator_url[len(listening) :]
            break
    if operator_url.startswith("tcpin:"):
        host, _, port = operator_url[len("tcpin:") :].rpartition(":")
        return f"tcp:{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{port}"
    # a scheme of a peer's URL stays; the rest is HOST:PORT (a dotless host too: "raspberrypi:14590"
    # had been kept as it was, which pymavlink opens as a listening socket on the daemon's port)
    if ":" in operator_url and operator_url.split(":", 1)[0] not in PEER_SCHEMES:
        host, _, port = operator_url.rpartition(":")
        serial_device = "/" in host or (host.upper().startswith("COM") and host[3:].isdigit())
        if port.isdigit() and not serial_device:
            return f"udpout:{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{port}"
    return operator_url


@dataclass
class StatusReport:
    tracking_status: int = 0
    tracking_mode: int = 0
    box_norm: tuple[float, float, float, float] | None = None
    values: dict[str, float] = field(default_factory=dict)
    text: str = ""


class OperatorClient:
    def __init__(
        self,
        url: str,
        *,
        sysid: int = 255,
        compid: int = 190,
        timeout_s: float = 5.0,
        signing: SigningSetup | None = None,
    ) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid)
        self.sysid = sysid
        self.compid = compid
        if signing is not None:  # sign our commands; refuse unsigned replies
            signing.apply_to_connection(self.conn)
        self.timeout_s = timeout_s
        self.camera_system = 1
        self.camera_component = 100
        self.resolution: tuple[int, int] | None = None
        self.last_reason = ""  # the STATUSTEXT the camera sent after its last track/stop ACK
        self._ignored: set[tuple[int, int, str]] = set()  # (sysid, compid, type) of replies dropped

    def close(self) -> None:
        self.conn.close()

    def _recv(self, types: list[str], deadline: float, *, any_source: bool = False) -> Any:
        """The next message of ``types`` from the camera component we address (from anyone with
        ``any_source``); replies from other nodes on the link are dropped: they are not our camera."""
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(type=types, blocking=True, timeout=0.1)
            if msg is None:
                continue
            if any_source or self._is_camera_reply(msg):
                return msg
            key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type())
            if key not in self._ignored:  # once per sender and type: a flood must not flood stderr
                self._ignored.add(key)
                log.warning(
                    "ignored %s from %d/%d: not the camera %d/%d, or not addressed to us",
                    key[2],
                    key[0],
                    key[1],
                    self.camera_system,
                    self.camera_component,
                )
        return None

    def _is_camera_reply(self, msg: Any) -> bool:
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (self.camera_system, self.camera_component):
            return False
        if msg.get_type() != "COMMAND_ACK":
            return True
        # the ACK's MAVLink 2 extension names the requester; 0 = not filled in (MAVLink 1, old cameras)
        return msg.target_system in (0, self.sysid) and msg.target_component in (0, self.compid)

    def connect(self) -> None:
        """Announce ourselves (the daemon answers the last sender) and wait for the camera heartbeat."""
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.heartbeat_send(
                mavutil.mavlink.MAV_TYPE_GCS,
                mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavutil.mavlink.MAV_STATE_ACTIVE,
            )
            msg = self._recv(["HEARTBEAT"], min(deadline, time.monotonic() + 1.0), any_source=True)
            if msg is not None and msg.type == mavutil.mavlink.MAV_TYPE_CAMERA:
                self.camera_system = msg.get_srcSystem()
                self.camera_component = msg.get_srcComponent()
                return
        raise ClientError(
            f"no camera component heartbeat within {self.timeout_s:g} s (is the daemon running?)"
        )

    def command(self, command: int, *params: float, collect: tuple[str, ...] = ()) -> tuple[int, list[Any]]:
        """COMMAND_LONG with retransmission; returns the ACK result and messages of ``collect`` types."""
        result, earlier, current, after = self._command(command, *params, collect=collect)
        return result, earlier + current + after

    def _command(
        self, command: int, *params: float, collect: tuple[str, ...] = ()
    ) -> tuple[int, list[Any], list[Any], list[Any]]:
        """:meth:`command`, with the ``collect`` messages in three parts: received before the last
        copy was sent (they may follow an earlier copy's lost ACK), between it and its ACK, after."""
        p = [*params, *([0.0] * (7 - len(params)))]
        collected: list[Any] = []
        tries = max(3, math.ceil(self.timeout_s / RESEND_MAX_S))
        earlier = 0
        for confirmation in range(tries):
            earlier = len(collected)
            self.conn.mav.command_long_send(
                self.camera_system, self.camera_component, command, min(confirmation, 255), *p
            )
            deadline = time.monotonic() + self.timeout_s / tries
            while True:
                msg = self._recv(["COMMAND_ACK", *collect], deadline)
                if msg is None:
                    break
                if msg.get_type() == "COMMAND_ACK":
                    if msg.command == command and msg.result == IN_PROGRESS:
                        # working on it (a snapshot being saved): no retransmission, wait for the
                        # final ACK a while longer
                        deadline = max(deadline, time.monotonic() + self.timeout_s)
                        continue
                    if msg.command == command:
                        # give messages that follow the ACK (status values, a reason) a moment to arrive
                        end = time.monotonic() + 0.3
                        after: list[Any] = []
                        while collect and (m := self._recv(list(collect), end)) is not None:
                            after.append(m)
                        return int(msg.result), collected[:earlier], collected[earlier:], after
                else:
                    collected.append(msg)
        ignored = ", ".join(sorted({f"{sys_id}/{comp_id}" for sys_id, comp_id, _ in self._ignored}))
        raise ClientError(
            f"no COMMAND_ACK for command {command} from the camera "
            f"{self.camera_system}/{self.camera_component} after {tries} tries"
            + (f" (ignored replies from {ignored})" if ignored else "")
        )

    def camera_resolution(self) -> tuple[int, int]:
        if self.resolution is None:
            result, msgs = self.command(
                MAV_CMD_REQUEST_MESSAGE, MSG_CAMERA_INFORMATION, collect=("CAMERA_INFORMATION",)
            )
            info = next((m for m in msgs if m.get_type() == "CAMERA_INFORMATION"), None)
            if info is None:
                deadline = time.monotonic() + 1.0
                info = self._recv(["CAMERA_INFORMATION"], deadline)
            if info is None:
                raise ClientError(
                    f"camera sent no CAMERA_INFORMATION (ack {RESULT_NAMES.get(result, result)})"
                )
            self.resolution = (int(info.resolution_h), int(info.resolution_v))
        return self.resolution

    def _operator_command(self, command: int, *params: float) -> int:
        """A track/stop command's ACK result; the reason the camera sent with it (its first
        STATUSTEXT after the ACK, e.g. "vehicle disarmed") in :attr:`last_reason`."""
        result, earlier, _, after = self._command(command, *params, collect=("STATUSTEXT",))
        # after the ACK, or, when the first ACK was lost, the one that came with it before the
        # retransmission: the newest (between the last copy and its ACK: a status line). Replies
        # are INFO; the daemon's notices to every endpoint (WARNING: "stopped: ...") answer nothing.
        earlier, after = [m for m in earlier if _is_reply(m)], [m for m in after if _is_reply(m)]
        reasons = after or earlier[-1:]
        self.last_reason = _text(reasons[0].text) if reasons else ""
        return result

    def track_rectangle(self, x0: float, y0: float, x1: float, y1: float) -> int:
        return self._operator_command(
            MAV_CMD_CAMERA_TRACK_RECTANGLE, x0, y0, x1, y1, 0.0, 0.0, _selection_token()
        )

    def track_point(self, x: float, y: float, radius: float = 0.0) -> int:
        return self._operator_command(
            MAV_CMD_CAMERA_TRACK_POINT, x, y, radius, 0.0, 0.0, 0.0, _selection_token()
        )

    def stop(self) -> int:
        return self._operator_command(MAV_CMD_CAMERA_STOP_TRACKING, 0.0)

    def status(self) -> tuple[int, StatusReport]:
        result, msgs = self.command(
            MAV_CMD_REQUEST_MESSAGE,
            MSG_CAMERA_TRACKING_IMAGE_STATUS,
            collect=("CAMERA_TRACKING_IMAGE_STATUS", "NAMED_VALUE_FLOAT", "STATUSTEXT"),
        )
        report = StatusReport()
        got_status = False
        for m in msgs:
            kind = m.get_type()
            if kind == "CAMERA_TRACKING_IMAGE_STATUS":
                got_status = True
                report.tracking_status = m.tracking_status
                report.tracking_mode = m.tracking_mode
                box = (m.rec_top_x, m.rec_top_y, m.rec_bottom_x, m.rec_bottom_y)
                report.box_norm = box if all(math.isfinite(v) for v in box) else None
            elif kind == "NAMED_VALUE_FLOAT":
                name = m.name if isinstance(m.name, str) else m.name.decode(errors="replace")
                report.values[name.rstrip("\0")] = float(m.value)
            elif kind == "STATUSTEXT" and not report.text and _is_reply(m):
                report.text = _text(m.text)
        if result == 0 and not got_status:
            raise ClientError("camera acknowledged but sent no CAMERA_TRACKING_IMAGE_STATUS (lost?)")
        return result, report

    def snapshot(self) -> tuple[int, str]:
        """Ask for one image; returns the ACK and the file URL from CAMERA_IMAGE_CAPTURED."""
        result, msgs = self.command(
            MAV_CMD_IMAGE_START_CAPTURE, 0.0, 0.0, 1.0, 0.0, collect=("CAMERA_IMAGE_CAPTURED",)
        )
        cap = next((m for m in msgs if m.get_type() == "CAMERA_IMAGE_CAPTURED"), None)
        if cap is None and result == 0:
            cap = self._recv(["CAMERA_IMAGE_CAPTURED"], time.monotonic() + 2.0)
        url = (
            "" if cap is None else (cap.file_url if isinstance(cap.file_url, str) else cap.file_url.decode())
        )
        return result, url.rstrip("\0")


def _selection_token() -> float:
    """A token for a selection's reserved param 7, new for every selection (its retransmissions
    keep it). The daemon takes an identical confirmation-0 selection within 4 s for a GCS's resend
    (QGroundControl resends so) and answers it without redoing it: the same ``track`` run again after
    a take-over or a STOP had been answered ACCEPTED or DENIED and not carried out. A whole number
    below 2**24, exact in the float32 the param travels as."""
    return float(secrets.randbelow(2**24 - 1) + 1)


def _is_reply(statustext: Any) -> bool:
    """A STATUSTEXT that answers a command (INFO), not one of the daemon's notices (WARNING)."""
    return bool(statustext.severity == mavutil.mavlink.MAV_SEVERITY_INFO)


def _text(value: str | bytes) -> str:
    """A STATUSTEXT's text (pymavlink gives str or bytes), without its padding."""
    return (value if isinstance(value, str) else value.decode(errors="replace")).rstrip("\0")


def copy_snapshot(url: str, out: str | Path) -> None:
    """Copy the image a CAMERA_IMAGE_CAPTURED ``file://`` URL names to ``out``.

    The URL comes off the link, so it is checked before anything is read: an absolute path without
    symlinks, naming a regular file that starts like a JPEG or PNG. Opened once (no symlink followed,
    no blocking on a FIFO) and checked and copied through that one descriptor, so it cannot be
    swapped in between.
    """
    if not url.startswith("file://"):
        raise ClientError(f"snapshot: camera sent {url!r}, not a file:// URL")
    path = url[len("file://") :]
    if not os.path.isabs(path) or os.path.realpath(path) != os.path.normpath(path):
        raise ClientError(f"snapshot: refusing {path!r}: not an absolute path without symlinks")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError as exc:
        raise ClientError(f"snapshot: cannot open {path!r}: {exc.strerror}") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ClientError(f"snapshot: refusing {path!r}: not a regular file")
    with os.fdopen(fd, "rb") as src:
        head = src.read(8)
        if not head.startswith(IMAGE_SIGNATURES):
            raise ClientError(f"snapshot: refusing {path!r}: not a JPEG or PNG image")
        src.seek(0)
        with open(out, "wb") as dst:
            shutil.copyfileobj(src, dst)
