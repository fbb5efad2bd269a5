"""Sampler ranges (spec §9.3), dataset mixing and processing validity (§9.4)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tracker.train.labels import build_labels
from tracker.train.processing import (
    CropSpec,
    InvalidSampleError,
    jitter_box,
    make_sample,
    make_search_at,
    paste_patch,
    random_crop_box,
)
from tracker.train.sampling import CausalSampler, DatasetMix, TridentProSampler, build_sampler
from tracker.train.sequences import ListDataset, PatternFrames, TrainSequence


def _seq(n: int, visible: np.ndarray | None = None, name: str = "s") -> TrainSequence:
    boxes = np.tile([10.0, 10.0, 20.0, 20.0], (n, 1))
    vis = np.ones(n, bool) if visible is None else visible
    return TrainSequence(name, PatternFrames("{}.jpg", n), boxes, vis)


def test_trident_pro_ranges():
    sampler = TridentProSampler()
    rng = np.random.default_rng(0)
    vis = np.ones(1000, bool)
    vis[::7] = False
    seq = _seq(1000, vis)
    for _ in range(300):
        d = sampler.draw(rng, seq)
        assert d is not None and len(d.template_ids) == 5 and len(d.search_ids) == 1
        t0, s = d.template_ids[0], d.search_ids[0]
        assert vis[t0] and vis[s]
        for dyn in d.template_ids[1:]:
            if t0 < s:
                assert s - 150 <= dyn < s
            else:
                assert s <= dyn < min(s + 150, 1000)


def test_trident_pro_dynamic_may_be_invisible():
    vis = np.zeros(400, bool)
    vis[[10, 390]] = True
    seq = _seq(400, vis)
    rng = np.random.default_rng(1)
    dyn_visible = [vis[t] for _ in range(50) for t in TridentProSampler().draw(rng, seq).template_ids[1:]]
    assert not all(dyn_visible)


def test_causal_range():
    sampler = CausalSampler(max_gap=200)
    rng = np.random.default_rng(2)
    seq = _seq(800)
    for _ in range(300):
        d = sampler.draw(rng, seq)
        (t,), (s,) = d.template_ids, d.search_ids
        assert t + 1 <= s < t + 200 + 5 * 100


def test_causal_grows_gap_when_needed():
    vis = np.zeros(600, bool)
    vis[[0, 400]] = True  # from t=0 the next visible frame is 400 frames on
    d = CausalSampler(max_gap=200).draw(np.random.default_rng(3), _seq(600, vis), max_tries=200)
    assert d is not None and d.search_ids == (400,) and d.template_ids == (0,)


def test_image_sequences_use_one_frame():
    img = TrainSequence("img", ["a.jpg"], np.array([[1.0, 1.0, 5.0, 5.0]]), np.ones(1, bool), is_image=True)
    d = TridentProSampler().draw(np.random.default_rng(0), img)
    assert d.template_ids == (0,) * 5 and d.search_ids == (0,)


def test_build_sampler_rejects_bad_combinations():
    assert build_sampler("trident_pro", 5, 150).num_templates == 5
    with pytest.raises(ValueError, match="one template"):
        build_sampler("causal", 5, 200)
    with pytest.raises(ValueError, match="unknown sampler"):
        build_sampler("stark", 5, 200)


def test_mix_respects_ratios_and_sequence_rule():
    short = ListDataset("short", [_seq(10, name="tiny")])  # < 20 frames: never picked
    a = ListDataset("a", [_seq(50, name="a"), _seq(10, name="tiny-a")])
    b = ListDataset("b", [_seq(50, name="b")])
    mix = DatasetMix([a, b, short], [3.0, 1.0, 0.0])
    rng = np.random.default_rng(4)
    names = [mix.pick(rng, min_visible=12).name for _ in range(2000)]
    assert set(names) == {"a", "b"}
    assert 0.70 < names.count("a") / len(names) < 0.80


def test_mix_rejects_bad_ratios():
    with pytest.raises(ValueError):
        DatasetMix([ListDataset("a", [_seq(30)])], [0.0])


def test_jitter_statistics():
    rng = np.random.default_rng(5)
    boxes = np.array([jitter_box(rng, (100.0, 100.0, 40.0, 40.0), 0.25, 4.5) for _ in range(4000)])
    log_w = np.log(boxes[:, 2] / 40.0)
    assert abs(log_w.std() - 0.25) < 0.02
    cx = boxes[:, 0] + boxes[:, 2] / 2 - 120.0
    # offset ∝ sqrt(w'h')·4.5·U(−0.5, 0.5): bounded by ~|4.5·w'|/2 and centred
    assert abs(cx.mean()) < 3.0 and np.abs(cx).max() < 0.5 * 4.5 * boxes[:, 2:].prod(1).max() ** 0.5


def test_make_sample_box_and_shapes():
    frame = np.zeros((200, 300, 3), np.uint8)
    frame[80:120, 130:170] = (0, 0, 255)  # BGR red square at x 130..170, y 80..120
    spec = CropSpec(
        template_size=32,
        search_size=64,
        scale_jitter=0.0,
        center_jitter=0.0,
        frame_flip_prob=0.0,
        crop_flip_prob=0.0,
        gray_prob=0.0,
        brightness_jitter=0.0,
    )
    box = (130.0, 80.0, 40.0, 40.0)
    s = make_sample(np.random.default_rng(0), lambda i: frame, lambda i: box, (0, 0), (0,), spec)
    assert s.templates.shape == (2, 3, 32, 32) and s.search.shape == (1, 3, 64, 64)
    x, _, w, _ = s.search_box[0]
    assert w == pytest.approx(0.2, abs=0.01) and x + w / 2 == pytest.approx(0.5, abs=0.02)
    # RGB order: the red channel is high at the centre of the search crop
    assert s.search[0, 0, 32, 32] > 1.5 and s.search[0, 2, 32, 32] < 0


def test_make_sample_flip_mirrors_box():
    frame = np.zeros((200, 300, 3), np.uint8)
    spec = CropSpec(
        template_size=32,
        search_size=128,
        scale_jitter=0.0,
        center_jitter=0.0,
        frame_flip_prob=1.0,
        crop_flip_prob=0.0,
        gray_prob=0.0,
        brightness_jitter=0.0,
    )
    box = (120.0, 80.0, 30.0, 40.0)  # centred crop: mirroring keeps the centre, w unchanged
    frame[80:120, 120:150] = 255
    frame[80:120, 120:128] = (255, 0, 0)  # BGR blue stripe on the left edge of the white box
    s = make_sample(np.random.default_rng(0), lambda i: frame, lambda i: box, (0,), (0,), spec)
    x, _, w, _ = s.search_box[0]
    assert x + w / 2 == pytest.approx(0.5, abs=0.02)
    red = s.search[0, 0, 64]  # the row through the box centre, red channel
    left, right = int(x * 128) + 2, int((x + w) * 128) - 3
    # after the flip the stripe (no red) is on the right, the white part (full red) on the left
    assert red[right] < 0 < red[left]


def test_make_sample_rejects_missing_box_and_all_padding():
    frame = np.zeros((50, 50, 3), np.uint8)
    spec = CropSpec(template_size=32, search_size=64)
    rng = np.random.default_rng(0)
    with pytest.raises(InvalidSampleError):
        make_sample(rng, lambda i: frame, lambda i: (np.nan,) * 4, (0,), (0,), spec)
    far = (5000.0, 5000.0, 10.0, 10.0)
    with pytest.raises(InvalidSampleError, match="padding"):
        make_sample(rng, lambda i: frame, lambda i: far, (0,), (0,), spec)


def test_search_at_labels_the_target_only_when_its_centre_is_in_the_crop():
    frame = np.zeros((400, 600, 3), np.uint8)
    frame[180:220, 280:320] = 255
    target = (280.0, 180.0, 40.0, 40.0)
    spec = CropSpec(
        template_size=32, search_size=64, gray_prob=0.0, brightness_jitter=0.0, crop_flip_prob=0.0
    )
    rng = np.random.default_rng(0)
    far = (20.0, 20.0, 40.0, 40.0)  # a crop of 5× the size around the corner misses the target's centre
    img, box = make_search_at(rng, frame, far, target, spec)
    assert img.shape == (3, 64, 64) and not box.any()
    labels = build_labels(torch.from_numpy(box[None]), 8)
    assert labels.cls.sum() == 0 and not labels.reg_mask.any()
    assert not make_search_at(rng, frame, target, None, spec)[1].any()  # another sequence's frame
    near = (330.0, 180.0, 40.0, 40.0)  # a look-alike 50 px to the right: the target stays in the crop
    _, box = make_search_at(rng, frame, near, target, spec)
    assert box[2] == pytest.approx(0.2, abs=0.01) and box[0] + box[2] / 2 == pytest.approx(0.25, abs=0.02)


def test_image_boxes_know_their_look_alikes(tmp_path):
    from tests.train.fixtures import write_detection
    from tracker.train.readers import read_detection_images

    root = write_detection(tmp_path)
    (root / "SRC" / "img2.jpg").write_bytes((root / "SRC" / "img1.jpg").read_bytes())
    (root / "SRC" / "img2.txt").write_text("5,5,10,10,car\n30,30,12,12,car\n60,60,9,9,car\n")
    ds = read_detection_images(root)
    assert len(ds) == 5
    for i in range(len(ds)):
        seq = ds.sequence(i)
        same = ds.boxes_px[(ds.image_index == ds.image_index[i]) & (np.arange(len(ds)) != i)]
        assert seq.others_px is not None and np.array_equal(np.sort(seq.others_px, 0), np.sort(same, 0))


def test_random_crop_boxes_cover_the_frame():
    rng = np.random.default_rng(1)
    boxes = np.array([random_crop_box(rng, (100, 200, 3), (0.0, 0.0, 10.0, 20.0), 0.0) for _ in range(500)])
    cx = boxes[:, 0] + boxes[:, 2] / 2
    assert np.allclose(boxes[:, 2:], (10.0, 20.0))
    assert cx.min() < 20 and cx.max() > 180


def test_paste_patch_lands_beside_the_target_at_its_size():
    crop = np.zeros((128, 128, 3), np.uint8)
    target = np.array([0.4, 0.4, 0.2, 0.2])  # 25.6 px square in the middle
    patch = np.full((10, 20, 3), 200, np.uint8)  # aspect 2
    rng = np.random.default_rng(3)
    for _ in range(20):
        out = paste_patch(rng, crop, target, patch, size_jitter=0.0)
        assert out.dtype == np.uint8 and not crop.any()  # the input is not written to
        ys, xs = np.nonzero(out[:, :, 0])
        assert len(xs)
        w, h = xs.max() - xs.min() + 1, ys.max() - ys.min() + 1
        assert w == pytest.approx(2 * h, rel=0.1) and w * h == pytest.approx(25.6**2, rel=0.15)
        inside = out[51:77, 51:77]
        assert not inside.any()  # the target's pixels stay as they were
        assert out.max() == 200 and np.median(out[ys, xs, 0]) == 200  # full patch away from the feathered rim


def test_paste_patch_leaves_the_crop_when_nothing_fits():
    crop = np.zeros((64, 64, 3), np.uint8)
    whole = np.array([0.0, 0.0, 1.0, 1.0])
    out = paste_patch(np.random.default_rng(0), crop, whole, np.full((8, 8, 3), 255, np.uint8))
    assert not out.any()
