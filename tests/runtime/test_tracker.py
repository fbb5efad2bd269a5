"""The tracker's machinery, with a scripted backend so every expected number is exact."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from tests.runtime.fakes import Peak, ScriptedBackend
from tracker.runtime.config import TrackerConfig, with_overrides
from tracker.runtime.crops import normalize, sample_crop
from tracker.runtime.tracker import TSiamTPNTracker, shape_change_penalty
from tracker.types import Box, TrackState

W, H = 320, 240
BOX = (100.0, 80.0, 40.0, 40.0)  # search crop side = 200 px; target = 0.2 of the crop


def frame(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def make(overrides: dict | None = None, num_templates: int = 5) -> tuple[TSiamTPNTracker, ScriptedBackend]:
    backend = ScriptedBackend(num_templates=num_templates)
    cfg = with_overrides(TrackerConfig(), overrides or {})
    tracker = TSiamTPNTracker(backend, cfg)
    tracker.initialize(frame(), BOX)
    return tracker, backend


def shifted(dx: float = 0.0, dy: float = 0.0, grow: float = 0.0) -> tuple[float, float, float, float]:
    """The centred target's crop box moved by (dx, dy) crop units and grown by ``grow`` per side."""
    return (0.4 + dx - grow, 0.4 + dy - grow, 0.6 + dx + grow, 0.6 + dy + grow)


def test_centred_answer_keeps_the_box_and_reports_the_network_confidence() -> None:
    tracker, backend = make()
    backend.push(Peak(score=0.8))
    r = tracker.track(frame(1))
    assert r.box.as_tuple() == pytest.approx(BOX, abs=1e-4)
    assert r.confidence == pytest.approx(0.8)  # not the blend 0.99·0.8 + 0.01·hanning
    assert r.state is TrackState.TRACKING and r.frame_index == 1


def test_another_search_factor_than_the_trained_one_scales_the_extents() -> None:
    backend = ScriptedBackend()
    cfg = with_overrides(TrackerConfig(), {"smoothing": {"enabled": False}})
    tracker = TSiamTPNTracker(backend, cfg, trained_search_factor=6.25)  # crops at 5.0: × 1.25
    tracker.initialize(frame(), BOX)
    backend.push(Peak(score=0.8))
    box = tracker.track(frame(1)).box.as_tuple()
    assert box[2:] == pytest.approx((50.0, 50.0), abs=1e-4)  # 40 px × 1.25
    # The extents grow about grid point 210, 5 px right of and below the true centre (120, 100),
    # so the centre moves a quarter of that the other way.
    centre = (box[0] + box[2] / 2, box[1] + box[3] / 2)
    assert centre == pytest.approx((120.0 - 1.25, 100.0 - 1.25), abs=1e-4)


def test_the_recoverys_wider_crops_scale_extents_by_the_square_root_of_the_factor_ratio() -> None:
    """trained / used at the recovery's factors 7.5 and 10 shrank a re-found box to 0.54 and 0.41
    of the target's area on the held-out training sequences (the network's boxes grow with the
    square root of the target's size in the crop); at the preset's own factor nothing changes."""
    cfg = with_overrides(TrackerConfig(), {"crops": {"search_factor": 4.0}, "recovery": {"enabled": True}})
    tracker = TSiamTPNTracker(ScriptedBackend(), cfg, trained_search_factor=5.0)
    assert tracker._extent_scale(4.0) == pytest.approx(1.25)  # the preset's own crops: as before
    assert tracker._extent_scale(7.5) == pytest.approx(1.25 * math.sqrt(4.0 / 7.5))  # not 5 / 7.5
    assert tracker._extent_scale(10.0) == pytest.approx(1.25 * math.sqrt(0.4))
    assert TSiamTPNTracker(ScriptedBackend(), cfg)._extent_scale(10.0) == 1.0  # no trained factor known


def test_window_breaks_ties_towards_the_centre() -> None:
    tracker, backend = make({"smoothing": {"enabled": False}})
    # Every point scores the same; only the Hanning window can choose. The scripted box is taken
    # from the chosen point, so a far-off choice would move the box by the grid offset.
    backend.push(Peak(score=0.5, floor=0.5, k=0))
    r = tracker.track(frame(1))
    assert r.confidence == pytest.approx(0.5)
    assert r.box.as_tuple() == pytest.approx(BOX, abs=1e-4)


def test_a_strong_window_does_not_hide_a_lost_target() -> None:
    # Nothing scores anywhere; a window of weight 0.9 would blend the centre to ~0.9.
    tracker, backend = make({"hanning_factor": 0.9, "recovery": {"enabled": True, "lost_after_frames": 3}})
    for _ in range(3):
        backend.push(Peak(score=0.0))
    results = [tracker.track(frame(i + 1)) for i in range(3)]
    assert [r.confidence for r in results] == [0.0, 0.0, 0.0]
    assert [r.state for r in results] == [TrackState.UNCERTAIN, TrackState.UNCERTAIN, TrackState.LOST]


def test_shape_change_penalty_values() -> None:
    ltrb = np.array([[0.1, 0.1, 0.1, 0.1], [0.2, 0.2, 0.2, 0.2], [0.2, 0.05, 0.2, 0.05]])
    penalty = shape_change_penalty(ltrb, (0.2, 0.2), 0.5)
    # Same box: 1. Twice the side: size change 2, aspect 1 → exp(−0.5). A 0.4 × 0.1 box: size 1,
    # aspect change 4 → exp(−1.5).
    np.testing.assert_allclose(penalty, [1.0, math.exp(-0.5), math.exp(-1.5)])
    np.testing.assert_allclose(shape_change_penalty(ltrb, (0.2, 0.2), 0.0), [1.0, 1.0, 1.0])


def test_shape_penalty_prefers_the_candidate_shaped_like_the_target() -> None:
    # Two points score the same: the first in row order predicts a box 2.5× as wide and 0.4× as
    # tall as the target (a look-alike of another shape), the second one the target's own shape.
    n = 20
    score = np.zeros(n * n)
    wide, same = 5 * n + 5, 14 * n + 14
    score[wide] = score[same] = 0.8
    ltrb = np.tile([0.1, 0.1, 0.1, 0.1], (n * n, 1))  # 0.2 of the crop = the 40 px target
    ltrb[wide] = [0.25, 0.04, 0.25, 0.04]

    def answer(search_norm: np.ndarray, feats: object) -> tuple[np.ndarray, np.ndarray]:
        return score, ltrb

    widths = {}
    for k in (0.0, 0.5):
        tracker, backend = make({"smoothing": {"enabled": False}, "hanning_factor": 0.0, "shape_penalty": k})
        backend.track = answer  # type: ignore[method-assign]
        r = tracker.track(frame(1))
        widths[k] = r.box.w
        assert r.confidence == pytest.approx(0.8)
    assert widths[0.0] == pytest.approx(100.0)  # the wide box, 0.5 of the 200 px crop
    assert widths[0.5] == pytest.approx(40.0)


def test_smoothing_blends_with_the_previous_state() -> None:
    tracker, backend = make()
    backend.push(Peak(score=0.9, xyxy=shifted(dx=0.1, grow=0.05)))
    r = tracker.track(frame(1))
    # Raw: centre +20 px in x, side 60 px → (110, 70, 60, 60); α = 0.9 against (100, 80, 40, 40).
    assert r.box.as_tuple() == pytest.approx((109.0, 71.0, 58.0, 58.0))
    plain, b2 = make({"smoothing": {"enabled": False}})
    b2.push(Peak(score=0.9, xyxy=shifted(dx=0.1, grow=0.05)))
    assert plain.track(frame(1)).box.as_tuple() == pytest.approx((110.0, 70.0, 60.0, 60.0))


def test_boxes_are_clipped_to_the_frame() -> None:
    tracker, backend = make({"smoothing": {"enabled": False}})
    backend.push(Peak(score=0.9, xyxy=(-2.0, 0.4, -1.5, 0.6)))  # far left of the image
    r = tracker.track(frame(1))
    assert r.box.x == 0.0 and r.box.w == 10.0  # clip margin


def test_correction_restores_last_stable_box_and_templates_once() -> None:
    over = {
        "smoothing": {"enabled": False},
        "correction": {"enabled": True},
        "update": {"interval_frames": 2},
    }
    tracker, backend = make(over)
    backend.push(Peak(0.9), Peak(0.9))  # frame 2 updates: dynamic slots become (0, 0, 0, 1)
    tracker.track(frame(1))
    tracker.track(frame(2))
    assert backend.feats_seen[-1] == [0] * 5 and len(backend.encoded) == 2
    jump = shifted(dx=0.5)  # 100 px > 1.5 × 56.6 px diagonal
    backend.push(Peak(0.5, jump))
    r3 = tracker.track(frame(3))
    assert r3.box.as_tuple() == pytest.approx(BOX)
    backend.push(Peak(0.5))
    tracker.track(frame(4))
    # Frame 2's last-stable templates were taken before its update: the new slot is gone.
    assert backend.feats_seen[-1] == [0] * 5
    backend.push(Peak(0.5, jump))
    r5 = tracker.track(frame(5))
    assert r5.box.x == pytest.approx(BOX[0] + 100.0)  # max_corrections = 1: no second correction


def test_unlimited_corrections_and_area_growth() -> None:
    over = {"smoothing": {"enabled": False}, "correction": {"enabled": True, "max_corrections": None}}
    tracker, backend = make(over)
    backend.push(Peak(0.9, shifted(grow=0.1)), Peak(0.9, shifted(grow=0.1)), Peak(0.9, shifted(grow=-0.05)))
    assert tracker.track(frame(1)).box.as_tuple() == pytest.approx(BOX)  # area ×4 > θ_s
    assert tracker.track(frame(2)).box.as_tuple() == pytest.approx(BOX)  # again
    assert tracker.track(frame(3)).box.w == pytest.approx(20.0)  # shrinking is never corrected


def test_template_update_interval_threshold_and_slot_shift() -> None:
    tracker, backend = make({"update": {"interval_frames": 3}})
    frames = {}
    for i in range(1, 16):
        backend.push(Peak(0.7 if i == 9 else 0.9))  # 0.99·0.7 + 0.01·hann < 0.75 → no update at 9
        frames[i] = frame(i)
        tracker.track(frames[i])
    # Updates at frames 3, 6, 12, 15 → features 1..4; the static slot never changes.
    assert len(backend.encoded) == 5
    assert backend.feats_seen[-1] == [0, 0, 1, 2, 3]
    backend.push(Peak(0.9))
    tracker.track(frame(16))
    assert backend.feats_seen[-1] == [0, 1, 2, 3, 4]
    # The new template is cropped from the frame of the update at the tracker's box.
    assert np.array_equal(backend.encoded[1], normalize(sample_crop(frames[3], BOX, 1.5, 80)[0]))


def test_siamtpn_behaviour_with_one_template() -> None:
    from tracker.runtime.config import load_tracker_config

    backend = ScriptedBackend(num_templates=1)
    tracker = TSiamTPNTracker(backend, load_tracker_config("siamtpn"))
    tracker.initialize(frame(), BOX)
    for i in range(1, 5):
        backend.push(Peak(0.99, shifted(dx=0.05)))
        r = tracker.track(frame(i))
    assert backend.feats_seen[-1] == [0] and len(backend.encoded) == 1
    assert r.box.x == pytest.approx(BOX[0] + 4 * 10.0)  # no smoothing: full 10 px steps


FOLLOW = {
    "update": {"interval_frames": 1, "conf_th": 0.4},
    "health": {"uncertain_conf_th": 0.5},
    "recovery": {
        "enabled": True,
        "lost_after_frames": 3,
        "reacquire_conf_th": 0.6,
        "widen_factors": [7.5, 10.0],
        "frames_per_widen": 2,
        "scan_tiles_per_frame": 2,
    },
}


def test_uncertain_frames_never_update_templates() -> None:
    tracker, backend = make({**FOLLOW, "recovery": {"enabled": False}})
    for i in range(1, 8):
        backend.push(Peak(0.45))  # above conf_th 0.4 but below the uncertain threshold 0.5
        assert tracker.track(frame(i)).state is TrackState.UNCERTAIN
    assert len(backend.encoded) == 1  # recovery off: uncertain for ever, never lost


def test_lost_widens_then_scans_with_the_static_template_then_reacquires() -> None:
    tracker, backend = make(FOLLOW)
    img = frame(1)
    backend.push(Peak(0.9, shifted(dx=0.05)))
    anchor = tracker.track(img).box.as_tuple()  # one confident frame: the anchor
    assert len(backend.encoded) == 2  # U = 1: it updated
    states = []
    for _ in range(3):
        backend.push(Peak(0.1, shifted(dx=0.3)))  # low scores that drag the box away
        states.append(tracker.track(img).state)
    assert states == [TrackState.UNCERTAIN, TrackState.UNCERTAIN, TrackState.LOST]
    assert tracker.box is not None and tracker.box.as_tuple() == anchor
    for factor in (7.5, 7.5, 10.0, 10.0):
        backend.push(Peak(0.45))  # below re-acquire, above conf_th: must not update
        r = tracker.track(img)
        assert r.state is TrackState.LOST and r.box.as_tuple() == anchor
        expect = normalize(sample_crop(img, anchor, factor, 320)[0])
        assert np.array_equal(backend.searches[-1], expect)
        assert backend.feats_seen[-1] == [0, 0, 0, 0, 1]  # frozen dynamic templates
    n_calls = len(backend.searches)
    backend.push(Peak(0.1), Peak(0.1))
    assert tracker.track(img).state is TrackState.LOST
    assert len(backend.searches) == n_calls + 2  # two scan tiles this frame
    assert backend.feats_seen[-1] == [0] * 5  # static template only
    assert len(backend.encoded) == 2  # nothing updated while lost
    backend.push(Peak(0.1), Peak(0.95))
    r = tracker.track(img)
    assert r.state is TrackState.TRACKING and r.confidence == pytest.approx(0.95)
    assert r.box.as_tuple() != anchor
    backend.push(Peak(0.9))
    r = tracker.track(img)
    assert r.state is TrackState.TRACKING and len(backend.encoded) == 3  # updates resume


def test_scan_tiles_cover_the_frame_nearest_first() -> None:
    tracker, _ = make(FOLLOW)
    tiles = tracker._scan_tiles(np.zeros((600, 1000, 3), np.uint8), (0.0, 0.0, 40.0, 40.0))
    side = 200
    xs = sorted({round(x) for x, _ in tiles})
    ys = sorted({round(y) for _, y in tiles})
    assert xs[0] == side // 2 and xs[-1] == 1000 - side // 2
    assert ys[0] == side // 2 and ys[-1] == 600 - side // 2
    assert max(np.diff(xs)) <= side * 0.75 + 1 and max(np.diff(ys)) <= side * 0.75 + 1
    assert tiles[0] == (100.0, 100.0)  # the tile nearest the anchor comes first


def test_non_finite_network_output_is_a_miss_not_a_box() -> None:
    tracker, backend = make()
    backend.push(Peak(0.9, (math.nan, 0.4, 0.6, 0.6)))
    r = tracker.track(frame(1))
    assert r.confidence == 0.0 and r.state is TrackState.UNCERTAIN
    assert r.box.as_tuple() == pytest.approx(BOX)
    assert all(math.isfinite(v) for v in r.box.as_tuple())


def test_reset_and_box_properties() -> None:
    tracker, _ = make()
    assert tracker.initialized and tracker.box == Box(*BOX) and tracker.state is TrackState.TRACKING
    tracker.reset()
    assert not tracker.initialized and tracker.box is None and tracker.state is None


def calibrated(peak_xyxy: tuple[float, ...], overrides: dict | None = None) -> TSiamTPNTracker:
    """A tracker with size calibration on, whose network boxes ``peak_xyxy`` in every crop."""
    backend = ScriptedBackend()
    backend.default = Peak(score=0.9, xyxy=peak_xyxy)
    cal = {"enabled": True, **(overrides or {})}
    cfg = with_overrides(TrackerConfig(), {"smoothing": {"enabled": False}, "size_calibration": cal})
    tracker = TSiamTPNTracker(backend, cfg)
    tracker.initialize(frame(), BOX)
    return tracker


def test_size_calibration_turns_the_network_box_into_the_given_one() -> None:
    # The network boxes 0.16 of every crop: 32 px in the 200 px crop of the 40 px target. The
    # calibration crops sized by 0.8× / 1.25× the target answer 25.6 / 40 px, the five others
    # 32 px, so the median gain is 40 / 32 = 1.25 and later frames come out 40 px again.
    small = (0.42, 0.42, 0.58, 0.58)
    uncalibrated, backend = make({"smoothing": {"enabled": False}})
    backend.default = Peak(score=0.9, xyxy=small)
    assert uncalibrated.track(frame(1)).box.w == pytest.approx(32.0)
    box = calibrated(small).track(frame(1)).box.as_tuple()
    assert box == pytest.approx(BOX, abs=1e-4)  # width and height × 1.25 about the same centre


def test_size_calibration_scales_the_reported_box_but_never_steers_the_search() -> None:
    small = (0.42, 0.42, 0.58, 0.58)
    plain, plain_backend = make({"smoothing": {"enabled": False}})
    plain_backend.default = Peak(score=0.9, xyxy=small)
    tracker = calibrated(small)
    assert tracker.box is not None and tracker.box.as_tuple() == pytest.approx(BOX)  # the given box
    assert isinstance(tracker.backend, ScriptedBackend)
    for i in range(1, 4):
        a, b = plain.track(frame(i)).box, tracker.track(frame(i)).box
        assert (b.x + b.w / 2, b.y + b.h / 2) == pytest.approx((a.x + a.w / 2, a.y + a.h / 2))
        assert (b.w, b.h) == pytest.approx((a.w * 1.25, a.h * 1.25))
        assert tracker.box == b
    # The same search crops, frame by frame, after the 7 calibration crops of initialize.
    calibration_crops = len(tracker.backend.searches) - len(plain_backend.searches)
    assert calibration_crops == 7
    for x, y in zip(plain_backend.searches, tracker.backend.searches[calibration_crops:], strict=True):
        np.testing.assert_array_equal(x, y)


def test_size_calibration_is_limited_and_weighted_by_its_strength() -> None:
    tiny = (0.45, 0.45, 0.55, 0.55)  # 20 px: a gain of 2 would restore 40
    assert calibrated(tiny).track(frame(1)).box.w == pytest.approx(20.0 * 1.5)  # max_gain 1.5
    assert calibrated(tiny, {"max_gain": 4.0, "strength": 0.5}).track(frame(1)).box.w == pytest.approx(
        20.0 * math.sqrt(2.0)
    )


def test_size_calibration_is_skipped_when_the_network_misses_the_target() -> None:
    # The network's box lies in the crop's corner, outside the target: its size says nothing.
    corner = (0.02, 0.02, 0.1, 0.1)
    tracker = calibrated(corner)
    assert tracker._state is not None and tracker._state.size_gain == (1.0, 1.0)


def test_size_calibration_leaves_out_extents_cut_by_the_frame_edge() -> None:
    # A target at the left edge whose network box (80 px wide about its centre) the frame's edge
    # cuts to 62 px: that width measures the edge, so the width keeps gain 1; the height, inside
    # the frame, is calibrated as usual (32 → 40 px).
    wide = (0.3, 0.42, 0.7, 0.58)
    backend = ScriptedBackend()
    backend.default = Peak(score=0.9, xyxy=wide)
    cfg = with_overrides(
        TrackerConfig(), {"smoothing": {"enabled": False}, "size_calibration": {"enabled": True}}
    )
    tracker = TSiamTPNTracker(backend, cfg)
    tracker.initialize(frame(), (2.0, 80.0, 40.0, 40.0))
    assert tracker._state is not None
    assert tracker._state.size_gain == pytest.approx((1.0, 1.25))
    # A given box the edge cuts: its width is the edge's too.
    tracker.initialize(frame(), (-10.0, 80.0, 40.0, 40.0))
    assert tracker._state.size_gain[0] == 1.0


def test_size_calibration_costs_no_network_run_when_off() -> None:
    _, backend = make()
    assert backend.searches == []  # initialize encodes the template only
    on = calibrated((0.4, 0.4, 0.6, 0.6))
    assert isinstance(on.backend, ScriptedBackend) and len(on.backend.searches) == 7
    assert on._state is not None and on._state.size_gain == pytest.approx((1.0, 1.0))


@pytest.mark.parametrize("bad", [{"strength": 1.5}, {"strength": -0.1}, {"max_gain": 0.9}])
def test_size_calibration_config_is_validated(bad: dict) -> None:
    with pytest.raises(ValueError, match="size_calibration"):
        with_overrides(TrackerConfig(), {"size_calibration": bad})


def test_selection_score_is_the_median_first_frame_score_and_warns_when_weak(caplog) -> None:
    backend = ScriptedBackend()
    # The 7 calibration crops score 0.9, 0.8, 0.01, 0.01, 0.01, 0.0, 0.0: median 0.01.
    backend.push(*(Peak(score=s) for s in (0.9, 0.8, 0.01, 0.01, 0.01, 0.0, 0.0)))
    cfg = with_overrides(TrackerConfig(), {"size_calibration": {"enabled": True}})
    tracker = TSiamTPNTracker(backend, cfg)
    assert tracker.selection_score is None  # before initialize
    with caplog.at_level("WARNING", logger="tracker.runtime.tracker"):
        tracker.initialize(frame(), BOX)
    assert tracker.selection_score == pytest.approx(0.01)
    assert "weak selection" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="tracker.runtime.tracker"):
        tracker.initialize(frame(), BOX)  # the scripted default scores 0.9 everywhere
    assert tracker.selection_score == pytest.approx(0.9) and "weak selection" not in caplog.text
    assert make()[0].selection_score is None  # calibration off: not measured


def test_a_corrected_frame_is_no_measurement() -> None:
    """A rejected jump restores the last stable box: that frame reports no confidence (it was the
    rejected detection's) and cuts no template at the restored box, even when an update is due
    (before: a template of whatever was there, and a 'tracking' box the tracker had rejected)."""
    over = {
        "smoothing": {"enabled": False},
        "correction": {"enabled": True, "max_corrections": None},
        "update": {"interval_frames": 1},
    }
    tracker, backend = make(over)
    backend.push(Peak(0.95, shifted(dx=0.5)))  # a confident jump, on a frame whose update is due
    r = tracker.track(frame(1))
    assert r.box.as_tuple() == pytest.approx(BOX)
    assert r.confidence == 0.0 and r.state is TrackState.UNCERTAIN
    assert len(backend.encoded) == 1  # the static template only
    backend.push(Peak(0.95))  # the target where it was: measured again, and updated
    r = tracker.track(frame(2))
    assert r.confidence > 0.9 and r.state is TrackState.TRACKING and len(backend.encoded) == 2


def test_a_frame_of_another_size_than_the_selection_is_refused() -> None:
    """The box is in the selection frame's pixels: a camera that came back at another resolution
    squeezed it into a corner of the new frame, silently."""
    tracker, backend = make()
    backend.push(Peak(0.9))
    with pytest.raises(ValueError, match="initialize again"):
        tracker.track(np.zeros((H // 2, W // 2, 3), np.uint8))
    assert tracker.track(frame(1)).state is TrackState.TRACKING  # the right size still tracks


def test_the_reported_box_stays_in_the_frame_while_lost() -> None:
    """A lost search keeps the initial box, which may reach outside the frame; the reported box
    does not (it was returned as given, x < 0)."""
    backend = ScriptedBackend(num_templates=5)
    tracker = TSiamTPNTracker(backend, with_overrides(TrackerConfig(), FOLLOW))
    tracker.initialize(frame(), (-30.0, -20.0, 60.0, 50.0))
    for i in range(1, 8):
        backend.push(Peak(0.05), Peak(0.05), Peak(0.05))
        r = tracker.track(frame(i))
        assert r.box.x >= 0.0 and r.box.y >= 0.0, (i, r)
    assert r.state is TrackState.LOST


@pytest.mark.parametrize("box", ["1234", b"dddd", (True, True, True, True)])
def test_a_box_that_is_not_four_numbers_is_refused(box: object) -> None:
    backend = ScriptedBackend(num_templates=5)
    with pytest.raises(ValueError, match="numbers"):
        TSiamTPNTracker(backend).initialize(frame(), box)  # type: ignore[arg-type]


def test_clip_box_in_a_frame_smaller_than_the_margin() -> None:
    from tracker.runtime.crops import clip_box

    x, y, w, h = clip_box((1.0, 1.0, 2.0, 2.0), 5, 5, margin=10.0)
    assert min(x, y) >= 0.0 and x + w <= 5.0 and y + h <= 5.0


def test_a_selection_during_a_running_track_is_not_overwritten() -> None:
    """initialize() from another thread while track() runs: the new target stands afterwards
    (before: the running track() wrote the old target's state back over it)."""
    import threading

    class SlowBackend(ScriptedBackend):
        """Blocks the one network call made on the thread named ``slow`` until released."""

        def __init__(self) -> None:
            super().__init__(num_templates=5)
            self.entered, self.release = threading.Event(), threading.Event()

        def track(self, search_norm, feats):  # type: ignore[no-untyped-def]
            if threading.current_thread().name == "slow":
                self.entered.set()
                self.release.wait(5.0)
            return super().track(search_norm, feats)

    backend = SlowBackend()
    cfg = with_overrides(
        TrackerConfig(), {"smoothing": {"enabled": False}, "size_calibration": {"enabled": False}}
    )
    tracker = TSiamTPNTracker(backend, cfg)
    tracker.initialize(frame(), BOX)
    backend.push(Peak(0.9))
    running = threading.Thread(target=tracker.track, args=(frame(1),), name="slow")
    running.start()
    assert backend.entered.wait(5.0)
    new_box = (200.0, 150.0, 30.0, 30.0)
    selecting = threading.Thread(target=tracker.initialize, args=(frame(2), new_box))
    selecting.start()
    selecting.join(0.3)  # without the lock it has finished by now, and the track() overwrites it
    backend.release.set()
    running.join(5.0)
    selecting.join(5.0)
    assert tracker.box is not None and tracker.box.as_tuple() == pytest.approx(new_box)


def test_a_tiny_selection_lost_at_once_scans_around_its_clipped_box() -> None:
    """The first anchor was the selection as given, later ones clipped to ≥ clip_margin_px: a
    1×1 px selection lost before any confident frame scanned ~100k tiles (67 ms a frame)."""
    backend = ScriptedBackend(num_templates=5)
    tracker = TSiamTPNTracker(backend, with_overrides(TrackerConfig(), FOLLOW))
    tracker.initialize(frame(), (150.0, 100.0, 1.0, 1.0))
    for i in range(1, 4):
        backend.push(Peak(0.05))
        r = tracker.track(frame(i))
    assert r.state is TrackState.LOST
    st = tracker._state
    assert st is not None and st.anchor == (150.0, 100.0, 10.0, 10.0)  # clip_margin_px 10
    assert len(tracker._scan_tiles(frame(), st.anchor)) < 100  # 50 px tiles; 5440 of 5 px before


def test_the_lost_scan_of_a_tiny_anchor_is_bounded_whatever_the_margin() -> None:
    """With crops.clip_margin_px 0 the anchor stays 1×1 px: tiles of its 5 px search window,
    5,440 of this frame (about 100k of a 1280×720 one), one or two a frame."""
    backend = ScriptedBackend(num_templates=5)
    tracker = TSiamTPNTracker(
        backend, with_overrides(TrackerConfig(), {**FOLLOW, "crops": {"clip_margin_px": 0.0}})
    )
    for anchor in ((150.0, 100.0, 1.0, 1.0), (150.0, 100.0, 10.0, 10.0)):
        tiles = np.array(tracker._scan_tiles(frame(), anchor))
        assert len(tiles) < 200, len(tiles)
        # and they still cover the frame: each searched with a crop of the tile's side
        half = tracker._scan_side(anchor) / 2.0
        h, w = frame().shape[:2]
        for x, y in itertools.product(np.linspace(0, w - 1, 17), np.linspace(0, h - 1, 13)):
            assert np.any((np.abs(tiles[:, 0] - x) <= half) & (np.abs(tiles[:, 1] - y) <= half)), (x, y)
