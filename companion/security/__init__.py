"""Who may command the drone: GCS system-id authorization and MAVLink 2 message signing.

* ``security:`` config section (validated here, wired by ``companion.config``): the GCS system ids
  whose tracking/stop commands are obeyed, and the signing key file.
* :func:`load_signing_key`: the 32-byte secret from a file that must be a regular file of mode 0600
  owned by us (raw 32 bytes or 64 hex digits).
* :class:`SigningSetup`: applies the key to a pymavlink connection (receive side: unsigned and badly
  signed messages are refused by the parser) and to every encoder that sends on it. All of them
  share one outgoing timestamp (the newest of the wall clock, what we sent and what we accepted on
  any connection); replay state (the accepted streams) is kept per connection, as in pymavlink, so
  two signers with the same (link id, system, component) on different connections never collide.
* :class:`CommandPolicy`: the per-command check the camera component runs before acting.
* :class:`SigningState`: the replay state kept across restarts (our clock at the save, the newest
  timestamp we signed with, per-stream timestamps), so a command captured before a restart, or
  signed long ago while this computer's clock is behind (no RTC, no NTP yet), is still refused.

Nothing here takes a file name or a program from the link: the key path comes from the config only.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import stat
import tempfile
import threading
import time
import types
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.operator import (
    MAV_CMD_CAMERA_STOP_TRACKING,
    MAV_CMD_CAMERA_TRACK_POINT,
    MAV_CMD_CAMERA_TRACK_RECTANGLE,
    MAV_CMD_IMAGE_START_CAPTURE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    CommandIn,
)
from tracker.files import durable_replace

log = logging.getLogger(__name__)

SIGNING_KEY_BYTES = 32
# seconds from the UNIX epoch to the MAVLink signing epoch (2015-01-01), timestamps in 10 µs units
SIGNING_EPOCH_S = 1_420_070_400
NEW_STREAM_MAX_AGE = 60 * 100_000  # a new stream's first timestamp may lag ours by one minute

# commands that change what the daemon does (start/stop following, write a file, change a stream)
CONTROL_COMMANDS = frozenset(
    {
        MAV_CMD_CAMERA_TRACK_RECTANGLE,
        MAV_CMD_CAMERA_TRACK_POINT,
        MAV_CMD_CAMERA_STOP_TRACKING,
        MAV_CMD_IMAGE_START_CAPTURE,
        MAV_CMD_SET_MESSAGE_INTERVAL,
    }
)

# vehicle telemetry the link reads; accepted unsigned only when ``unsigned_vehicle_telemetry`` is on
# (autopilots that do not sign). Commands are never in this set.
TELEMETRY_MSG_IDS = frozenset(
    {
        0,  # HEARTBEAT
        1,  # SYS_STATUS
        2,  # SYSTEM_TIME
        22,  # PARAM_VALUE
        24,  # GPS_RAW_INT
        30,  # ATTITUDE
        32,  # LOCAL_POSITION_NED
        33,  # GLOBAL_POSITION_INT
        74,  # VFR_HUD
        77,  # COMMAND_ACK
        109,  # RADIO_STATUS
        111,  # TIMESYNC
        132,  # DISTANCE_SENSOR
        147,  # BATTERY_STATUS
        193,  # EKF_STATUS_REPORT (ArduPilot's estimate: refused, the estimate-loss hold never came)
        230,  # ESTIMATOR_STATUS (PX4's)
        241,  # VIBRATION
        242,  # HOME_POSITION
        244,  # MESSAGE_INTERVAL
        245,  # EXTENDED_SYS_STATE
        253,  # STATUSTEXT
    }
)


class SecurityError(ValueError):
    """A security setting or the signing key file is unusable; the message names the field."""


@dataclass(frozen=True)
class SecurityConfig:
    """The ``security:`` section."""

    gcs_sysids: tuple[int, ...] = (255,)  # systems whose control commands are obeyed (1..255)
    signing_key_file: str = ""  # '' = signing off; else a 0600 file with the 32-byte key
    unsigned_vehicle_telemetry: bool = False  # signing on: still accept unsigned vehicle telemetry

    @property
    def signing(self) -> bool:
        return bool(self.signing_key_file)


_FIELDS = {
    "gcs_sysids": "a list of GCS system ids, each an integer in [1, 255]",
    "signing_key_file": "a path to the signing key file ('' = signing off)",
    "unsigned_vehicle_telemetry": "true or false",
}


_DOCS = {
    "gcs_sysids": "GCS system ids whose track/stop/capture/stream-rate commands are obeyed (each 1..255)",
    "signing_key_file": "MAVLink 2 signing key file, mode 0600, 32 raw bytes or 64 hex digits ('' = off)",
    "unsigned_vehicle_telemetry": "with signing on, still accept unsigned vehicle telemetry (never commands)",
}


def describe_security_options() -> list[tuple[str, Any, str]]:
    """(dotted name, default, doc) of the ``security:`` options, for ``companion options``."""
    defaults = SecurityConfig()
    return [(f"security.{name}", getattr(defaults, name), doc) for name, doc in _DOCS.items()]


def security_config_from_dict(raw: Any) -> SecurityConfig:
    """Validate the ``security:`` mapping; every error names the field and what it accepts."""
    if raw is None:
        return SecurityConfig()
    if not isinstance(raw, dict):
        raise SecurityError(f"security: expected a mapping, got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(_FIELDS), key=str)
    if unknown:
        raise SecurityError(f"security.{unknown[0]}: unknown option (allowed: {', '.join(_FIELDS)})")
    values: dict[str, Any] = {}
    if "gcs_sysids" in raw:
        ids = raw["gcs_sysids"]
        if isinstance(ids, int) and not isinstance(ids, bool):
            ids = [ids]
        if not isinstance(ids, list | tuple) or not ids:
            raise SecurityError(f"security.gcs_sysids: expected {_FIELDS['gcs_sysids']}, got {ids!r}")
        for v in ids:
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
                raise SecurityError(
                    f"security.gcs_sysids: {v!r} is not an integer in the allowed range [1, 255]"
                )
        values["gcs_sysids"] = tuple(sorted(set(ids)))
    if "signing_key_file" in raw:
        path = raw["signing_key_file"]
        if path is None:
            path = ""
        if not isinstance(path, str):
            raise SecurityError(
                f"security.signing_key_file: expected {_FIELDS['signing_key_file']}, got {path!r}"
            )
        values["signing_key_file"] = os.path.expanduser(path)  # ~ is the home, as in a shell
    if "unsigned_vehicle_telemetry" in raw:
        flag = raw["unsigned_vehicle_telemetry"]
        if not isinstance(flag, bool):
            raise SecurityError(f"security.unsigned_vehicle_telemetry: expected true or false, got {flag!r}")
        values["unsigned_vehicle_telemetry"] = flag
    return SecurityConfig(**values)


def load_signing_key(path: str | Path, field_name: str = "security.signing_key_file") -> bytes:
    """The 32-byte key from ``path``: a regular file, mode 0600 (no group/other bits), ours.

    Content: exactly 32 raw bytes, or 64 hex digits (surrounding whitespace allowed).
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        raise SecurityError(f"{field_name}: {p} does not exist") from None
    except OSError as exc:
        # O_NOFOLLOW gives ELOOP on a symlink: a link could be swapped to point at another file
        raise SecurityError(f"{field_name}: cannot open {p} ({exc.strerror}; symlinks are refused)") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SecurityError(f"{field_name}: {p} is not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise SecurityError(
                f"{field_name}: {p} has mode {mode:04o}; it must be 0600 (run: chmod 600 {p})"
            )
        if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
            raise SecurityError(f"{field_name}: {p} is owned by uid {st.st_uid}, not by this user")
        data = os.read(fd, 4096)
    finally:
        os.close(fd)
    if len(data) == SIGNING_KEY_BYTES:
        key = data
    else:
        text = data.strip()
        try:
            key = bytes.fromhex(text.decode("ascii")) if len(text) == 2 * SIGNING_KEY_BYTES else b""
        except (UnicodeDecodeError, ValueError):
            key = b""
        if len(key) != SIGNING_KEY_BYTES:
            raise SecurityError(
                f"{field_name}: {p} must hold exactly {SIGNING_KEY_BYTES} raw bytes or "
                f"{2 * SIGNING_KEY_BYTES} hex digits (found {len(data)} bytes)"
            )
    if key == bytes(SIGNING_KEY_BYTES):
        raise SecurityError(f"{field_name}: {p} holds an all-zero key")
    return key


def write_signing_key(path: str | Path, key: bytes) -> None:
    """Create ``path`` (mode 0600 from the start) holding ``key`` as hex: for set-up and tests."""
    if len(key) != SIGNING_KEY_BYTES:
        raise ValueError(f"a signing key has {SIGNING_KEY_BYTES} bytes, got {len(key)}")
    fd = os.open(Path(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as fh:
        fh.write(key.hex() + "\n")


def signing_timestamp_now() -> int:
    """MAVLink signing timestamp for the wall clock: 10 µs units since 2015-01-01."""
    return int(max(time.time() - SIGNING_EPOCH_S, 0.0) * 100_000)


class SigningClock:
    """The signing state one :class:`SigningSetup` shares between its connections and encoders.

    MAVLink signing: a system's timestamp never goes backwards and follows the newest one it has
    seen. Ours is the newest of the wall clock, every timestamp we sent and every timestamp we
    accepted: a companion without RTC/NTP whose clock lags the autopilot's by more than a minute
    would otherwise send "new streams from long ago" that the autopilot drops, for good.
    Only the clock and the accepted commands (:class:`AcceptedCommands`) are shared: each
    connection keeps its own per-stream replay state (:class:`SharedSigning`).
    """

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.newest = 0

    def now(self) -> int:
        return max(self.newest, signing_timestamp_now())

    def advance(self, timestamp: int) -> None:
        # send threads of several encoders call this: check and write under the lock
        with self.lock:
            if timestamp > self.newest:
                self.newest = int(timestamp)


Stream = tuple[int, int, int]  # (link id, system, component) of a signer
SIGNING_STATE_FILE = "signing-state.json"  # the service's, in output.dir beside its run folders
STATE_SAVE_INTERVAL_S = 5.0  # telemetry moves the saved timestamps on at most this often
STATE_STREAMS_KEPT = 1024
SIGNING_TIMESTAMP_LIMIT = 1 << 48  # the signature block's timestamp field
# Timestamps are refused from a year before the field's end (the year 2104): our own, which
# follows the newest accepted, would reach the end and go out as 0, 1... (refused by the vehicle)
SIGNING_TIMESTAMP_MAX = SIGNING_TIMESTAMP_LIMIT - 365 * 86_400 * 100_000


class SigningState:
    """Replay state of one :class:`SigningSetup`, saved to ``path`` (JSON, replaced atomically) and
    read back at the next start. Without it a restarted daemon takes a command captured seconds
    earlier for the first of a new stream, and a computer whose clock restarts at 1970 accepts one
    signed a month ago. Kept:

    * ``wall``: our own clock (the signing timestamp of the wall clock) at the last save, the floor
      a new stream's first timestamp is judged against after a restart (another connection's
      signer running ahead does not move it: a GCS at the right time stays accepted);
    * ``sent``: the newest timestamp we signed with, so ours never go back;
    * each stream's last accepted timestamp, so its replays are refused.

    Values beyond the 48-bit field are dropped (a corrupt file put timestamp 5 on the wire).
    Saves run on a thread of their own (an SD card may stall for a second; the receive threads
    must not): at once after a command was accepted, else at most every
    :data:`STATE_SAVE_INTERVAL_S`. An unreadable file is warned about and replaced: it must not
    keep the vehicle from flying (delete it to start afresh).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.wall = 0
        self.sent = 0
        self.streams: dict[Stream, int] = {}
        self._load()
        self._sources: list[SharedSigning] = []
        self._clock: SigningClock | None = None
        self._lock = threading.Lock()
        self._save_lock = threading.Lock()
        self._wanted = threading.Event()
        self._stop = threading.Event()
        self._last_request = -math.inf
        self._thread: threading.Thread | None = None
        self.failed_saves = 0

    def _load(self) -> None:
        try:
            raw = json.loads(self.path.read_text(encoding="utf-8"))
            wall, sent = int(raw["wall"]), int(raw["sent"])
            streams = {(int(a), int(b), int(c)): int(t) for a, b, c, t in raw["streams"]}
            if not 0 <= wall < SIGNING_TIMESTAMP_MAX:
                raise ValueError(f"wall clock {wall} at or past the 48-bit timestamp's last year")
        except FileNotFoundError:
            return
        except (OSError, ValueError, TypeError, KeyError) as exc:
            log.warning("signing state %s unreadable (%s): replay protection starts afresh", self.path, exc)
            return
        # Only the field's range bounds them: our own clock may be days behind every peer's (no
        # RTC, no NTP), and dropping "far ahead" values dropped every stream and the replay
        # protection with them.
        dropped = [k for k, t in streams.items() if not 0 <= t < SIGNING_TIMESTAMP_LIMIT]
        bad_sent = not 0 <= sent < SIGNING_TIMESTAMP_MAX  # ours: never to wrap
        if dropped or bad_sent:
            log.warning(
                "signing state %s: %d timestamp(s) outside the 48-bit field (ours: in its last year) dropped",
                self.path,
                len(dropped) + bad_sent,
            )
        self.wall = wall
        self.sent = wall if bad_sent else sent
        self.streams = {k: t for k, t in streams.items() if k not in dropped}

    def watch(self, clock: SigningClock, signing: SharedSigning) -> None:
        """Include ``signing``'s streams (and ``clock``) in what is saved."""
        with self._lock:
            self._clock = clock
            self._sources.append(signing)

    def accepted(self, command: bool) -> None:
        """A receive thread accepted a signed packet: save soon (at once for a command)."""
        now = time.monotonic()
        if not command and now - self._last_request < STATE_SAVE_INTERVAL_S:
            return
        self._last_request = now
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="signing-state", daemon=True)
                self._thread.start()
        self._wanted.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wanted.wait()
            self._wanted.clear()
            if not self._stop.is_set():
                self.save()

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            wall = max(self.wall, signing_timestamp_now())
            sent = max(self.sent, self._clock.newest if self._clock is not None else 0)
            streams = dict(self.streams)
            sources = list(self._sources)
        for src in sources:
            with src.lock:
                for stream, t in src.stream_timestamps.items():
                    if t > streams.get(stream, -1):
                        streams[stream] = t
        if len(streams) > STATE_STREAMS_KEPT:
            streams = dict(sorted(streams.items(), key=lambda kv: kv[1])[-STATE_STREAMS_KEPT:])
        return {"wall": wall, "sent": sent, "streams": [[*k, t] for k, t in streams.items()]}

    def save(self) -> None:
        """Write the state now (the writer thread, and :meth:`close`), durably: a private temporary
        file, fsynced, renamed over the old one, and the folder fsynced."""
        text = json.dumps(self.snapshot())
        with self._save_lock:
            tmp: str | None = None
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=self.path.parent)
                with os.fdopen(fd, "w", encoding="utf-8") as fh:  # mkstemp: mode 0600
                    fh.write(text)
                durable_replace(Path(tmp), self.path)
                tmp = None
            except OSError as exc:
                self.failed_saves += 1
                if self.failed_saves == 1:
                    log.warning("cannot save the signing state to %s: %s", self.path, exc)
            finally:
                if tmp is not None:
                    with contextlib.suppress(OSError):
                        os.unlink(tmp)

    def close(self) -> None:
        self._stop.set()
        self._wanted.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.save()


COMMAND_MSG_IDS = frozenset({75, 76})  # COMMAND_INT, COMMAND_LONG: what the camera component acts on
RECENT_COMMANDS_KEPT = 4096


class AcceptedCommands:
    """Signed commands accepted on any connection of one :class:`SigningSetup`, by their signature
    block (link id, timestamp, signature), so a command captured on one connection and played back
    on another (which never saw its stream, so takes it for a new one) is refused.

    Per-stream timestamps stay per connection (two signers with the same ids on two connections
    must not lock each other out); a replay is the same bytes, which no other signer produces.
    Kept while a replay could still pass as a new stream (:data:`NEW_STREAM_MAX_AGE` behind the
    newest, with a margin), at most :data:`RECENT_COMMANDS_KEPT`.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seen: dict[bytes, int] = {}  # signature block -> timestamp, oldest first

    def first_time(self, block: bytes, timestamp: int, reference: int) -> bool:
        """Record ``block``; False when it was accepted before (on any connection)."""
        with self._lock:
            if block in self._seen:
                return False
            horizon = reference - 2 * NEW_STREAM_MAX_AGE
            while self._seen and (
                len(self._seen) >= RECENT_COMMANDS_KEPT or next(iter(self._seen.values())) < horizon
            ):
                del self._seen[next(iter(self._seen))]
            self._seen[block] = timestamp
            return True


class SharedSigning:
    """A drop-in for pymavlink's ``MAVLinkSigning`` whose ``timestamp`` is the shared clock's.

    Replay state is this connection's own: ``stream_timestamps`` and ``newest_accepted`` (the
    reference a new stream's first timestamp may lag by :data:`NEW_STREAM_MAX_AGE`, with the wall
    clock), so another connection's signer using the same ids or a clock far ahead changes nothing.
    """

    def __init__(
        self,
        clock: SigningClock,
        key: bytes,
        link_id: int,
        allow_unsigned: Any,
        commands: AcceptedCommands | None = None,
        state: SigningState | None = None,
    ) -> None:
        self.clock = clock
        self.commands = commands if commands is not None else AcceptedCommands()
        self.state = state
        self.secret_key: bytes | None = key
        self.link_id = link_id
        self.sign_outgoing = True
        self.allow_unsigned_callback = allow_unsigned
        # (link id, system, component) -> last accepted timestamp, on this connection only
        self.stream_timestamps: dict[Stream, int] = dict(state.streams) if state is not None else {}
        # after a restart new streams are judged against our clock at the last save, not against
        # what other connections' signers said
        self.newest_accepted = state.wall if state is not None else 0
        self.lock = threading.Lock()
        self.sig_count = 0
        self.badsig_count = 0
        self.goodsig_count = 0
        self.unsigned_count = 0
        self.reject_count = 0

    @property
    def timestamp(self) -> int:
        # pymavlink signs with this, then stores it + 1: each packet of a stream is newer
        return self.clock.now()

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self.clock.advance(value)


def _check_signature(mav: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """MAVLink 2 signature check where only a *valid* signature advances a stream's timestamp.

    pymavlink records the timestamp before comparing the signature, so one forged packet with a
    far-future timestamp would make every later genuine packet of that stream look like a replay.
    """
    s: SharedSigning = mav.signing  # installed with this check by SigningSetup.apply_to_encoder
    link_id = msgbuf[-13]
    t_low, t_high = mav.mav_sign_unpacker.unpack(msgbuf[-12:-6])
    timestamp = t_low + (t_high << 32)
    key = s.secret_key
    if key is None or hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
        return False
    stream = (link_id, src_system, src_component)
    # replay state is this connection's; its lock guards it against another receive thread
    with s.lock:
        last = s.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            return False  # a replay (or reordering) of this stream on this connection
        if timestamp >= SIGNING_TIMESTAMP_MAX:
            return False  # our clock would follow it to the field's end and wrap
        # not the shared clock: another connection's signer far ahead must not age our new streams
        reference = max(s.newest_accepted, signing_timestamp_now())
        if last is None and timestamp + NEW_STREAM_MAX_AGE < reference:
            return False  # a "new" stream from long ago: a recorded session played back
        msg_id = msgbuf[7] | msgbuf[8] << 8 | msgbuf[9] << 16
        if msg_id in COMMAND_MSG_IDS and not s.commands.first_time(bytes(msgbuf[-13:]), timestamp, reference):
            return False  # accepted on another connection already: played back here
        s.stream_timestamps[stream] = timestamp
        s.newest_accepted = max(s.newest_accepted, timestamp)
    s.clock.advance(timestamp)  # our outgoing timestamp follows the newest accepted anywhere
    if s.state is not None:
        s.state.accepted(msg_id in COMMAND_MSG_IDS)
    return True


@dataclass
class SigningSetup:
    """One key for a process: applied to connections (verify incoming) and encoders (sign outgoing)."""

    key: bytes
    unsigned_vehicle_telemetry: bool = False
    _next_link_id: int = field(default=1, repr=False)
    refused: int = field(default=0, repr=False)
    clock: SigningClock = field(default_factory=SigningClock, repr=False, compare=False)
    commands: AcceptedCommands = field(default_factory=AcceptedCommands, repr=False, compare=False)
    state: SigningState | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.key) != SIGNING_KEY_BYTES:
            raise ValueError(f"a signing key has {SIGNING_KEY_BYTES} bytes, got {len(self.key)}")
        if self.state is not None:
            self.clock.advance(self.state.sent)  # never sign older than before the restart

    def close(self) -> None:
        """Save the replay state one last time (when it is kept)."""
        if self.state is not None:
            self.state.close()

    def allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        """pymavlink's callback for an unsigned (or badly signed) message: telemetry only, if allowed."""
        ok = self.unsigned_vehicle_telemetry and msg_id in TELEMETRY_MSG_IDS
        if not ok:
            self.refused += 1
            log.debug("refused unsigned/badly signed message id %d", msg_id)
        return ok

    def _link_id(self) -> int:
        # each encoder its own link id, so two encoders never share a timestamp stream
        link_id = self._next_link_id
        self._next_link_id = link_id % 255 + 1
        return link_id

    def apply_to_connection(self, conn: Any) -> None:
        """A ``mavutil`` connection: verify what it receives, sign what its own encoder sends."""
        self.apply_to_encoder(conn.mav)

    def apply_to_encoder(self, mav: Any) -> None:
        """A ``MAVLink`` encoder/parser (e.g. ``companion.link.pymavlink_link.Sender.mav``): sign its
        output, verify its input; its timestamp is this setup's shared clock, its per-stream replay
        state its own, the commands it accepted known to every connection of this setup."""
        mav.signing = SharedSigning(
            self.clock, self.key, self._link_id(), self.allow_unsigned, self.commands, self.state
        )
        if self.state is not None:
            self.state.watch(self.clock, mav.signing)
        mav.check_signature = types.MethodType(_check_signature, mav)


def signing_from_config(cfg: SecurityConfig, state_file: str | Path | None = None) -> SigningSetup | None:
    """Load the key named by the config (errors name the field), or None when signing is off;
    ``state_file`` keeps the replay state across restarts (:class:`SigningState`)."""
    if not cfg.signing:
        return None
    key = load_signing_key(cfg.signing_key_file)
    state = SigningState(state_file) if state_file is not None else None
    return SigningSetup(key, cfg.unsigned_vehicle_telemetry, state=state)


@dataclass(frozen=True)
class CommandPolicy:
    """Which received commands the camera component may act on."""

    gcs_sysids: frozenset[int] = frozenset({255})
    require_signed: bool = False

    @classmethod
    def from_config(cls, cfg: SecurityConfig) -> CommandPolicy:
        return cls(frozenset(cfg.gcs_sysids), cfg.signing)

    @classmethod
    def of(cls, sysids: Iterable[int], require_signed: bool = False) -> CommandPolicy:
        return cls(frozenset(sysids), require_signed)

    def refusal(self, cmd: CommandIn, signed: bool) -> str | None:
        """Why ``cmd`` must be refused (DENIED, no action), or None when it may be handled."""
        if self.require_signed and not signed:
            return f"unsigned command {cmd.command} from {cmd.source_system}/{cmd.source_component} refused"
        if cmd.command in CONTROL_COMMANDS and cmd.source_system not in self.gcs_sysids:
            return (
                f"command {cmd.command} from system {cmd.source_system} refused: not a GCS in "
                f"security.gcs_sysids {sorted(self.gcs_sysids)}"
            )
        return None
