"""Frame sources, capture thread and the one-slot mailbox that keeps only the newest frame."""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from companion.clock import Clock, MonotonicClock
from tracker.files import natural_order
from tracker.types import Box

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
# a live camera giving no usable frame for this long is reopened, however few reads that took
FROZEN_CAMERA_S = 3.0


@dataclass(frozen=True)
class Frame:
    """One captured RGB image.

    ``t_capture_s`` is the daemon clock at capture (the exposure time when the source knows it, else
    when the read returned); ``t_read_s`` is when the read returned, where latency is measured from.
    ``truth_box`` is only set by simulated sources (the world's ground truth, None when the target is
    not visible) and is read only by the oracle tracker and the logs.
    """

    image_rgb: np.ndarray
    t_capture_s: float
    index: int
    truth_box: Box | None = None
    t_read_s: float = math.nan

    @property
    def t_arrival_s(self) -> float:
        return self.t_read_s if math.isfinite(self.t_read_s) else self.t_capture_s


@dataclass(frozen=True)
class RawFrame:
    """What a reader returns: the RGB image (None = failed/empty read), the simulator's truth box,
    and the exposure time when the source knows it (None = stamp at capture). A source that
    stamps its frames needs ``control.camera.capture_latency_s: 0``, as the simulator sets it: the
    controller takes that latency off every frame's time."""

    image: np.ndarray | None
    truth_box: Box | None = None
    exposure_t_s: float | None = None


class FrameReader(Protocol):
    """A source of raw images; ``read`` raises EOFError at the end of a file or folder."""

    def open(self) -> None: ...

    def read(self) -> RawFrame: ...

    def close(self) -> None: ...

    @property
    def live(self) -> bool: ...


def valid_image(img: object) -> bool:
    return (
        isinstance(img, np.ndarray)
        and img.dtype == np.uint8
        and img.ndim == 3
        and img.shape[2] == 3
        and img.shape[0] >= 16
        and img.shape[1] >= 16
    )


def to_rgb8(image: object) -> np.ndarray | None:
    """An OpenCV capture's picture as 8-bit RGB: BGR, grey (H×W or H×W×1), BGRA/BGRx (a GStreamer
    pipeline's) and 16-bit depths are converted; None for anything else (a camera in such a mode
    could otherwise never be tracked from)."""
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
        return None
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.dtype != np.uint8:
        return None
    channels = 1 if image.ndim == 2 else image.shape[2]
    code = {1: cv2.COLOR_GRAY2RGB, 3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}.get(channels)
    return None if code is None else cv2.cvtColor(image, code)


def is_live_source(spec: str) -> bool:
    """A camera (paced by itself, read as fast as it delivers, reopened when it fails) rather than
    a file: a device, a GStreamer pipeline, any network URL (rtsp, rtsps, rtmp, srt, tcp, udp,
    http...) or an SDP description of an RTP stream. A network stream read as a file was paced at
    ``camera.fps``, fell seconds behind a faster camera while each frame was stamped fresh, and
    ended the run at its first failed read."""
    lower = spec.strip().lower()
    scheme, sep, _ = lower.partition("://")
    url = bool(sep) and scheme.isalnum() and scheme != "file"
    return lower.isdigit() or url or lower.startswith(("/dev/", "gst:")) or lower.endswith(".sdp")


class CameraSourceError(ValueError):
    """A ``camera.source`` this machine can never open (retrying would wait for ever)."""


def check_source(spec: str) -> None:
    """Raise CameraSourceError for a source no retry can open: a ``gst:`` pipeline on an OpenCV
    built without GStreamer (opencv-python-headless from PyPI is one; the pipeline was retried for
    ever, logged only as "camera unavailable")."""
    if spec.strip().lower().startswith("gst:") and not cv2.videoio_registry.hasBackend(cv2.CAP_GSTREAMER):
        raise CameraSourceError(
            f"camera.source {spec!r}: this OpenCV ({cv2.__version__}) has no GStreamer support; "
            "install an OpenCV built with it (e.g. the distribution's python3-opencv) or name the "
            "device or stream URL instead"
        )


class OpenCVReader:
    """Camera index, device path, video file, RTSP/HTTP URL or ``gst:`` GStreamer pipeline."""

    def __init__(self, spec: str, width_px: int = 0, height_px: int = 0) -> None:
        check_source(spec)
        self.spec = spec
        self.width_px = width_px
        self.height_px = height_px
        self._cap: cv2.VideoCapture | None = None
        self._live = is_live_source(spec)

    @property
    def live(self) -> bool:
        return self._live

    def open(self) -> None:
        if self.spec.isdigit():
            cap = cv2.VideoCapture(int(self.spec))
        elif self.spec.startswith("gst:"):
            cap = cv2.VideoCapture(self.spec[4:], cv2.CAP_GSTREAMER)
        else:
            cap = cv2.VideoCapture(self.spec)
        if not cap.isOpened():
            cap.release()
            raise OSError(f"cannot open camera source {self.spec!r}")
        if self._live and self.width_px and self.height_px:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width_px)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height_px)
        self._cap = cap

    def read(self) -> RawFrame:
        if self._cap is None:
            raise OSError("source not open")
        ok, image = self._cap.read()
        if not ok:
            if not self._live:
                raise EOFError(self.spec)
            return RawFrame(None)
        rgb = to_rgb8(image)
        return RawFrame(rgb if rgb is not None and valid_image(rgb) else None)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class ImageFolderReader:
    """The images of a folder in natural name order; unreadable files come back as failed reads."""

    live = False

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self._files: list[Path] = []
        self._next = 0

    def open(self) -> None:
        files = sorted(
            # natural order: unpadded frame names played 1, 10, 2, the picture jumping back in time
            (p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
            key=natural_order,
        )
        if not files:
            raise OSError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {self.folder}")
        self._files = files
        self._next = 0

    def read(self) -> RawFrame:
        if self._next >= len(self._files):
            raise EOFError(str(self.folder))
        path = self._files[self._next]
        self._next += 1
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None or not valid_image(bgr):
            log.warning("unreadable image %s", path)
            return RawFrame(None)
        return RawFrame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))

    def close(self) -> None:
        self._files = []


def make_reader(spec: str, width_px: int = 0, height_px: int = 0) -> FrameReader:
    """Pick the reader for a ``camera.source`` string (the simulator is wired by the daemon)."""
    if Path(spec).is_dir():
        return ImageFolderReader(spec)
    return OpenCVReader(spec, width_px, height_px)


class Mailbox:
    """One slot: ``put`` replaces what is there (counting it as dropped), ``get`` takes the newest."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Frame | None = None
        self.dropped = 0
        self.closed = False

    def put(self, frame: Frame) -> None:
        with self._cond:
            if self._item is not None:
                self.dropped += 1
            self._item = frame
            self._cond.notify_all()

    def get(self, timeout_s: float) -> Frame | None:
        """Newest frame, or None after ``timeout_s`` (wall seconds) or when closed and empty."""
        with self._cond:
            if self._item is None and not self.closed:
                self._cond.wait(timeout_s)
            item, self._item = self._item, None
            self._cond.notify_all()
            return item

    def wait_empty(self, timeout_s: float) -> bool:
        with self._cond:
            if self._item is not None and not self.closed:
                self._cond.wait(timeout_s)
            return self._item is None

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


@dataclass
class CaptureStats:
    captured: int = 0
    bad: int = 0
    reconnects: int = 0
    ended: bool = False
    failure: str = ""  # the error the capture thread ended with ('' if none)


class CaptureThread(threading.Thread):
    """Reads frames, timestamps them at capture, and posts the newest into a mailbox.

    Live sources that fail are reopened with exponential backoff; bad frames are skipped and counted.
    ``lockstep`` waits for the consumer to take each frame (replays); ``period_s`` paces files/folders.
    """

    def __init__(
        self,
        reader: FrameReader,
        mailbox: Mailbox,
        *,
        clock: Clock | None = None,
        period_s: float = 0.0,
        lockstep: bool = False,
        loop: bool = False,
        reconnect_initial_s: float = 0.5,
        reconnect_max_s: float = 8.0,
    ) -> None:
        super().__init__(name="capture", daemon=True)
        self.reader = reader
        self.mailbox = mailbox
        self.clock = clock or MonotonicClock()
        self.period_s = period_s
        self.lockstep = lockstep
        self.loop = loop
        self.reconnect_initial_s = reconnect_initial_s
        self.reconnect_max_s = reconnect_max_s
        self.stats = CaptureStats()
        self._halt = threading.Event()

    def stop(self) -> None:
        self._halt.set()

    def finish(self, timeout_s: float) -> None:
        """Stop, and wait up to ``timeout_s`` for the thread if it was ever started."""
        self.stop()
        if self.ident is not None:
            self.join(timeout_s)

    def _open_with_backoff(self) -> bool:
        wait_s = self.reconnect_initial_s
        while not self._halt.is_set():
            try:
                self.reader.open()
                return True
            except OSError as exc:
                if not self.reader.live:
                    raise
                log.warning("camera unavailable (%s); retrying in %.1f s", exc, wait_s)
                self.stats.reconnects += 1
                self._halt.wait(wait_s)
                wait_s = min(wait_s * 2.0, self.reconnect_max_s)
        return False

    def run(self) -> None:
        try:
            self._run()
        except Exception as exc:
            log.exception("capture thread failed")
            self.stats.failure = f"{type(exc).__name__}: {exc}"
        finally:
            self.stats.ended = True
            self.reader.close()
            self.mailbox.close()

    def _run(self) -> None:
        if not self._open_with_backoff():
            return
        consecutive_bad = 0
        reopen_wait_s = self.reconnect_initial_s  # between reopens of a camera giving bad frames
        captured_at_open = self.stats.captured
        next_t = self.clock.now_s()
        last_good_s = next_t  # a frozen camera is reopened on time, not only on a count of reads
        while not self._halt.is_set():
            if self.lockstep:
                # before the read, so that a frame is stamped when it is taken, not a tracker
                # period earlier (a replay's latencies had counted one more period)
                while not self.mailbox.wait_empty(0.1):
                    if self._halt.is_set():
                        return
            try:
                raw = self.reader.read()
            except EOFError:
                if not self.loop:
                    log.info("frame source ended after %d frames", self.stats.captured)
                    return
                if self.stats.captured == captured_at_open:
                    # a looped file or folder of unreadable frames was reread for ever, a core busy
                    raise OSError("the looped frame source has no usable frame") from None
                self.reader.close()
                self.reader.open()
                captured_at_open = self.stats.captured
                continue
            t_read_s = self.clock.now_s()
            image = raw.image
            if image is None or not valid_image(image):
                self.stats.bad += 1
                consecutive_bad += 1
                # a frozen camera's reads each time out (V4L2: after 10 s): 30 of them took 5 min
                frozen = t_read_s - last_good_s >= FROZEN_CAMERA_S
                if self.reader.live and (consecutive_bad >= 30 or frozen):
                    # backed off like a failed open: a camera that opens and gives only unusable
                    # frames was reopened thousands of times a second (a log line each)
                    log.warning("camera returns no usable frames; reopening in %.1f s", reopen_wait_s)
                    self.reader.close()
                    self.stats.reconnects += 1
                    consecutive_bad = 0
                    self._halt.wait(reopen_wait_s)
                    reopen_wait_s = min(reopen_wait_s * 2.0, self.reconnect_max_s)
                    if not self._open_with_backoff():
                        return
                    last_good_s = self.clock.now_s()
                continue
            last_good_s = t_read_s
            consecutive_bad = 0
            reopen_wait_s = self.reconnect_initial_s
            t_capture_s = t_read_s
            if raw.exposure_t_s is not None and math.isfinite(raw.exposure_t_s):
                t_capture_s = min(raw.exposure_t_s, t_read_s)  # never exposed after it was read
            frame = Frame(
                image_rgb=image,
                t_capture_s=t_capture_s,
                index=self.stats.captured,
                truth_box=raw.truth_box,
                t_read_s=t_read_s,
            )
            self.stats.captured += 1
            self.mailbox.put(frame)
            if self.period_s > 0:
                next_t += self.period_s
                self.clock.sleep(next_t - self.clock.now_s())
