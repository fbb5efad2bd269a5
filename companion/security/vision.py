"""Is this camera frame fit to steer by? Black/blank frames and a frozen camera are faults, not a
lost target: the daemon then holds (zero velocity) instead of coasting on the last estimate.

A frozen camera re-delivers the same buffer. A live sensor never yields two bit-identical frames
(noise), but a rendered simulator does whenever its picture does not change, so "frozen" needs a
textured picture that stayed exactly the same while the vehicle moved or turned. Low-texture views
are not checked (documented limitation).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VisionGuardConfig:
    dark_mean_max: float = 8.0  # mean grey level at or below this and flat: a black frame
    bright_mean_min: float = 247.0  # at or above this and flat: a saturated/blank frame
    flat_std_max: float = 2.0  # grey-level spread below this counts as flat
    textured_std_min: float = 8.0  # frozen-camera check only on pictures with at least this spread
    frozen_after_s: float = 0.3  # identical frames for this long (with motion) = frozen camera
    frozen_turn_rad: float = math.radians(0.5)  # attitude change that must show in the picture
    frozen_move_m: float = 0.1  # position change that must show in the picture


@dataclass(frozen=True)
class Pose:
    """Vehicle position (NED, m) and attitude (rad) when the frame was taken; NaN = unknown."""

    north_m: float
    east_m: float
    down_m: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


def _angle_diff(a: float, b: float) -> float:
    return abs(math.atan2(math.sin(a - b), math.cos(a - b)))


def moved(a: Pose, b: Pose, cfg: VisionGuardConfig) -> bool:
    """True if the vehicle turned or moved measurably between ``a`` and ``b`` (unknowns ignored)."""
    turns = [
        _angle_diff(x, y)
        for x, y in ((a.roll_rad, b.roll_rad), (a.pitch_rad, b.pitch_rad), (a.yaw_rad, b.yaw_rad))
        if math.isfinite(x) and math.isfinite(y)
    ]
    if turns and max(turns) >= cfg.frozen_turn_rad:
        return True
    deltas = [
        (x - y)
        for x, y in ((a.north_m, b.north_m), (a.east_m, b.east_m), (a.down_m, b.down_m))
        if math.isfinite(x) and math.isfinite(y)
    ]
    return bool(deltas) and math.sqrt(sum(d * d for d in deltas)) >= cfg.frozen_move_m


class VisionGuard:
    """Feed every frame to :meth:`check`; it returns why the frame is unusable, or None."""

    def __init__(self, cfg: VisionGuardConfig | None = None) -> None:
        self.cfg = cfg or VisionGuardConfig()
        self._digest = b""
        self._run_start_s = math.nan
        self._run_pose: Pose | None = None
        self._last: np.ndarray | None = None

    def reset(self) -> None:
        self._last = None
        self._digest = b""
        self._run_start_s = math.nan
        self._run_pose = None

    def check(self, image_rgb: np.ndarray, t_s: float, pose: Pose | None) -> str | None:
        cfg = self.cfg
        # a coarse grid is enough: sensor noise or any scene change alters many of its pixels
        sample = np.ascontiguousarray(image_rgb[::4, ::4])
        grey = sample.mean(axis=2)
        mean, std = float(grey.mean()), float(grey.std())
        if std < cfg.flat_std_max and mean <= cfg.dark_mean_max:
            return f"black frame (mean grey {mean:.1f})"
        if std < cfg.flat_std_max and mean >= cfg.bright_mean_min:
            return f"blank saturated frame (mean grey {mean:.1f})"
        if std < cfg.textured_std_min:
            # a low-texture view (fog, sky, a flat rendered scene) can look the same from anywhere
            self.reset()
            return None
        digest = hashlib.blake2b(sample.tobytes(), digest_size=16).digest()
        same = digest == self._digest and self._last is not None and np.array_equal(image_rgb, self._last)
        self._last = image_rgb
        if not same or not math.isfinite(self._run_start_s):
            self._digest, self._run_start_s, self._run_pose = digest, t_s, pose
            return None
        same_for_s = t_s - self._run_start_s
        if (
            same_for_s >= cfg.frozen_after_s
            and pose is not None
            and self._run_pose is not None
            and moved(self._run_pose, pose, cfg)
        ):
            return f"camera frozen: the same image for {same_for_s:.2f} s while the vehicle moved"
        return None
