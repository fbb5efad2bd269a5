"""A live camera on a simulated vehicle: renders the world from the vehicle's pose at the camera rate.

:class:`VehicleCamera` is a ``companion.frames.FrameReader`` (``open``, ``read`` -> ``RawFrame``
with the truth box and the exposure time, ``close``, ``live``), so a capture thread and the daemon
can take their frames from it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

from companion.frames import RawFrame
from sim_tests.world.camera import CameraRig, DronePose
from sim_tests.world.render import RenderedFrame, World


class _Clock(Protocol):
    def now_s(self) -> float: ...

    def sleep(self, duration_s: float) -> None: ...


class VehicleCamera:
    """Frames of ``world`` as seen from ``vehicle()`` (anything with NED position and Euler angles).

    ``read`` waits on ``clock`` until the next frame is due (``fps``), so with a stepped clock it
    returns only as the simulation advances. World time is ``clock.now_s() - start_s`` (start_s
    defaults to the clock at :meth:`open`). ``latency_s`` > 0 makes each image show the world and the
    vehicle pose that much earlier than the moment ``read`` returns (a camera pipeline's delay; the
    pose is the newest sample at least that old, sampled once per frame). ``last`` keeps the newest
    :class:`RenderedFrame`; rendering is not thread-safe, so one camera per thread.
    """

    live = True

    def __init__(
        self,
        world: World,
        rig: CameraRig,
        vehicle: Callable[[], Any],
        clock: _Clock,
        fps: float = 30.0,
        start_s: float | None = None,
        latency_s: float = 0.0,
    ) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        if not latency_s >= 0:
            raise ValueError(f"latency must be >= 0, got {latency_s}")
        self.latency_s = latency_s
        self._history: deque[tuple[float, DronePose]] = deque()  # pruned by age in render_now
        self.world = world
        self.rig = rig
        self.vehicle = vehicle
        self.clock = clock
        self.period_s = 1.0 / fps
        self.start_s = start_s
        self.last: RenderedFrame | None = None
        self.frames = 0
        self._next_s: float | None = None

    @classmethod
    def on_autopilot(cls, autopilot: Any, world: World, rig: CameraRig, fps: float = 30.0) -> VehicleCamera:
        """Camera on a ``FakeAutopilot``'s vehicle, on its clock."""
        return cls(world, rig, lambda: autopilot.vehicle, autopilot.clock, fps)

    def open(self) -> None:
        now = self.clock.now_s()
        if self.start_s is None:
            self.start_s = now
        self._next_s = now

    def render_now(self) -> RenderedFrame:
        """Render at the current clock time (minus the latency) without waiting."""
        if self.start_s is None:
            self.open()
        now = self.clock.now_s()
        self._history.append((now, DronePose.from_vehicle(self.vehicle())))
        # kept by age, not by count: renders faster than fps (render_now, a read catching up) had
        # pushed the sample latency_s old out, and frames showed a shorter delay than asked
        while len(self._history) > 1 and self._history[1][0] <= now - self.latency_s + 1e-9:
            self._history.popleft()
        t, pose = self._history[0]  # oldest kept sample when none is old enough yet
        for sample_t, sample in reversed(self._history):
            if sample_t <= now - self.latency_s + 1e-9:
                t, pose = sample_t, sample
                break
        frame = self.world.render(t - float(self.start_s or 0.0), pose, self.rig)
        self.last = frame
        self.frames += 1
        return frame

    def read(self) -> RawFrame:
        if self._next_s is None:
            self.open()
        assert self._next_s is not None
        wait = self._next_s - self.clock.now_s()
        if wait > 0:
            self.clock.sleep(wait)
        now = self.clock.now_s()
        # Keep the cadence; if rendering fell behind, drop the missed frames instead of bursting.
        self._next_s = max(self._next_s + self.period_s, now + self.period_s / 2)
        frame = self.render_now()
        # stamped with the moment shown (latency_s before now), on the clock the reader waits on
        exposure_t_s = frame.t_s + float(self.start_s or 0.0)
        return RawFrame(frame.image_rgb, frame.truth.box, exposure_t_s=exposure_t_s)

    def close(self) -> None:
        self._next_s = None
