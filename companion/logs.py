"""Per-frame JSONL log, the optional annotated video, and one folder per daemon run."""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import math
import os
import re
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from companion.queued_writer import QueuedWriter

log = logging.getLogger(__name__)


def clean_json(value: Any) -> Any:
    """JSON has no NaN/inf: write them as null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: clean_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean_json(v) for v in value]
    return value


RUN_NAME = re.compile(r"^(\d{5,})-(\d{8}-\d{6})$")  # NNNNN-YYYYmmdd-HHMMSS
LATEST = "latest"
JSONL_QUEUE_RECORDS = 10_000  # ~5 min of frames: a stalled card catches up, a dead one is dropped
VIDEO_QUEUE_FRAMES = 8  # full frames: an encoder falling behind drops frames, not memory
VIDEO_GROWTH_CHECK_FRAMES = 300  # the video file must have grown over this many frames (OpenCV buffers)
LOG_CLOSE_WAIT_S = 2.0


def _runs(base: Path) -> list[tuple[int, Path]]:
    """The run folders in ``base`` as (sequence number, path), oldest first."""
    found = []
    for p in base.iterdir() if base.is_dir() else ():
        m = RUN_NAME.match(p.name)
        if m and p.is_dir() and not p.is_symlink():
            found.append((int(m.group(1)), p))
    return sorted(found)


# A vehicle's telemetry fills this in seconds; a start that never heard one logs only our own
# heartbeats (~20 bytes a second) before it gives up.
TLOG_HEARD_VEHICLE_BYTES = 64 * 1024


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _logged_flight(run: Path) -> bool:
    """Whether a run logged a frame or a vehicle's telemetry: a flight whose camera never gave a
    frame (the one to look into) has a full telemetry.tlog, and was pruned first as "never flew"."""
    return _size(run / "frames.jsonl") > 0 or _size(run / "telemetry.tlog") > TLOG_HEARD_VEHICLE_BYTES


def _point_latest(base: Path, run: Path) -> None:
    """Make ``base/latest`` a relative symlink to ``run``, atomically (rename over the old link)."""
    latest = base / LATEST
    if latest.exists() and not latest.is_symlink():
        # a real folder from before run folders existed: keep its logs, out of the way
        aside = base / f"{LATEST}-before-runs-{time.strftime('%Y%m%d-%H%M%S')}"
        latest.rename(aside)
        log.warning("moved the old %s aside to %s", latest, aside)
    tmp = base / f".{LATEST}.{os.getpid()}.tmp"
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(run.name)
    os.replace(tmp, latest)


# A run folder is in use while a process holds an flock on the folder itself (no marker file to
# go stale: the kernel drops the lock when the process ends, however it ends). The base folder's
# own flock is held while a run folder is made and old ones are pruned.
_held_run_locks: dict[Path, int] = {}


def _lock_dir(path: Path, *, wait: bool) -> int | None:
    """An open descriptor of the folder ``path`` holding an exclusive flock, or None when it is gone
    or another process holds the lock (``wait=False``)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:  # gone, or not ours to open: not deleted either way
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except BlockingIOError:
        os.close(fd)
        return None
    except OSError as exc:  # a file system without flock: no protection, as before run locks
        log.warning("cannot lock %s (%s): runs on this file system are not protected from pruning", path, exc)
    return fd


def _delete_unless_in_use(run: Path) -> bool:
    """Delete a run folder unless a process still logs into it (holds its lock)."""
    fd = _lock_dir(run, wait=False)
    if fd is None:
        return not run.exists()
    failures: list[str] = []
    try:
        shutil.rmtree(run, onerror=lambda _fn, path, info: failures.append(f"{path}: {info[1]}"))
    finally:
        os.close(fd)
    if failures or run.exists():
        # a read-only or failing card: it was said deleted while it was still there
        log.warning("cannot delete old run folder %s: %s", run, failures[0] if failures else "still there")
        return False
    return True


def new_run_dir(base: str | Path, keep: int = 20, keep_bytes: int | None = None) -> Path:
    """Create a fresh, empty ``base/<NNNNN>-<YYYYmmdd-HHMMSS>/`` for one daemon run and return it.

    ``base/latest`` then links to it, and only the newest ``keep`` run folders stay (this one
    included), the older ones together within ``keep_bytes`` when given. The sequence number
    orders the runs, not the time in the name: a companion computer without a real-time clock may
    boot with its clock behind the last run's. The new folder is marked in use (an flock on it,
    released by ``release_run_dir`` or when the process ends, however it ends): no other start on
    the same ``base`` deletes a running daemon's folder, whatever ``keep`` is.
    """
    base = Path(base)
    base.mkdir(parents=True, exist_ok=True)
    guard = _lock_dir(base, wait=True)
    try:
        # old runs go first: on a full disk the new folder needs their room
        runs = _runs(base)
        _prune([path for _, path in runs], keep, keep_bytes)
        run = _make_run_dir(base, runs[-1][0] + 1 if runs else 1)
    finally:
        if guard is not None:
            os.close(guard)
    log.info("logs of this run: %s", run)
    return run


def _make_run_dir(base: Path, seq: int) -> Path:
    """The new run folder, numbered ``seq`` or above (marked in use, ``latest`` pointed at it)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    while True:
        run = base / f"{seq:05d}-{stamp}"
        try:
            # never an existing folder: a run never writes over another's logs. Not readable by
            # other users: the tlog holds positions and the operator's signed commands
            run.mkdir(mode=0o750)
            break
        except FileExistsError:
            seq += 1
    fd = _lock_dir(run, wait=False)
    if fd is not None:
        _held_run_locks[run] = fd
    try:
        _point_latest(base, run)
    except OSError as exc:  # e.g. a file system without symlinks: the run itself still logs
        log.warning("cannot point %s at %s: %s", base / LATEST, run, exc)
    return run


def _folder_bytes(path: Path) -> int:
    """Bytes of the files under ``path`` (links not followed)."""
    total = 0
    for folder, _, names in os.walk(path):
        for name in names:
            with contextlib.suppress(OSError):  # deleted meanwhile
                total += os.lstat(os.path.join(folder, name)).st_size
    return total


def _prune(
    older: list[Path], keep: int, keep_bytes: int | None = None, limit_mb: float | None = None
) -> None:
    """Delete the oldest of ``older`` until ``keep`` runs remain with the new one, and (when given)
    the rest of ``older`` holds at most ``keep_bytes``, skipping runs in use. ``limit_mb``: the
    output.keep_mb the log names (``keep_bytes`` when not given)."""
    excess = len(older) + 1 - max(1, keep)
    budget = math.inf if keep_bytes is None else keep_bytes
    sizes = {run: _folder_bytes(run) for run in older} if keep_bytes is not None else {}
    over_bytes = sum(sizes.values()) - budget
    # runs that logged no frame and no vehicle (a start that found no vehicle, in a restart loop)
    # go first, so that such a loop does not delete the logs of the flight that failed
    order = sorted(range(len(older)), key=lambda i: (_logged_flight(older[i]), i))
    for old in (older[i] for i in order):
        if excess <= 0 and over_bytes <= 0:
            break
        limit = budget / 1e6 if limit_mb is None else limit_mb
        why = f"output.keep_runs {keep}" if excess > 0 else f"output.keep_mb {limit:g}"
        # deleted or in use, its bytes are done with: none other goes for a running daemon's
        over_bytes -= sizes.get(old, 0)
        if _delete_unless_in_use(old):
            excess -= 1
            log.info("deleted old run folder %s (%s)", old, why)
        else:
            log.info("kept run folder %s: a running daemon still logs into it", old)


RUN_BUDGET_CHECK_S = 60.0  # how often a running run's growth is set against output.keep_mb


class RunBudget:
    """While a run logs, the earlier runs make room for it: every ``check_s`` the oldest earlier
    run folders under ``base`` are deleted while they and the running one together hold more than
    ``keep_bytes`` (never one a daemon logs into). The limit had held only at a start: a day-long
    run (about 100 MB an hour of frames and telemetry) grew past it until the card was full. A run
    over the limit by itself is said once; it goes on logging (the disk-full stop of each log is
    the last line)."""

    def __init__(
        self, base: str | Path, run: Path, keep_bytes: int, check_s: float = RUN_BUDGET_CHECK_S
    ) -> None:
        self.base, self.run, self.keep_bytes, self.check_s = Path(base), run, keep_bytes, check_s
        self._warned = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="run-budget", daemon=True)

    def start(self) -> RunBudget:
        self._thread.start()
        return self

    def _loop(self) -> None:
        while not self._stop.wait(self.check_s):
            try:
                self.check()
            except OSError as exc:  # a failing card: the logs say so themselves
                log.warning("cannot keep output.keep_mb while running: %s", exc)

    def check(self) -> None:
        running = _folder_bytes(self.run)
        guard = _lock_dir(self.base, wait=True)
        try:
            older = [path for _, path in _runs(self.base) if path != self.run]
            _prune(older, len(older) + 1, max(0, self.keep_bytes - running), limit_mb=self.keep_bytes / 1e6)
        finally:
            if guard is not None:
                os.close(guard)
        if running > self.keep_bytes and not self._warned:
            self._warned = True
            log.warning(
                "this run's logs alone hold %.0f MB, over output.keep_mb %g: on until the disk is full",
                running / 1e6,
                self.keep_bytes / 1e6,
            )

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)


def release_run_dir(run: Path) -> None:
    """Mark a run folder of this process as no longer in use (pruning may delete it from now on)."""
    fd = _held_run_locks.pop(run, None)
    if fd is not None:
        os.close(fd)


class JsonlLog:
    """One JSON line per record, written by a thread of its own (``QueuedWriter``): the control
    loop, which records every frame, never waits on the disk (a 1 s SD-card stall in its write
    had held back 15 setpoints, the streamer sending zeros mid-follow)."""

    def __init__(self, path: str | Path, *, overwrite: bool = True) -> None:
        """``overwrite=False``: refuse (FileExistsError) to replace an existing log."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("w" if overwrite else "x", encoding="utf-8")
        self._writer: QueuedWriter[str] = QueuedWriter(
            f"frame log {self.path}", lambda lines: self._f.write("".join(lines)), JSONL_QUEUE_RECORDS
        )

    @property
    def failed(self) -> bool:
        return self._writer.failed

    def write(self, record: dict[str, Any]) -> None:
        """Queue one record; never blocks."""
        if not self._writer.failed:
            self._writer.put(json.dumps(clean_json(record), separators=(",", ":")) + "\n")

    def close(self) -> None:
        self._writer.close_file(self._f, LOG_CLOSE_WAIT_S)


def iter_jsonl(path: str | Path) -> Iterator[tuple[int, Any]]:
    """(line number, record) of a JSONL log, one line at a time (a long run's log is hundreds of
    MB parsed); a last line cut short (disk full, power cut) is skipped, logged; a damaged line
    before it is a ValueError naming the line."""
    pending: tuple[int, str] | None = None  # a line that did not parse: fatal unless it is the last
    with Path(path).open(encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            if pending is not None:
                raise ValueError(f"{path}:{pending[0]}: not a JSON record: {pending[1][:60]!r}")
            try:
                yield number, json.loads(line)
            except json.JSONDecodeError:
                pending = (number, line)
    if pending is not None:
        log.warning("%s: its last line is cut short (the run ended mid-write): skipped", path)


def read_jsonl(path: str | Path) -> list[Any]:
    """The records of a JSONL log (see :func:`iter_jsonl`)."""
    return [record for _, record in iter_jsonl(path)]


STATE_COLOURS = {
    "tracking": (0, 220, 0),
    "acquiring": (0, 200, 255),
    "coasting": (255, 200, 0),
    "hold": (255, 80, 0),
    "give_up": (255, 0, 0),
    "disengaged": (160, 160, 160),
}


def annotate(image_rgb: np.ndarray, record: dict[str, Any]) -> np.ndarray:
    """Box, follow state, confidence and setpoint drawn on a copy of the frame (RGB)."""
    out = image_rgb.copy()
    colour = STATE_COLOURS.get(str(record.get("follow_state")), (255, 255, 255))
    box = record.get("box")
    if box is not None and record.get("tracker_state") not in (None, "lost"):
        x, y, w, h = (round(v) for v in box)
        cv2.rectangle(out, (x, y), (x + w, y + h), colour, 2)
    truth = record.get("truth_box")
    if truth is not None:
        x, y, w, h = (round(v) for v in truth)
        cv2.rectangle(out, (x, y), (x + w, y + h), (255, 0, 255), 1)
    sp = record.get("setpoint") or {}
    t_capture = record.get("t_capture_s")
    lines = [
        # the frame's number and time, as in frames.jsonl: the AVI holds the processed frames only
        # (a tracker slower than the camera plays back fast), so this is what lines it up with the log
        f"frame {record.get('frame', '?')}  t {t_capture:.2f} s" if isinstance(t_capture, float) else "",
        f"{record.get('daemon_state', '?')} / {record.get('follow_state', '?')}  "
        f"conf {record.get('confidence', 0) or 0:.2f}",
        f"vx {sp.get('vx_m_s', 0):+.1f} vy {sp.get('vy_m_s', 0):+.1f} vz {sp.get('vz_m_s', 0):+.1f} m/s  "
        f"yaw {math.degrees(sp.get('yaw_rate_rad_s', 0)):+.0f} deg/s",
    ]
    for i, text in enumerate(line for line in lines if line):
        y = 22 + 22 * i
        cv2.putText(out, text, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, text, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def draw_grid(image_rgb: np.ndarray, step_px: int = 100) -> np.ndarray:
    """The frame with a labelled pixel grid, so an operator can read box coordinates off it."""
    out = image_rgb.copy()
    h, w = out.shape[:2]
    for x in range(0, w, step_px):
        cv2.line(out, (x, 0), (x, h - 1), (255, 255, 0), 1)
        cv2.putText(out, str(x), (x + 2, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
    for y in range(0, h, step_px):
        cv2.line(out, (0, y), (w - 1, y), (255, 255, 0), 1)
        cv2.putText(out, str(y), (2, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
    return out


class VideoLog:
    """Annotated frames to an AVI of Motion-JPEG frames (opened at the first frame's size),
    annotated and encoded on a thread of its own. AVI, not MP4: an MP4 without its index (a kill,
    a power cut, systemd's stop timeout) opens nowhere; an AVI cut short still plays to its last
    frame. Frames the encoder cannot keep up with are dropped, never the control loop's time."""

    def __init__(self, path: str | Path, fps: float) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        self._writer: cv2.VideoWriter | None = None
        self._size = (0, 0)
        self.frames = 0
        self._checked_size = 0
        self._queue: QueuedWriter[tuple[np.ndarray, dict[str, Any]]] = QueuedWriter(
            f"video log {self.path}", self._encode, VIDEO_QUEUE_FRAMES, batch=1
        )

    def write(self, image_rgb: np.ndarray, record: dict[str, Any]) -> None:
        """Queue a frame and its record (drawn on it); never blocks."""
        self._queue.put((image_rgb, record))

    def _encode(self, items: list[tuple[np.ndarray, dict[str, Any]]]) -> None:
        for image_rgb, record in items:
            frame = annotate(image_rgb, record)
            h, w = frame.shape[:2]
            if self._writer is None:
                self._writer = cv2.VideoWriter(
                    str(self.path), cv2.VideoWriter.fourcc(*"MJPG"), self.fps, (w, h)
                )
                if not self._writer.isOpened():
                    raise OSError(f"cannot open a video writer for {self.path}")
                self._size = (w, h)
            if (w, h) != self._size:  # a camera back at another resolution: the writer takes one size
                frame = cv2.resize(frame, self._size, interpolation=cv2.INTER_AREA)
            self._writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            self.frames += 1
            if self.frames % VIDEO_GROWTH_CHECK_FRAMES == 0:
                self._check_growing()

    def _check_growing(self) -> None:
        """OpenCV's writer says nothing of a full disk: the file not growing over a check's frames
        (megabytes of JPEG) is one. It had gone on encoding every frame into nothing."""
        size = _size(self.path)
        if size <= self._checked_size:
            raise OSError(f"{self.path} stopped growing at {size} bytes (disk full?)")
        self._checked_size = size

    def close(self) -> None:
        # still encoding after the wait: not released under the thread (the AVI plays as it is)
        if self._queue.close(LOG_CLOSE_WAIT_S) and self._writer is not None:
            self._writer.release()
            self._writer = None
