"""Daemon configuration: typed sections, YAML loading, ``key=value`` overrides and validation.

Every option carries its documentation, type and allowed values in the field metadata, so a bad value
fails at start with a message that names the field and what it accepts.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from companion.security import (
    SecurityConfig,
    SecurityError,
    describe_security_options,
    security_config_from_dict,
)
from tracker.config_schema import apply_overrides as apply_dotted_overrides
from tracker.config_schema import load_yaml

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "configs" / "default.yaml"


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


def _opt(
    default: Any,
    doc: str,
    *,
    choices: tuple[Any, ...] | None = None,
    lo: float | None = None,
    hi: float | None = None,
    why: str = "",
    path: bool = False,
    required: bool = False,
) -> Any:
    """An option; ``why`` explains a non-obvious range in its error message; ``path``: a leading
    ``~`` is the user's home, as in a shell; ``required``: a string that must not be empty."""
    meta = {
        "doc": doc,
        "choices": choices,
        "lo": lo,
        "hi": hi,
        "why": why,
        "path": path,
        "required": required,
    }
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class CameraConfig:
    source: str = _opt(
        "sim",
        "frames: 'sim' (simulated world), a camera index ('0'), a device path "
        "(/dev/video0), a video file, an RTSP/HTTP URL, a GStreamer pipeline "
        "('gst:...'), or an image folder",
        path=True,
        required=True,
    )
    width_px: int = _opt(1280, "requested capture width in pixels (0 = the source's own)", lo=0, hi=8192)
    height_px: int = _opt(720, "requested capture height in pixels (0 = the source's own)", lo=0, hi=8192)
    fps: float = _opt(
        30.0, "frame rate for image folders, files paced in real time, and the simulator", lo=0.1, hi=240.0
    )
    pace: str = _opt(
        "realtime",
        "files/folders: 'realtime' plays at fps and drops what the tracker "
        "misses; 'lockstep' hands every frame to the tracker (replays, tests)",
        choices=("realtime", "lockstep"),
    )
    loop: bool = _opt(False, "restart a file or folder at its end instead of ending the run")
    hfov_deg: float = _opt(
        90.0, "horizontal field of view of the (undistorted) image in degrees", lo=1.0, hi=170.0
    )
    mount_pitch_deg: float = _opt(
        -35.0, "camera pitch on its mount, degrees (negative = looking down)", lo=-90.0, hi=30.0
    )
    reconnect_initial_s: float = _opt(
        0.5, "first wait before reopening a camera that went away", lo=0.01, hi=60.0
    )
    reconnect_max_s: float = _opt(
        8.0, "longest wait between reopen attempts (the backoff doubles up to this)", lo=0.01, hi=600.0
    )


@dataclass(frozen=True)
class TrackerConfig:
    kind: str = _opt(
        "tsiamtpn",
        "'tsiamtpn' (the network) or 'oracle' (test/sim only: reads the simulated world's ground-truth box)",
        choices=("tsiamtpn", "oracle"),
    )
    weights: str = _opt("default", "'default' (the shipped weights) or a .safetensors path", path=True)
    preset: str = _opt("follow", "tracker preset name (configs/tracker/*.yaml) or a YAML path", path=True)
    backend: str = _opt(
        "auto", "inference backend", choices=("auto", "torch", "torch-bf16", "onnx", "onnx-int8", "pixel")
    )
    threads: int = _opt(
        2,
        "inference threads (on the 2-core dev machines the `follow` preset's capture-to-setpoint "
        "p95 was 47 ms (median of 7 runs) with 2, 69 ms with 1; BENCHMARKS.md)",
        lo=1,
        hi=64,
    )
    oracle_noise_px: float = _opt(
        0.0, "oracle only: Gaussian noise (std, pixels) on box corners", lo=0.0, hi=200.0
    )
    oracle_dropout: float = _opt(
        0.0, "oracle only: probability that a visible target is reported lost", lo=0.0, hi=1.0
    )
    oracle_seed: int = _opt(0, "oracle only: random seed for noise and dropout", lo=0, hi=2**31 - 1)


@dataclass(frozen=True)
class MavlinkConfig:
    backend: str = _opt("pymavlink", "link implementation", choices=("pymavlink", "mavsdk"))
    url: str = _opt(
        "sim",  # as configs/default.yaml; 'sim' only together with camera.source 'sim' (uses_simulator)
        "vehicle connection: 'sim' (the simulator's fake autopilot, with camera.source 'sim'), "
        "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, or a serial device (/dev/ttyAMA0); "
        "the mavsdk backend also takes its own udpin:// style URLs",
    )
    baud: int = _opt(921600, "serial baud rate", lo=1200, hi=12_000_000)
    sysid: int = _opt(1, "our system id (the vehicle's)", lo=1, hi=255)
    compid: int = _opt(191, "our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)", lo=1, hi=255)
    camera: bool = _opt(True, "run the MAVLink camera component (target selection from a GCS video view)")
    camera_compid: int = _opt(100, "camera component id (QGC listens to 100..105)", lo=100, hi=105)
    operator_url: str = _opt(
        "udpin:127.0.0.1:14590",
        "extra endpoint of the camera component for the 'companion' CLI and direct GCS links ('' = none)",
    )
    autopilot: str = _opt(
        "auto",
        "autopilot behaviour: 'auto' from its heartbeat, or forced",
        choices=("auto", "ardupilot", "px4"),
    )
    request_mode: bool = _opt(
        True,
        "switch the vehicle to GUIDED/OFFBOARD ourselves when a target is "
        "selected (false: wait for the pilot to switch)",
    )
    setpoint_rate_hz: float = _opt(20.0, "setpoint stream rate", lo=2.5, hi=50.0)
    setpoint_timeout_s: float = _opt(
        0.3, "a control setpoint older than this is replaced by zero velocity", lo=0.05, hi=2.0
    )
    heartbeat_timeout_s: float = _opt(
        2.0,
        "vehicle heartbeat silence that counts as link loss",
        lo=1.5,
        hi=30.0,
        why="autopilots send HEARTBEAT at 1 Hz: a shorter timeout declares a healthy link lost",
    )
    wait_heartbeat_s: float = _opt(30.0, "how long to wait for the vehicle at start", lo=0.5, hi=3600.0)
    px4_prestream_s: float = _opt(
        1.0, "PX4: stream zero setpoints this long before asking for OFFBOARD", lo=0.2, hi=10.0
    )
    stop_burst_s: float = _opt(
        0.5, "zero-velocity setpoints sent this long when we stop commanding", lo=0.1, hi=5.0
    )
    video_uri: str = _opt(
        "",
        "video stream URI announced in VIDEO_STREAM_INFORMATION so a GCS can show "
        "the picture it selects targets on (e.g. rtsp://192.168.1.10:8554/cam); '' = none announced "
        "(the GCS keeps its own video source)",
    )
    max_horizontal_m_s: float = _opt(
        10.0, "last-line clamp on the commanded horizontal speed", lo=0.0, hi=30.0
    )
    # not 0: a vehicle below the height floor could not climb out (control.follow.max_climb_m_s
    # is above 0 for the same reason)
    max_vertical_m_s: float = _opt(2.0, "last-line clamp on the commanded vertical speed", lo=0.1, hi=10.0)
    max_yaw_rate_deg_s: float = _opt(90.0, "last-line clamp on the commanded yaw rate", lo=0.0, hi=360.0)
    status_rate_hz: float = _opt(
        0.0, "CAMERA_TRACKING_IMAGE_STATUS rate before a GCS asks (0 = only when asked)", lo=0.0, hi=50.0
    )


@dataclass(frozen=True)
class OutputConfig:
    dir: str = _opt(
        "runs/daemon",
        "log folder. On a vehicle every run gets its own <dir>/<NNNNN>-<YYYYmmdd-HHMMSS>/ (never "
        "overwritten) and <dir>/latest links to the newest; the simulator writes into <dir> itself",
        path=True,
    )
    keep_runs: int = _opt(
        20,
        "run folders kept in output.dir (the oldest are deleted when a run starts, never one a running "
        "daemon logs into; bounds disk use)",
        lo=1,
        hi=100_000,
    )
    keep_mb: float = _opt(
        4000.0,
        "most megabytes the run folders in output.dir keep together, the running one included (the "
        "oldest are deleted when a run starts and, as it grows, every minute; at 30 fps a run logs "
        "about 100 MB an hour following, more with video); 0 = no limit",
        lo=0.0,
        hi=1e9,
    )
    jsonl: bool = _opt(True, "write frames.jsonl: one line per frame")
    video: bool = _opt(False, "write annotated.avi (box, state, setpoint drawn on each frame)")
    tlog: bool = _opt(True, "write telemetry.tlog (every MAVLink message in and out)")


@dataclass(frozen=True)
class DaemonConfig:
    frame_timeout_s: float = _opt(
        0.5,
        "no new frame for this long: the camera is silent and the control law gets no observation",
        lo=0.05,
        hi=10.0,
    )
    duration_s: float = _opt(0.0, "stop after this many seconds (0 = run until signalled)", lo=0.0, hi=1e7)
    auto_select: bool = _opt(
        True,
        "simulator only (ignored with a real camera): select the target from the simulated world's "
        "ground truth at start, as an operator would",
    )


@dataclass(frozen=True)
class Config:
    camera: CameraConfig = field(default_factory=CameraConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    control: dict[str, Any] = field(default_factory=dict)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)


_SECTIONS: dict[str, type] = {
    "camera": CameraConfig,
    "tracker": TrackerConfig,
    "mavlink": MavlinkConfig,
    "output": OutputConfig,
    "daemon": DaemonConfig,
}


def _coerce(path: str, value: Any, f: dataclasses.Field[Any]) -> Any:
    kind = (
        f.type
        if isinstance(f.type, type)
        else {"str": str, "int": int, "float": float, "bool": bool}[str(f.type)]
    )
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:  # a 400-digit integer: a traceback and exit 1, a restart loop
            raise ConfigError(
                f"{path}: expected a finite number, got a {len(str(value))}-digit integer"
            ) from None
        if not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
    elif kind is str:
        if isinstance(value, int) and not isinstance(value, bool) and path == "camera.source":
            value = str(value)  # 0 means camera index 0
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        if f.metadata.get("required") and not value.strip():
            # an empty camera.source read the working folder as an image folder
            raise ConfigError(f"{path}: must not be empty")
        if f.metadata.get("path"):
            value = os.path.expanduser(value)
    meta = f.metadata
    if meta.get("choices") and value not in meta["choices"]:
        allowed = ", ".join(str(c) for c in meta["choices"])
        raise ConfigError(f"{path}: {value!r} is not one of: {allowed}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        why = f" ({meta['why']})" if meta.get("why") else ""
        raise ConfigError(f"{path}: {value!r} is outside the allowed range [{lo}, {hi}]{why}")
    return value


def _build_section(name: str, cls: type, raw: Any) -> Any:
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{name}: expected a mapping, got {type(raw).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields), key=str)
    if unknown:
        raise ConfigError(f"{name}.{unknown[0]}: unknown option (allowed: {', '.join(fields)})")
    values = {k: _coerce(f"{name}.{k}", v, fields[k]) for k, v in raw.items()}
    section = cls(**values)
    if cls is CameraConfig and section.reconnect_max_s < section.reconnect_initial_s:
        raise ConfigError("camera.reconnect_max_s: must be >= camera.reconnect_initial_s")
    if cls is MavlinkConfig:
        if section.compid == 1:
            raise ConfigError(
                "mavlink.compid: 1 is the autopilot's component (MAV_COMP_ID_AUTOPILOT1); "
                "use another id, e.g. 191 (MAV_COMP_ID_ONBOARD_COMPUTER)"
            )
        _check_network_url("mavlink.url", section.url, section.backend)
        # the operator endpoint is always pymavlink's, whatever the vehicle backend
        _check_network_url("mavlink.operator_url", section.operator_url, "pymavlink")
        if _udp_binds_clash(section.url, section.operator_url):
            raise ConfigError(
                f"mavlink.url: {section.url!r} listens on the port of mavlink.operator_url "
                f"({section.operator_url!r}); give the operator endpoint its own port"
            )
        if section.camera and section.compid == section.camera_compid:
            raise ConfigError(
                f"mavlink.compid: {section.compid} equals mavlink.camera_compid; the link and the "
                "camera component need different component ids"
            )
    return section


def _check_network_url(path: str, url: str, backend: str) -> None:
    """``udpin:``/``udpout:``/``udp:``/``tcp:``/``tcpin:`` URLs need HOST:PORT with a port in 1..65535
    (found only after the vehicle link was up, and as exit 1, before: systemd restarted it in vain)."""
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        return  # 'sim', a serial device, '' (none)
    if rest.startswith("//"):
        if backend == "mavsdk":
            return  # MAVSDK's own udpin://HOST:PORT style
        raise ConfigError(f"{path}: {url!r} is MAVSDK's style; this endpoint takes {scheme}:HOST:PORT")
    _, colon, port = rest.rpartition(":")
    if not colon or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ConfigError(f"{path}: {url!r} must be {scheme}:HOST:PORT with a port in 1..65535")


def udp_bind(url: str) -> tuple[str, int] | None:
    """The local (host, port) a listening URL (udpin:HOST:PORT, udp:HOST:PORT) binds, else None."""
    scheme, sep, rest = url.partition(":")
    host, colon, port = rest.removeprefix("//").rpartition(":")
    if not sep or not colon or scheme not in ("udpin", "udp") or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def _udp_binds_clash(a: str, b: str) -> bool:
    """Two listening URLs on one port and an overlapping address (a wildcard overlaps all)."""
    bind_a, bind_b = udp_bind(a), udp_bind(b)
    if bind_a is None or bind_b is None or bind_a[1] != bind_b[1]:
        return False
    wildcard = {"", "0.0.0.0", "::"}
    return bind_a[0] == bind_b[0] or bind_a[0] in wildcard or bind_b[0] in wildcard


def config_from_dict(raw: dict[str, Any]) -> Config:
    """Validate a parsed YAML mapping; unknown sections and options are errors."""
    if not isinstance(raw, dict):
        raise ConfigError(f"config: expected a mapping of sections, got {type(raw).__name__}")
    allowed = [*_SECTIONS, "control", "security"]
    unknown = sorted(set(raw) - set(allowed), key=str)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section (allowed: {', '.join(allowed)})")
    control = raw.get("control") or {}
    if not isinstance(control, dict):
        raise ConfigError("control: expected a mapping")
    sections = {name: _build_section(name, cls, raw.get(name)) for name, cls in _SECTIONS.items()}
    frame_period_s = 1.0 / sections["camera"].fps
    if sections["mavlink"].setpoint_timeout_s <= frame_period_s:
        # each frame makes one setpoint: a shorter timeout zeroes the command between frames
        raise ConfigError(
            f"mavlink.setpoint_timeout_s: {sections['mavlink'].setpoint_timeout_s} s must be longer than "
            f"the frame period 1/camera.fps = {frame_period_s:.3f} s, or every setpoint expires before "
            "the next frame's"
        )
    _check_against_frame_period(sections, control, frame_period_s)
    _check_control_camera(sections["camera"], control)
    try:
        security = security_config_from_dict(raw.get("security"))
    except SecurityError as exc:
        raise ConfigError(str(exc)) from None
    if security.signing and sections["mavlink"].backend == "mavsdk":
        # found here, not when the link is made: that start had pruned an old flight's run folder
        raise ConfigError("security.signing_key_file: signing needs mavlink.backend pymavlink")
    return Config(control=dict(control), security=security, **sections)


def _check_against_frame_period(
    sections: dict[str, Any], control: dict[str, Any], frame_period_s: float
) -> None:
    """Timeouts that a frame gap must not reach. At camera.fps 5 with control.follow.max_tick_s
    0.1 every frame restarted the limits (487 of 491 setpoints zero); at camera.fps 1 the camera
    was "silent" between every two frames and the follow flapped to holding once a second."""
    from control.config import ControlConfig, ControlConfigError

    camera = {"hfov_deg": sections["camera"].hfov_deg, "mount_pitch_deg": sections["camera"].mount_pitch_deg}
    try:  # with the camera's geometry, as the daemon builds it: its view checks then hold for this camera
        ctl = ControlConfig.from_dict(control, camera=camera)
    except ControlConfigError as exc:  # found at load, as the other sections' errors are
        raise ConfigError(str(exc)) from None
    for key, value in (
        ("daemon.frame_timeout_s", sections["daemon"].frame_timeout_s),
        ("control.follow.max_tick_s", ctl.follow.max_tick_s),
        ("control.supervisor.loss_timeout_s", ctl.supervisor.loss_timeout_s),
    ):
        if value <= frame_period_s:
            raise ConfigError(
                f"{key}: {value} s must be longer than the frame period 1/camera.fps = "
                f"{frame_period_s:.3f} s, or every gap between two frames reaches it"
            )


def _check_control_camera(camera: CameraConfig, control: dict[str, Any]) -> None:
    """control.camera.hfov_deg and mount_pitch_deg override camera's for the bearings only: the
    ground station was told the camera's (configs/control.yaml, merged in, set -35° over -20°)."""
    ctl_camera = control.get("camera")
    if not isinstance(ctl_camera, dict):
        return
    for key in ("hfov_deg", "mount_pitch_deg"):
        if key in ctl_camera and ctl_camera[key] != getattr(camera, key):
            raise ConfigError(
                f"control.camera.{key}: {ctl_camera[key]!r} differs from camera.{key} "
                f"({getattr(camera, key)!r}), which the ground station is told; set it once, in camera.{key}"
            )


def apply_overrides(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``section.option=value`` strings (value parsed as YAML) to a copy of a raw mapping.

    Nested sections take a longer path: ``control.supervisor.min_confidence=0.2``.
    """
    return apply_dotted_overrides(raw, overrides, ConfigError)


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Read YAML (the shipped default when ``path`` is None), apply overrides, validate."""
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    try:
        raw = load_yaml(p.read_text(encoding="utf-8")) or {}
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {p}") from exc
    except UnicodeDecodeError as exc:  # a comment saved in Latin-1 ("-35°"): a traceback and exit 1
        raise ConfigError(f"config file {p} is not UTF-8 text: {exc.reason} at byte {exc.start}") from exc
    except OSError as exc:  # a folder, no permission
        raise ConfigError(f"cannot read config file {p}: {exc.strerror or exc}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {p} is not valid YAML: {exc}") from exc
    return config_from_dict(apply_overrides(raw, overrides or []))


def uses_simulator(cfg: Config) -> bool:
    """Whether ``companion run`` runs against the simulator: camera.source and mavlink.url both 'sim'.

    Only one of them 'sim' is refused: the simulator would replace the real camera or the real
    vehicle named in the other, silently.
    """
    camera_sim, link_sim = cfg.camera.source == "sim", cfg.mavlink.url == "sim"
    if camera_sim != link_sim:
        raise ConfigError(
            "camera.source and mavlink.url: both 'sim' (the simulator) or neither (a real camera and "
            f"vehicle), got camera.source={cfg.camera.source!r} and mavlink.url={cfg.mavlink.url!r}"
        )
    return camera_sim


def _allowed(meta: Any) -> str:
    if meta.get("choices"):
        return f" [{' | '.join(map(str, meta['choices']))}]"
    if meta.get("lo") is not None or meta.get("hi") is not None:
        low = "above" if meta.get("lo_open") else "from"
        return f" (range: {low} {meta.get('lo')} to {meta.get('hi')})"
    return ""


# control.camera keys that default to the daemon's camera section (companion.app.control_config)
_CONTROL_CAMERA_FROM = {
    "hfov_deg": "camera.hfov_deg",
    "mount_pitch_deg": "camera.mount_pitch_deg",
    "width_px": "camera.width_px (the frame width)",
    "height_px": "camera.height_px (the frame height)",
}


def describe_control_options() -> list[tuple[str, Any, str]]:
    """(dotted name, default, doc) of every ``control.*`` key, from control/config.py's dataclasses."""
    from control.config import ControlConfig

    defaults = ControlConfig()
    rows: list[tuple[str, Any, str]] = []
    for sec in dataclasses.fields(defaults):
        sub = getattr(defaults, sec.name)
        for f in dataclasses.fields(sub):
            name = f"control.{sec.name}.{f.name}"
            value = getattr(sub, f.name)
            doc = f.metadata["doc"] + _allowed(f.metadata)
            if sec.name == "camera" and f.name in _CONTROL_CAMERA_FROM:
                value = getattr(CameraConfig(), f.name, value)
                doc += f"; default: {_CONTROL_CAMERA_FROM[f.name]}"
            if isinstance(value, dict):  # range.targets: named classes, each a small dataclass
                value = {k: dataclasses.asdict(v) for k, v in value.items()}
            rows.append((name, value, doc))
    return rows


def describe_options() -> list[tuple[str, Any, str]]:
    """(dotted name, default, doc) for every option, for docs and ``companion options``."""
    rows = []
    for name, cls in _SECTIONS.items():
        for f in dataclasses.fields(cls):
            choices = f.metadata.get("choices")
            doc = f.metadata["doc"] + (f" [{' | '.join(map(str, choices))}]" if choices else "")
            rows.append((f"{name}.{f.name}", f.default, doc))
    return rows + describe_control_options() + describe_security_options()
