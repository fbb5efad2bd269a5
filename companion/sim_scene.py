"""Simulator-only: a box-shaped target on flat ground drawn on grey, seen from the fake autopilot.

Only geometry matters here (the oracle tracker reads the projected box); the textured world in
``sim_tests/world`` is what the closed-loop and network tests render.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from control.camera import CameraModel
from control.config import CameraConfig
from control.rotations import CAMERA_TO_BODY_AXES, euler_to_matrix
from sim_tests.fake_autopilot import VehicleSnapshot
from tracker.types import Box


@dataclass
class BoxScene:
    path: Callable[[float], tuple[float, float]]  # t -> (north, east) of the target's foot
    width_px: int = 320
    height_px: int = 180
    hfov_deg: float = 90.0
    mount_pitch_deg: float = -35.0
    size_m: tuple[float, float, float] = (0.5, 0.5, 1.7)  # along north, east, up
    hidden: Callable[[float], bool] = lambda t: False

    def __post_init__(self) -> None:
        cam = CameraConfig(
            width_px=self.width_px,
            height_px=self.height_px,
            hfov_deg=self.hfov_deg,
            mount_pitch_deg=self.mount_pitch_deg,
        )
        self._camera = CameraModel(cam)
        self.image_size = (self.width_px, self.height_px)
        self._r_body_cam = euler_to_matrix(0.0, math.radians(self.mount_pitch_deg), 0.0) @ CAMERA_TO_BODY_AXES

    def target_position_ned_m(self, t_s: float) -> tuple[float, float, float]:
        n, e = self.path(t_s)
        return (n, e, 0.0)

    def truth(self, t_s: float, v: VehicleSnapshot) -> Box | None:
        if self.hidden(t_s):
            return None
        n, e = self.path(t_s)
        sn, se, su = self.size_m
        corners = np.array(
            [[n + a * sn / 2, e + b * se / 2, -c * su] for a in (-1, 1) for b in (-1, 1) for c in (0, 1)]
        )
        r_ned_cam = euler_to_matrix(v.roll_rad, v.pitch_rad, v.yaw_rad) @ self._r_body_cam
        rel = corners - np.array(v.position_ned_m)
        cam = rel @ r_ned_cam  # rows: camera-frame coordinates
        if np.any(cam[:, 2] <= 0.1):
            return None
        px = self._camera.project(cam)
        x0, y0 = px.min(axis=0)
        x1, y1 = px.max(axis=0)
        x0, y0 = max(0.0, x0), max(0.0, y0)
        x1, y1 = min(float(self.width_px), x1), min(float(self.height_px), y1)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return None
        return Box(float(x0), float(y0), float(x1 - x0), float(y1 - y0))

    def render(self, t_s: float, vehicle: VehicleSnapshot) -> tuple[np.ndarray, Box | None]:
        img = np.full((self.height_px, self.width_px, 3), 110, np.uint8)
        box = self.truth(t_s, vehicle)
        if box is not None:
            cv2.rectangle(
                img, (int(box.x), int(box.y)), (int(box.x + box.w), int(box.y + box.h)), (200, 40, 40), -1
            )
        return img, box
