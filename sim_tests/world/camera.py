"""Pinhole camera on a drone: intrinsics, mount (and optional gimbal), pose, projection.

Frames: world NED (z down, ground plane z = 0), body FRD, camera OpenCV (x right, y down, z along
the optical axis). Rotations are ZYX Euler (yaw, pitch, roll); a negative mount pitch looks down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# camera axes expressed in body axes: optical axis = body forward, image right = body right
BODY_FROM_CAMERA = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def rot_zyx(yaw_rad: float, pitch_rad: float, roll_rad: float) -> np.ndarray:
    """Rotation taking vectors from the rotated frame to the reference frame (R = Rz Ry Rx)."""
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, no distortion."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @classmethod
    def from_hfov(cls, width_px: int = 1280, height_px: int = 720, hfov_deg: float = 80.0) -> Intrinsics:
        if not (width_px > 0 and height_px > 0 and 0.0 < hfov_deg < 180.0):
            raise ValueError(f"bad camera {width_px}x{height_px} hfov {hfov_deg}")
        f = (width_px / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width_px, height_px, f, f, width_px / 2.0, height_px / 2.0)

    def scaled(self, factor: float) -> Intrinsics:
        """Same field of view at ``factor`` times the resolution (for fast tests)."""
        w, h = max(1, round(self.width_px * factor)), max(1, round(self.height_px * factor))
        sx, sy = w / self.width_px, h / self.height_px
        return Intrinsics(w, h, self.fx_px * sx, self.fy_px * sy, self.cx_px * sx, self.cy_px * sy)

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width_px / (2.0 * self.fx_px)))


@dataclass(frozen=True)
class DronePose:
    """Vehicle position (NED, m) and attitude (ZYX Euler, rad)."""

    position_ned_m: tuple[float, float, float]
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    @classmethod
    def from_vehicle(cls, vehicle: object) -> DronePose:
        """From anything with ``position_ned_m``, ``roll_rad``, ``pitch_rad``, ``yaw_rad`` (e.g. the
        fake autopilot's ``VehicleSnapshot``)."""
        n, e, d = (float(v) for v in vehicle.position_ned_m)  # type: ignore[attr-defined]
        return cls(
            (n, e, d),
            float(vehicle.roll_rad),  # type: ignore[attr-defined]
            float(vehicle.pitch_rad),  # type: ignore[attr-defined]
            float(vehicle.yaw_rad),  # type: ignore[attr-defined]
        )


@dataclass(frozen=True)
class CameraRig:
    """Camera, its mount on the airframe and an optional gimbal.

    ``mount_*_deg`` fix the camera to the body; ``stabilized`` = a gimbal cancels the vehicle's roll
    and pitch (the camera keeps the vehicle's heading); ``offset_body_m`` is the lens position in FRD.
    """

    intrinsics: Intrinsics
    mount_pitch_deg: float = -35.0
    mount_yaw_deg: float = 0.0
    mount_roll_deg: float = 0.0
    stabilized: bool = False
    offset_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def scaled(self, factor: float) -> CameraRig:
        return CameraRig(
            self.intrinsics.scaled(factor),
            self.mount_pitch_deg,
            self.mount_yaw_deg,
            self.mount_roll_deg,
            self.stabilized,
            self.offset_body_m,
        )

    def pose(
        self, drone: DronePose, gimbal_pitch_deg: float = 0.0, gimbal_yaw_deg: float = 0.0
    ) -> CameraPose:
        """Camera pose for a drone pose; gimbal angles turn the camera in the mount's own axes
        (mount, then gimbal, as control.bearing composes them: adding them to the mount's Euler
        angles had yawed a pitched camera about the body's vertical, 4° from the daemon's ray)."""
        full_body = rot_zyx(drone.yaw_rad, drone.pitch_rad, drone.roll_rad)
        body = rot_zyx(drone.yaw_rad, 0.0, 0.0) if self.stabilized else full_body
        mount = rot_zyx(
            math.radians(self.mount_yaw_deg),
            math.radians(self.mount_pitch_deg),
            math.radians(self.mount_roll_deg),
        )
        gimbal = rot_zyx(math.radians(gimbal_yaw_deg), math.radians(gimbal_pitch_deg), 0.0)
        r_nc = body @ mount @ gimbal @ BODY_FROM_CAMERA
        centre = np.array(drone.position_ned_m, dtype=float) + full_body @ np.array(self.offset_body_m)
        return CameraPose(self.intrinsics, r_nc, centre)


@dataclass(frozen=True)
class CameraPose:
    """``r_nc`` takes camera-frame vectors to NED; ``centre_ned_m`` is the optical centre."""

    intrinsics: Intrinsics
    r_nc: np.ndarray
    centre_ned_m: np.ndarray

    def to_camera(self, points_ned_m: np.ndarray) -> np.ndarray:
        """(N, 3) NED points -> (N, 3) camera-frame points."""
        return (np.asarray(points_ned_m, dtype=float) - self.centre_ned_m) @ self.r_nc

    def project_camera(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points with z > 0 -> (N, 2) pixels."""
        k = self.intrinsics
        z = points_cam[:, 2]
        return np.stack(
            [k.fx_px * points_cam[:, 0] / z + k.cx_px, k.fy_px * points_cam[:, 1] / z + k.cy_px], 1
        )

    def project(self, points_ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of NED points and a mask of those in front of the camera."""
        pc = self.to_camera(points_ned_m)
        front = pc[:, 2] > 1e-6
        uv = np.full((len(pc), 2), np.nan)
        if front.any():
            uv[front] = self.project_camera(pc[front])
        return uv, front

    def ground_homography(self) -> np.ndarray:
        """3x3 H mapping ground points (north, east, 1) on z = 0 to homogeneous pixels."""
        rt = self.r_nc.T
        m = np.column_stack([rt[:, 0], rt[:, 1], -rt @ self.centre_ned_m])
        return self.intrinsics.matrix @ m

    def ray_down_coefficients(self) -> np.ndarray:
        """(a, b, c): the NED down component of the ray through pixel (u, v) is a*u + b*v + c (for the
        ray with camera z = 1); positive means the ray points below the horizon."""
        kinv = np.linalg.inv(self.intrinsics.matrix)
        return self.r_nc[2, :] @ kinv
