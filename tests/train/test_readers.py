"""Every reader parses a fixture in its layout, with the dataset's visibility rule."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.train import fixtures
from tracker.train.frame_cache import cached_frame_count, decode_video
from tracker.train.readers import (
    got10k_class,
    random_box_views,
    read_coco,
    read_detection_images,
    read_got10k,
    read_lasot,
    read_local_images,
    read_local_videos,
    read_trackingnet,
)
from tracker.train.sequences import load_rgb, parse_box_lines


def test_lasot(tmp_path):
    ds = read_lasot(fixtures.write_lasot(tmp_path))
    assert len(ds) == 1
    seq = ds.sequence(0)
    assert seq.name == "cat-1" and len(seq) == 12
    assert seq.frames[0].endswith("cat-1/img/00000001.jpg")
    assert list(np.flatnonzero(~seq.visible)) == [3, 5]
    assert load_rgb(seq.frames[11]).shape == (96, 128, 3)


def test_lasot_split_list(tmp_path):
    fixtures.write_lasot(tmp_path)
    assert len(read_lasot(tmp_path, include=["cat-1"])) == 1
    assert len(read_lasot(tmp_path, exclude=["cat-1"])) == 0
    # a typo trained on what it meant to leave out, or dropped what it meant to keep
    for names in ({"include": ["dog-2"]}, {"exclude": ["cat-1-typo"]}):
        with pytest.raises(ValueError, match="are not sequences there"):
            read_lasot(tmp_path, **names)


def test_lasot_without_a_split_list_leaves_its_test_split_out(tmp_path):
    """The full download keeps the test sequences beside the training ones: the paper preset
    (no include) trained on the LaSOT test set it is meant to be evaluated on."""
    fixtures.write_lasot(tmp_path)
    shutil.copytree(tmp_path / "cat" / "cat-1", tmp_path / "cat" / "cat-2")
    (tmp_path / "testing_set.txt").write_text("cat-2\n")
    assert [s.name for s in read_lasot(tmp_path).sequences] == ["cat-1"]
    assert [s.name for s in read_lasot(tmp_path, include=["cat-2"]).sequences] == ["cat-2"]  # asked for


def test_got10k_and_trackingnet_read_their_include_lists_and_check_every_name(tmp_path):
    got = fixtures.write_got10k(tmp_path / "got")
    assert [s.name for s in read_got10k(got, include=["GOT-10k_Train_000002"]).sequences] == [
        "GOT-10k_Train_000002"
    ]
    with pytest.raises(ValueError, match="GOT-10k_Train_00001_typo"):
        read_got10k(got, exclude=["GOT-10k_Train_00001_typo"])
    net = fixtures.write_trackingnet(tmp_path / "net")
    assert len(read_trackingnet(net, chunks=[0], include=["vidA"])) == 1
    with pytest.raises(ValueError, match="nonexistent"):
        read_trackingnet(net, chunks=[0], include=["nonexistent"])
    with pytest.raises(FileNotFoundError, match="chunk 13 not unpacked"):
        read_trackingnet(net, chunks=[0, 13])


def test_got10k(tmp_path):
    ds = read_got10k(fixtures.write_got10k(tmp_path))
    assert len(ds) == 2
    seq = ds.sequence(1)
    assert seq.name == "GOT-10k_Train_000002"
    assert list(np.flatnonzero(~seq.visible)) == [2, 4]
    assert seq.frames[9].endswith("GOT-10k_Train_000002/00000010.jpg")
    assert got10k_class(tmp_path / seq.name) == "square"


def test_got10k_split_indices(tmp_path):
    fixtures.write_got10k(tmp_path)
    ds = read_got10k(tmp_path, split_indices=[1])
    assert [ds.sequence(0).name] == ["GOT-10k_Train_000002"]
    with pytest.raises(ValueError, match="out of range"):
        read_got10k(tmp_path, split_indices=[5])


def test_trackingnet_zero_based(tmp_path):
    ds = read_trackingnet(fixtures.write_trackingnet(tmp_path), chunks=[0])
    seq = ds.sequence(0)
    assert seq.frames[0].endswith("TRAIN_0/frames/vidA/0.jpg")
    assert len(seq) == 8 and list(np.flatnonzero(~seq.visible)) == [1]


def test_coco_skips_crowd(tmp_path):
    ds = read_coco(fixtures.write_coco(tmp_path))
    assert len(ds) == 2
    seq = ds.sequence(1)
    assert seq.is_image and len(seq) == 1
    assert seq.box(0) == (13.0, 10.0, 21.0, 17.0)
    assert seq.frames[0].endswith("images/train2017/000000000002.jpg")


def test_local_video_decoded_once(tmp_path):
    boxes = fixtures.write_local_video(tmp_path / "train")
    cache = tmp_path / "cache"
    ds = read_local_videos(tmp_path / "train", cache)
    seq = ds.sequence(0)
    assert len(seq) == 24 and cached_frame_count(cache / "clipA") == 24
    assert not seq.visible[6] and seq.visible.sum() == 23
    np.testing.assert_allclose(seq.boxes_px[0], boxes[0])
    img = load_rgb(seq.frames[0])
    x, y, w, h = (int(v) for v in boxes[0])
    # the square is bright orange inside its box, dark outside (lossy video, so loose bounds)
    assert img[y + h // 2, x + w // 2, 0] > 180 and img[2, 2].max() < 150
    mtime = (cache / "clipA" / "000001.jpg").stat().st_mtime_ns
    assert decode_video(tmp_path / "train" / "clipA" / "video.mp4", cache / "clipA") == 24
    assert (cache / "clipA" / "000001.jpg").stat().st_mtime_ns == mtime  # not decoded again


@pytest.mark.parametrize(
    "damage", ["marker cut short", "frame missing", "frame empty", "video replaced", "marker unstamped"]
)
def test_a_broken_or_stale_frame_cache_is_decoded_again(tmp_path, damage):
    """A marker cut short was a bare ``invalid literal for int()``; missing or empty frames were
    trained on unnoticed (their draws silently redrawn); a replaced video kept its old frames; a
    marker from before the video stamp (the frame count alone) vouched for any video."""
    fixtures.write_local_video(tmp_path / "train")
    video = tmp_path / "train" / "clipA" / "video.mp4"
    cache = tmp_path / "cache" / "clipA"
    assert decode_video(video, cache) == 24
    if damage == "marker cut short":
        (cache / ".complete").write_text("")
    elif damage == "frame missing":
        (cache / "000007.jpg").unlink()
    elif damage == "frame empty":
        (cache / "000007.jpg").write_bytes(b"")
    elif damage == "marker unstamped":
        (cache / ".complete").write_text("24\n")
    else:
        fixtures.write_local_video(tmp_path / "train", n=20)  # another video under the same name
    assert cached_frame_count(cache, video) is None
    expected = 20 if damage == "video replaced" else 24
    assert decode_video(video, cache) == expected
    assert cached_frame_count(cache, video) == expected and (cache / "000007.jpg").stat().st_size > 0


def test_cache_built_with_several_workers_matches_one(tmp_path):
    from tracker.train.frame_cache import build_cache

    for name, n in (("a", 10), ("b", 14), ("c", 12)):
        fixtures.write_local_video(tmp_path / "train", name, n=n)
    one = build_cache(tmp_path / "train", tmp_path / "one")
    three = build_cache(tmp_path / "train", tmp_path / "three", workers=3)
    assert one == three == {"a": 10, "b": 14, "c": 12}
    for name in one:
        assert (tmp_path / "one" / name / "000005.jpg").read_bytes() == (
            tmp_path / "three" / name / "000005.jpg"
        ).read_bytes()
    with pytest.raises(ValueError, match="workers"):
        build_cache(tmp_path / "train", tmp_path / "none", workers=0)


def test_local_video_frame_count_mismatch(tmp_path):
    fixtures.write_local_video(tmp_path / "train")
    gt = tmp_path / "train" / "clipA" / "groundtruth.txt"
    gt.write_text(gt.read_text() + "1,1,5,5\n")
    with pytest.raises(ValueError, match="24 decoded frames but 25"):
        read_local_videos(tmp_path / "train", tmp_path / "cache")


def test_random_box_views_on_local_video_frames(tmp_path):
    fixtures.write_local_video(tmp_path / "train")
    fixtures.write_local_video(tmp_path / "train", name="clipB", n=20, nan_at=None)
    videos = read_local_videos(tmp_path / "train", tmp_path / "cache")
    views = random_box_views(videos)
    assert len(views) == (24 + 20) * views.boxes_per_frame
    w_img, h_img = load_rgb(videos.sequence(0).frames[0]).shape[1::-1]
    sides, aspects = [], []
    for k in range(0, len(views), 7):
        seq = views.sequence(k)
        assert seq.is_image and len(seq) == 1 and bool(seq.visible[0])
        # frame k // boxes_per_frame of the two clips in order; no box depends on the target's
        assert seq.frames[0] == (
            videos.sequence(0).frames[k // 16] if k < 24 * 16 else videos.sequence(1).frames[k // 16 - 24]
        )
        # in its video's group: no "other target" for that video's samples (its crops of their
        # frames had been labelled background with the target in them)
        assert seq.group == videos.sequence(0 if k < 24 * 16 else 1).group
        x, y, w, h = seq.box(0)
        assert x >= 0 and y >= 0 and x + w <= w_img + 1e-9 and y + h <= h_img + 1e-9
        sides.append(np.sqrt(w * h))
        aspects.append(w / h)
    assert min(sides) >= views.min_side_px - 1e-6
    assert max(sides) <= views.max_side_frac * min(w_img, h_img) + 1e-6
    assert min(aspects) >= 1 / 3.0 - 1e-9 and max(aspects) <= 3.0 + 1e-9
    assert max(sides) > 1.5 * min(sides) and max(aspects) > 2 * min(aspects)  # they do vary
    assert views.sequence(5).box(0) == views.sequence(5).box(0)  # the same index, the same box
    assert views.sequence(5).box(0) != views.sequence(6).box(0)


def test_random_box_views_as_a_configured_dataset_make_samples(tmp_path):
    from tracker.train.config import DatasetConfig
    from tracker.train.data import open_dataset
    from tracker.train.processing import CropSpec, make_sample
    from tracker.train.sampling import TridentProSampler
    from tracker.train.sequences import load_bgr

    fixtures.write_local_video(tmp_path / "train")
    cfg = DatasetConfig(kind="local_video_boxes", root=str(tmp_path / "train"), cache=str(tmp_path / "cache"))
    views = open_dataset(cfg)
    assert len(views) == 24 * 16
    seq = views.sequence(100)
    draw = TridentProSampler().draw(np.random.default_rng(0), seq)
    assert draw is not None and set(draw.template_ids) | set(draw.search_ids) == {0}
    spec = CropSpec(template_size=64, search_size=128, crop_flip_prob=0.0, frame_flip_prob=0.0)
    sample = make_sample(
        np.random.default_rng(0),
        lambda i: load_bgr(seq.frames[i]),
        seq.box,
        draw.template_ids,
        draw.search_ids,
        spec,
    )
    assert sample.templates.shape == (5, 3, 64, 64) and sample.search.shape == (1, 3, 128, 128)
    # The label is the random box, sized by the crop: sqrt(w·h) of it is 1/5 of the search crop
    # up to the scale jitter.
    side = float(np.sqrt(sample.search_box[0, 2] * sample.search_box[0, 3]))
    assert 0.2 * np.exp(-1.0) < side < 0.2 * np.exp(1.0)


def test_local_images(tmp_path):
    ds = read_local_images(fixtures.write_local_images(tmp_path), exclude=["seqB"])
    assert len(ds) == 1 and len(ds.sequence(0)) == 30
    assert ds.sequence(0).frames[0].endswith("seqA/img/000001.jpg")
    # names not zero-padded come in frame order: as text, 10.jpg was frame 2 and took line 2's box
    for i, image in enumerate(sorted((tmp_path / "seqA" / "img").glob("*.jpg"))):
        image.rename(image.with_name(f"{i + 1}.jpg"))
    frames = read_local_images(tmp_path, include=["seqA"]).sequence(0).frames
    assert [Path(f).name for f in frames[:3]] == ["1.jpg", "2.jpg", "3.jpg"] and frames[9].endswith("/10.jpg")


def test_two_datasets_sharing_a_cache_with_a_sequence_of_one_name_are_refused(tmp_path):
    """rootA/clipA and rootB/clipA in one cache: each decoded its own over the other's, and the
    dataset read first trained on the other's frames with its own boxes."""
    fixtures.write_local_video(tmp_path / "a")
    fixtures.write_local_video(tmp_path / "b", n=20)
    cache = tmp_path / "cache"
    assert len(read_local_videos(tmp_path / "a", cache).sequence(0)) == 24
    with pytest.raises(ValueError, match=r"holds the frames of .*a/clipA/video.mp4, not of .*b/clipA"):
        read_local_videos(tmp_path / "b", cache)
    assert len(read_local_videos(tmp_path / "b", tmp_path / "cache-b").sequence(0)) == 20
    # the same video by another path (a copy, another mount) is the same cache: no error, no decode
    shutil.copytree(tmp_path / "a", tmp_path / "a-copy", copy_function=shutil.copy2)
    marker = (cache / "clipA" / ".complete").read_text()
    assert len(read_local_videos(tmp_path / "a-copy", cache).sequence(0)) == 24
    assert (cache / "clipA" / ".complete").read_text() == marker


def test_detection_images(tmp_path):
    ds = read_detection_images(fixtures.write_detection(tmp_path))
    assert len(ds) == 2  # the 1×1 box is dropped
    assert ds.sequence(1).box(0) == (50.0, 40.0, 30.0, 12.0)
    assert ds.sequence(0).frames[0] == ds.sequence(1).frames[0]


def test_box_lines_formats():
    arr = parse_box_lines("1,2,3,4\n5\t6\t7\t8\nNaN,NaN,NaN,NaN\n\n")
    assert arr.shape == (3, 4) and np.isnan(arr[2]).all() and arr[1, 3] == 8
    with pytest.raises(ValueError, match=":2: expected 4 values"):
        parse_box_lines("1,2,3,4\n1,2\n")


def _decode_after(barrier, video: str, cache: str, out) -> None:  # a process of the test below
    from pathlib import Path

    from tracker.train.frame_cache import decode_video

    barrier.wait()
    try:
        out.put(decode_video(Path(video), Path(cache)))
    except Exception as exc:  # reported to the test, which fails on it
        out.put(repr(exc))


def test_processes_decoding_one_cache_at_once_all_get_it_whole(tmp_path):
    """The ranks of a torchrun job (or two runs) decode the same cache in Trainer start-up: they all
    wrote one marker's .tmp, and all but one died on the rename (28 of 40 trials with 4 processes),
    or trained on frames another one was rewriting."""
    import multiprocessing

    fixtures.write_local_video(tmp_path / "train")
    video = tmp_path / "train" / "clipA" / "video.mp4"
    cache = tmp_path / "cache" / "clipA"
    ctx = multiprocessing.get_context("spawn")
    for _ in range(2):  # a fresh cache, then a stale one (another video) decoded again
        barrier, out = ctx.Barrier(4), ctx.Queue()
        procs = [
            ctx.Process(target=_decode_after, args=(barrier, str(video), str(cache), out)) for _ in range(4)
        ]
        for p in procs:
            p.start()
        results = [out.get(timeout=120) for _ in procs]
        for p in procs:
            p.join(timeout=60)
        assert results == [24] * 4
        assert cached_frame_count(cache, video) == 24
        assert sorted(p.name for p in cache.parent.iterdir()) == ["clipA", "clipA.lock"]
        os.utime(video, ns=(1, 1))  # the video "changed": the cache is stale now


def test_a_cache_folder_holding_other_files_is_refused_not_replaced(tmp_path):
    """The staged decode moved the old folder aside and deleted it: a cache pointed at the
    dataset's own sequence folder lost its video and ground truth."""
    fixtures.write_local_video(tmp_path / "train")
    seq = tmp_path / "train" / "clipA"
    with pytest.raises(OSError, match="holds other files"):
        decode_video(seq / "video.mp4", seq)
    assert (seq / "video.mp4").is_file() and (seq / "groundtruth.txt").is_file()


def test_what_a_killed_decode_left_is_cleared(tmp_path):
    fixtures.write_local_video(tmp_path / "train")
    cache = tmp_path / "cache" / "clipA"
    for left in ("clipA.decoding-99999", "clipA.stale-99998"):
        (tmp_path / "cache" / left).mkdir(parents=True)
        (tmp_path / "cache" / left / "000001.jpg").write_bytes(b"x")
    assert decode_video(tmp_path / "train" / "clipA" / "video.mp4", cache) == 24
    assert sorted(p.name for p in cache.parent.iterdir()) == ["clipA", "clipA.lock"]


def test_a_public_dataset_without_its_frames_is_refused_when_opened(tmp_path):
    """Annotations without their frame archives read fine; every draw then failed and was redrawn
    from the other datasets: LaSOT's share of the mix went to nothing, logged only by OpenCV."""
    from tracker.train.config import DatasetConfig
    from tracker.train.data import open_dataset

    root = fixtures.write_lasot(tmp_path / "lasot")
    assert len(open_dataset(DatasetConfig(kind="lasot", root=str(root)))) == 1
    shutil.rmtree(root / "cat" / "cat-1" / "img")
    with pytest.raises(FileNotFoundError, match="frames not unpacked"):
        open_dataset(DatasetConfig(kind="lasot", root=str(root)))
