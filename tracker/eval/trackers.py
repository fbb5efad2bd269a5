"""Trackers the toolkit can run, behind one pytracking-style interface.

Every adapter has ``initialize(frame_rgb, box_xywh)`` and ``track(frame_rgb) -> TrackResult``.
OpenCV trackers take BGR images and integer boxes, so the adapters convert; when an OpenCV tracker
reports failure the adapter returns the previous box with state LOST (the one-pass protocol of the
standard toolkits keeps the last box rather than dropping the frame).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from tracker.types import Box, TrackResult, TrackState

log = logging.getLogger(__name__)

# OpenCV's type stubs lack the tracker classes; look them up untyped.
_cv2: Any = cv2

VITTRACK_MODEL = "vittrack.onnx"
NANOTRACK_BACKBONE = "nanotrackv2_backbone_sim.onnx"
NANOTRACK_HEAD = "nanotrackv2_head_sim.onnx"


class TrackerUnavailableError(RuntimeError):
    """A tracker cannot be built here (missing model file, OpenCV build, or package)."""


class Tracker(Protocol):
    """What the runner and the benchmark need from a tracker."""

    def initialize(self, frame_rgb: np.ndarray, box_xywh: tuple[float, float, float, float]) -> None: ...

    def track(self, frame_rgb: np.ndarray) -> TrackResult: ...


@dataclass(frozen=True)
class TrackerOptions:
    """Settings a tracker factory may use.

    ``peer_models_dir``: folder of the OpenCV peer ONNX models. ``backend``, ``threads``: T-SiamTPN
    inference backend and its intra-op threads. ``preset``: T-SiamTPN tracker preset (``None`` =
    ``default``). ``weights`` / ``siamtpn_weights``: safetensors files (``None`` = shipped default /
    untrained baseline).
    """

    peer_models_dir: Path | None = None
    backend: str = "auto"
    threads: int = 1
    preset: str | None = None
    weights: Path | None = None
    siamtpn_weights: Path | None = None


def _int_rect(box: tuple[float, float, float, float], shape: tuple[int, ...]) -> tuple[int, int, int, int]:
    """Round a box to the integer rect OpenCV wants, at least 1 px wide and high."""
    if not all(math.isfinite(v) for v in box):
        raise ValueError(f"initial box must be finite, got {box}")
    x, y, w, h = (round(v) for v in box)
    if w < 1 or h < 1:
        raise ValueError(f"initial box must have positive size, got {box}")
    if x >= shape[1] or y >= shape[0] or x + w <= 0 or y + h <= 0:
        raise ValueError(f"initial box {box} lies outside the {shape[1]}x{shape[0]} frame")
    return x, y, w, h


class OpenCVTracker:
    """Adapter for an OpenCV ``cv2.Tracker`` made by ``factory`` (a fresh one per sequence)."""

    def __init__(self, factory: Callable[[], Any], has_score: bool) -> None:
        self._factory = factory
        self._has_score = has_score
        self._impl: Any = None
        self._last: Box | None = None
        self._frame_index = 0

    def initialize(self, frame_rgb: np.ndarray, box_xywh: tuple[float, float, float, float]) -> None:
        rect = _int_rect(box_xywh, frame_rgb.shape)
        self._impl = self._factory()
        self._impl.init(cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR), rect)
        self._last = Box(*(float(v) for v in box_xywh))
        self._frame_index = 0

    def track(self, frame_rgb: np.ndarray) -> TrackResult:
        if self._impl is None or self._last is None:
            raise RuntimeError("track() called before initialize()")
        ok, rect = self._impl.update(cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR))
        self._frame_index += 1
        score = float(self._impl.getTrackingScore()) if self._has_score else (1.0 if ok else 0.0)
        score = min(max(score, 0.0), 1.0) if math.isfinite(score) else 0.0
        box = Box(*(float(v) for v in rect)) if ok else self._last
        if ok and (box.w <= 0 or box.h <= 0):
            ok, box = False, self._last
        self._last = box
        state = TrackState.TRACKING if ok else TrackState.LOST
        return TrackResult(box=box, confidence=score, state=state, frame_index=self._frame_index)


def _peer_file(options: TrackerOptions, name: str) -> str:
    if options.peer_models_dir is None:
        raise TrackerUnavailableError(f"{name} is needed: pass --peer-models DIR (e.g. ../shared/peers)")
    path = options.peer_models_dir / name
    if not path.is_file():
        raise TrackerUnavailableError(f"peer model {path} not found")
    return str(path)


def _vittrack(options: TrackerOptions) -> Tracker:
    if not hasattr(cv2, "TrackerVit"):
        raise TrackerUnavailableError(f"OpenCV {cv2.__version__} has no TrackerVit")
    params = _cv2.TrackerVit_Params()
    params.net = _peer_file(options, VITTRACK_MODEL)
    return OpenCVTracker(lambda: _cv2.TrackerVit_create(params), has_score=True)


def _nanotrack(options: TrackerOptions) -> Tracker:
    if not hasattr(cv2, "TrackerNano"):
        raise TrackerUnavailableError(f"OpenCV {cv2.__version__} has no TrackerNano")
    params = _cv2.TrackerNano_Params()
    params.backbone = _peer_file(options, NANOTRACK_BACKBONE)
    params.neckhead = _peer_file(options, NANOTRACK_HEAD)
    return OpenCVTracker(lambda: _cv2.TrackerNano_create(params), has_score=True)


def _mil(options: TrackerOptions) -> Tracker:
    return OpenCVTracker(_cv2.TrackerMIL_create, has_score=False)


def _contrib(name: str) -> Callable[[TrackerOptions], Tracker]:
    """KCF / CSRT exist only in opencv-contrib builds (``cv2.TrackerKCF_create``)."""

    def build(options: TrackerOptions) -> Tracker:
        factory = getattr(cv2, f"Tracker{name}_create", None)
        if factory is None:
            raise TrackerUnavailableError(
                f"{name.lower()} needs opencv-contrib: cv2.Tracker{name}_create is missing "
                f"in OpenCV {cv2.__version__}"
            )
        return OpenCVTracker(factory, has_score=False)

    return build


# Dataset format → the tracker preset tuned for that benchmark (configs/tracker/).
FORMAT_PRESETS = {
    "uav123": "uav123",
    "uav123_10fps": "uav123_10fps",
    "uav20l": "uav20l",
    "uavdt": "uavdt",
    "uavtrack112": "uavtrack112",
    "uavtrack112l": "uavtrack112l",
    "dtb70": "dtb70",
    "otb": "otb100",
    "lasot": "lasot",
    "got10k": "got10k",
}


UNTRAINED_SEED = 0


def _load_network(weights: Path | None, baseline: bool) -> Any:
    from tracker.model import build_model, load_model_config
    from tracker.model.builder import CONFIG_DIR
    from tracker.model.weights import load_default_model, load_model

    if weights is not None:
        return load_model(weights)[0]
    if baseline:
        log.warning("siamtpn: no --siamtpn-weights given, using an UNTRAINED SiamTPN network (seed 0)")
        import torch

        # one untrained network every run (it scored differently each time: AUC 1.49, then 1.63)
        with torch.random.fork_rng():
            torch.manual_seed(UNTRAINED_SEED)
            return build_model(load_model_config(CONFIG_DIR / "siamtpn.yaml")).eval()
    return load_default_model()[0]


def _tsiamtpn(baseline: bool) -> Callable[[TrackerOptions], Tracker]:
    """The project's tracker (``baseline``: the SiamTPN network and preset), imported only when
    asked for, since it pulls in torch."""

    def build(options: TrackerOptions) -> Tracker:
        try:
            from tracker.runtime.config import load_tracker_config
            from tracker.runtime.factory import tracker_on
        except ImportError as exc:
            raise TrackerUnavailableError(f"the T-SiamTPN runtime is not available: {exc}") from exc
        preset = "siamtpn" if baseline else (options.preset or "default")
        weights = options.siamtpn_weights if baseline else options.weights
        model = None if options.backend == "pixel" else _load_network(weights, baseline)
        return tracker_on(model, load_tracker_config(preset), options.backend, options.threads)

    return build


TRACKERS: dict[str, Callable[[TrackerOptions], Tracker]] = {
    "tsiamtpn": _tsiamtpn(baseline=False),
    "siamtpn": _tsiamtpn(baseline=True),
    "vittrack": _vittrack,
    "nanotrack": _nanotrack,
    "mil": _mil,
    "kcf": _contrib("KCF"),
    "csrt": _contrib("CSRT"),
}


def has_opencv_contrib() -> bool:
    """True when this OpenCV build has the contrib trackers (KCF, CSRT)."""
    return hasattr(cv2, "TrackerCSRT_create")


def make_tracker(name: str, options: TrackerOptions) -> Tracker:
    """Build the tracker ``name``; raises :class:`TrackerUnavailableError` with the reason when it can't."""
    if name not in TRACKERS:
        raise ValueError(f"unknown tracker {name!r}; choose from {', '.join(TRACKERS)}")
    return TRACKERS[name](options)
