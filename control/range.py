"""Horizontal range to the target: flat-ground intersection fused with the known target size."""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass

import numpy as np

from control.bearing import BearingModel, bearing_of
from control.config import RangeConfig, TargetSize
from control.rotations import Matrix

_BORDER_PX = 1.0


@dataclass(frozen=True)
class RangeEstimate:
    """One fused horizontal range with its sigma, the two sources (None = unavailable) and a note."""

    range_m: float
    sigma_m: float
    ground_m: float | None
    size_m: float | None
    note: str = ""


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b)))


def axis_tilt_rad(
    line_of_sight: np.ndarray, edge_a: np.ndarray, edge_b: np.ndarray, horizontal: bool
) -> float:
    """Angle between the box axis from ray ``edge_a`` to ray ``edge_b`` and the world direction the
    target's known size lies along, seen across the line of sight: the horizontal (``horizontal``,
    a car's width) or the vertical (a person's height). Camera roll tilts it by the roll; a box far
    off centre in a pitched camera a little too. 0 when looking straight down (no horizon)."""
    across = np.cross(line_of_sight, np.array([0.0, 0.0, 1.0]))  # horizontal, across the sight line
    axis = edge_b - edge_a
    n_across, n_axis = float(np.linalg.norm(across)), float(np.linalg.norm(axis))
    if n_across < 1e-9 or n_axis < 1e-12:
        return 0.0
    c = min(abs(float(axis @ across)) / (n_across * n_axis), 1.0)
    return math.acos(c) if horizontal else math.asin(c)


def ground_range(
    depression_rad: float, height_agl_m: float, depth_m: float, fy_px: float, cfg: RangeConfig
) -> tuple[float, float] | None:
    """Range and sigma from the ray to the target's ground contact (box bottom) hitting flat ground."""
    if depression_rad < math.radians(cfg.min_depression_deg) or height_agl_m <= 0.0:
        return None
    tan_d = math.tan(depression_rad)
    r_contact = height_agl_m / tan_d
    # the box bottom is the near edge of the target's footprint; its centre is half a depth further
    r = r_contact + depth_m / 2.0
    sigma_angle = cfg.box_sigma_px / fy_px
    d_angle = height_agl_m / math.sin(depression_rad) ** 2 * sigma_angle
    d_height = cfg.height_sigma_m / tan_d
    sigma = math.sqrt(d_angle**2 + d_height**2 + (cfg.ground_rel_sigma * r) ** 2)
    return r, sigma


def top_range(
    depression_rad: float, height_agl_m: float, target: TargetSize, fy_px: float, cfg: RangeConfig
) -> tuple[float, float] | None:
    """Range and sigma from the ray to the top of a standing target (a person's head, ``size_m``
    above the ground) hitting that height: what a box whose lower part is hidden still shows. A
    target lower than that (a person sitting) reads nearer, never further."""
    drop_m = height_agl_m - target.size_m
    if depression_rad < math.radians(cfg.min_depression_deg) or drop_m <= 0.0:
        return None
    tan_d = math.tan(depression_rad)
    # seen from above the box's top is the target's far top edge: its centre is half a depth nearer
    r = max(drop_m / tan_d - target.depth_m / 2.0, 0.0)
    d_angle = drop_m / math.sin(depression_rad) ** 2 * cfg.box_sigma_px / fy_px
    d_height = math.hypot(cfg.height_sigma_m, target.size_rel_sigma * target.size_m) / tan_d
    return r, math.sqrt(d_angle**2 + d_height**2 + (cfg.ground_rel_sigma * r) ** 2)


def size_range(
    angle_rad: float,
    extent_px: float,
    depression_rad: float,
    target: TargetSize,
    cfg: RangeConfig,
    tilt_rad: float = 0.0,
) -> tuple[float, float] | None:
    """Range and sigma from the angle a known target size subtends; ``tilt_rad`` (``axis_tilt_rad``)
    adds the other dimensions a tilted box also spans: its sigma grows, and beyond
    ``cfg.max_size_tilt_deg`` there is no size range (a car's box in a 30° bank ranged it 23-31 %
    short, 3 sigma off)."""
    if angle_rad <= 0.0 or extent_px <= 0.0 or tilt_rad > math.radians(cfg.max_size_tilt_deg):
        return None
    offset_m = 0.0
    if target.axis == "height":
        # looking down, the box height spans the standing height foreshortened plus some depth
        d = max(depression_rad, 0.0)
        extent_m = target.size_m * math.cos(d) + target.depth_m * math.sin(d)
    else:
        # the widest part of the box is the target's near face (seen from behind); its centre is
        # half a depth further
        extent_m = target.size_m
        offset_m = target.depth_m / 2.0
    slant = extent_m / (2.0 * math.tan(angle_rad / 2.0))
    r = slant * math.cos(depression_rad) + offset_m
    rel = math.hypot(target.size_rel_sigma, math.sqrt(2.0) * cfg.box_sigma_px / extent_px, math.tan(tilt_rad))
    return r, r * rel


def estimate_range(
    model: BearingModel,
    box: tuple[float, float, float, float],
    r_ned_body: Matrix,
    gimbal: tuple[float, float, float],
    image_size: tuple[int, int] | None,
    height_agl_m: float | None,
    target: TargetSize,
    cfg: RangeConfig,
    predicted: tuple[float, float] | None,
    hidden_bottom: bool = False,
) -> RangeEstimate | None:
    """Fuse ground and size ranges for one box ``(x, y, w, h)``; None when neither is usable.
    ``hidden_bottom`` (a height-measured target's box cut from below, :class:`HiddenBottomCheck`):
    the range from the box's top alone (:func:`top_range`)."""
    x, y, w, h = box
    cx, cy = x + w / 2.0, y + h / 2.0
    # centre, bottom and top; a width-measured target's left and right edges too
    pts = [[cx, cy], [cx, y + h], [cx, y]]
    if target.axis == "height":
        extent_px = h
    else:
        pts += [[x, cy], [x + w, cy]]
        extent_px = w
    rays = model.rays_ned(pts, r_ned_body, gimbal, image_size)
    # the two ends of the measured extent: top and bottom, or left and right
    edge_a, edge_b = (rays[2], rays[1]) if target.axis == "height" else (rays[3], rays[4])
    depression_centre = -bearing_of(rays[0]).elevation_rad
    depression_bottom = -bearing_of(rays[1]).elevation_rad
    depression_top = -bearing_of(rays[2]).elevation_rad
    width, height = image_size or (model.camera.width_px, model.camera.height_px)
    fy = float(model.camera.k_for(image_size)[1, 1])  # as the rays see it (square pixels kept)
    if hidden_bottom and target.axis == "height":
        if y <= _BORDER_PX:
            return None  # the top cut by the image border too: nothing of the target's size is left
        top = top_range(depression_top, height_agl_m or 0.0, target, fy, cfg)
        if top is None or not 0.0 < top[0] <= cfg.max_range_m:
            return None
        return RangeEstimate(top[0], top[1], None, None, "lower part of the box hidden: range from its top")
    # a box cut by the image border no longer shows the target's ground contact or full size
    cut_bottom = y + h >= height - _BORDER_PX
    cut_size = (
        (y <= _BORDER_PX or cut_bottom)
        if target.axis == "height"
        else (x <= _BORDER_PX or x + w >= width - _BORDER_PX)
    )
    # the box's bottom edge is the ground contact only while it lies below its top in the world: a
    # camera looking straight down at someone behind or beside the point below it sees the head
    # there (ranged 3.7 m for 2.5 m)
    ground = (
        ground_range(depression_bottom, height_agl_m, target.depth_m, fy, cfg)
        if height_agl_m is not None and not cut_bottom and depression_bottom > depression_top
        else None
    )
    size = (
        None
        if cut_size
        else size_range(
            _angle_between(edge_a, edge_b),
            extent_px,
            depression_centre,
            target,
            cfg,
            axis_tilt_rad(rays[0], edge_a, edge_b, horizontal=target.axis != "height"),
        )
    )
    cands = [c for c in (ground, size) if c is not None and 0.0 < c[0] <= cfg.max_range_m]
    ground = ground if ground in cands else None
    size = size if size in cands else None
    g_m = ground[0] if ground else None
    s_m = size[0] if size else None
    if ground and size:
        diff = abs(ground[0] - size[0])
        if diff <= cfg.agreement_sigma * math.hypot(ground[1], size[1]):
            w_g, w_s = 1.0 / ground[1] ** 2, 1.0 / size[1] ** 2
            r = (w_g * ground[0] + w_s * size[0]) / (w_g + w_s)
            return RangeEstimate(r, 1.0 / math.sqrt(w_g + w_s), g_m, s_m)
        choice = _choose(ground, size, cfg.prefer_on_disagreement, predicted)
        name = "ground" if choice is ground else "size"
        note = f"ground {ground[0]:.1f} m and size {size[0]:.1f} m disagree: using {name}"
        return RangeEstimate(choice[0], choice[1], g_m, s_m, note)
    if ground:
        return RangeEstimate(ground[0], ground[1], g_m, None)
    if size:
        return RangeEstimate(size[0], size[1], None, s_m)
    return None


def _choose(
    ground: tuple[float, float],
    size: tuple[float, float],
    prefer: str,
    predicted: tuple[float, float] | None,
) -> tuple[float, float]:
    if prefer == "ground":
        return ground
    if prefer == "size":
        return size
    if predicted is not None:
        return ground if abs(ground[0] - predicted[0]) <= abs(size[0] - predicted[0]) else size
    return ground if ground[1] <= size[1] else size


class HiddenBottomCheck:
    """Tells a box whose lower part is hidden (a person walking behind a wall, a parked car, a bush)
    by its shape, for targets measured along their height: a box markedly squatter than this
    target's boxes of the last ``window_s`` has lost its ground contact and its full height, so
    neither the ground nor the size range can be read from it (both read far, and the vehicle
    closed in by metres); :func:`top_range` still can. Boxes cut by the image border, or tilted
    (the camera rolled in a turn squeezes the box's height/width with nothing hidden), neither
    count as hidden nor set the normal shape."""

    MIN_SAMPLES = 8
    # for normal boxes shorter than this a pixel of rounding moves the aspect by 5 % and more: a
    # far target's box jitters past any threshold without being cut
    MIN_HEIGHT_PX = 24.0

    def __init__(self, drop: float, window_s: float) -> None:
        self.drop = drop
        self.window_s = window_s
        self._aspects: deque[tuple[float, float, float]] = deque()  # (t, height/width, height)
        self._hidden = False

    def reset(self) -> None:
        self._aspects.clear()
        self._hidden = False

    def hidden(self, t_s: float, w_px: float, h_px: float, not_judged: bool) -> bool:
        """Whether this box (``w_px`` × ``h_px`` at ``t_s``) looks cut from below; ``not_judged``:
        cut by the image border or tilted (neither hidden nor a sample of the normal shape)."""
        if not_judged:
            return self._hidden  # one rolled or cut frame neither ends an occlusion nor is a sample
        aspect = h_px / w_px
        hidden = False
        judged = self.drop > 0.0 and len(self._aspects) >= self.MIN_SAMPLES
        if judged and statistics.median(h for _, _, h in self._aspects) >= self.MIN_HEIGHT_PX:
            hidden = aspect < (1.0 - self.drop) * statistics.median(a for _, a, _ in self._aspects)
        if hidden:
            self._hidden = True
            return True
        if self._hidden:
            # out from behind it: the shape before the occlusion is stale by now, and the last
            # frames before it were already part-hidden
            self.reset()
        self._aspects.append((t_s, aspect, h_px))
        while self._aspects[0][0] < t_s - self.window_s:
            self._aspects.popleft()
        return False


def box_axis_tilt_rad(
    model: BearingModel,
    box: tuple[float, float, float, float],
    r_ned_body: Matrix,
    gimbal: tuple[float, float, float],
    image_size: tuple[int, int] | None,
) -> float:
    """How far the box's vertical axis leans from the world's vertical across the line of sight
    (:func:`axis_tilt_rad`): the camera's roll in a banked turn."""
    x, y, w, h = box
    cx, cy = x + w / 2.0, y + h / 2.0
    rays = model.rays_ned([[cx, cy], [cx, y], [cx, y + h]], r_ned_body, gimbal, image_size)
    return axis_tilt_rad(rays[0], rays[1], rays[2], horizontal=False)


def unleaned_size(w_px: float, h_px: float, tilt_rad: float) -> tuple[float, float]:
    """Width and height of an upright rectangle whose bounding box, leaning by ``tilt_rad`` in the
    image (camera roll, or perspective off the image centre), is ``w_px`` × ``h_px``: the lean
    alone squeezes a person's box (a 10° lean: 31 % squatter) with nothing hidden."""
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    det = c * c - s * s
    if det <= 0.1:
        return w_px, h_px  # beyond ~40°: no longer invertible; the caller does not judge such boxes
    return max((c * w_px - s * h_px) / det, 1e-6), max((c * h_px - s * w_px) / det, 1e-6)
