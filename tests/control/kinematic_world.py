"""A small kinematic world for closed-loop control tests: a multicopter that tracks body-frame
velocity setpoints with first-order lags and tilts to accelerate, a ground target on a path, and a
camera that projects the target's 3-D box through the controller's own camera model."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from control.bearing import BearingModel
from control.config import ControlConfig
from control.controller import FollowController
from control.rotations import euler_to_matrix
from control.types import AttitudeSample, Setpoint, TargetObservation, VehicleState

G_M_S2 = 9.81


@dataclass(frozen=True)
class TargetShape:
    length_m: float
    width_m: float
    height_m: float
    target_class: str


PERSON = TargetShape(0.5, 0.5, 1.7, "person")
CAR = TargetShape(4.5, 1.8, 1.5, "car")


@dataclass
class Drone:
    pos_ned_m: np.ndarray
    yaw_rad: float
    vel_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_rate_rad_s: float = 0.0
    accel_ned_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tau_v_s: float = 0.4
    tau_yaw_s: float = 0.15
    max_accel_m_s2: float = 5.0

    def step(self, sp: Setpoint | None, dt: float) -> None:
        if sp is None or not sp.active:
            cmd = np.zeros(3)
            yaw_cmd = 0.0
        else:
            c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            cmd = np.array([c * sp.vx_m_s - s * sp.vy_m_s, s * sp.vx_m_s + c * sp.vy_m_s, sp.vz_m_s])
            yaw_cmd = sp.yaw_rate_rad_s
        acc = (cmd - self.vel_ned_m_s) / self.tau_v_s
        n = float(np.linalg.norm(acc))
        if n > self.max_accel_m_s2:
            acc *= self.max_accel_m_s2 / n
        self.accel_ned_m_s2 = acc
        self.vel_ned_m_s = self.vel_ned_m_s + acc * dt
        self.pos_ned_m = self.pos_ned_m + self.vel_ned_m_s * dt
        self.yaw_rate_rad_s += (yaw_cmd - self.yaw_rate_rad_s) * min(dt / self.tau_yaw_s, 1.0)
        self.yaw_rad += self.yaw_rate_rad_s * dt

    def attitude(self) -> tuple[float, float, float]:
        """Tilt that produces the current horizontal acceleration (nose down to speed up)."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        a_fwd = c * self.accel_ned_m_s2[0] + s * self.accel_ned_m_s2[1]
        a_right = -s * self.accel_ned_m_s2[0] + c * self.accel_ned_m_s2[1]
        return math.atan2(a_right, G_M_S2), -math.atan2(a_fwd, G_M_S2), self.yaw_rad


def box_corners(centre_ne: np.ndarray, heading_rad: float, shape: TargetShape) -> np.ndarray:
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    pts = []
    for dl in (-0.5, 0.5):
        for dw in (-0.5, 0.5):
            for dz in (0.0, -shape.height_m):
                n = centre_ne[0] + c * dl * shape.length_m - s * dw * shape.width_m
                e = centre_ne[1] + s * dl * shape.length_m + c * dw * shape.width_m
                pts.append([n, e, dz])
    return np.array(pts)


def project_box(
    model: BearingModel,
    drone_pos: np.ndarray,
    att: tuple[float, float, float],
    corners: np.ndarray,
    clip: bool = False,
) -> tuple[float, float, float, float] | None:
    """Pixel box (x, y, w, h) around projected corners (optionally clipped to the image), or None if
    any corner is behind the camera or nothing is visible."""
    r_ned_cam = euler_to_matrix(*att) @ model.camera_to_body()
    rel = (corners - drone_pos) @ r_ned_cam  # rows: camera-frame coordinates
    if np.any(rel[:, 2] <= 0.1):
        return None
    px = model.camera.project(rel)
    x0, y0 = px.min(axis=0)
    x1, y1 = px.max(axis=0)
    if clip:  # what a tracker reports: the visible part
        w, h = model.camera.width_px, model.camera.height_px
        x0, x1 = min(max(x0, 0.0), w), min(max(x1, 0.0), w)
        y0, y1 = min(max(y0, 0.0), h), min(max(y1, 0.0), h)
        if x1 - x0 < 1.0 or y1 - y0 < 1.0:
            return None
    return float(x0), float(y0), float(x1 - x0), float(y1 - y0)


@dataclass(frozen=True)
class RunResult:
    in_frame_fraction: float
    distance_rms_m: float
    distance_errors_m: np.ndarray
    setpoints: list[Setpoint]
    final_offset_ne_m: np.ndarray  # drone minus target at the end


def run_follow(
    path: Callable[[float], tuple[np.ndarray, float]],
    shape: TargetShape,
    cfg: ControlConfig,
    duration_s: float,
    *,
    fps: float = 30.0,
    tick_hz: float = 20.0,
    processing_delay_s: float = 0.05,
    noise_px: float = 1.0,
    seed: int = 0,
    settle_s: float = 3.0,
    hidden_s: tuple[float, float] | None = None,
    start_distance_m: float | None = None,
) -> RunResult:
    """Fly the controller behind a target; ``path(t) -> (position NE, heading)``.

    The drone starts at the follow height, follow distance (or ``start_distance_m``) behind the
    target, facing it; during ``hidden_s`` the tracker sees nothing."""
    rng = np.random.default_rng(seed)
    ctl = FollowController(cfg)
    model = BearingModel(cfg.camera)
    f = cfg.follow
    p0, h0 = path(0.0)
    behind = f.follow_distance_m if start_distance_m is None else start_distance_m
    start = p0 - behind * np.array([math.cos(h0), math.sin(h0)])
    drone = Drone(np.array([start[0], start[1], -f.follow_height_m]), h0)
    ctl.operator_confirm()
    dt = 0.01
    latency = cfg.camera.capture_latency_s
    next_frame, next_tick, next_att = 0.0, 0.0, 0.0
    pending: list[tuple[float, TargetObservation | None]] = []
    sp: Setpoint | None = None
    frames = in_frame = 0
    errs: list[float] = []
    sps: list[Setpoint] = []
    t = 0.0
    while t < duration_s:
        if t >= next_att:
            r, p, y = drone.attitude()
            ctl.add_attitude(AttitudeSample(t, r, p, y))
            next_att += 0.02
        if t >= next_frame:
            pos, heading = path(t)
            corners = box_corners(pos, heading, shape)
            full = project_box(model, drone.pos_ned_m, drone.attitude(), corners)
            box = project_box(model, drone.pos_ned_m, drone.attitude(), corners, clip=True)
            frames += 1
            # in frame: the centre of the target's whole (unclipped) box is inside the image
            visible = (
                full is not None
                and 0 <= full[0] + full[2] / 2 <= model.camera.width_px
                and (0 <= full[1] + full[3] / 2 <= model.camera.height_px)
            )
            in_frame += int(visible)
            obs = None
            occluded = hidden_s is not None and hidden_s[0] <= t < hidden_s[1]
            if visible and box is not None and not occluded:
                x, y_, w, h = (v + rng.normal(0.0, noise_px) for v in box)
                obs = TargetObservation(
                    x, y_, max(w, 1.0), max(h, 1.0), 0.9, t + latency, target_class=shape.target_class
                )
            pending.append((t + latency + processing_delay_s, obs))
            if t >= settle_s:
                errs.append(float(np.hypot(*(pos - drone.pos_ned_m[:2]))) - f.follow_distance_m)
            next_frame += 1.0 / fps
        if t >= next_tick:
            ready = [o for (ta, o) in pending if ta <= t]
            pending = [(ta, o) for (ta, o) in pending if ta > t]
            obs = next((o for o in reversed(ready) if o is not None), None)
            state = VehicleState(t, -drone.pos_ned_m[2], tuple(drone.vel_ned_m_s), True, True)
            sp = ctl.update(obs, state, t)
            sps.append(sp)
            next_tick += 1.0 / tick_hz
        drone.step(sp, dt)
        t += dt
    e = np.array(errs)
    rms = float(np.sqrt(np.mean(e**2))) if e.size else math.nan
    return RunResult(in_frame / max(frames, 1), rms, e, sps, drone.pos_ned_m[:2] - path(t)[0])
