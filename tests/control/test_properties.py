"""Property tests: bearing round trip over random poses, limiters under random commands."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from control.bearing import BearingModel
from control.config import CameraConfig
from control.limits import ScalarLimiter, VectorLimiter
from tests.control.helpers import CAM_AXES, ang_diff_deg, az_el, body_to_ned, ry, rz

MODEL = BearingModel(
    CameraConfig(
        fx_px=800.0,
        fy_px=800.0,
        cx_px=640.0,
        cy_px=360.0,
        dist_coeffs=(-0.2, 0.05, 0.0, 0.0),
        mount_pitch_deg=-30.0,
    )
)
deg = st.floats(-1.0, 1.0)


@settings(max_examples=100, deadline=None)
@given(
    roll=st.floats(-30, 30),
    pitch=st.floats(-30, 30),
    yaw=st.floats(-180, 180),
    gpitch=st.floats(-40, 20),
    gyaw=st.floats(-60, 60),
    u=st.floats(0.05, 0.95),
    v=st.floats(0.05, 0.95),
)
def test_bearing_round_trip(roll, pitch, yaw, gpitch, gyaw, u, v):
    r_ned_body = body_to_ned(math.radians(roll), math.radians(pitch), math.radians(yaw))
    g = (0.0, math.radians(gpitch), math.radians(gyaw))
    px = (u * 1280.0, v * 720.0)
    b = MODEL.bearing(*px, r_ned_body, g)
    # the ray through that pixel, built independently, reprojects onto the pixel
    r_ned_cam = r_ned_body @ ry(math.radians(-30.0)) @ rz(g[2]) @ ry(g[1]) @ CAM_AXES
    ray_ned = np.array(
        [
            math.cos(b.elevation_rad) * math.cos(b.azimuth_rad),
            math.cos(b.elevation_rad) * math.sin(b.azimuth_rad),
            -math.sin(b.elevation_rad),
        ]
    )
    ray_cam = r_ned_cam.T @ ray_ned
    assert ray_cam[2] > 0
    assert np.allclose(MODEL.camera.project(ray_cam[None])[0], px, atol=1e-3)
    az, el = az_el(ray_ned)
    assert ang_diff_deg(az, b.azimuth_rad) < 1e-6 and abs(el - b.elevation_rad) < 1e-9


@settings(max_examples=60, deadline=None)
@given(
    targets=st.lists(
        st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.integers(1, 40)), min_size=1, max_size=8
    ),
    dt=st.sampled_from([0.01, 0.033, 0.05, 0.1]),
)
def test_limiters_hold_for_any_command_sequence(targets, dt):
    lim = VectorLimiter(2, 10.0, 4.0, 8.0)
    sc = ScalarLimiter(-2.0, 1.5, 2.0, 5.0)
    v_prev, a_prev = np.zeros(2), np.zeros(2)
    s_prev, sa_prev = 0.0, 0.0
    for x, y, n in targets:
        for _ in range(n):
            v = lim.step(np.array([x, y]), dt)
            s = sc.step(x, dt)
            a = (v - v_prev) / dt
            sa = (s - s_prev) / dt
            assert np.linalg.norm(v) <= 10.0 + 1e-9 and -2.0 - 1e-9 <= s <= 1.5 + 1e-9
            assert np.linalg.norm(a) <= 4.0 + 1e-6 and abs(sa) <= 2.0 + 1e-6
            # the speed bound is hard: a tick that lands on it may brake harder than the jerk limit
            if np.linalg.norm(v) < 10.0 - 1e-9:
                assert np.linalg.norm(a - a_prev) / dt <= 8.0 + 1e-4
            if -2.0 + 1e-9 < s < 1.5 - 1e-9:
                assert abs(sa - sa_prev) / dt <= 5.0 + 1e-4
            v_prev, a_prev, s_prev, sa_prev = v, a, s, sa
