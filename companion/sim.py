"""The daemon against the simulator: fake autopilot + a rendered scene + the real daemon, closed loop.

Everything the daemon sees still comes through its real interfaces: frames through a frame reader,
the vehicle through MAVLink over loopback UDP. The scene reads the fake autopilot's true pose only to
render what the camera would see. Two clocks:

* stepped (tests): simulated time moves only in :meth:`SimSession.step`, which then waits for the
  daemon to process the frame and for the streamer to tick, so results do not depend on machine load;
* real time (demo, ``companion run``): everything runs freely on a (optionally sped-up) clock.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from companion.app import Running, build, make_tracker
from companion.config import Config, load_config
from companion.frames import Frame, RawFrame
from companion.operator import Action, ActionKind, NormBox
from companion.trackers import FrameTracker
from sim_tests.fake_autopilot import (
    FakeAutopilot,
    Personality,
    RealTimeClock,
    SteppedClock,
    VehicleParams,
    VehicleSnapshot,
)
from tracker.types import Box

log = logging.getLogger(__name__)


class Scene(Protocol):
    """What the simulated camera sees: an RGB image and the target's true box (None = not visible).

    ``hfov_deg`` and ``mount_pitch_deg`` describe the simulated camera; the daemon is configured with
    the same values, as a calibrated camera would be. ``image_size`` is (width, height) in pixels.
    """

    hfov_deg: float
    mount_pitch_deg: float
    image_size: tuple[int, int]

    def render(self, t_s: float, vehicle: VehicleSnapshot) -> tuple[np.ndarray, Box | None]: ...


class SimCamera:
    """A frame reader that renders ``scene`` from the fake autopilot's vehicle at the clock's time.

    ``stepped``: each :meth:`trigger` releases one frame (the capture thread runs in lockstep).
    ``latency_frames``: 0 = each frame carries its exposure time (the pose it was rendered from);
    N > 0 = a camera pipeline N frames deep, as a real camera's: a read returns the frame rendered
    N reads before, with no exposure time, so the daemon stamps it on arrival and subtracts its
    configured ``capture_latency_s`` (the real-camera path).
    """

    live = False

    def __init__(
        self, scene: Scene, autopilot: FakeAutopilot, clock: Any, stepped: bool, latency_frames: int = 0
    ) -> None:
        if latency_frames < 0:
            raise ValueError(f"latency_frames must be >= 0, got {latency_frames}")
        self.scene = scene
        self.autopilot = autopilot
        self.clock = clock
        self.stepped = stepped
        self.latency_frames = latency_frames
        self._pipeline: deque[RawFrame] = deque()
        self._triggers: queue.Queue[bool] = queue.Queue()
        self.blank = False  # camera fault injection: deliver empty frames

    def open(self) -> None:
        pass

    def trigger(self) -> None:
        self._triggers.put(True)

    def end(self) -> None:
        self._triggers.put(False)

    def read(self) -> RawFrame:
        if self.stepped:
            while True:
                try:
                    if not self._triggers.get(timeout=0.5):
                        raise EOFError("simulation ended")
                    break
                except queue.Empty:
                    continue
        if self.blank:
            return RawFrame(None)
        vehicle = self.autopilot.vehicle
        # exposure = the pose's time: rendering takes a while, as a real camera's readout does
        image, truth = self.scene.render(vehicle.t_s, vehicle)
        if not self.latency_frames:
            return RawFrame(image, truth, vehicle.t_s)
        frame = RawFrame(image, truth)  # no exposure time: a camera that only says when it arrived
        while len(self._pipeline) < self.latency_frames:  # a camera starting up: its first picture
            self._pipeline.append(frame)
        self._pipeline.append(frame)
        return self._pipeline.popleft()

    def close(self) -> None:
        pass


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class SimOptions:
    personality: str | Personality = "arducopter"  # a name, or one built e.g. with ``with_signing``
    tracker: str = "oracle"
    stepped: bool = True
    speed: float = 1.0  # real-time clock only
    fps: float = 25.0
    takeoff_m: float = 8.0
    out_dir: Path = Path("runs/sim")
    video: bool = False
    operator_url: str = ""  # serve the CLI endpoint here ('' = none)
    records_limit: int = 0  # keep only the newest records in memory (0 = all)
    vehicle_params: VehicleParams | None = None  # airframe response (None = the fake's default)
    camera_latency_frames: int = 0  # a camera pipeline this many frames deep (see SimCamera)
    autopilot_record_limit: int = 200_000  # messages the fake autopilot keeps for assertions
    overrides: list[str] = field(default_factory=list)
    auto_select: bool = True


def sim_config(opts: SimOptions, scene: Scene, port: int, base: Config | None = None) -> Config:
    cfg = base if base is not None else load_config(None, opts.overrides)
    control = dict(cfg.control)
    # The simulated camera is the whole camera model: a pinhole at the scene's field of view, centred,
    # undistorted, pitched on a fixed mount. Frames carry their exposure time (the rendered pose's),
    # or arrive latency_frames late.
    control["camera"] = {"capture_latency_s": opts.camera_latency_frames / opts.fps}
    return dataclasses.replace(
        cfg,
        control=control,
        camera=dataclasses.replace(
            cfg.camera,
            fps=opts.fps,
            pace="lockstep" if opts.stepped else "realtime",
            hfov_deg=scene.hfov_deg,
            mount_pitch_deg=scene.mount_pitch_deg,
        ),
        tracker=dataclasses.replace(cfg.tracker, kind=opts.tracker),
        mavlink=dataclasses.replace(
            cfg.mavlink, url=f"udpout:127.0.0.1:{port}", operator_url=opts.operator_url, wait_heartbeat_s=10.0
        ),
        output=dataclasses.replace(cfg.output, dir=str(opts.out_dir), video=opts.video),
    )


def _warn_replaced_camera(base: Config, scene: Scene) -> None:
    """Say so when the scene's camera replaces the configured one (the daemon must see the camera
    it is shown; a user who set ``camera.hfov_deg`` or calibrated intrinsics under
    ``control.camera`` expects to be told they have no effect here)."""
    for name, configured, simulated in (
        ("hfov_deg", base.camera.hfov_deg, scene.hfov_deg),
        ("mount_pitch_deg", base.camera.mount_pitch_deg, scene.mount_pitch_deg),
    ):
        if not math.isclose(configured, simulated, abs_tol=1e-6):
            log.warning(
                "simulator: camera.%s %g replaced by the simulated camera's %g", name, configured, simulated
            )
    replaced = sorted(set(dict(base.control.get("camera") or {})) - {"capture_latency_s"})
    if replaced:
        log.warning(
            "simulator: control.camera.%s ignored: the simulated camera (%.4g deg wide, pitched %.4g deg, "
            "centred, undistorted) is the camera model",
            ", ".join(replaced),
            scene.hfov_deg,
            scene.mount_pitch_deg,
        )


class SimSession:
    """Fake autopilot + scene + daemon; use as a context manager."""

    def __init__(
        self,
        scene: Scene,
        opts: SimOptions,
        base: Config | None = None,
        on_step: Callable[[dict[str, Any]], None] | None = None,
        tracker: FrameTracker | None = None,
    ) -> None:
        self.scene = scene
        self.opts = opts
        if base is not None:
            _warn_replaced_camera(base, scene)
        # the tracker is built before the simulated clock starts: loading a network takes seconds
        planned = sim_config(opts, scene, 0, base)
        self.tracker = tracker or make_tracker(planned)
        self.clock: Any = SteppedClock() if opts.stepped else RealTimeClock(opts.speed)
        self.autopilot = FakeAutopilot(
            opts.personality,
            clock=self.clock,
            sysid=planned.mavlink.sysid,  # the vehicle the daemon is configured for
            vehicle_params=opts.vehicle_params,
            record_limit=opts.autopilot_record_limit,
        )
        self.camera = SimCamera(scene, self.autopilot, self.clock, opts.stepped, opts.camera_latency_frames)
        self.records: deque[dict[str, Any]] = deque(maxlen=opts.records_limit or None)
        self._user_on_step = on_step
        self._base = base
        self.running: Running | None = None
        self._thread: threading.Thread | None = None
        self.exit_code: int | None = None
        self.frame_period_s = 1.0 / opts.fps

    @property
    def daemon(self):  # type: ignore[no-untyped-def]
        assert self.running is not None
        return self.running.daemon

    def _on_step(self, record: dict[str, Any]) -> None:
        self.records.append(record)
        if self._user_on_step is not None:
            self._user_on_step(record)

    def __enter__(self) -> SimSession:
        ap = self.autopilot.start()
        if not (ap.arm() and ap.takeoff(self.opts.takeoff_m, teleport=True)):
            events = ap.events[-3:]
            self._stop_simulation()
            raise RuntimeError(f"fake autopilot refused arm/takeoff: {events}")
        cfg = sim_config(self.opts, self.scene, ap.port, self._base)
        self.config = cfg

        def first_truth(frame: Frame) -> Box | None:
            return frame.truth_box

        result: dict[str, Any] = {}

        def connect() -> None:
            try:
                result["running"] = build(
                    cfg,
                    reader=self.camera,
                    clock=self.clock,
                    on_step=self._on_step,
                    auto_select=first_truth if self.opts.auto_select else None,
                    image_size=self.scene.image_size,
                    tracker=self.tracker,
                )
            except Exception as exc:
                result["error"] = exc

        # the link waits for a heartbeat, which a stepped autopilot only sends while time advances
        t = threading.Thread(target=connect, daemon=True)
        t.start()
        while t.is_alive():
            if self.opts.stepped:
                ap.advance(0.1)
            t.join(0.01)
        if "error" in result:
            self._stop_simulation()
            raise result["error"]
        self.running = result["running"]
        self._thread = threading.Thread(target=self._run, name="daemon-main", daemon=True)
        self._thread.start()
        return self

    @property
    def daemon_alive(self) -> bool:
        """The daemon's thread is running (it may die of an exception and set no exit code)."""
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        assert self.running is not None
        self.exit_code = self.running.run()

    def step(self, n_frames: int = 1) -> None:
        """Stepped clock: advance one frame period per frame, then wait for the daemon to catch up."""
        daemon = self.daemon
        for _ in range(n_frames):
            self.autopilot.advance(self.frame_period_s)
            done = daemon.frames_processed
            self.camera.trigger()
            target_s = self.clock.now_s()
            deadline = time.monotonic() + 10.0
            while (
                daemon.frames_processed <= done or daemon.last_stream_tick_s < target_s - daemon.cfg_period_s
            ):
                if time.monotonic() > deadline:
                    raise TimeoutError("daemon did not process the simulated frame within 10 s")
                if self._thread is not None and not self._thread.is_alive():
                    raise RuntimeError(f"daemon exited (code {self.exit_code})")
                time.sleep(0.0005)
            time.sleep(0.001)  # let the setpoints sent during this step reach the autopilot

    def run_for(self, sim_s: float) -> None:
        if self.opts.stepped:
            self.step(max(1, round(sim_s / self.frame_period_s)))
        else:
            end = self.clock.now_s() + sim_s
            while self.clock.now_s() < end:
                if self._thread is not None and not self._thread.is_alive():
                    break
                time.sleep(0.05)

    def select(self, box: Box, width_px: int, height_px: int) -> int:
        norm = NormBox(
            box.x / width_px, box.y / height_px, (box.x + box.w) / width_px, (box.y + box.h) / height_px
        )
        return self.daemon.apply_action(Action(ActionKind.SELECT, box=norm, tracking_mode=2))[0]

    def __exit__(self, *exc: object) -> None:
        if self.running is not None:
            self.daemon.request_stop()
            if self.opts.stepped:
                self.camera.end()
                # the shutdown zero burst sleeps on the clock: keep time moving until the daemon is done
                deadline = time.monotonic() + 10.0
                while self._thread is not None and self._thread.is_alive() and time.monotonic() < deadline:
                    self.autopilot.advance(self.frame_period_s)
                    self._thread.join(0.005)
            elif self._thread is not None:
                self._thread.join(10.0)
        self._stop_simulation()

    def _stop_simulation(self) -> None:
        self.autopilot.stop()
        if isinstance(self.clock, SteppedClock):
            self.clock.close()
