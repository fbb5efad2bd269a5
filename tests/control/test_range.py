"""Range from flat-ground intersection and known target size: accuracy, fusion, disagreement gate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control import ControlConfig
from control.bearing import BearingModel
from control.config import CameraConfig, RangeConfig, TargetSize
from control.range import HiddenBottomCheck, box_axis_tilt_rad, estimate_range, top_range, unleaned_size
from control.rotations import euler_to_matrix
from tests.control.kinematic_world import CAR, PERSON, box_corners, project_box

CAM = CameraConfig(width_px=1280, height_px=720, hfov_deg=90.0, mount_pitch_deg=-35.0)


def _box(model, shape, distance_m, height_m, heading=0.0):
    drone = np.array([0.0, 0.0, -height_m])
    box = project_box(model, drone, (0.0, 0.0, 0.0), box_corners(np.array([distance_m, 0.0]), heading, shape))
    assert box is not None
    return box


@pytest.mark.parametrize("distance_m", [8.0, 10.0, 15.0, 25.0])
@pytest.mark.parametrize(("shape", "cls"), [(PERSON, "person"), (CAR, "car")])
def test_both_sources_agree_with_truth(distance_m, shape, cls):
    model = BearingModel(CAM)
    cfg = RangeConfig()
    box = _box(model, shape, distance_m, 8.0)
    est = estimate_range(model, box, np.eye(3), (0, 0, 0), None, 8.0, cfg.targets[cls], cfg, None)
    assert est is not None and est.ground_m is not None and est.size_m is not None
    assert est.ground_m == pytest.approx(distance_m, rel=0.08)
    assert est.size_m == pytest.approx(distance_m, rel=0.12)
    assert est.range_m == pytest.approx(distance_m, rel=0.08)
    assert est.note == ""
    assert est.sigma_m < min(est.range_m * 0.2, 5.0)


def test_size_only_without_height_and_ground_only_near_horizon():
    model = BearingModel(CAM)
    cfg = RangeConfig()
    box = _box(model, PERSON, 12.0, 8.0)
    est = estimate_range(model, box, np.eye(3), (0, 0, 0), None, None, cfg.targets["person"], cfg, None)
    assert est is not None and est.ground_m is None
    assert est.range_m == pytest.approx(12.0, rel=0.12)
    # nearly level view of a far target: the ground intersection is not trusted
    level = BearingModel(CameraConfig(width_px=1280, height_px=720, hfov_deg=90.0, mount_pitch_deg=0.0))
    box = _box(level, PERSON, 150.0, 2.0)
    est = estimate_range(level, box, np.eye(3), (0, 0, 0), None, 2.0, cfg.targets["person"], cfg, None)
    assert est is not None and est.ground_m is None and est.size_m is not None


def test_disagreement_is_gated():
    model = BearingModel(CAM)
    cfg = RangeConfig()
    box = _box(model, PERSON, 10.0, 8.0)
    # the box says "person" but it is a child of half the height: size range doubles
    child = TargetSize(axis="height", size_m=3.4, depth_m=0.4, size_rel_sigma=0.1)
    est = estimate_range(model, box, np.eye(3), (0, 0, 0), None, 8.0, child, cfg, (10.0, 0.5))
    assert est is not None and "disagree" in est.note
    assert est.range_m == pytest.approx(10.0, rel=0.08)  # closer to the filter: the ground range
    forced = RangeConfig(prefer_on_disagreement="size")
    est = estimate_range(model, box, np.eye(3), (0, 0, 0), None, 8.0, child, forced, (10.0, 0.5))
    assert est is not None and est.range_m == pytest.approx(est.size_m)


def test_pitched_vehicle_still_ranges_correctly():
    model = BearingModel(CAM)
    cfg = RangeConfig()
    drone = np.array([0.0, 0.0, -8.0])
    att = (math.radians(4.0), math.radians(-12.0), math.radians(30.0))
    target = np.array([10.0 * math.cos(math.radians(30)), 10.0 * math.sin(math.radians(30))])
    box = project_box(model, drone, att, box_corners(target, 0.3, PERSON))
    assert box is not None
    est = estimate_range(
        model, box, euler_to_matrix(*att), (0, 0, 0), None, 8.0, cfg.targets["person"], cfg, None
    )
    assert est is not None and est.range_m == pytest.approx(10.0, rel=0.08)


def test_box_cut_by_the_image_border_gives_no_ground_or_size_range():
    model = BearingModel(CAM)
    cfg = RangeConfig()
    box = _box(model, PERSON, 10.0, 8.0)
    x, y, w, _ = box
    cut_bottom = (x, y, w, CAM.height_px - y)  # the feet are below the image
    est = estimate_range(model, cut_bottom, np.eye(3), (0, 0, 0), None, 8.0, cfg.targets["person"], cfg, None)
    assert est is None
    car = _box(model, CAR, 10.0, 8.0)
    cut_side = (0.0, car[1], car[0] + car[2], car[3])  # width cut at the left border
    est = estimate_range(model, cut_side, np.eye(3), (0, 0, 0), None, 8.0, cfg.targets["car"], cfg, None)
    assert est is not None and est.size_m is None and est.ground_m is not None


@pytest.mark.parametrize("mount_deg", [0.0, -35.0])
def test_a_car_seen_from_a_rolled_camera_is_not_ranged_short_with_confidence(mount_deg):
    """In a 30° bank the car's box also spans its height: the size range came out 23-31 % short with
    its usual sigma (3 sigma off where no ground range backs it up). Its sigma now grows with the
    box's tilt against the horizon, and a tilt beyond max_size_tilt_deg gives no size range."""
    model = BearingModel(CameraConfig(width_px=1280, height_px=720, hfov_deg=90.0, mount_pitch_deg=mount_deg))
    cfg = RangeConfig()
    drone = np.array([0.0, 0.0, -8.0])
    for roll_deg in (0.0, 20.0, 30.0, 45.0):
        attitude = (math.radians(roll_deg), 0.0, 0.0)
        box = project_box(model, drone, attitude, box_corners(np.array([10.0, 0.0]), 0.0, CAR), clip=True)
        assert box is not None
        est = estimate_range(
            model, box, euler_to_matrix(*attitude), (0, 0, 0), None, 8.0, cfg.targets["car"], cfg, None
        )
        if roll_deg > cfg.max_size_tilt_deg:
            assert est is None or est.size_m is None  # no range beats a confidently wrong one
            continue
        assert est is not None
        assert abs(est.range_m - 10.0) <= 3.0 * est.sigma_m, (roll_deg, est)
    level = estimate_range(
        model,
        _box(model, CAR, 10.0, 8.0),
        np.eye(3),
        (0, 0, 0),
        None,
        8.0,
        cfg.targets["car"],
        RangeConfig(max_size_tilt_deg=1.0),  # a level camera, the car dead ahead: no tilt at all
        None,
    )
    assert level is not None and level.size_m is not None


def test_a_fov_camera_at_another_aspect_ratio_ranges_as_one_calibrated_at_it():
    """Frames of 640x480 from a camera set by its field of view at 1280x720: the rays keep square
    pixels, but the ground range's sigma used fy scaled per axis (25 % too small)."""
    native = BearingModel(CameraConfig(width_px=640, height_px=480, hfov_deg=90.0, mount_pitch_deg=-35.0))
    other = BearingModel(CAM)
    cfg = RangeConfig()
    box = _box(native, PERSON, 12.0, 8.0)
    want = estimate_range(native, box, np.eye(3), (0, 0, 0), None, 8.0, cfg.targets["person"], cfg, None)
    got = estimate_range(other, box, np.eye(3), (0, 0, 0), (640, 480), 8.0, cfg.targets["person"], cfg, None)
    assert want is not None and got is not None
    assert got.range_m == pytest.approx(want.range_m, rel=1e-6)
    assert got.sigma_m == pytest.approx(want.sigma_m, rel=1e-6)


def test_a_squat_box_reads_as_hidden_below_for_as_long_as_it_lasts() -> None:
    check = HiddenBottomCheck(drop=0.3, window_s=2.0)
    rng = np.random.default_rng(0)
    t = 0.0
    for _ in range(100):  # walking: a 17 × 47 px person whose box wobbles ±10 %
        t += 0.04
        assert not check.hidden(t, 17.0, 47.0 * rng.uniform(0.9, 1.1), not_judged=False)
    hidden = []
    for _ in range(200):  # legs behind a wall, for 8 s: only the upper 13 px in view
        t += 0.04
        hidden.append(check.hidden(t, 17.0, 13.0, not_judged=False))
    assert all(hidden)  # a person waiting behind the wall stays hidden below
    # one frame cut by the border or leaning too far is not judged: the occlusion goes on (it
    # ended it, and the squat boxes after it became the normal shape)
    assert check.hidden(t + 0.04, 17.0, 13.0, not_judged=True)
    assert check.hidden(t + 0.08, 17.0, 13.0, not_judged=False)
    assert not check.hidden(t + 0.12, 17.0, 47.0, not_judged=False)  # out from behind it
    assert not HiddenBottomCheck(drop=0.0, window_s=2.0).hidden(0.0, 20.0, 1.0, False)
    far = HiddenBottomCheck(drop=0.3, window_s=2.0)
    for i in range(20):  # a far person, 7 × 21 px: a pixel is 5 %, no cut is read from its jitter
        far.hidden(i * 0.04, 7.0, 21.0, not_judged=False)
    assert not far.hidden(1.0, 8.0, 13.0, not_judged=False)


def test_the_range_from_the_top_of_a_box_whose_bottom_is_hidden() -> None:
    cfg = RangeConfig()
    person = cfg.targets["person"]
    # a head 1.7 m up, its far top edge 10 m away, seen from 8 m: 6.3 m below the camera; the
    # person's centre is half their depth nearer
    r, sigma = top_range(math.atan2(6.3, 10.0), 8.0, person, 700.0, cfg) or (0.0, 0.0)
    assert r == pytest.approx(10.0 - person.depth_m / 2.0) and 0.3 < sigma < 1.5
    # someone sitting (head 1.2 m up) reads nearer, never further
    r_sitting, _ = top_range(math.atan2(6.8, 10.0), 8.0, person, 700.0, cfg) or (0.0, 0.0)
    assert r_sitting < 10.0
    assert top_range(math.atan2(0.2, 10.0), 8.0, person, 700.0, cfg) is None  # near the horizon
    assert top_range(0.5, 1.5, person, 700.0, cfg) is None  # the camera below the head


def test_a_rolled_camera_tilts_the_box_axis_so_its_shape_is_not_judged() -> None:
    # a fixed camera banked 12° in a turn makes a standing person's box 30 % squatter with
    # nothing hidden: the controller judges boxes upright (unleaned_size), and none beyond 20°
    model = BearingModel(CameraConfig(width_px=640, height_px=360, hfov_deg=80.0, mount_pitch_deg=-35.0))
    box = (300.0, 150.0, 17.0, 47.0)
    level = box_axis_tilt_rad(model, box, euler_to_matrix(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), None)
    banked = box_axis_tilt_rad(
        model, box, euler_to_matrix(math.radians(12.0), 0.0, 0.0), (0.0, 0.0, 0.0), None
    )
    assert math.degrees(level) < 2.0 and math.degrees(banked) > 10.0


def test_looking_straight_down_the_box_bottom_is_not_taken_for_the_feet_behind_the_drone() -> None:
    # gimbal pitched to the nadir: for someone behind the point below the drone the box's bottom
    # edge is the head, and the ground intersection ranged them at 3.7 m for 2.5 m
    cfg = ControlConfig.from_dict({})
    model = BearingModel(cfg.camera)
    gimbal = (0.0, math.radians(-55.0), 0.0)  # with the -35° mount: straight down
    drone = np.array([0.0, 0.0, -8.0])
    for north, truth_m in ((2.5, 2.5), (-2.5, 2.5)):
        corners = box_corners(np.array([north, 0.0]), 0.0, PERSON)
        px = model.camera.project((corners - drone) @ model.camera_to_body(*gimbal))
        (x0, y0), (x1, y1) = px.min(0), px.max(0)
        est = estimate_range(
            model,
            (x0, y0, x1 - x0, y1 - y0),
            np.eye(3),
            gimbal,
            None,
            8.0,
            cfg.range.targets["person"],
            cfg.range,
            None,
        )
        assert est is not None and est.range_m == pytest.approx(truth_m, abs=0.3), (north, est)
        assert (est.ground_m is None) is (north < 0)


def test_a_leaning_box_is_judged_upright() -> None:
    # off the image centre a pitched camera leans an upright person's box (5° at 7° of azimuth
    # with the -35° mount): judged as drawn it read as squat, or was not judged at all
    w0, h0 = 17.0, 47.0
    for lean_deg in (0.0, 5.0, 12.0):
        c, s = math.cos(math.radians(lean_deg)), math.sin(math.radians(lean_deg))
        w, h = w0 * c + h0 * s, h0 * c + w0 * s  # the bounding box of the leaning rectangle
        assert unleaned_size(w, h, math.radians(lean_deg)) == pytest.approx((w0, h0))
