"""Build a running daemon from a validated Config: frame source, tracker, controller, link, outputs."""

from __future__ import annotations

import ipaddress
import logging
import math
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from companion.camera_component import CameraComponent, OwnComponentResponder
from companion.clock import Clock, MonotonicClock
from companion.config import Config, udp_bind
from companion.daemon import Daemon, StreamerConfig
from companion.endpoint import OperatorEndpoint
from companion.frames import CaptureThread, Frame, FrameReader, Mailbox, make_reader
from companion.link.base import Link
from companion.link.mavsdk_link import MavsdkLink
from companion.link.pymavlink_link import PymavlinkLink, refuse_port_in_use
from companion.logs import JsonlLog, RunBudget, VideoLog, new_run_dir, release_run_dir
from companion.operator import OperatorContext
from companion.security import (
    SIGNING_STATE_FILE,
    CommandPolicy,
    SecurityError,
    SigningSetup,
    signing_from_config,
)
from companion.tlog import TlogWriter
from companion.trackers import FrameTracker, NetworkTracker, OracleTracker
from control import ControlConfig, FollowController
from tracker.types import Box

log = logging.getLogger(__name__)

LogT = TypeVar("LogT")


def control_config(cfg: Config, width_px: int, height_px: int) -> ControlConfig:
    """The ``control:`` section, with the camera section's geometry as defaults."""
    camera = {
        "hfov_deg": cfg.camera.hfov_deg,
        "mount_pitch_deg": cfg.camera.mount_pitch_deg,
        "width_px": width_px,
        "height_px": height_px,
    }
    return ControlConfig.from_dict(cfg.control, camera=camera)


def make_tracker(cfg: Config) -> FrameTracker:
    t = cfg.tracker
    if t.kind == "oracle":
        return OracleTracker(t.oracle_noise_px, t.oracle_dropout, t.oracle_seed)
    return NetworkTracker(t.weights, t.preset, t.backend, t.threads)


def make_link(
    cfg: Config, clock: Clock, tlog: TlogWriter | None, signing: SigningSetup | None = None
) -> Link:
    m = cfg.mavlink
    if m.backend == "mavsdk":
        if signing is not None:
            raise SecurityError("security.signing_key_file: signing needs mavlink.backend pymavlink")
        return MavsdkLink(
            m.url,
            baud=m.baud,
            sysid=m.sysid,
            compid=m.compid,
            autopilot=m.autopilot,
            wait_heartbeat_s=m.wait_heartbeat_s,
            clock=clock,
        )
    return PymavlinkLink(
        m.url,
        baud=m.baud,
        sysid=m.sysid,
        compid=m.compid,
        autopilot=m.autopilot,
        wait_heartbeat_s=m.wait_heartbeat_s,
        clock=clock,
        tlog=tlog,
        signing=signing,
    )


def _open_log(kind: Callable[..., LogT], path: Path, wanted: bool, **kwargs: Any) -> LogT | None:
    """A log file opened at ``path``, or None when it is off or cannot be opened (logged: a full
    disk must not stop the start)."""
    if not wanted:
        return None
    try:
        return kind(path, **kwargs)
    except OSError as exc:
        log.error("NO %s for this run: %s", path.name, exc)
        return None


@dataclass
class Running:
    """A built daemon and what must be closed after it ran."""

    daemon: Daemon
    capture: CaptureThread
    link: Link
    camera: CameraComponent | None
    tracker: FrameTracker
    out_dir: Path
    stack: ExitStack
    extras: dict[str, Any] = field(default_factory=dict)
    source_ended = False  # the frame source ended by itself, before the daemon stopped

    def run(self) -> int:
        with self.stack:
            self.capture.start()
            code = self.daemon.run()
            self.source_ended = self.capture.stats.ended  # before the stack stops the capture
            return code

    def unexpected_end(self) -> str:
        """Why the run ended although nobody stopped it and its source had not simply run out
        ('' if it had): a camera that failed, or a live camera that stopped delivering frames."""
        if not self.source_ended:
            return ""
        if self.capture.stats.failure:
            return f"the camera failed ({self.capture.stats.failure})"
        if self.capture.reader.live:
            return "the live camera stopped delivering frames"
        return ""


def listening_host(url: str) -> str | None:
    """The address a listening URL (``udpin:``, ``udp:`` as pymavlink reads it, ``tcpin:``, or
    MAVSDK's ``udpin://`` / ``udp://``) listens on, else None."""
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in ("udpin", "udp", "tcpin"):
        return None
    host = rest.removeprefix("//").rpartition(":")[0]
    return host.strip("[]") or "0.0.0.0"


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: whatever it resolves to may be reachable


def _warn_of_open_listeners(url: str, operator_url: str, request_mode: bool) -> None:
    """Without signing, any host that reaches a listening port can select and stop targets (as GCS
    255, which every ground station uses): say so at every start where a port listens beyond
    this computer."""
    for name, value in (("mavlink.url", url), ("mavlink.operator_url", operator_url)):
        host = listening_host(value)
        if host is None or is_loopback(host):
            continue
        log.warning(
            "%s %s listens on %s with signing off: any host that can reach it can select and stop "
            "targets%s. Behind a mavlink-router on this computer listen on 127.0.0.1; otherwise set "
            "security.signing_key_file (RELIABILITY.md, 'Who may command the drone')",
            name,
            value,
            host,
            " and, with mavlink.request_mode, switch the vehicle to GUIDED/OFFBOARD" if request_mode else "",
        )


def build(
    cfg: Config,
    *,
    reader: FrameReader | None = None,
    clock: Clock | None = None,
    auto_select: Callable[[Frame], Box | None] | None = None,
    on_step: Callable[[dict[str, Any]], None] | None = None,
    image_size: tuple[int, int] | None = None,
    tracker: FrameTracker | None = None,
    new_run: bool = False,
) -> Running:
    """Wire the parts; the link is connected (waits for the vehicle) before this returns.

    ``new_run``: log into a new run folder under ``output.dir`` (``companion.logs.new_run_dir``: never
    over an earlier run's logs, the oldest beyond ``output.keep_runs`` deleted); otherwise into
    ``output.dir`` itself, replacing its logs (the simulator, tests).
    """
    clock = clock or MonotonicClock()
    # a start that fails half-way closes what it opened (the run folder's lock, link, files)
    with ExitStack() as stack:
        width_px, height_px = image_size or (cfg.camera.width_px or 1280, cfg.camera.height_px or 720)
        ctrl_cfg = control_config(cfg, width_px, height_px)  # validate before touching any device
        # a bad key file stops the start, before any device; the service keeps its replay state
        # beside its run folders, so a command captured before a restart stays refused after it
        state_file = Path(cfg.output.dir) / SIGNING_STATE_FILE if new_run else None
        signing = signing_from_config(cfg.security, state_file)
        if signing is not None:
            stack.callback(signing.close)
        tracker = tracker or make_tracker(cfg)
        reader = reader or make_reader(cfg.camera.source, cfg.camera.width_px, cfg.camera.height_px)
        # a second daemon on the same ports fails here too, before the run folder: it had pruned an
        # old flight's logs and moved `latest` to its own empty folder before the link refused it
        operator_url = cfg.mavlink.operator_url if cfg.mavlink.camera else ""  # opened only then
        for url in (cfg.mavlink.url, operator_url):
            bind = udp_bind(url)
            if bind is not None:
                refuse_port_in_use(f"{bind[0]}:{bind[1]}")
        # the run folder only once the config, key and model are good: a start that fails on them
        # leaves no empty folder behind (and so deletes no old run to make room for one)
        logs = True
        try:
            if new_run:
                keep_bytes = int(cfg.output.keep_mb * 1e6) if cfg.output.keep_mb > 0 else None
                out_dir = new_run_dir(cfg.output.dir, cfg.output.keep_runs, keep_bytes)
                stack.callback(release_run_dir, out_dir)
                if keep_bytes is not None:  # the limit holds while this run grows, too
                    stack.callback(RunBudget(cfg.output.dir, out_dir, keep_bytes).start().close)
            else:
                out_dir = Path(cfg.output.dir)
                out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            # a full or read-only card (ext4 remounts read-only after errors): follow without logs
            # rather than not at all (a service restarting in vain)
            log.error("NO LOGS for this run: cannot create a run folder in %s: %s", cfg.output.dir, exc)
            out_dir, logs = Path(cfg.output.dir), False
        overwrite = not new_run
        tlog_path = out_dir / "telemetry.tlog"
        tlog = _open_log(TlogWriter, tlog_path, logs and cfg.output.tlog, overwrite=overwrite)
        if tlog is not None:
            stack.callback(tlog.close)
        mailbox = Mailbox()
        paced = not reader.live and cfg.camera.pace == "realtime"
        capture = CaptureThread(
            reader,
            mailbox,
            clock=clock,
            period_s=1.0 / cfg.camera.fps if paced else 0.0,
            lockstep=not reader.live and cfg.camera.pace == "lockstep",
            loop=cfg.camera.loop,
            reconnect_initial_s=cfg.camera.reconnect_initial_s,
            reconnect_max_s=cfg.camera.reconnect_max_s,
        )
        stack.callback(capture.finish, 2.0)
        link = make_link(cfg, clock, tlog, signing)
        link.start()
        stack.callback(link.close)
        jsonl = _open_log(JsonlLog, out_dir / "frames.jsonl", logs and cfg.output.jsonl, overwrite=overwrite)
        if jsonl is not None:
            stack.callback(jsonl.close)
        video = _open_log(VideoLog, out_dir / "annotated.avi", logs and cfg.output.video, fps=cfg.camera.fps)
        if video is not None:
            stack.callback(video.close)
        m = cfg.mavlink
        streamer = StreamerConfig(
            rate_hz=m.setpoint_rate_hz,
            setpoint_timeout_s=m.setpoint_timeout_s,
            heartbeat_timeout_s=m.heartbeat_timeout_s,
            px4_prestream_s=m.px4_prestream_s,
            stop_burst_s=m.stop_burst_s,
            request_mode=m.request_mode,
            max_horizontal_m_s=m.max_horizontal_m_s,
            max_vertical_m_s=m.max_vertical_m_s,
            max_yaw_rate_rad_s=math.radians(m.max_yaw_rate_deg_s),
            min_select_height_m=ctrl_cfg.follow.min_height_m,
        )

        daemon = Daemon(
            link=link,
            mailbox=mailbox,
            tracker=tracker,
            controller=FollowController(ctrl_cfg),
            clock=clock,
            streamer=streamer,
            out_dir=out_dir,
            frame_timeout_s=cfg.daemon.frame_timeout_s,
            duration_s=cfg.daemon.duration_s,
            jsonl=jsonl,
            video=video,
            auto_select=auto_select,
            on_step=on_step,
        )
        stack.callback(daemon.request_stop)
        camera = None
        if m.camera:
            ctx = OperatorContext(
                camera_compid=m.camera_compid,
                image_width_px=width_px,
                image_height_px=height_px,
                # the status stream goes out on the streamer's ticks: no faster rate can be kept
                min_interval_us=max(OperatorContext.min_interval_us, math.ceil(1e6 / m.setpoint_rate_hz)),
            )
            camera = CameraComponent(
                ctx,
                daemon.apply_action,
                daemon.tracking_status,
                sysid=m.sysid,
                hfov_deg=cfg.camera.hfov_deg,
                video_uri=m.video_uri,
                default_status_rate_hz=m.status_rate_hz,
                clock=clock,
                policy=CommandPolicy.from_config(cfg.security),
                frame_size=daemon.frame_size,
                take_notices=daemon.take_notices,
            )
            if isinstance(link, PymavlinkLink):
                link_sender = link.make_sender(m.camera_compid)
                camera.attach(link_sender, routed=True)
                # the link hands its handlers its own (compid 191) encoder: the camera answers as itself
                link.handlers.append(camera.handler_for(link_sender))
            if m.operator_url:
                endpoint = OperatorEndpoint(
                    m.operator_url, m.sysid, m.camera_compid, camera.on_message, tlog, signing=signing
                )
                camera.attach(endpoint.sender)
                endpoint.start()
                stack.callback(endpoint.close)
            daemon.tickers.append(camera.tick)
            camera.start()
            stack.callback(camera.close)
        if isinstance(link, PymavlinkLink):
            link.handlers.append(OwnComponentResponder(m.sysid, m.compid, clock).on_message)
        if camera is None and auto_select is None:
            log.warning(
                "mavlink.camera is false: no camera component and no operator endpoint, so no target "
                "can be selected (from a ground station or `companion track`): nothing will be followed"
            )
        if signing is None:
            _warn_of_open_listeners(m.url, m.operator_url, m.request_mode)
        log.info("tracker: %s; link: %s %s", tracker.name, m.backend, m.url)
        return Running(
            daemon=daemon,
            capture=capture,
            link=link,
            camera=camera,
            tracker=tracker,
            out_dir=out_dir,
            stack=stack.pop_all(),
        )
