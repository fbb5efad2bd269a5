"""Simulated world: camera geometry, ground homography, target truth, occlusion, paths, speed."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_tests.world import (
    Actor,
    CameraRig,
    DronePose,
    GroundSpec,
    Intrinsics,
    Prop,
    SpeedChange,
    Stop,
    Straight,
    TargetPath,
    TruthState,
    Turn,
    World,
    car,
    ground_texture,
    person,
    wall,
)

SMALL_GROUND = GroundSpec(extent_m=80.0, res_m_px=0.1, seed=3, bushes=20, stones=40)
K = Intrinsics.from_hfov(640, 360, 80.0)


def _standing(north: float, east: float, body=None, heading_deg: float = 0.0, hidden=()) -> Actor:
    return Actor(body or person(), TargetPath((north, east), heading_deg, 0.0, [Stop(100.0)]), hidden)


def _eye_level(height_m: float = 0.85, yaw_rad: float = 0.0) -> DronePose:
    return DronePose((0.0, 0.0, -height_m), 0.0, 0.0, yaw_rad)


LEVEL = CameraRig(K, mount_pitch_deg=0.0)


def test_intrinsics_from_hfov_and_scaling() -> None:
    k = Intrinsics.from_hfov(1280, 720, 80.0)
    assert k.fx_px == pytest.approx(640 / math.tan(math.radians(40)))
    assert k.hfov_deg == pytest.approx(80.0)
    s = k.scaled(0.25)
    assert (s.width_px, s.height_px) == (320, 180)
    assert s.hfov_deg == pytest.approx(80.0) and s.cx_px == pytest.approx(160.0)
    with pytest.raises(ValueError):
        Intrinsics.from_hfov(640, 360, 180.0)


def test_projection_matches_ground_homography() -> None:
    rig = CameraRig(K, mount_pitch_deg=-35.0)
    cam = rig.pose(DronePose((3.0, -2.0, -12.0), 0.05, -0.1, 0.7))
    pts = np.array([[15.0, 4.0, 0.0], [9.0, -6.0, 0.0], [20.0, 10.0, 0.0]])
    uv, front = cam.project(pts)
    assert front.all()
    h = cam.ground_homography() @ np.column_stack([pts[:, :2], np.ones(3)]).T
    np.testing.assert_allclose((h[:2] / h[2]).T, uv, atol=1e-6)


def test_looking_straight_down_at_the_road() -> None:
    """Nadir camera 20 m above the north-south road at east 0: the road fills the centre columns with
    the width the intrinsics predict."""
    world = World(_standing(500.0, 500.0), ground=SMALL_GROUND, shadows=False)
    rig = CameraRig(K, mount_pitch_deg=-90.0)
    img = world.render(0.0, DronePose((0.0, 0.0, -20.0)), rig).image_rgb.astype(float)
    # image right = body right = east; the road is grey (r ~ g ~ b), grass is green-dominated
    greyness = np.abs(img[..., 1] - img[..., 2]).mean(axis=0)
    road_cols = np.flatnonzero(greyness < 12)
    width_px = SMALL_GROUND.road_width_m * K.fx_px / 20.0
    assert road_cols.min() == pytest.approx(K.cx_px - width_px / 2, abs=3)
    assert road_cols.max() == pytest.approx(K.cx_px + width_px / 2, abs=3)


def test_person_box_matches_pinhole_size_and_pixels() -> None:
    target = _standing(10.0, 0.0)
    world = World(target, ground=SMALL_GROUND, shadows=False)
    frame = world.render(0.0, _eye_level(), LEVEL)
    t = frame.truth
    assert t.state is TruthState.VISIBLE and t.box is not None
    near_face_m = 10.0 - 0.15  # the torso's front face is 0.15 m nearer
    assert t.box.h == pytest.approx(K.fy_px * 1.7 / near_face_m, rel=0.01)
    assert t.box.w == pytest.approx(K.fx_px * 0.5 / near_face_m, rel=0.01)
    assert t.box.cx == pytest.approx(K.cx_px, abs=0.5)
    empty = World(_standing(10.0, 0.0, hidden=((0.0, math.inf),)), ground=SMALL_GROUND, shadows=False)
    diff = np.abs(frame.image_rgb.astype(int) - empty.render(0.0, _eye_level(), LEVEL).image_rgb).sum(axis=2)
    ys, xs = np.nonzero(diff > 30)
    assert xs.min() == pytest.approx(t.box.x, abs=1.5) and xs.max() == pytest.approx(
        t.box.x + t.box.w, abs=1.5
    )
    assert ys.min() == pytest.approx(t.box.y, abs=1.5) and ys.max() == pytest.approx(
        t.box.y + t.box.h, abs=1.5
    )


def test_car_is_car_sized() -> None:
    frame = World(_standing(20.0, 0.0, car(), heading_deg=90.0), ground=SMALL_GROUND).render(
        0.0, _eye_level(0.75), LEVEL
    )
    box = frame.truth.box
    assert box is not None
    assert box.w == pytest.approx(K.fx_px * 4.5 / 19.1, rel=0.03)  # broadside, near side 0.9 m closer
    assert box.h == pytest.approx(K.fy_px * 1.5 / 19.1, rel=0.05)


def test_yaw_moves_target_left_and_gimbal_cancels_tilt() -> None:
    world = World(_standing(10.0, 0.0), ground=SMALL_GROUND, shadows=False)
    base = world.render(0.0, _eye_level(), LEVEL).truth.box
    yawed = world.render(0.0, _eye_level(yaw_rad=math.radians(10)), LEVEL).truth.box
    assert base is not None and yawed is not None
    assert base.cx - yawed.cx == pytest.approx(K.fx_px * math.tan(math.radians(10)), rel=0.03)
    tilted = DronePose((0.0, 0.0, -0.85), math.radians(8), math.radians(-12), 0.0)
    moved = world.render(0.0, tilted, LEVEL).truth.box
    steady = world.render(0.0, tilted, CameraRig(K, mount_pitch_deg=0.0, stabilized=True)).truth.box
    assert moved is not None and steady is not None
    assert abs(moved.cy - base.cy) > 20  # nose down: target moves up the image
    assert steady.cx == pytest.approx(base.cx, abs=0.5) and steady.cy == pytest.approx(base.cy, abs=0.5)


def test_occlusion_states_and_fractions() -> None:
    target = _standing(12.0, 0.0)
    hidden = World(target, props=(Prop(wall(length_m=3.0, height_m=3.0), 6.0, 0.0),), ground=SMALL_GROUND)
    t = hidden.render(0.0, _eye_level(), LEVEL).truth
    assert t.state is TruthState.OCCLUDED and t.box is None and t.visible_fraction < 0.1
    half = World(target, props=(Prop(wall(length_m=3.0, height_m=3.0), 6.0, 1.5),), ground=SMALL_GROUND)
    t = half.render(0.0, _eye_level(), LEVEL).truth
    assert t.state is TruthState.PARTIAL and t.box is not None and t.visible_box is not None
    assert 0.35 < t.visible_fraction < 0.65
    assert t.visible_box.w < 0.7 * t.box.w
    behind_us = World(_standing(-10.0, 0.0), ground=SMALL_GROUND).render(0.0, _eye_level(), LEVEL).truth
    assert behind_us.state is TruthState.OUT_OF_FRAME and behind_us.box is None
    # at the right image border: half of it in the frame
    edge_east = 10.0 * (K.width_px - K.cx_px) / K.fx_px
    cut = World(_standing(10.0, edge_east), ground=SMALL_GROUND).render(0.0, _eye_level(), LEVEL).truth
    assert cut.state is TruthState.PARTIAL and 0.3 < cut.in_frame_fraction < 0.7
    assert cut.box is not None and cut.box.x + cut.box.w == pytest.approx(K.width_px)


def test_gone_for_good_and_distractor_truth() -> None:
    target = Actor(person(), TargetPath((10.0, 0.0), 0.0, 1.0, [Straight(20.0)]), hidden=((5.0, math.inf),))
    twin = Actor(person(), TargetPath((10.0, 1.0), 0.0, 1.0, [Straight(20.0)]))
    world = World(target, (twin,), ground=SMALL_GROUND)
    rig = CameraRig(K, mount_pitch_deg=-30.0)
    pose = DronePose((0.0, 0.0, -6.0))
    before, after = world.render(4.9, pose, rig), world.render(5.0, pose, rig)
    assert before.truth.visible and not after.truth.visible
    assert after.truth.state is TruthState.GONE
    assert after.distractors[0].visible and after.distractors[0].box is not None
    assert before.distractors[0].box.cx > before.truth.box.cx  # the twin walks 1 m to the east (right)


def test_sky_above_the_horizon() -> None:
    world = World(_standing(10.0, 0.0), ground=SMALL_GROUND)
    img = world.render(0.0, _eye_level(10.0), CameraRig(K, mount_pitch_deg=10.0)).image_rgb
    top, bottom = img[:40].reshape(-1, 3).mean(axis=0), img[-40:].reshape(-1, 3).mean(axis=0)
    assert top[2] > top[1] > top[0]  # blue sky
    assert bottom[1] > bottom[2]  # green-ish ground


def test_small_render_scales_the_truth() -> None:
    world = World(_standing(10.0, 0.0), ground=SMALL_GROUND)
    rig = CameraRig(K, mount_pitch_deg=-20.0)
    pose = DronePose((0.0, 0.0, -3.0))
    big, small = world.render(0.0, pose, rig), world.render(0.0, pose, rig.scaled(0.5))
    assert small.image_rgb.shape == (180, 320, 3)
    assert small.truth.box is not None and big.truth.box is not None
    assert small.truth.box.cx == pytest.approx(big.truth.box.cx / 2, abs=0.5)
    assert small.truth.box.h == pytest.approx(big.truth.box.h / 2, abs=0.5)


def test_ground_texture_is_seamless_and_seeded() -> None:
    tex = ground_texture(SMALL_GROUND).image_rgb.astype(float)
    wrap = np.abs(tex[:, 0] - tex[:, -1]).mean()
    inner = np.abs(tex[:, 400] - tex[:, 401]).mean()
    assert wrap < 1.5 * inner + 2
    again = ground_texture(GroundSpec(extent_m=80.0, res_m_px=0.1, seed=3, bushes=20, stones=40))
    other = ground_texture(GroundSpec(extent_m=80.0, res_m_px=0.1, seed=4, bushes=20, stones=40))
    assert np.array_equal(again.image_rgb, tex.astype(np.uint8))
    assert not np.array_equal(other.image_rgb, again.image_rgb)


def test_ground_continues_across_texture_tiles() -> None:
    world = World(_standing(500.0, 500.0), ground=SMALL_GROUND, shadows=False)
    rig = CameraRig(K, mount_pitch_deg=-90.0)
    a = world.render(0.0, DronePose((0.0, 0.0, -15.0)), rig).image_rgb
    b = world.render(0.0, DronePose((SMALL_GROUND.extent_m, 0.0, -15.0)), rig).image_rgb
    assert np.abs(a.astype(int) - b).mean() < 2.0  # one period north: the same ground
    c = world.render(0.0, DronePose((SMALL_GROUND.extent_m / 2, 0.0, -15.0)), rig).image_rgb  # tile edge
    assert (c.sum(axis=2) > 0).all()  # no black border


def test_paths_straight_turn_stop_speed_change() -> None:
    path = TargetPath(
        (0.0, 0.0),
        0.0,
        2.0,
        [Straight(5.0), Turn(3.0, 30.0), Stop(2.0), Straight(2.0), SpeedChange(2.0, 4.0)],
    )
    assert path.duration_s == pytest.approx(14.0)
    s = path.state_at(5.0)
    assert (s.north_m, s.east_m, s.speed_m_s) == pytest.approx((10.0, 0.0, 2.0), abs=0.02)
    s = path.state_at(8.0)
    assert s.heading_rad == pytest.approx(math.radians(90.0), abs=1e-3)
    radius = 2.0 / math.radians(30.0)
    assert (s.north_m, s.east_m) == pytest.approx((10.0 + radius, radius), abs=0.03)
    assert path.state_at(9.0).speed_m_s == 0.0
    assert path.state_at(9.9).east_m == pytest.approx(s.east_m, abs=1e-6)
    assert path.state_at(11.0).speed_m_s == pytest.approx(2.0)
    assert path.state_at(13.0).speed_m_s == pytest.approx(3.0, abs=0.02)
    end = path.state_at(14.0)
    assert end.east_m == pytest.approx(s.east_m + 4.0 + 6.0, abs=0.03)  # 2 m/s x 2 s + ramp 2->4 over 2 s
    assert path.state_at(30.0).east_m == pytest.approx(end.east_m) and path.state_at(30.0).speed_m_s == 0.0
    with pytest.raises(ValueError):
        TargetPath((0.0, 0.0), 0.0, 1.0, [Straight(-1.0)])


def test_render_time_full_hd_720p() -> None:
    world = World(
        Actor(person(), TargetPath((12.0, -14.0), 0.0, 1.5, [Straight(30.0)])),
        (Actor(car(), TargetPath((20.0, 1.7), 0.0, 8.0, [Straight(30.0)])),),
    )
    rig = CameraRig(Intrinsics.from_hfov(1280, 720, 80.0), mount_pitch_deg=-35.0)
    times = []
    for i in range(15):
        t0 = time.perf_counter()
        frame = world.render(i / 30, DronePose((0.0, -14.0, -8.0)), rig)
        times.append(time.perf_counter() - t0)
    assert frame.image_rgb.shape == (720, 1280, 3) and frame.truth.visible
    # ~10 ms on an idle core; the bound is loose because the test machine's 2 cores are shared
    assert float(np.median(times)) < 0.1


def test_non_finite_pose_is_a_clear_error() -> None:
    world = World(_standing(10.0, 0.0), ground=SMALL_GROUND)
    with pytest.raises(ValueError, match="non-finite"):
        world.render(0.0, DronePose((math.nan, 0.0, -5.0)), LEVEL)
    with pytest.raises(ValueError, match="non-finite"):
        world.render(math.inf, _eye_level(), LEVEL)


@settings(max_examples=25, deadline=None)
@given(
    north=st.floats(-30, 30),
    east=st.floats(-30, 30),
    height=st.floats(0.5, 60),
    roll=st.floats(-0.6, 0.6),
    pitch=st.floats(-0.6, 0.6),
    yaw=st.floats(-math.pi, math.pi),
    mount=st.floats(-90, 20),
)
def test_truth_is_consistent_from_any_pose(
    north: float, east: float, height: float, roll: float, pitch: float, yaw: float, mount: float
) -> None:
    world = World(_standing(0.0, 0.0, car()), props=(Prop(wall(), 3.0, 3.0),), ground=SMALL_GROUND)
    rig = CameraRig(K.scaled(0.25), mount_pitch_deg=mount)
    frame = world.render(0.0, DronePose((north, east, -height), roll, pitch, yaw), rig)
    t = frame.truth
    assert frame.image_rgb.shape == (90, 160, 3)
    assert 0.0 <= t.visible_fraction <= 1.0 and 0.0 <= t.in_frame_fraction <= 1.0 + 1e-6
    if t.box is not None:
        assert t.state in (TruthState.VISIBLE, TruthState.PARTIAL)
        assert t.box.x >= 0.0 and t.box.x + t.box.w <= 160.0 + 1e-6
        assert t.box.y >= 0.0 and t.box.y + t.box.h <= 90.0 + 1e-6
    else:
        assert t.state in (TruthState.OCCLUDED, TruthState.OUT_OF_FRAME, TruthState.TOO_SMALL)


@pytest.mark.parametrize(
    (
        "roll_deg",
        "pitch_deg",
        "yaw_deg",
        "mount_pitch_deg",
        "mount_yaw_deg",
        "gimbal_pitch_deg",
        "gimbal_yaw_deg",
    ),
    [
        (0.0, 0.0, 0.0, -35.0, 0.0, 0.0, 0.0),
        (12.0, -15.0, 30.0, -35.0, 0.0, 0.0, 0.0),
        (-8.0, 6.0, -140.0, -50.0, 10.0, 0.0, 0.0),
        (5.0, -3.0, 60.0, -35.0, 0.0, -20.0, 30.0),  # gimbal angles had been added to the mount's
    ],
)
def test_the_daemons_bearing_inverts_the_world_cameras_projection(
    roll_deg: float,
    pitch_deg: float,
    yaw_deg: float,
    mount_pitch_deg: float,
    mount_yaw_deg: float,
    gimbal_pitch_deg: float,
    gimbal_yaw_deg: float,
) -> None:
    # Two implementations of the camera conventions (image axes, mount, body-to-NED): the daemon's
    # (control.bearing) and the world's. Scenes drawn with the daemon's own projection cannot show
    # a convention error in it; this one can (an image y taken as body up: 38° off in elevation).
    from control.bearing import BearingModel, bearing_of
    from control.config import CameraConfig
    from control.rotations import euler_to_matrix

    w, h, hfov = 640, 360, 90.0
    rig = CameraRig(
        Intrinsics.from_hfov(w, h, hfov), mount_pitch_deg=mount_pitch_deg, mount_yaw_deg=mount_yaw_deg
    )
    roll, pitch, yaw = (math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg))
    drone = np.array([2.0, -1.0, -8.0])
    cam = rig.pose(DronePose(tuple(drone), roll, pitch, yaw), gimbal_pitch_deg, gimbal_yaw_deg)
    model = BearingModel(
        CameraConfig(
            width_px=w,
            height_px=h,
            hfov_deg=hfov,
            mount_pitch_deg=mount_pitch_deg,
            mount_yaw_deg=mount_yaw_deg,
        )
    )
    rng = np.random.default_rng(4)
    targets = drone + rng.uniform([-30, -30, 0.5], [30, 30, 8.5], (400, 3))
    uv, in_front = cam.project(targets)
    inside = in_front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    assert inside.sum() > 20
    for (u, v), target in zip(uv[inside], targets[inside], strict=True):
        gimbal = (0.0, math.radians(gimbal_pitch_deg), math.radians(gimbal_yaw_deg))
        b = model.bearing(float(u), float(v), euler_to_matrix(roll, pitch, yaw), gimbal)
        truth = bearing_of(target - drone)
        assert math.degrees(abs(math.remainder(b.azimuth_rad - truth.azimuth_rad, math.tau))) < 0.01
        assert abs(math.degrees(b.elevation_rad - truth.elevation_rad)) < 0.01


@pytest.mark.parametrize("east_m", [0.0, 10.0, 18.0])
def test_a_person_in_front_of_a_long_wall_is_drawn_over_it(east_m: float) -> None:
    """Faces sorted by their centre: a 60 m wall's centre lies "farther" than a person standing
    3 m in front of it off the wall's middle, so the wall was painted over them (visible 0.3 from
    10 m east on, the truth agreeing with the wrong picture)."""
    rig = CameraRig(K, mount_pitch_deg=-10.0)
    pose = DronePose((15.0, 0.0, -3.0), yaw_rad=math.atan2(east_m, 12.0))  # facing the person
    walled = World(
        _standing(27.0, east_m),
        props=(Prop(wall(length_m=60.0, height_m=3.0), 30.0, 0.0),),
        ground=SMALL_GROUND,
        shadows=False,
    )
    truth = walled.render(0.0, pose, rig).truth
    assert truth.state == TruthState.VISIBLE and truth.visible_fraction > 0.99, truth


def test_a_scene_refuses_a_rig_the_daemon_cannot_be_told() -> None:
    """The daemon is configured with the field of view and mount pitch only: a mount yawed 10°
    rendered a target the daemon placed 10° off."""
    from companion.sim_world import WorldScene

    world = World(Actor(person(), TargetPath((12.0, 0.0), 0.0, 1.5, ())))
    with pytest.raises(ValueError, match="mount yaw or roll"):
        WorldScene(world, CameraRig(Intrinsics.from_hfov(320, 180, 80.0), mount_yaw_deg=10.0))
