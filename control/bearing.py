"""Bearing of a pixel in NED: undistorted camera ray rotated by gimbal, mount and vehicle attitude."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from control.camera import CameraModel
from control.config import CameraConfig
from control.rotations import CAMERA_TO_BODY_AXES, Matrix, euler_to_matrix, wrap_pi


@dataclass(frozen=True)
class Bearing:
    """Direction of a ray in NED: azimuth clockwise from north (wrapped to [-pi, pi)) and elevation
    above the horizon (negative below)."""

    azimuth_rad: float
    elevation_rad: float


def bearing_of(ray_ned: npt.NDArray[np.float64]) -> Bearing:
    n, e, d = (float(v) for v in ray_ned)
    return Bearing(wrap_pi(math.atan2(e, n)), math.atan2(-d, math.hypot(n, e)))


class BearingModel:
    """Camera model plus mount: turns pixels and attitudes into NED rays."""

    def __init__(self, cfg: CameraConfig) -> None:
        self.camera = CameraModel(cfg)
        self._r_body_mount = euler_to_matrix(
            math.radians(cfg.mount_roll_deg),
            math.radians(cfg.mount_pitch_deg),
            math.radians(cfg.mount_yaw_deg),
        )
        self.mount_yaw_rad = math.radians(cfg.mount_yaw_deg)

    def camera_to_body(
        self, gimbal_roll_rad: float = 0.0, gimbal_pitch_rad: float = 0.0, gimbal_yaw_rad: float = 0.0
    ) -> Matrix:
        """Rotation of camera-frame vectors into body FRD (mount, then gimbal, then axis swap)."""
        r_mount_gimbal = euler_to_matrix(gimbal_roll_rad, gimbal_pitch_rad, gimbal_yaw_rad)
        return self._r_body_mount @ r_mount_gimbal @ CAMERA_TO_BODY_AXES

    def rays_ned(
        self,
        points_px: npt.ArrayLike,
        r_ned_body: Matrix,
        gimbal: tuple[float, float, float] = (0.0, 0.0, 0.0),
        image_size: tuple[int, int] | None = None,
    ) -> npt.NDArray[np.float64]:
        """Unit NED rays (N, 3) through pixels (N, 2) for a vehicle attitude and gimbal angles."""
        rays_cam = self.camera.rays(points_px, image_size)
        r = r_ned_body @ self.camera_to_body(*gimbal)
        return rays_cam @ r.T

    def bearing(
        self,
        u_px: float,
        v_px: float,
        r_ned_body: Matrix,
        gimbal: tuple[float, float, float] = (0.0, 0.0, 0.0),
        image_size: tuple[int, int] | None = None,
    ) -> Bearing:
        return bearing_of(self.rays_ned([[u_px, v_px]], r_ned_body, gimbal, image_size)[0])
