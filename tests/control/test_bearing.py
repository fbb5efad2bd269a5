"""Pixel → ray → NED bearing from synthetic projections with attitude, mount, gimbal, distortion."""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np
import pytest

from control import ControlConfig, FollowController, TargetObservation, VehicleState
from control.attitude import AttitudeHistory
from control.bearing import BearingModel
from control.camera import CameraModel
from control.config import AttitudeConfig, CameraConfig
from control.types import AttitudeSample
from tests.control.helpers import CAM_AXES, ang_diff_deg, az_el, body_to_ned, rx, ry, rz

DISTORTED = CameraConfig(
    width_px=1280,
    height_px=720,
    fx_px=700.0,
    fy_px=705.0,
    cx_px=652.0,
    cy_px=351.0,
    dist_coeffs=(-0.28, 0.09, 0.0012, -0.0008, -0.012),
    mount_pitch_deg=-35.0,
    mount_yaw_deg=5.0,
)


def _project(cfg: CameraConfig, r_ned_cam: np.ndarray, drone: np.ndarray, target: np.ndarray) -> np.ndarray:
    rel_cam = r_ned_cam.T @ (target - drone)
    k = np.array([[cfg.fx_px, 0, cfg.cx_px], [0, cfg.fy_px, cfg.cy_px], [0, 0, 1]])
    px, _ = cv2.projectPoints(rel_cam.reshape(1, 3), np.zeros(3), np.zeros(3), k, np.array(cfg.dist_coeffs))
    return px.reshape(2)


@pytest.mark.parametrize(
    ("roll_deg", "pitch_deg", "yaw_deg", "gimbal_deg"),
    [
        (0.0, 0.0, 0.0, (0.0, 0.0, 0.0)),
        (12.0, -8.0, 137.0, (0.0, 0.0, 0.0)),
        (-15.0, 10.0, -170.0, (0.0, -12.0, 20.0)),
        (5.0, -20.0, 60.0, (3.0, 15.0, -25.0)),
    ],
)
def test_bearing_recovers_known_target_within_0p2_deg(roll_deg, pitch_deg, yaw_deg, gimbal_deg):
    cfg = DISTORTED
    model = BearingModel(cfg)
    r_ned_body = body_to_ned(*(math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg)))
    g = tuple(math.radians(a) for a in gimbal_deg)
    r_body_cam = rz(math.radians(cfg.mount_yaw_deg)) @ ry(math.radians(cfg.mount_pitch_deg))
    r_body_cam = r_body_cam @ rz(g[2]) @ ry(g[1]) @ rx(g[0]) @ CAM_AXES
    r_ned_cam = r_ned_body @ r_body_cam
    drone = np.array([3.0, -2.0, -9.0])
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(200):
        # random targets spread over the whole image, including the distorted corners
        d_cam = np.array([rng.uniform(-0.85, 0.85), rng.uniform(-0.48, 0.48), 1.0])
        target = drone + r_ned_cam @ d_cam * rng.uniform(5.0, 60.0)
        u, v = _project(cfg, r_ned_cam, drone, target)
        if not (0 <= u < cfg.width_px and 0 <= v < cfg.height_px):
            continue
        b = model.bearing(u, v, r_ned_body, g)
        az, el = az_el(target - drone)
        assert ang_diff_deg(b.azimuth_rad, az) < 0.2
        assert abs(math.degrees(b.elevation_rad - el)) < 0.2
        checked += 1
    assert checked > 100


def test_undistortion_not_linear_pixel_times_fov():
    model = CameraModel(DISTORTED)
    corner = model.rays([[20.0, 20.0]])[0]
    # a linear mapping scales pixel offsets by FOV; with barrel distortion the true ray is wider
    linear = np.array([(20.0 - 652.0) / 700.0, (20.0 - 351.0) / 705.0, 1.0])
    angle_true = math.degrees(math.acos(corner[2]))
    angle_linear = math.degrees(math.acos(1.0 / np.linalg.norm(linear)))
    assert angle_true > angle_linear + 3.0
    # and the ray reprojects onto the same pixel
    assert np.allclose(model.project(corner[None]), [[20.0, 20.0]], atol=1e-6)


def test_fov_model_edges_and_resolution_scaling():
    model = CameraModel(CameraConfig(width_px=1280, height_px=720, hfov_deg=90.0))
    right = model.rays([[1280.0, 360.0]])[0]
    assert math.degrees(math.atan2(right[0], right[2])) == pytest.approx(45.0, abs=1e-6)
    # the same direction in a half-size frame
    half = model.rays([[640.0, 180.0]], image_size=(640, 360))[0]
    assert np.allclose(half, right, atol=1e-9)


def test_a_fov_camera_at_another_aspect_ratio_keeps_square_pixels(caplog):
    """Frames of 640x480 from a camera configured by hfov at the default 1280x720 (width/height 0,
    "the source's own", falls back to it): fy was scaled by 480/720 and fx by 640/1280, so the
    bottom edge read 29.4° below the axis instead of 36.9° (ranges off by 20 %)."""
    model = CameraModel(CameraConfig(width_px=1280, height_px=720, hfov_deg=90.0))
    bottom = model.rays([[320.0, 480.0]], image_size=(640, 480))[0]
    assert math.degrees(math.atan2(bottom[1], bottom[2])) == pytest.approx(
        math.degrees(math.atan(0.75)), abs=1e-6
    )
    right = model.rays([[640.0, 240.0]], image_size=(640, 480))[0]
    assert math.degrees(math.atan2(right[0], right[2])) == pytest.approx(45.0, abs=1e-6)
    # a calibrated camera is scaled, and a frame of another aspect ratio is warned about
    calibrated = CameraModel(CameraConfig(width_px=1280, height_px=720, fx_px=640.0))
    with caplog.at_level(logging.WARNING, logger="control.camera"):
        calibrated.rays([[320.0, 240.0]], image_size=(640, 480))
    assert "another aspect ratio" in caplog.text


def test_mount_pitch_points_image_centre_down():
    model = BearingModel(CameraConfig(width_px=640, height_px=480, hfov_deg=80.0, mount_pitch_deg=-40.0))
    b = model.bearing(320.0, 240.0, np.eye(3))
    assert math.degrees(b.elevation_rad) == pytest.approx(-40.0, abs=1e-9)
    assert math.degrees(b.azimuth_rad) == pytest.approx(0.0, abs=1e-9)


def test_attitude_interpolated_at_exposure_time_beats_nearest_sample():
    hist = AttitudeHistory(AttitudeConfig())
    # a fast yaw turn sampled at 10 Hz: 60 deg/s
    for i in range(11):
        t = i * 0.1
        hist.add(AttitudeSample(t, math.radians(2.0 * i), math.radians(-1.0 * i), math.radians(60.0 * t)))
    r = hist.at(0.53)
    assert not isinstance(r, str)
    want = body_to_ned(math.radians(10.6), math.radians(-5.3), math.radians(31.8))
    assert np.allclose(r, want, atol=2e-3)
    assert isinstance(hist.at(5.0), str)  # far beyond the history: refused, not guessed
    assert hist.add(AttitudeSample(0.5, 0.0, 0.0, 0.0)) == "attitude timestamp went backwards"
    assert hist.add(AttitudeSample(2.0, math.nan, 0.0, 0.0)) is not None


@pytest.mark.parametrize("latency_s", [0.0, 0.08])
def test_controller_aligns_attitude_to_exposure_time(latency_s):
    """The vehicle yaws at 90 deg/s; the bearing uses the attitude at t_capture - latency."""
    cfg = ControlConfig.from_dict({"camera": {"capture_latency_s": latency_s, "mount_pitch_deg": -30.0}})
    ctl = FollowController(cfg)
    model = BearingModel(cfg.camera)
    yaw_rate = math.radians(90.0)
    drone = np.array([0.0, 0.0, -8.0])
    target = np.array([9.0, 4.0, 0.0])
    for i in range(101):
        ctl.add_attitude(AttitudeSample(i * 0.01, math.radians(3.0), math.radians(-4.0), yaw_rate * i * 0.01))
    t_exp = 0.537
    r_ned_body = body_to_ned(math.radians(3.0), math.radians(-4.0), yaw_rate * t_exp)
    r_ned_cam = r_ned_body @ model.camera_to_body()
    rel = r_ned_cam.T @ (target - drone)
    u, v = model.camera.project(rel[None])[0]
    t_capture = t_exp + latency_s
    obs = TargetObservation(u - 5, v - 10, 10.0, 20.0, 0.9, t_capture)
    ctl.update(obs, VehicleState(t_capture, 8.0, (0.0, 0.0, 0.0), True, True), t_capture + 0.02)
    tel = ctl.telemetry()
    az, el = az_el(target - drone)
    assert ang_diff_deg(math.radians(tel["bearing_az_deg"]), az) < 0.2
    assert abs(tel["bearing_el_deg"] - math.degrees(el)) < 0.2
    # ignoring the latency would have been off by yaw_rate * latency
    assert latency_s == 0.0 or math.degrees(yaw_rate * latency_s) > 5.0


def test_controller_uses_observation_gimbal_angles():
    cfg = ControlConfig.from_dict({"camera": {"mount_pitch_deg": 0.0}})
    ctl = FollowController(cfg)
    model = BearingModel(cfg.camera)
    ctl.add_attitude(AttitudeSample(0.0, 0.0, 0.0, math.radians(20.0)))
    g = (0.0, math.radians(-40.0), math.radians(15.0))
    drone = np.array([0.0, 0.0, -10.0])
    target = np.array([8.0, 9.0, 0.0])
    r_ned_cam = body_to_ned(0.0, 0.0, math.radians(20.0)) @ model.camera_to_body(*g)
    u, v = model.camera.project((r_ned_cam.T @ (target - drone))[None])[0]
    obs = TargetObservation(u - 5, v - 10, 10.0, 20.0, 0.9, 0.05, gimbal_pitch_rad=g[1], gimbal_yaw_rad=g[2])
    ctl.update(obs, VehicleState(0.05, 10.0, (0.0, 0.0, 0.0), True, True), 0.06)
    az, el = az_el(target - drone)
    assert ang_diff_deg(math.radians(ctl.telemetry()["bearing_az_deg"]), az) < 0.2
    assert abs(ctl.telemetry()["bearing_el_deg"] - math.degrees(el)) < 0.2
