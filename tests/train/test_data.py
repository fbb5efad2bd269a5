"""The training samples (tracker.train.data): what counts as another target, and dynamic
templates on invisible frames (spec §9.3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import tracker.train.data as data_module
from tests.train import fixtures
from tracker.runtime.crops import box_to_crop, crop_window
from tracker.train.config import TrainConfig, train_config_from_dict
from tracker.train.data import TrackingSamples
from tracker.train.processing import CropSpec, InvalidSampleError, make_sample
from tracker.train.readers import ImageBoxDataset, read_detection_images, read_local_images, read_local_videos
from tracker.train.sampling import DatasetMix, TridentProSampler
from tracker.train.sequences import ListDataset, PatternFrames, TrackingDataset, TrainSequence


def _config() -> TrainConfig:
    phase = {"start_epoch": 0, "template_size": 32, "search_size": 64, "batch_size": 4}
    return train_config_from_dict(
        {
            "name": "t",
            "model": "unused.yaml",
            "data": {"datasets": [{"kind": "local_img", "root": "unused"}]},
            "phases": [phase],
        }
    )


def _samples(*datasets: TrackingDataset, num_templates: int = 3) -> TrackingSamples:
    mix = DatasetMix(datasets, [1.0] * len(datasets))
    return TrackingSamples(mix, TridentProSampler(gaps=(10,) * (num_templates - 1)), _config())


def _seq(name: str, group: str = "") -> TrainSequence:
    boxes = np.tile([10.0, 10.0, 20.0, 20.0], (30, 1))
    return TrainSequence(name, PatternFrames("{}.jpg", 30), boxes, np.ones(30, bool), group=group)


# ---------------------------------------------------------------- groups


def test_ranges_of_one_video_share_a_group(tmp_path):
    for name in ("walk_1", "walk_2", "lone"):
        fixtures.write_local_video(tmp_path, name, n=20, nan_at=None)
    ungrouped = read_local_videos(tmp_path, tmp_path / "cache")
    assert [ungrouped.sequence(i).group for i in range(3)] == ["lone", "walk_1", "walk_2"]  # no index
    fixtures.write_index(tmp_path, {"walk_1": "seq/walk", "walk_2": "seq/walk", "lone": "seq/lone"})
    ds = read_local_videos(tmp_path, tmp_path / "cache")
    groups = {ds.sequence(i).name: ds.sequence(i).group for i in range(len(ds))}
    walk, lone = "UAV123@10fps:seq/walk", "UAV123@10fps:seq/lone"
    assert groups == {"walk_1": walk, "walk_2": walk, "lone": lone}
    fixtures.write_local_images(tmp_path / "img", names=("walk_1", "walk_2"), n=20)
    fixtures.write_index(tmp_path / "img", {"walk_1": "seq/walk", "walk_2": "seq/walk"})
    imgs = read_local_images(tmp_path / "img")
    assert imgs.sequence(0).group == imgs.sequence(1).group


def test_boxes_of_one_image_share_a_group(tmp_path):
    root = fixtures.write_detection(tmp_path)
    (root / "SRC" / "img2.jpg").write_bytes((root / "SRC" / "img1.jpg").read_bytes())
    (root / "SRC" / "img2.txt").write_text("5,5,10,10,car\n")
    ds = read_detection_images(root)
    groups = [ds.sequence(i).group for i in range(len(ds))]
    assert groups[0] == groups[1] != groups[2] and groups[2].endswith("img2.jpg")
    assert len({ds.sequence(i).name for i in range(len(ds))}) == 3


def test_other_targets_are_never_a_range_of_our_own_video():
    ours, sibling, other = _seq("walk_1", "v:walk"), _seq("walk_2", "v:walk"), _seq("car")
    samples = _samples(ListDataset("videos", [ours, sibling, other]))
    drawn = [samples._other_visible_frame(np.random.default_rng([3, k]), ours, 8) for k in range(200)]
    names = {d[0].name for d in drawn if d is not None}
    assert names == {"car"}


def _two_ships(tmp_path: Path) -> ImageBoxDataset:
    """One image with two ships side by side: a crop around either shows the other's centre too."""
    image = np.full((120, 160, 3), 40, np.uint8)
    image[50:62, 50:70] = 220
    image[50:62, 74:94] = 180
    fixtures._write_jpg(tmp_path / "SRC" / "pair.jpg", image)
    (tmp_path / "SRC" / "pair.txt").write_text("50,50,20,12,ship\n74,50,20,12,ship\n")
    return read_detection_images(tmp_path)


def test_off_target_crops_label_our_target_wherever_it_is_in_view(tmp_path, monkeypatch):
    ds = _two_ships(tmp_path)
    samples = _samples(ds)
    seq = ds.sequence(0)
    spec = samples.spec_for(0)
    calls: list[tuple[tuple[float, ...], np.ndarray]] = []
    make_search_at = data_module.make_search_at

    def spy(rng, image, crop_box, target_box, spec, brightness=True):  # type: ignore[no-untyped-def]
        out = make_search_at(rng, image, crop_box, target_box, spec, brightness)
        calls.append((crop_box, out[1]))
        return out

    monkeypatch.setattr(data_module, "make_search_at", spy)
    load = data_module._frame_loader(seq)
    for k in range(120):
        samples._off_target_search(np.random.default_rng([7, k]), seq, load, 0, spec, 8)
    in_view = 0
    for crop_box, label in calls:
        b = box_to_crop(seq.box(0), crop_window(crop_box, spec.search_factor, spec.search_size))
        if 0 < b[0] + b[2] / 2 < 1 and 0 < b[1] + b[3] / 2 < 1:  # our ship's centre is in the crop
            in_view += 1
            assert label.any(), (crop_box, b)
    assert in_view > 60


def test_pasted_distractors_never_come_from_our_own_image(tmp_path):
    ds = _two_ships(tmp_path)
    samples = _samples(ds)
    patches = [
        samples._other_target_patch(np.random.default_rng([1, k]), ds.sequence(0), 8) for k in range(50)
    ]
    assert all(p is None for p in patches)


# ---------------------------------------------------------------- invisible dynamic templates


def test_nearest_visible_frame():
    seq = _seq("s")
    seq.visible[3:8] = False
    assert [seq.nearest_visible(i) for i in (0, 3, 4, 5, 6, 7, 8)] == [0, 2, 2, 2, 8, 8, 8]  # 5: tie → 2


def test_dynamic_template_on_an_invisible_frame_is_cropped_at_the_given_box():
    frames = [np.full((96, 128, 3), v, np.uint8) for v in (60, 120, 180)]
    for f in frames:
        f[40:60, 50:70] = 250
    known = (50.0, 40.0, 20.0, 20.0)
    boxes = {0: known, 1: (np.nan,) * 4, 2: known}
    spec = CropSpec(template_size=32, search_size=64, gray_prob=0.0)

    def sample(box_of, **kw):  # type: ignore[no-untyped-def]
        return make_sample(np.random.default_rng(0), frames.__getitem__, box_of, (0, 1), (2,), spec, **kw)

    got = sample(boxes.__getitem__, dynamic_box=lambda i: known)
    want = sample(lambda i: known)  # frame 1's pixels, cropped where the target was last seen
    np.testing.assert_array_equal(got.templates, want.templates)
    np.testing.assert_array_equal(got.search_box, want.search_box)
    with pytest.raises(InvalidSampleError):
        sample(boxes.__getitem__)  # without a fallback the draw is invalid, as before
    for static, search in (((1, 0), (2,)), ((0, 2), (1,))):  # the static template and the search
        with pytest.raises(InvalidSampleError):
            rng = np.random.default_rng(0)
            make_sample(
                rng, frames.__getitem__, boxes.__getitem__, static, search, spec, dynamic_box=lambda i: known
            )


def test_draws_with_dynamic_templates_in_an_occlusion_are_kept(tmp_path, monkeypatch):
    root = fixtures.write_local_images(tmp_path, names=("seqA",), n=30)
    gt = (root / "seqA" / "groundtruth.txt").read_text().splitlines()
    gt[5:25] = ["NaN,NaN,NaN,NaN"] * 20  # a long occlusion: visible 0-4 and 25-29
    (root / "seqA" / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    samples = _samples(read_local_images(root))
    seq = samples.mix.datasets[0].sequence(0)
    kept, rejected = [], []
    make = data_module.make_sample

    def spy(rng, load, boxes, template_ids, *args, **kw):  # type: ignore[no-untyped-def]
        try:
            out = make(rng, load, boxes, template_ids, *args, **kw)
        except InvalidSampleError as exc:
            rejected.append(str(exc))
            raise
        kept.append(template_ids)
        return out

    monkeypatch.setattr(data_module, "make_sample", spy)
    for k in range(20):
        samples[k]
    assert not [r for r in rejected if "no usable box" in r]  # (a crop all padding still is redrawn)
    assert sum(not seq.visible[i] for ids in kept for i in ids[1:]) >= 10
