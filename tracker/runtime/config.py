"""Typed tracker configuration loaded from YAML (``configs/tracker/``).

``configs/tracker/default.yaml`` holds every key. A preset (``uav123.yaml``, ``follow.yaml``, ...)
names ``base: default`` and overrides only what differs; :func:`load_tracker_config` merges them.
The network's input sizes come from the model unless the ``network`` section sets them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tracker.config_schema import build_dataclass, load_yaml_file

REPO_ROOT = Path(__file__).resolve().parents[2]
PRESET_DIR = REPO_ROOT / "configs" / "tracker"

PRESETS = (
    "default",
    "uav123",
    "uav123_10fps",
    "uav20l",
    "uavdt",
    "uavtrack112",
    "uavtrack112l",
    "dtb70",
    "got10k",
    "lasot",
    "otb100",
    "follow",
    "follow-wide",
    "siamtpn",
)


class TrackerConfigError(ValueError):
    """A tracker config value is missing, unknown or out of range; the message names the field."""


@dataclass(frozen=True)
class CropConfig:
    """Crop factors (spec §7): crop side = ceil(sqrt(w·h)·factor) image pixels."""

    template_factor: float = 1.5
    search_factor: float = 5.0
    clip_margin_px: float = 10.0


@dataclass(frozen=True)
class SmoothingConfig:
    """Box smoothing (paper Alg. 1): box ← α·new + (1−α)·previous, element-wise on (x, y, w, h)."""

    enabled: bool = True
    alpha: float = 0.9


@dataclass(frozen=True)
class CorrectionConfig:
    """Box correction (paper Alg. 2).

    A jump of the centre by more than ``theta_d`` × the previous box's diagonal, or an area growth
    above ``theta_s``, restores the last stable box and dynamic templates. ``max_corrections``:
    corrections allowed per sequence (the reference code: 1); ``None`` = unlimited.
    """

    enabled: bool = False
    theta_d: float = 1.5
    theta_s: float = 2.0
    max_corrections: int | None = 1


@dataclass(frozen=True)
class UpdateConfig:
    """Dynamic template update (paper Alg. 3): every ``interval_frames`` frames when conf > conf_th."""

    enabled: bool = True
    interval_frames: int = 150
    conf_th: float = 0.75


@dataclass(frozen=True)
class HealthConfig:
    """Confidence below ``uncertain_conf_th`` marks a frame uncertain (reported in every result).

    A selection whose first-frame score (``TSiamTPNTracker.selection_score``, measured with the
    size calibration) is below ``weak_selection_score`` is logged as a warning: the network hardly
    sees that target and the track is likely to fail."""

    uncertain_conf_th: float = 0.3
    weak_selection_score: float = 0.02


@dataclass(frozen=True)
class RecoveryConfig:
    """Lost-target handling, beyond the paper (off in the benchmark presets).

    After ``lost_after_frames`` consecutive uncertain frames the tracker reports ``lost``, returns to
    the last confident box and searches wider: each factor of ``widen_factors`` for
    ``frames_per_widen`` frames, then a coarse scan of the whole frame with the static template,
    ``scan_tiles_per_frame`` search-sized tiles per frame (tiles overlap by ``scan_overlap``), until
    a candidate scores above ``reacquire_conf_th``.
    """

    enabled: bool = False
    lost_after_frames: int = 10
    reacquire_conf_th: float = 0.5
    widen_factors: tuple[float, ...] = (7.5, 10.0)
    frames_per_widen: int = 5
    scan_tiles_per_frame: int = 2
    scan_overlap: float = 0.25


@dataclass(frozen=True)
class SizeCalibrationConfig:
    """Per-target box-size calibration, beyond the paper (off in the benchmark presets).

    At ``initialize`` the network boxes the target in its own first frame; the ratio of the given
    box's width and height to the network's (``strength`` its exponent, each gain at most
    ``max_gain`` either way) then scales every reported box about its centre. The operator's box
    convention (tight or loose, a rider with or without the bike) replaces the one the network
    learnt from its training annotations. Only the reported boxes change: the search state stays
    in the network's convention, so the track follows the same path as without calibration.
    Skipped (gains 1) unless most first-frame crops box the target; a width or height that the
    frame's edge cuts (the given box's, or the network's in most crops) keeps gain 1.
    """

    enabled: bool = False
    strength: float = 1.0
    max_gain: float = 1.5


@dataclass(frozen=True)
class ClassifierFitConfig:
    """First-frame classifier fit, beyond the paper (off in the benchmark presets).

    At ``initialize`` the network's final classification layer is refitted to the selected target
    (``tracker.runtime.classifier_fit``): logistic regression on its hidden features in the size
    calibration's 7 first-frame crops plus ``away_crops`` crops shifted 2.5 target sizes off it,
    ``steps`` Adam steps at ``learning_rate`` from the trained weights, ``l2`` the pull back to
    them. The refitted layer scores every later frame of that target. With
    ``max_selection_score`` set, only a target whose selection score is below it is refitted
    (needs ``size_calibration``, which measures that score); ``null``: every target. Needs a
    backend that exposes the head's hidden features (torch, onnx); elsewhere it is skipped.
    """

    enabled: bool = False
    max_selection_score: float | None = None
    steps: int = 50
    learning_rate: float = 0.01
    l2: float = 0.01
    away_crops: int = 4


@dataclass(frozen=True)
class NetworkInputConfig:
    """Crop resolutions fed to the network; ``None`` keeps the model's own (80 / 320 px).

    Smaller crops trade accuracy for speed: the per-frame cost grows with ``search_size``². Set both
    or neither; the crop factors (image context) stay as they are.
    """

    template_size: int | None = None
    search_size: int | None = None

    @property
    def sizes(self) -> tuple[int, int] | None:
        """(template, search) when set, else None."""
        if self.template_size is None or self.search_size is None:
            return None
        return (self.template_size, self.search_size)


@dataclass(frozen=True)
class TrackerConfig:
    """Everything the tracker's behaviour depends on; ``name`` is the preset it came from."""

    name: str = "default"
    hanning_factor: float = 0.01
    # Beyond the paper (0 = off): rank candidates by score × exp(−k·(size change · aspect change − 1))
    # against the previous box, so a look-alike of another shape does not win on its score alone.
    shape_penalty: float = 0.0
    crops: CropConfig = field(default_factory=CropConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    correction: CorrectionConfig = field(default_factory=CorrectionConfig)
    update: UpdateConfig = field(default_factory=UpdateConfig)
    health: HealthConfig = field(default_factory=HealthConfig)
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    size_calibration: SizeCalibrationConfig = field(default_factory=SizeCalibrationConfig)
    classifier_fit: ClassifierFitConfig = field(default_factory=ClassifierFitConfig)
    network: NetworkInputConfig = field(default_factory=NetworkInputConfig)

    def __post_init__(self) -> None:
        rec = self.recovery
        net = self.network
        fit = self.classifier_fit
        checks = [
            ("hanning_factor", 0.0 <= self.hanning_factor <= 1.0, "in [0, 1]"),
            ("shape_penalty", 0.0 <= self.shape_penalty <= 10.0, "in [0, 10]"),
            ("crops.template_factor", self.crops.template_factor > 0, "> 0"),
            ("crops.search_factor", self.crops.search_factor > 0, "> 0"),
            # the least box size reported: beyond a few dozen pixels it inflates every small target
            ("crops.clip_margin_px", 0.0 <= self.crops.clip_margin_px <= 64.0, "in [0, 64]"),
            ("smoothing.alpha", 0.0 < self.smoothing.alpha <= 1.0, "in (0, 1]"),
            ("correction.theta_d", self.correction.theta_d > 0, "> 0"),
            ("correction.theta_s", self.correction.theta_s > 1, "> 1"),
            (
                "correction.max_corrections",
                self.correction.max_corrections is None or self.correction.max_corrections >= 0,
                "≥ 0 or null",
            ),
            ("update.interval_frames", self.update.interval_frames >= 1, "≥ 1"),
            ("update.conf_th", 0.0 <= self.update.conf_th <= 1.0, "in [0, 1]"),
            ("health.uncertain_conf_th", 0.0 <= self.health.uncertain_conf_th <= 1.0, "in [0, 1]"),
            ("health.weak_selection_score", 0.0 <= self.health.weak_selection_score <= 1.0, "in [0, 1]"),
            ("recovery.lost_after_frames", rec.lost_after_frames >= 1, "≥ 1"),
            ("recovery.reacquire_conf_th", 0.0 <= rec.reacquire_conf_th <= 1.0, "in [0, 1]"),
            (
                "recovery.widen_factors",
                all(f > self.crops.search_factor for f in rec.widen_factors),
                "each > crops.search_factor",
            ),
            ("recovery.frames_per_widen", rec.frames_per_widen >= 1, "≥ 1"),
            ("recovery.scan_tiles_per_frame", rec.scan_tiles_per_frame >= 1, "≥ 1"),
            ("recovery.scan_overlap", 0.0 <= rec.scan_overlap < 1.0, "in [0, 1)"),
            ("size_calibration.strength", 0.0 <= self.size_calibration.strength <= 1.0, "in [0, 1]"),
            ("size_calibration.max_gain", 1.0 <= self.size_calibration.max_gain <= 4.0, "in [1, 4]"),
            ("classifier_fit.steps", 1 <= fit.steps <= 1000, "in [1, 1000]"),
            ("classifier_fit.learning_rate", 0.0 < fit.learning_rate <= 1.0, "in (0, 1]"),
            ("classifier_fit.l2", fit.l2 >= 0.0, "≥ 0"),
            ("classifier_fit.away_crops", 0 <= fit.away_crops <= 4, "in [0, 4]"),
            (
                "classifier_fit.max_selection_score",
                # a fit switched off needs no score: `base: follow` with the calibration off had
                # been refused for the fit's threshold, whatever classifier_fit.enabled said
                not fit.enabled
                or fit.max_selection_score is None
                or (0.0 <= fit.max_selection_score <= 1.0 and self.size_calibration.enabled),
                "null, or in [0, 1] with size_calibration.enabled (which measures the score)",
            ),
            (
                "network",
                (net.template_size is None) == (net.search_size is None),
                "template_size and search_size both set or both null",
            ),
            (
                "network.template_size",
                net.template_size is None or (net.template_size >= 32 and net.template_size % 16 == 0),
                "null or a multiple of 16, ≥ 32",
            ),
            (
                "network.search_size",
                net.search_size is None or (net.search_size >= 64 and net.search_size % 16 == 0),
                "null or a multiple of 16, ≥ 64",
            ),
        ]
        for name, ok, allowed in checks:
            if not ok:
                raise TrackerConfigError(f"tracker config {self.name!r}: {name} must be {allowed}")


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _resolve(path: Path, seen: tuple[Path, ...]) -> dict[str, Any]:
    if path in seen:
        raise TrackerConfigError(f"tracker config: circular 'base' chain through {path}")
    try:
        data = load_yaml_file(path, TrackerConfigError) or {}
    except FileNotFoundError:
        raise TrackerConfigError(f"tracker config file not found: {path}") from None
    if not isinstance(data, dict):
        raise TrackerConfigError(f"{path}: expected a mapping at the top level")
    base = data.pop("base", None)
    if base is None:
        return data
    text = str(base)
    base_path = path.parent / text if text.endswith((".yaml", ".yml")) else _preset_path(text)
    return _merge(_resolve(base_path.resolve(), (*seen, path)), data)


def _preset_path(name: str) -> Path:
    return PRESET_DIR / f"{name}.yaml"


def tracker_config_from_dict(data: dict[str, Any]) -> TrackerConfig:
    """Build and validate a :class:`TrackerConfig` from a (merged) mapping."""
    return build_dataclass(TrackerConfig, data, "tracker config", TrackerConfigError)


def load_tracker_config(preset_or_path: str | Path = "default") -> TrackerConfig:
    """Load a preset by name (``"uav123"``, ``"follow"``, ...) or a YAML file by path.

    The file's ``base`` key (a preset name, or a ``.yaml`` path relative to the file) is loaded first and
    the file's keys override it; ``name`` defaults to the file's stem.
    """
    text = str(preset_or_path)
    path = Path(text) if text.endswith((".yaml", ".yml")) else _preset_path(text)
    if not path.is_file():
        raise TrackerConfigError(f"unknown tracker preset or file {text!r}; presets: {', '.join(PRESETS)}")
    data = _resolve(path.resolve(), ())
    data.setdefault("name", path.stem)
    try:
        return tracker_config_from_dict(data)
    except TrackerConfigError as exc:
        raise TrackerConfigError(f"{path}: {exc}") from None


def with_overrides(cfg: TrackerConfig, overrides: dict[str, Any]) -> TrackerConfig:
    """A copy of ``cfg`` with nested overrides (``{"update": {"enabled": False}}``), validated."""
    return tracker_config_from_dict(_merge(dataclasses.asdict(cfg), overrides))
