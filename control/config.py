"""Typed, validated configuration of ``control/`` (the daemon's ``control:`` YAML section).

Every option documents itself in its field metadata (``doc``, allowed range or choices), so a bad
value fails at start with a message that names the field and what it accepts. Angles in the config
are in degrees (``_deg``) because people write them; the code converts once.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


class ControlConfigError(ValueError):
    """A control configuration value is unknown, of the wrong type or out of range."""


def _opt(
    default: Any,
    doc: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    choices: tuple[Any, ...] | None = None,
    lo_open: bool = False,
) -> Any:
    """``lo_open``: the value must be strictly above ``lo`` (a sigma that is divided by)."""
    return field(
        default=default,
        metadata={"doc": doc, "lo": lo, "hi": hi, "choices": choices, "lo_open": lo_open},
    )


@dataclass(frozen=True)
class CameraConfig:
    """Camera model: intrinsics (fx/fy/cx/cy + OpenCV distortion) or fields of view, and the mount.

    When ``fx_px`` is given the pinhole intrinsics are used (``fy_px`` defaults to ``fx_px``,
    ``cx_px/cy_px`` to the image centre); otherwise ``hfov_deg`` (and ``vfov_deg``, default from the
    aspect ratio with square pixels) describe an undistorted pinhole camera.
    """

    width_px: int = _opt(1280, "calibrated image width in pixels", lo=1, hi=16384)
    height_px: int = _opt(720, "calibrated image height in pixels", lo=1, hi=16384)
    fx_px: float | None = _opt(None, "focal length x in pixels (None = from hfov_deg)", lo=1.0, hi=1e6)
    fy_px: float | None = _opt(
        None, "focal length y in pixels (None = fx_px or from vfov_deg)", lo=1.0, hi=1e6
    )
    cx_px: float | None = _opt(None, "principal point x in pixels (None = width/2)", lo=-1e5, hi=1e5)
    cy_px: float | None = _opt(None, "principal point y in pixels (None = height/2)", lo=-1e5, hi=1e5)
    dist_coeffs: tuple[float, ...] = _opt(
        (), "OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]); [] = none"
    )
    hfov_deg: float = _opt(90.0, "horizontal field of view, used when fx_px is None", lo=1.0, hi=170.0)
    vfov_deg: float | None = _opt(None, "vertical field of view (None = square pixels)", lo=1.0, hi=170.0)
    mount_roll_deg: float = _opt(0.0, "camera mount roll relative to the body", lo=-180.0, hi=180.0)
    mount_pitch_deg: float = _opt(
        -35.0, "camera mount pitch relative to the body (negative = looking down)", lo=-90.0, hi=90.0
    )
    mount_yaw_deg: float = _opt(
        0.0, "camera mount yaw relative to the nose (positive = right)", lo=-180.0, hi=180.0
    )
    capture_latency_s: float = _opt(
        0.05, "exposure-to-timestamp latency: attitude is taken at t_capture_s minus this", lo=0.0, hi=1.0
    )


@dataclass(frozen=True)
class AttitudeConfig:
    """Attitude history used to rotate rays at the frame's exposure time."""

    history_s: float = _opt(2.0, "how much attitude history is kept", lo=0.1, hi=30.0)
    max_extrapolation_s: float = _opt(
        0.1, "an exposure time this far outside the history still uses the nearest sample", lo=0.0, hi=1.0
    )
    max_gap_s: float = _opt(
        0.5, "two attitude samples further apart than this are not interpolated", lo=0.01, hi=5.0
    )


@dataclass(frozen=True)
class FilterConfig:
    """Kalman filter on azimuth, elevation (constant rate) and horizontal range (constant speed)."""

    angle_sigma_deg: float = _opt(
        0.5, "azimuth/elevation measurement noise at confidence 1 (std)", lo=0.001, hi=30.0
    )
    angle_accel_sigma_deg_s2: float = _opt(
        20.0, "process noise: angular acceleration (std) of azimuth and elevation", lo=0.001, hi=1000.0
    )
    range_accel_sigma_m_s2: float = _opt(
        3.0, "process noise: the target's acceleration along the line of sight (std)", lo=0.001, hi=100.0
    )
    initial_rate_sigma_deg_s: float = _opt(30.0, "initial angular-rate uncertainty (std)", lo=0.01, hi=1000.0)
    initial_target_speed_sigma_m_s: float = _opt(
        5.0, "initial uncertainty (std) of the target's speed along the line of sight", lo=0.01, hi=100.0
    )
    min_confidence_scale: float = _opt(
        0.1, "measurement noise is divided by max(confidence, this)", lo=0.01, hi=1.0
    )
    border_sigma_scale: float = _opt(
        5.0,
        "bearing noise multiplier along an axis where the box is cut by the image border",
        lo=1.0,
        hi=100.0,
    )
    gate_sigma: float = _opt(
        4.0,
        "innovation gate: a measurement more than this many sigmas (Mahalanobis) away is rejected",
        lo=1.0,
        hi=100.0,
    )
    reset_after_rejections: int = _opt(
        8,
        "this many rejected (but confident) bearings, or ranges, in a row restart that filter on the newest",
        lo=1,
        hi=1000,
    )


@dataclass(frozen=True)
class TargetSize:
    """Known physical size of a target class: ``size_m`` along the box ``axis``."""

    axis: str = _opt("height", "which box side is measured", choices=("height", "width"))
    size_m: float = _opt(1.7, "real extent along that axis", lo=0.05, hi=100.0)
    depth_m: float = _opt(
        0.4,
        "horizontal depth seen along the line of sight (adds to the box height when looking down)",
        lo=0.0,
        hi=100.0,
    )
    size_rel_sigma: float = _opt(
        0.1, "relative uncertainty of the size (std / size)", lo=0.0, hi=1.0, lo_open=True
    )


def _default_targets() -> dict[str, TargetSize]:
    return {
        "person": TargetSize(axis="height", size_m=1.7, depth_m=0.4, size_rel_sigma=0.1),
        "car": TargetSize(axis="width", size_m=1.8, depth_m=4.5, size_rel_sigma=0.15),
    }


@dataclass(frozen=True)
class RangeConfig:
    """Range from the flat-ground intersection fused with the box size of a known target class."""

    default_class: str = _opt("person", "target class when the observation names none")
    targets: dict[str, TargetSize] = field(
        default_factory=_default_targets,
        metadata={"doc": "known sizes per class: {name: {axis, size_m, depth_m, size_rel_sigma}}"},
    )
    # range fusion weighs by 1/sigma^2: the sigmas must not be zero
    box_sigma_px: float = _opt(2.0, "box edge noise (std) in pixels", lo=0.0, hi=100.0, lo_open=True)
    height_sigma_m: float = _opt(0.3, "height-above-ground noise (std)", lo=0.0, hi=100.0, lo_open=True)
    ground_rel_sigma: float = _opt(
        0.05,
        "flat-ground model error (std / range): slopes, target's own height",
        lo=0.0,
        hi=1.0,
        lo_open=True,
    )
    min_depression_deg: float = _opt(
        3.0, "the ground intersection is only used this far below the horizon", lo=0.1, hi=89.0
    )
    max_range_m: float = _opt(200.0, "range estimates beyond this are discarded", lo=1.0, hi=10000.0)
    max_size_tilt_deg: float = _opt(
        30.0,
        "the size range is only used while the box's axis is within this angle of the target's (the "
        "camera rolled in a banked turn); below it its sigma grows with the tilt",
        lo=0.0,
        hi=89.0,
    )
    agreement_sigma: float = _opt(
        3.0, "ground and size ranges further apart than this many combined sigmas disagree", lo=0.5, hi=100.0
    )
    prefer_on_disagreement: str = _opt(
        "filter",
        "on disagreement use the estimate closer to the filter ('filter'), or always one",
        choices=("filter", "ground", "size"),
    )
    hidden_aspect_drop: float = _opt(
        0.3,
        "a height-measured target's box this much squatter (height/width) than its recent boxes has "
        "its lower part hidden: its range is read from its top alone (0 = off)",
        lo=0.0,
        hi=0.9,
    )
    hidden_window_s: float = _opt(2.0, "the recent boxes that set the normal shape", lo=0.1, hi=60.0)


@dataclass(frozen=True)
class FollowConfig:
    """Follow law and output limits."""

    follow_distance_m: float = _opt(10.0, "desired horizontal distance to the target", lo=1.0, hi=200.0)
    follow_height_m: float = _opt(8.0, "desired height above ground", lo=1.0, hi=500.0)
    min_height_m: float = _opt(
        3.0, "hard floor: never descend below this height above ground", lo=0.5, hi=500.0
    )
    floor_climb_m_s: float = _opt(0.5, "climb speed commanded while below the floor", lo=0.05, hi=10.0)
    yaw_gain_per_s: float = _opt(2.0, "yaw rate per rad of azimuth error", lo=0.0, hi=20.0)
    yaw_rate_ff_gain: float = _opt(1.0, "share of the filtered azimuth rate fed forward", lo=0.0, hi=2.0)
    yaw_deadband_deg: float = _opt(0.5, "azimuth error ignored by the proportional term", lo=0.0, hi=30.0)
    range_gain_per_s: float = _opt(1.2, "forward speed per metre of range error", lo=0.0, hi=20.0)
    range_deadband_m: float = _opt(0.2, "range error ignored by the proportional term", lo=0.0, hi=50.0)
    # Proportional closing alone arrives at speed: v = k·e needs k·v of braking (12 m/s² at 10 m/s
    # with the defaults), and a target selected 30 m away was overflown. Beyond a few metres the
    # closing speed is the one that can still stop at the follow distance at this deceleration.
    range_brake_accel_m_s2: float = _opt(
        2.0,
        "deceleration the closing speed is planned for (the speed from which the vehicle can still "
        "stop at the follow distance); at most max_horizontal_accel_m_s2, with room left for the "
        "autopilot's own acceleration and jerk limits",
        lo=0.01,
        hi=50.0,
    )
    velocity_ff_gain: float = _opt(
        1.0, "share of the target's estimated velocity along the line of sight fed forward", lo=0.0, hi=2.0
    )
    lateral_ff_gain: float = _opt(
        0.0,
        "share of the target's velocity across the line of sight fed forward (0 = yaw only)",
        lo=0.0,
        hi=2.0,
    )
    follow_angle_deg: float | None = _opt(
        None,
        "keep this angle from the target's course (180 = behind, 90 = on its right; the "
        "target's sideways velocity is then fed forward in full); None = any",
        lo=-180.0,
        hi=180.0,
    )
    # beyond these a standing target's course is noise, or the orbit overshoots: at a gain of 10 or
    # a minimum speed of 0 the vehicle flew round a person standing still (61-102 m in 28 s)
    follow_angle_gain_per_s: float = _opt(
        0.3, "sideways speed per rad of follow-angle error per metre of range", lo=0.0, hi=1.0
    )
    follow_angle_min_speed_m_s: float = _opt(
        1.0, "the target's course is only trusted above this speed", lo=0.5, hi=50.0
    )
    # Normal tracking shows a relative range sigma of about 0.02 (0.06 on the first fix); without
    # range fixes (box cut by the image border) it grows by about 0.05 a second at 10 m.
    range_trust_rel_sigma: float = _opt(
        0.15,
        "horizontal motion (range closing, target-speed feed-forward, follow angle) is at full "
        "strength while range sigma / max(range, follow distance) is at most this",
        lo=0.001,
        hi=10.0,
    )
    range_ignore_rel_sigma: float = _opt(
        0.3,
        "horizontal motion fades linearly from range_trust_rel_sigma to none at this relative "
        "range sigma (the range dead-reckoned too long); yaw keeps tracking the bearing",
        lo=0.001,
        hi=10.0,
    )
    height_gain_per_s: float = _opt(0.8, "vertical speed per metre of height error", lo=0.0, hi=20.0)
    height_deadband_m: float = _opt(0.2, "height error ignored", lo=0.0, hi=50.0)
    max_horizontal_speed_m_s: float = _opt(
        10.0, "limit on the horizontal speed (vector norm)", lo=0.0, hi=50.0
    )
    # zero would leave a vehicle below the height floor unable to climb out (it may not move sideways)
    max_climb_m_s: float = _opt(2.0, "limit on the upward speed", lo=0.0, hi=20.0, lo_open=True)
    max_descent_m_s: float = _opt(1.5, "limit on the downward speed", lo=0.0, hi=20.0)
    max_yaw_rate_deg_s: float = _opt(60.0, "limit on the yaw rate", lo=0.0, hi=720.0)
    max_horizontal_accel_m_s2: float = _opt(
        4.0, "limit on the horizontal acceleration (norm)", lo=0.01, hi=50.0
    )
    max_vertical_accel_m_s2: float = _opt(2.0, "limit on the vertical acceleration", lo=0.01, hi=50.0)
    max_yaw_accel_deg_s2: float = _opt(180.0, "limit on the yaw acceleration", lo=0.1, hi=10000.0)
    max_horizontal_jerk_m_s3: float = _opt(8.0, "limit on the horizontal jerk (norm)", lo=0.01, hi=1000.0)
    max_vertical_jerk_m_s3: float = _opt(5.0, "limit on the vertical jerk", lo=0.01, hi=1000.0)
    max_yaw_jerk_deg_s3: float = _opt(1000.0, "limit on the yaw jerk", lo=0.1, hi=100000.0)
    # below the tick period every tick would restart the limits: all-zero commands while TRACKING
    max_tick_s: float = _opt(
        0.5,
        "a longer gap between ticks (a stalled loop) restarts the limits from standstill, so a stall "
        "cannot release a large step; above the setpoint period",
        lo=0.1,
        hi=10.0,
    )


@dataclass(frozen=True)
class SupervisorConfig:
    """Lost-target state machine timing and thresholds."""

    # Matched to the shipped tracker's calibration (its `follow` preset calls frames uncertain
    # below 0.1): its score hardly separates on- from off-target frames, so a higher bar only
    # made the follow coast on good frames (stepped demo: 23 % of frames coasting at 0.3 / 0.45,
    # 0.6 % at 0.1 / 0.3); the filter's gate and the tracker's lost state do the rejecting.
    min_confidence: float = _opt(0.1, "frames below this confidence count as missing", lo=0.0, hi=1.0)
    reacquire_confidence: float = _opt(0.3, "confidence needed by the re-acquire frames", lo=0.0, hi=1.0)
    reacquire_frames: int = _opt(5, "consecutive confident frames needed to (re-)acquire", lo=1, hi=1000)
    # Both at least a few frames (30 fps) long (the loss clock runs from a good frame's arrival):
    # below that every tick found the last good frame "lost", and with coast_time_s 0 the filter
    # restarted on every frame (no rates, the vehicle's own speed fed forward as the target's: the
    # range swung and grew).
    loss_timeout_s: float = _opt(
        0.3, "no good frame for this long while TRACKING starts COASTING", lo=0.1, hi=10.0
    )
    coast_time_s: float = _opt(
        1.5,
        "COASTING lasts this long after the last good frame, then HOLD (at least loss_timeout_s)",
        lo=0.1,
        hi=30.0,
    )
    give_up_time_s: float = _opt(
        10.0, "HOLD turns into GIVE_UP this long after the last good frame", lo=0.1, hi=3600.0
    )
    give_up_needs_confirm: bool = _opt(True, "after GIVE_UP only an operator confirm re-acquires")
    max_observation_age_s: float = _opt(
        0.5, "observations captured longer ago than this are stale and ignored", lo=0.01, hi=10.0
    )
    max_state_age_s: float = _opt(0.5, "vehicle state older than this is unsafe", lo=0.01, hi=10.0)
    max_future_s: float = _opt(
        0.05, "timestamps this far after now_s are accepted (clock jitter)", lo=0.0, hi=1.0
    )


@dataclass(frozen=True)
class ControlConfig:
    """Everything ``FollowController`` needs; build it with ``ControlConfig.from_dict``."""

    camera: CameraConfig = field(default_factory=CameraConfig)  # camera model and mount
    attitude: AttitudeConfig = field(default_factory=AttitudeConfig)  # attitude history and interpolation
    filter: FilterConfig = field(default_factory=FilterConfig)  # bearing/range Kalman filter
    range: RangeConfig = field(default_factory=RangeConfig)  # range estimation
    follow: FollowConfig = field(default_factory=FollowConfig)  # follow law and limits
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)  # lost-target supervisor

    @classmethod
    def from_dict(cls, raw: dict[str, Any] | None, camera: dict[str, Any] | None = None) -> ControlConfig:
        """Validate a ``control:`` mapping; ``camera`` (e.g. the daemon's ``camera:`` section, only the
        keys this camera model knows) gives defaults that ``control.camera`` overrides."""
        if raw is not None and not isinstance(raw, dict):
            raise ControlConfigError(f"control: expected a mapping, got {type(raw).__name__}")
        if camera is not None and not isinstance(camera, dict):
            raise ControlConfigError(f"camera: expected a mapping, got {type(camera).__name__}")
        raw = dict(raw or {})
        if camera is not None:
            known = {f.name for f in dataclasses.fields(CameraConfig)}
            merged = {k: v for k, v in camera.items() if k in known}
            sub = raw.get("camera") or {}
            if not isinstance(sub, dict):
                raise ControlConfigError(f"control.camera: expected a mapping, got {type(sub).__name__}")
            merged.update(sub)
            raw["camera"] = merged
        raw = _over_builtin_targets(raw)
        cfg = _build(cls, raw, "control")
        if isinstance(raw.get("range"), dict) and "targets" in raw["range"]:
            # named classes replace or extend the built-in ones instead of dropping them
            targets = {**_default_targets(), **cfg.range.targets}
            cfg = dataclasses.replace(cfg, range=dataclasses.replace(cfg.range, targets=targets))
        _check_consistency(cfg)
        return cfg


def _over_builtin_targets(raw: dict[str, Any]) -> dict[str, Any]:
    """``range.targets`` entries for a built-in class over that class's values: ``car: {size_m:
    2.0}`` had built a car from the person's defaults (a 2 m *height*, 0.4 m deep)."""
    range_raw = raw.get("range")
    if not isinstance(range_raw, dict) or not isinstance(range_raw.get("targets"), dict):
        return raw
    builtin = _default_targets()
    targets = {}
    for name, value in range_raw["targets"].items():
        base = builtin.get(str(name))
        if base is not None and (value is None or isinstance(value, dict)):
            value = {**dataclasses.asdict(base), **(value or {})}
        targets[name] = value
    return {**raw, "range": {**range_raw, "targets": targets}}


def _check_consistency(cfg: ControlConfig) -> None:
    if cfg.range.default_class not in cfg.range.targets:
        raise ControlConfigError(
            f"control.range.default_class: {cfg.range.default_class!r} is not one of: "
            f"{', '.join(cfg.range.targets)}"
        )
    if cfg.follow.min_height_m >= cfg.follow.follow_height_m:
        raise ControlConfigError("control.follow.min_height_m: must be below follow.follow_height_m")
    if cfg.follow.range_ignore_rel_sigma <= cfg.follow.range_trust_rel_sigma:
        raise ControlConfigError(
            "control.follow.range_ignore_rel_sigma: must be above follow.range_trust_rel_sigma"
        )
    if cfg.follow.range_brake_accel_m_s2 > cfg.follow.max_horizontal_accel_m_s2:
        raise ControlConfigError(
            "control.follow.range_brake_accel_m_s2: must be at most follow.max_horizontal_accel_m_s2"
        )
    if cfg.supervisor.loss_timeout_s > cfg.supervisor.coast_time_s:
        # it would fly on prediction at full strength, TRACKING, until the loss timeout
        raise ControlConfigError("control.supervisor.loss_timeout_s: must be <= supervisor.coast_time_s")
    if cfg.supervisor.give_up_time_s < cfg.supervisor.coast_time_s:
        raise ControlConfigError("control.supervisor.give_up_time_s: must be >= supervisor.coast_time_s")
    need_s = cfg.camera.capture_latency_s + cfg.supervisor.max_observation_age_s
    if cfg.attitude.history_s < need_s:
        raise ControlConfigError(
            f"control.attitude.history_s: {cfg.attitude.history_s} s is shorter than "
            f"camera.capture_latency_s + supervisor.max_observation_age_s = {need_s:g} s, so the "
            "attitude at an accepted frame's exposure time could already be forgotten"
        )
    _check_target_in_view(cfg)
    n = len(cfg.camera.dist_coeffs)
    if n not in (0, 4, 5, 8, 12, 14):
        raise ControlConfigError(f"control.camera.dist_coeffs: expected 0, 4, 5, 8, 12 or 14 values, got {n}")
    if any(c != 0.0 for c in cfg.camera.dist_coeffs):
        _check_distortion_inverts(cfg.camera)


def _check_target_in_view(cfg: ControlConfig) -> None:
    """Warn unless the target's ground point at the follow position lies inside the image's vertical
    field of view (level flight): else a fixed camera loses it out of the frame's edge as the
    vehicle closes in. (20 m over a target 5 m away is 76° down; the default camera sees 6°–64° down.)"""
    from control.camera import CameraModel  # camera.py imports this module

    cam = cfg.camera
    model = CameraModel(cam)
    pitch = math.radians(cam.mount_pitch_deg)
    cy = float(model.K[1, 2])
    top = pitch + math.atan2(cy, model.fy_px)
    bottom = pitch - math.atan2(cam.height_px - cy, model.fy_px)
    wanted = -math.atan2(cfg.follow.follow_height_m, cfg.follow.follow_distance_m)
    if not bottom <= wanted <= top:
        # a warning, not an error: a gimbal reports its own angles with each frame, and the mount
        # pitch is then only its neutral
        log.warning(
            "control.follow: at follow_height_m %g and follow_distance_m %g the target is %.0f° below "
            "the horizon, outside a fixed camera's view (%.0f° to %.0f° below it, from "
            "camera.mount_pitch_deg and the field of view): unless a gimbal tilts the camera, it "
            "will leave the frame",
            cfg.follow.follow_height_m,
            cfg.follow.follow_distance_m,
            math.degrees(-wanted),
            math.degrees(-top),
            math.degrees(-bottom),
        )


def _check_distortion_inverts(camera: CameraConfig) -> None:
    """Every pixel of the image must undistort to a ray that projects back onto it: a calibration
    used beyond the region it was fitted on (a strong k1 at the corners) otherwise gives finite
    but wrong bearings, silently."""
    from control.camera import CameraModel  # camera.py imports this module

    model = CameraModel(camera)
    u, v = np.meshgrid(np.linspace(0.0, camera.width_px, 33), np.linspace(0.0, camera.height_px, 19))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1)
    rays = model.rays(pixels)
    error = np.full(len(pixels), np.inf)
    ahead = rays[:, 2] > 1e-6
    error[ahead] = np.linalg.norm(model.project(rays[ahead]) - pixels[ahead], axis=1)
    worst = int(np.argmax(np.where(np.isfinite(error), error, np.inf)))
    if not error[worst] <= 1.0:
        x, y = pixels[worst]
        raise ControlConfigError(
            f"control.camera.dist_coeffs: the distortion model does not invert over the image (pixel "
            f"({x:.0f}, {y:.0f}) undistorts to a ray {error[worst]:.0f} px away); use a calibration "
            "fitted to the whole image at this resolution"
        )


def _build(cls: type, raw: Any, path: str) -> Any:
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ControlConfigError(f"{path}: expected a mapping, got {type(raw).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields), key=str)
    if unknown:
        raise ControlConfigError(f"{path}.{unknown[0]}: unknown option (allowed: {', '.join(fields)})")
    hints = typing.get_type_hints(cls)
    values = {k: _coerce(f"{path}.{k}", v, hints[k], fields[k]) for k, v in raw.items()}
    return cls(**values)


def _coerce(path: str, value: Any, hint: Any, f: dataclasses.Field[Any]) -> Any:
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return _build(hint, value, path)
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        if value is None:
            return None
        inner = next(a for a in args if a is not type(None))
        return _coerce(path, value, inner, f)
    if origin is dict:
        if not isinstance(value, dict):
            raise ControlConfigError(f"{path}: expected a mapping, got {type(value).__name__}")
        item_type = args[1]
        return {str(k): _coerce(f"{path}.{k}", v, item_type, f) for k, v in value.items()}
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ControlConfigError(f"{path}: expected a list, got {type(value).__name__}")
        return tuple(_scalar(f"{path}[{i}]", v, args[0], f) for i, v in enumerate(value))
    return _scalar(path, value, hint, f)


def _scalar(path: str, value: Any, kind: Any, f: dataclasses.Field[Any]) -> Any:
    if kind is bool:
        if not isinstance(value, bool):
            raise ControlConfigError(f"{path}: expected true or false, got {value!r}")
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ControlConfigError(f"{path}: expected an integer, got {value!r}")
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ControlConfigError(f"{path}: expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:  # a 400-digit integer
            raise ControlConfigError(
                f"{path}: expected a finite number, got a {len(str(value))}-digit integer"
            ) from None
        if not math.isfinite(value):
            raise ControlConfigError(f"{path}: expected a finite number, got {value!r}")
    elif kind is str and not isinstance(value, str):
        raise ControlConfigError(f"{path}: expected a string, got {value!r}")
    meta = f.metadata
    choices = meta.get("choices")
    if choices and value not in choices:
        raise ControlConfigError(f"{path}: {value!r} is not one of: {', '.join(map(str, choices))}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if isinstance(value, int | float) and not isinstance(value, bool):
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise ControlConfigError(f"{path}: {value!r} is outside the allowed range [{lo}, {hi}]")
        if meta.get("lo_open") and value == lo:
            raise ControlConfigError(f"{path}: must be greater than {lo}, got {value!r}")
    return value


def defaults_yaml() -> str:
    """The defaults as a commented ``control:`` YAML section (``python -m control``)."""
    lines = [
        "# Defaults of the `control:` section, generated by `python -m control` from",
        "# control/config.py (tests/control/test_config.py keeps them in sync). Angles in degrees.",
        "# The daemon may also pass its `camera:` section; control.camera overrides it key by key",
        "# (the daemon refuses a hfov_deg or mount_pitch_deg here that differs from its camera's).",
        "control:",
    ]
    cfg = ControlConfig()
    for sec in dataclasses.fields(cfg):
        sub = getattr(cfg, sec.name)
        lines.append(f"  {sec.name}:")
        for f in dataclasses.fields(sub):
            value = getattr(sub, f.name)
            meta = f.metadata
            if isinstance(value, dict):
                lines.append(f"    # {meta['doc']}")
                lines.append(f"    {f.name}:")
                for name, t in value.items():
                    items = ", ".join(
                        f"{g.name}: {_yaml_value(getattr(t, g.name))}" for g in dataclasses.fields(t)
                    )
                    lines.append(f"      {name}: {{{items}}}")
                continue
            allowed = ""
            if meta.get("choices"):
                allowed = " (" + " | ".join(meta["choices"]) + ")"
            elif meta.get("lo") is not None:
                allowed = f" {'(' if meta.get('lo_open') else '['}{meta['lo']}, {meta['hi']}]"
            lines.append(f"    {f.name}: {_yaml_value(value)}  # {meta['doc']}{allowed}")
    return "\n".join(lines) + "\n"


def _yaml_value(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return "[" + ", ".join(map(str, value)) + "]"
    return str(value)
