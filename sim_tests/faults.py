"""Fault injection around the simulator session: a faulty camera, a faulty tracker, a jumping clock,
a full log disk, and a stepping driver that keeps simulated time moving while the camera is dead.

The daemon under test is the real one (``companion.sim.SimSession``: fake autopilot over loopback UDP,
stepped clock). Faults are injected only at its real interfaces: the frame reader, the tracker, the
clock, the log file and the fake autopilot's transport. Evidence is what the fake autopilot received.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from companion.daemon import DaemonState
from companion.frames import RawFrame
from companion.sim import Scene, SimCamera, SimOptions, SimSession
from sim_tests.fake_autopilot import ReceivedMessage, SteppedClock
from tracker.types import Box, TrackResult

SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"
MAX_SPEED = 8.0  # simulated seconds per wall second, at most


class CameraFault(enum.StrEnum):
    NONE = "none"
    UNPLUGGED = "unplugged"  # reads fail: no image at all
    FROZEN = "frozen"  # the same image again and again (a hung driver or encoder)
    BLACK = "black"  # an all-black image (lens cap, dead sensor)
    CORRUPT_JPEG = "corrupt_jpeg"  # the frame passes through JPEG with damaged bytes
    SLOW = "slow"  # only every ``slow_every``-th trigger delivers a frame (frame-rate drop)


class FaultyCamera(SimCamera):
    """The simulator camera with switchable faults; counts every read so a driver can wait on it."""

    def __init__(self, scene: Scene, autopilot: Any, clock: Any, stepped: bool, seed: int = 0) -> None:
        super().__init__(scene, autopilot, clock, stepped)
        self.fault = CameraFault.NONE
        self.slow_every = 8
        self.noise_std = 16.0  # grey levels of sensor noise on delivered frames
        self.crash = False  # the next read raises (a driver bug, not a failed read)
        self.reads = 0
        self.delivered = 0
        self._last: tuple[np.ndarray, Box | None] | None = None
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()

    def read(self) -> RawFrame:
        raw = super().read()
        if self.crash:
            raise RuntimeError("injected camera driver crash")
        image, truth = self._apply(raw.image, raw.truth_box)
        with self._lock:
            self.reads += 1
            if image is not None:
                self.delivered += 1
        return RawFrame(image, truth, raw.exposure_t_s if image is not None else None)

    def _apply(self, image: np.ndarray | None, truth: Box | None) -> tuple[np.ndarray | None, Box | None]:
        fault = self.fault
        if image is None or fault == CameraFault.UNPLUGGED:
            return None, None
        if fault == CameraFault.FROZEN and self._last is not None:
            return self._last[0].copy(), self._last[1]
        if fault == CameraFault.BLACK:
            return np.zeros_like(image), None  # nothing to see: a tracker finds no target
        if fault == CameraFault.CORRUPT_JPEG:
            return self._corrupt(image), None
        if fault == CameraFault.SLOW and self.reads % self.slow_every != 0:
            return None, None
        if self.noise_std > 0:  # a real sensor never repeats a frame exactly
            noise = self._rng.normal(0.0, self.noise_std, image.shape)
            image = np.clip(image + noise, 0, 255).astype(np.uint8)
        self._last = (image, truth)
        return image, truth

    def _corrupt(self, image: np.ndarray) -> np.ndarray | None:
        ok, buf = cv2.imencode(".jpg", image)
        assert ok
        data = bytearray(buf.tobytes())
        # damage the entropy-coded data (after the headers) and cut the end off
        start = min(len(data) - 1, 600)
        for i in self._rng.integers(start, len(data), size=max(8, len(data) // 50)):
            data[int(i)] = int(self._rng.integers(0, 256))
        data = data[: int(len(data) * 0.7)]
        decoded = cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_COLOR)
        return decoded if decoded is not None and decoded.shape == image.shape else None


class FaultyTracker:
    """Wraps the daemon's tracker; ``track`` raises while ``raising`` is set."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = f"faulty({inner.name})"
        self.raising = False
        self.raised = 0

    def initialize(self, frame: Any, box: Box) -> None:
        self.inner.initialize(frame, box)

    @property
    def selection_score(self) -> float | None:
        score: float | None = self.inner.selection_score
        return score

    def track(self, frame: Any) -> TrackResult:
        if self.raising:
            self.raised += 1
            raise RuntimeError("injected tracker failure")
        result: TrackResult = self.inner.track(frame)
        return result

    def reset(self) -> None:
        self.inner.reset()


class JumpingClock:
    """The daemon's view of a stepped clock, plus an offset a test can jump (NTP step, RTC reset)."""

    def __init__(self, base: SteppedClock) -> None:
        self.base = base
        self.offset_s = 0.0

    def now_s(self) -> float:
        return self.base.now_s() + self.offset_s

    def sleep(self, duration_s: float) -> None:
        self.base.sleep(duration_s)

    def jump(self, delta_s: float) -> None:
        self.offset_s += delta_s


class DiskFull:
    """Makes a log's file object raise ENOSPC on write (``companion.logs.JsonlLog``, ``TlogWriter``)."""

    class _Full:
        def __init__(self, inner: Any) -> None:
            self.inner = inner
            self.closed = False

        def write(self, _data: Any) -> int:
            raise OSError(28, "No space left on device")

        def flush(self) -> None:
            raise OSError(28, "No space left on device")

        def close(self) -> None:
            self.closed = True
            self.inner.close()

    @classmethod
    def apply(cls, log_object: Any) -> None:
        log_object._f = cls._Full(log_object._f)


class FaultSession(SimSession):
    """A ``SimSession`` whose camera can fail, driven by :meth:`tick` (which works without frames)."""

    camera: FaultyCamera

    def __init__(
        self,
        scene: Scene,
        opts: SimOptions,
        *,
        jumping_clock: bool = False,
        on_step: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        super().__init__(scene, opts, on_step=on_step)
        self.stepped_clock: SteppedClock = self.clock
        self.camera = FaultyCamera(scene, self.autopilot, self.clock, opts.stepped)
        self.jumping: JumpingClock | None = None
        self._streamer_at_jump: float | None = None
        if jumping_clock:
            self.jumping = JumpingClock(self.stepped_clock)
            self.clock = self.jumping  # the daemon's clock; the vehicle keeps the stepped one

    def jump_clock(self, delta_s: float) -> None:
        """Step the daemon's clock by ``delta_s`` (the vehicle's time runs on)."""
        assert self.jumping is not None, "FaultSession(jumping_clock=True) needed"
        self._streamer_at_jump = self.daemon.last_stream_tick_s
        self.jumping.jump(delta_s)

    @property
    def sim_time_s(self) -> float:
        """The vehicle's (stepped) time: what the autopilot's records are stamped with."""
        return self.stepped_clock.now_s()

    def tick(self, sim_s: float) -> None:
        """Advance ``sim_s`` in frame periods, releasing one camera read per period, and wait until the
        daemon took the frame (if any) and its streamer ticked, so results do not depend on load."""
        daemon = self.daemon
        for _ in range(max(1, round(sim_s / self.frame_period_s))):
            wall0 = time.monotonic()
            self.autopilot.advance(self.frame_period_s)
            reads, frames = self.camera.reads, daemon.frames_processed
            delivered = self.camera.delivered
            self.camera.trigger()
            target_s = self.clock.now_s()
            deadline = time.monotonic() + 10.0
            while True:
                if self._thread is not None and not self._thread.is_alive():
                    return  # the daemon exited; the caller checks how
                capture_ended = self.running is not None and self.running.capture.stats.ended
                read_done = self.camera.reads > reads or capture_ended
                got_frame = self.camera.delivered > delivered
                frame_done = not got_frame or daemon.frames_processed > frames
                stopped = daemon.state == DaemonState.STOPPED  # shutting down: only time must move
                streamed = stopped or daemon.last_stream_tick_s >= target_s - daemon.cfg_period_s
                if self._streamer_at_jump is not None:
                    # its last tick is on the old time scale: wait only for it to tick again
                    streamed = daemon.last_stream_tick_s != self._streamer_at_jump
                    if streamed:
                        self._streamer_at_jump = None
                    elif self.camera.reads > reads:
                        break
                if read_done and frame_done and streamed:
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError(
                        "daemon did not keep up with the simulated clock within 10 s: "
                        f"read {read_done}, frame {frame_done}, streamed {streamed} "
                        f"(streamer at {daemon.last_stream_tick_s:.2f}, target {target_s:.2f})"
                    )
                time.sleep(0.0005)
            # let this step's setpoints reach the autopilot, and the link's receive thread keep up
            # with the vehicle's telemetry (it is not in the lock-step): at most MAX_SPEED x real time
            time.sleep(max(0.001, self.frame_period_s / MAX_SPEED - (time.monotonic() - wall0)))

    def __enter__(self) -> FaultSession:
        super().__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        super().__exit__(*exc)
        self.stepped_clock.close()

    @property
    def daemon_alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()


@dataclass(frozen=True)
class SetpointOnWire:
    time_s: float
    vx_m_s: float
    vy_m_s: float
    vz_m_s: float
    yaw_rate_rad_s: float

    @property
    def is_zero(self) -> bool:
        return (self.vx_m_s, self.vy_m_s, self.vz_m_s, self.yaw_rate_rad_s) == (0.0, 0.0, 0.0, 0.0)

    @property
    def finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.vx_m_s, self.vy_m_s, self.vz_m_s, self.yaw_rate_rad_s))


def setpoints_received(ap: Any, since_s: float = -math.inf, compid: int = 191) -> list[SetpointOnWire]:
    """The velocity setpoints the fake autopilot received from the daemon, in arrival order."""
    out = []
    for m in ap.received_of(SETPOINT):
        if m.time_s < since_s or m.src_component != compid:
            continue
        f = m.fields
        out.append(SetpointOnWire(m.time_s, f["vx"], f["vy"], f["vz"], f["yaw_rate"]))
    return out


def first_zero_after(setpoints: list[SetpointOnWire], t_s: float) -> float | None:
    """Time of the first zero setpoint at or after ``t_s`` after which no non-zero one follows."""
    later = [s for s in setpoints if s.time_s >= t_s]
    for i, s in enumerate(later):
        if s.is_zero and all(x.is_zero for x in later[i:]):
            return s.time_s
    return None


def nonzero_between(setpoints: list[SetpointOnWire], t0_s: float, t1_s: float) -> list[SetpointOnWire]:
    return [s for s in setpoints if t0_s <= s.time_s < t1_s and not s.is_zero]


def received_messages(ap: Any, msg_type: str) -> list[ReceivedMessage]:
    return list(ap.received_of(msg_type))
