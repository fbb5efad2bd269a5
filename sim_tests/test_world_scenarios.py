"""Scenarios seen by an ideal follower, and the vehicle camera on the fake autopilot's clock."""

from __future__ import annotations

import math
import threading

import cv2
import numpy as np
import pytest

from companion.frames import CaptureThread, Mailbox
from sim_tests.fake_autopilot import SteppedClock
from sim_tests.scenarios import SCENARIOS, Scenario, hovering_autopilot, main
from sim_tests.world import DronePose, GroundSpec, TruthState
from sim_tests.world.source import VehicleCamera

GROUND = GroundSpec(extent_m=160.0, res_m_px=0.2, seed=1, bushes=40, stones=50)


def _fly(sc: Scenario, rate_hz: float, t0: float = 0.0, t1: float | None = None) -> list:
    end = sc.duration_s if t1 is None else t1
    times = np.arange(t0, end, 1.0 / rate_hz)
    return [sc.world.render(float(t), sc.ideal_drone_pose(float(t)), sc.rig) for t in times]


@pytest.mark.parametrize("name", ["walker", "car"])
def test_target_stays_in_view_of_an_ideal_follower(name: str) -> None:
    sc = SCENARIOS[name](GROUND).scaled(0.25)
    frames = _fly(sc, 4.0)
    states = [f.truth.state for f in frames]
    assert states.count(TruthState.VISIBLE) == len(states)
    heights = np.array([f.truth.box.h for f in frames])
    size_m = 1.7 if sc.target_class == "person" else 1.5
    slant = math.hypot(sc.follow_distance_m, sc.follow_height_m)
    # height of an upright target seen from above is roughly its size plus its depth foreshortened
    assert np.median(heights) > sc.rig.intrinsics.fy_px * size_m / slant * 0.8
    speeds = [f.truth.speed_m_s for f in frames]
    assert max(speeds) >= sc.target_speed_m_s and min(speeds) == 0.0  # it speeds up and stops


def test_occlusion_lasts_about_one_second() -> None:
    sc = SCENARIOS["walker_occluded"](GROUND).scaled(0.25)
    (start, end) = sc.occlusions_s[0]
    frames = _fly(sc, 30.0, start - 3.0, end + 3.0)
    hidden = [f.t_s for f in frames if f.truth.state is TruthState.OCCLUDED]
    assert 0.8 <= len(hidden) / 30.0 <= 1.3
    assert start - 0.3 <= hidden[0] and hidden[-1] <= end + 0.3
    assert frames[0].truth.state is TruthState.VISIBLE and frames[-1].truth.state is TruthState.VISIBLE
    assert all(f.truth.box is None for f in frames if f.truth.state is TruthState.OCCLUDED)


def test_target_gone_for_good() -> None:
    sc = SCENARIOS["walker_gone"](GROUND).scaled(0.25)
    frames = _fly(sc, 2.0)
    for f in frames:
        if f.t_s < sc.gone_after_s:
            assert f.truth.state is TruthState.VISIBLE
        else:
            assert f.truth.state is TruthState.GONE and f.truth.box is None


def test_lookalike_passes_close_to_the_target() -> None:
    sc = SCENARIOS["walker_lookalike"](GROUND).scaled(0.25)
    frames = _fly(sc, 4.0)
    seen = [f for f in frames if f.distractors[0].visible]
    assert len(seen) >= 8
    gaps = [abs(f.distractors[0].box.cx - f.truth.box.cx) for f in seen if f.truth.visible]
    assert min(gaps) < 3.0 * frames[0].truth.box.w  # side by side in the image when they pass


def test_vehicle_camera_on_the_stepped_autopilot_clock() -> None:
    sc = SCENARIOS["walker"](GROUND).scaled(0.25)
    with hovering_autopilot(sc, "px4", clock="stepped") as ap:
        assert ap.mode == "AUTO.LOITER" and ap.armed
        assert ap.vehicle.position_ned_m == pytest.approx(sc.drone_start_ned_m)
        cam = VehicleCamera.on_autopilot(ap, sc.world, sc.rig, fps=10.0)
        cam.open()
        got: list = []

        def capture() -> None:
            for _ in range(5):
                raw = cam.read()
                assert raw.image is not None
                got.append((cam.last.t_s, raw.image.shape, raw.truth_box, raw.exposure_t_s - cam.start_s))

        reader = threading.Thread(target=capture)
        reader.start()
        for _ in range(200):
            if not reader.is_alive():
                break
            ap.advance(0.02)
            reader.join(timeout=0.01)
        ap.clock.close()
        reader.join(timeout=2.0)
    assert len(got) == 5
    times = [t for t, _, _, _ in got]
    np.testing.assert_allclose(np.diff(times), 0.1, atol=0.021)
    assert all(shape == (180, 320, 3) for _, shape, _, _ in got)
    assert all(box is not None for _, _, box, _ in got)
    assert all(exposure == pytest.approx(t) for t, _, _, exposure in got)  # no latency: the moment shown


def test_vehicle_camera_is_a_frame_source_for_the_capture_thread() -> None:
    """It returned a tuple: a capture thread failed on its first frame ('tuple' has no 'image')."""
    sc = SCENARIOS["walker"](GROUND).scaled(0.25)
    clock = SteppedClock()
    cam = VehicleCamera(
        sc.world, sc.rig, lambda: DronePose((0.0, -14.0, -8.0)), clock, fps=10.0, latency_s=0.2
    )
    mailbox = Mailbox()
    capture = CaptureThread(cam, mailbox, clock=clock)
    capture.start()
    frames = []
    for _ in range(100):
        clock.advance(0.05)
        frame = mailbox.get(0.05)
        if frame is not None:
            frames.append(frame)
        if len(frames) >= 3:
            break
    capture.finish(2.0)
    clock.close()
    assert capture.stats.failure == "" and len(frames) >= 3
    assert all(f.truth_box is not None and f.image_rgb.shape == (180, 320, 3) for f in frames)
    # stamped at exposure: the frame shows the moment 0.2 s before it was read (at most, at the start)
    assert all(f.t_read_s - f.t_capture_s <= 0.2 + 1e-9 for f in frames)
    assert frames[-1].t_read_s - frames[-1].t_capture_s == pytest.approx(0.2, abs=1e-6)


def test_vehicle_camera_latency_shows_the_past() -> None:
    sc = SCENARIOS["walker"](GROUND).scaled(0.25)
    clock = SteppedClock()

    def vehicle() -> DronePose:  # flies north at 1 m/s
        return DronePose((clock.now_s(), -14.0, -8.0))

    cam = VehicleCamera(sc.world, sc.rig, vehicle, clock, fps=10.0, latency_s=0.2)
    cam.open()
    for _ in range(6):
        frame = cam.render_now()
        clock.advance(0.1)
    assert frame.t_s == pytest.approx(0.5 - 0.2)
    assert frame.camera.centre_ned_m[0] == pytest.approx(0.3)
    # rendered twice as often as fps: the history had been sized by frame count and showed 0.15 s
    for _ in range(8):
        frame = cam.render_now()
        clock.advance(0.05)
    assert clock.now_s() - 0.05 - frame.t_s == pytest.approx(0.2)
    with pytest.raises(ValueError):
        VehicleCamera(sc.world, sc.rig, vehicle, clock, latency_s=-1.0)


def test_hovering_autopilot_for_arducopter_holds_position() -> None:
    sc = SCENARIOS["car"](GROUND)
    with hovering_autopilot(sc, "arducopter", clock="stepped") as ap:
        ap.advance(2.0)
        assert ap.mode == "LOITER" and ap.armed
        assert ap.vehicle.position_ned_m == pytest.approx(sc.drone_start_ned_m, abs=1e-3)


def test_preview_cli_writes_a_video(tmp_path) -> None:
    out = tmp_path / "walker.mp4"
    assert main(["walker_gone", "--out", str(out), "--seconds", "1", "--fps", "5", "--scale", "0.25"]) == 0
    cap = cv2.VideoCapture(str(out))
    frames = 0
    while cap.read()[0]:
        frames += 1
    cap.release()
    assert frames == 5
    assert main([]) == 0  # lists the scenarios
