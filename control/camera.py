"""Pinhole camera with OpenCV distortion: pixels to unit rays in the camera frame, and back."""

from __future__ import annotations

import dataclasses
import logging
import math

import cv2
import numpy as np
import numpy.typing as npt

from control.config import CameraConfig

log = logging.getLogger(__name__)

# Iterate the undistortion to convergence: OpenCV's default is 5 fixed iterations.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-10)


class CameraModel:
    """Intrinsics ``K`` and distortion ``dist`` for one image resolution."""

    def __init__(self, cfg: CameraConfig) -> None:
        self._cfg = cfg
        w, h = cfg.width_px, cfg.height_px
        if cfg.fx_px is not None:
            fx = cfg.fx_px
            fy = cfg.fy_px if cfg.fy_px is not None else fx
        else:
            fx = (w / 2.0) / math.tan(math.radians(cfg.hfov_deg) / 2.0)
            fy = (h / 2.0) / math.tan(math.radians(cfg.vfov_deg) / 2.0) if cfg.vfov_deg is not None else fx
            if cfg.fy_px is not None:
                fy = cfg.fy_px
        cx = cfg.cx_px if cfg.cx_px is not None else w / 2.0
        cy = cfg.cy_px if cfg.cy_px is not None else h / 2.0
        self.width_px = w
        self.height_px = h
        self.K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.dist = np.asarray(cfg.dist_coeffs, dtype=np.float64)
        self._scaled: dict[tuple[int, int], npt.NDArray[np.float64]] = {}

    @property
    def fx_px(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy_px(self) -> float:
        return float(self.K[1, 1])

    def k_for(self, image_size: tuple[int, int] | None) -> npt.NDArray[np.float64]:
        """The intrinsics at ``image_size`` (width, height; None: the calibrated size)."""
        if image_size is None or image_size == (self.width_px, self.height_px):
            return self.K
        if image_size not in self._scaled:
            cfg = self._cfg
            fov_only = (cfg.fx_px, cfg.fy_px, cfg.vfov_deg, cfg.cx_px, cfg.cy_px) == (None,) * 5
            if fov_only:
                # A camera described by its horizontal field of view alone (square pixels) at
                # another size: the same view at that size. Scaling the axes apart would stretch a
                # 4:3 frame into the 16:9 one's vertical field of view (ranges off by ~20 %).
                width, height = image_size
                self._scaled[image_size] = CameraModel(
                    dataclasses.replace(cfg, width_px=width, height_px=height)
                ).K
            else:
                sx, sy = image_size[0] / self.width_px, image_size[1] / self.height_px
                if abs(sx / sy - 1.0) > 0.01:
                    log.warning(
                        "frames are %dx%d, the camera was calibrated at %dx%d (another aspect ratio): "
                        "its intrinsics scaled per axis; calibrate at the size the camera delivers",
                        *image_size,
                        self.width_px,
                        self.height_px,
                    )
                self._scaled[image_size] = np.diag([sx, sy, 1.0]) @ self.K
        return self._scaled[image_size]

    def rays(
        self, points_px: npt.ArrayLike, image_size: tuple[int, int] | None = None
    ) -> npt.NDArray[np.float64]:
        """Unit rays (N, 3) through pixel points (N, 2) by undistortion, in the camera frame."""
        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
        k = self.k_for(image_size)
        if self.dist.size:
            norm = cv2.undistortPoints(pts, k, self.dist, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
        else:
            norm = cv2.undistortPoints(pts, k, None).reshape(-1, 2)
        rays = np.concatenate([norm, np.ones((norm.shape[0], 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def project(self, rays_cam: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Pixels (N, 2) of camera-frame directions (N, 3) with z > 0 (for simulations and tests)."""
        pts = np.asarray(rays_cam, dtype=np.float64).reshape(-1, 3)
        out, _ = cv2.projectPoints(
            pts, np.zeros(3), np.zeros(3), self.K, self.dist if self.dist.size else None
        )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)
