"""Readers on tiny sequences written into tmp_path in each standard layout."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from tracker.eval.readers import (
    detect_format,
    list_images,
    load_sequences,
    parse_config_seqs,
    read_attributes,
)
from tracker.eval.sequences import read_boxes

W, H = 32, 24


def write_images(folder: Path, n: int, pattern: str = "{:06d}.jpg", first: int = 1) -> None:
    """``n`` JPEGs whose blue level encodes the frame number (so order can be checked)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img = np.zeros((H, W, 3), np.uint8)
        img[..., 0] = 10 * (i + 1)  # BGR: blue channel
        img[..., 2] = 200  # red, to check the RGB conversion
        cv2.imwrite(str(folder / pattern.format(first + i)), img)


def write_gt(path: Path, rows: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(rows) + "\n")


def boxes(n: int, sep: str = ",", start: int = 0) -> list[str]:
    return [sep.join(str(v) for v in (start + i, 2, 8, 6)) for i in range(n)]


def blue_levels(seq) -> list[int]:  # type: ignore[no-untyped-def]
    return [round(float(f[..., 2].mean()) / 10) for f in seq.frames]


def test_a_frame_missing_inside_the_annotated_range_is_an_error(tmp_path: Path) -> None:
    """Every ground-truth row after a missing image was paired with the next image, silently."""
    write_images(tmp_path / "seq" / "img", 12)
    (tmp_path / "seq" / "img" / "000005.jpg").unlink()
    write_gt(tmp_path / "seq" / "groundtruth.txt", boxes(10))
    with pytest.raises(ValueError, match="frame 5 is missing"):
        load_sequences(tmp_path, "clips")


def test_clips_layout_with_nan_rows_and_index_attributes(tmp_path: Path) -> None:
    write_images(tmp_path / "a" / "img", 3)
    write_gt(tmp_path / "a" / "groundtruth.txt", ["1,2,8,6", "NaN,NaN,NaN,NaN", "3.5,2,8,6"])
    write_images(tmp_path / "b" / "img", 2)
    write_gt(tmp_path / "b" / "groundtruth.txt", boxes(2))
    (tmp_path / "index.json").write_text(json.dumps([{"name": "a", "attributes": ["SV", "LR"]}]))
    assert detect_format(tmp_path) == "clips"
    seqs = load_sequences(tmp_path)
    assert [s.name for s in seqs] == ["a", "b"]
    a = seqs[0]
    assert a.attributes == ("SV", "LR") and seqs[1].attributes == ()
    assert a.gt[2, 0] == 3.5 and all(math.isnan(v) for v in a.gt[1])
    frames = list(a.frames)
    assert frames[0].shape == (H, W, 3) and frames[0].dtype == np.uint8
    assert frames[0][..., 0].mean() > 150  # red first: frames come as RGB
    assert blue_levels(a) == [1, 2, 3]
    assert [s.name for s in load_sequences(tmp_path, names=["b"])] == ["b"]
    with pytest.raises(ValueError, match="not in"):
        load_sequences(tmp_path, names=["zzz"])
    with pytest.raises(ValueError, match="named more than once: b"):
        load_sequences(tmp_path, names=["b", "a", "b"])


def test_video_layout(tmp_path: Path) -> None:
    d = tmp_path / "clip"
    d.mkdir()
    writer = cv2.VideoWriter(str(d / "video.mp4"), cv2.VideoWriter.fourcc(*"mp4v"), 10, (W, H))
    for i in range(5):
        writer.write(np.full((H, W, 3), 40 * i, np.uint8))
    writer.release()
    write_gt(d / "groundtruth.txt", boxes(5))
    assert detect_format(tmp_path) == "video"
    (seq,) = load_sequences(tmp_path)
    levels = [float(f.mean()) for f in seq.frames]
    assert len(levels) == 5 and levels == sorted(levels) and levels[-1] > 120


def test_otb_layout_two_targets_and_tabs(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    write_images(tmp_path / "Jogging" / "img", 3, "{:04d}.jpg")
    write_gt(tmp_path / "Jogging" / "groundtruth_rect.1.txt", boxes(3, "\t"))
    write_gt(tmp_path / "Jogging" / "groundtruth_rect.2.txt", boxes(3, " "))
    assert detect_format(tmp_path) == "otb"
    seqs = {s.name: s for s in load_sequences(tmp_path)}
    # DTB70 looks the same: a DTB70 root was scored with the otb100 preset without a word
    assert "pass --format dtb70" in caplog.text
    assert sorted(seqs) == ["Jogging-1", "Jogging-2"]
    np.testing.assert_array_equal(seqs["Jogging-1"].gt[1], [1, 2, 8, 6])


def test_otb_tiger1_omits_its_first_five_frames(tmp_path: Path) -> None:
    # OTB-100 ships Tiger1 with 354 images and 354 rows; the toolkit drops the first 5 of both
    write_images(tmp_path / "Tiger1" / "img", 8, "{:04d}.jpg")
    write_gt(tmp_path / "Tiger1" / "groundtruth_rect.txt", boxes(8))
    (seq,) = load_sequences(tmp_path, "otb")
    assert blue_levels(seq) == [6, 7, 8]
    np.testing.assert_array_equal(seq.gt[:, 0], [5, 6, 7])


def test_otb_start_frames_follow_the_image_counts(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # BlurCar1's files are numbered from its start frame 247: one image per row, no offset
    write_images(tmp_path / "BlurCar1" / "img", 4, "{:04d}.jpg", first=247)
    write_gt(tmp_path / "BlurCar1" / "groundtruth_rect.txt", boxes(4))
    # David: 302 images, the annotation covers images 300..302
    (tmp_path / "David" / "img").mkdir(parents=True)
    for i in range(1, 303):
        (tmp_path / "David" / "img" / f"{i:04d}.jpg").touch()
    write_gt(tmp_path / "David" / "groundtruth_rect.txt", boxes(3))
    # Football1: unannotated trailing images are dropped
    write_images(tmp_path / "Football1" / "img", 5, "{:04d}.jpg")
    write_gt(tmp_path / "Football1" / "groundtruth_rect.txt", boxes(3))
    with caplog.at_level(logging.INFO, logger="tracker.eval"):
        seqs = {s.name: s for s in load_sequences(tmp_path, "otb")}
    assert seqs["BlurCar1"].frames.paths[0].name == "0247.jpg" and len(seqs["BlurCar1"]) == 4
    assert [p.name for p in seqs["David"].frames.paths] == ["0300.jpg", "0301.jpg", "0302.jpg"]
    assert blue_levels(seqs["Football1"]) == [1, 2, 3]
    assert any(r.levelno == logging.WARNING and "Football1" in r.getMessage() for r in caplog.records)


def test_otb_copy_already_trimmed_to_the_annotation_is_taken_as_is(tmp_path: Path) -> None:
    write_images(tmp_path / "David" / "img", 3, "{:04d}.jpg", first=300)
    write_gt(tmp_path / "David" / "groundtruth_rect.txt", boxes(3))
    (seq,) = load_sequences(tmp_path, "otb")
    assert blue_levels(seq) == [1, 2, 3]


def test_otb_empty_annotation_file_is_skipped_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # OTB-100's Human4 ships an empty groundtruth_rect.1.txt beside groundtruth_rect.2.txt
    write_images(tmp_path / "Human4" / "img", 3, "{:04d}.jpg")
    (tmp_path / "Human4" / "groundtruth_rect.1.txt").write_text("")
    write_gt(tmp_path / "Human4" / "groundtruth_rect.2.txt", boxes(3))
    with caplog.at_level(logging.WARNING, logger="tracker.eval"):
        seqs = load_sequences(tmp_path, "otb")
    assert [s.name for s in seqs] == ["Human4-2"]
    assert any("groundtruth_rect.1.txt is empty" in r.getMessage() for r in caplog.records)


def test_otb_sequence_that_cannot_be_paired_is_named(tmp_path: Path) -> None:
    write_images(tmp_path / "Basketball" / "img", 3, "{:04d}.jpg")
    write_gt(tmp_path / "Basketball" / "groundtruth_rect.txt", boxes(3))
    (tmp_path / "David" / "img").mkdir(parents=True)
    for i in range(1, 11):
        (tmp_path / "David" / "img" / f"{i:04d}.jpg").touch()
    write_gt(tmp_path / "David" / "groundtruth_rect.txt", boxes(5))
    with pytest.raises(
        ValueError, match=r"^David: 5 rows from image 300 on need 304 images, the folder holds 10"
    ):
        load_sequences(tmp_path, "otb")


def test_dtb70_reads_like_otb(tmp_path: Path) -> None:
    write_images(tmp_path / "Animal1" / "img", 4, "{:05d}.jpg")
    write_gt(tmp_path / "Animal1" / "groundtruth_rect.txt", boxes(4))
    (seq,) = load_sequences(tmp_path, "dtb70")
    assert seq.name == "Animal1" and len(seq) == 4


def _uav_root(tmp_path: Path, subset: str, data_subset: str) -> Path:
    root = tmp_path / "UAV123"
    write_images(root / "data_seq" / data_subset / "bird1", 7)
    write_images(root / "data_seq" / data_subset / "car1", 3)
    write_gt(root / "anno" / subset / "car1.txt", boxes(3))
    return root


def test_uav123_subsequences_back_to_back_and_attributes(tmp_path: Path) -> None:
    root = _uav_root(tmp_path, "UAV123", "UAV123")
    write_gt(root / "anno" / "UAV123" / "bird1_1.txt", boxes(4))
    write_gt(root / "anno" / "UAV123" / "bird1_2.txt", boxes(3))
    write_gt(root / "anno" / "UAV123" / "att" / "car1.txt", ["1,0,1,0,0,0,0,0,0,0,0,1"])
    assert detect_format(root) == "uav123"
    seqs = {s.name: s for s in load_sequences(root)}
    assert blue_levels(seqs["bird1_1"]) == [1, 2, 3, 4]
    assert blue_levels(seqs["bird1_2"]) == [5, 6, 7]
    assert seqs["car1"].attributes == ("SV", "LR", "SOB")


def test_uav123_10fps_subsequences_share_boundary_frame(tmp_path: Path) -> None:
    root = _uav_root(tmp_path, "UAV123_10fps", "UAV123_10fps")
    write_gt(root / "anno" / "UAV123_10fps" / "bird1_1.txt", boxes(4))
    write_gt(root / "anno" / "UAV123_10fps" / "bird1_2.txt", boxes(4))
    assert detect_format(root) == "uav123_10fps"
    seqs = {s.name: s for s in load_sequences(root)}
    assert blue_levels(seqs["bird1_2"]) == [4, 5, 6, 7]


def test_uav123_config_seqs_gives_ranges_with_gaps(tmp_path: Path) -> None:
    root = _uav_root(tmp_path, "UAV123", "UAV123")
    write_gt(root / "anno" / "UAV123" / "bird1_1.txt", boxes(2))
    write_gt(root / "anno" / "UAV123" / "bird1_2.txt", boxes(2))
    (root / "configSeqs.m").write_text(
        "seqUAV123={struct('name','bird1_1','path','.\\data_seq\\UAV123\\bird1\\','startFrame',1,"
        "'endFrame',2,'nz',6,'ext','jpg','init_rect',[0,0,0,0]),...\n"
        "struct('name','bird1_2','path','.\\data_seq\\UAV123\\bird1\\','startFrame',5,'endFrame',6,"
        "'nz',6,'ext','jpg','init_rect',[0,0,0,0]),...\n"
        "struct('name','car1','path','./data_seq/UAV123/car1/','startFrame',1,'endFrame',3,'nz',6)};\n"
    )
    assert parse_config_seqs(root / "configSeqs.m")["bird1_2"].start_frame == 5
    seqs = {s.name: s for s in load_sequences(root, "uav123")}
    assert blue_levels(seqs["bird1_2"]) == [5, 6]


def test_uav123_ambiguous_subsequences_ask_for_config(tmp_path: Path) -> None:
    root = _uav_root(tmp_path, "UAV123", "UAV123")
    write_gt(root / "anno" / "UAV123" / "bird1_1.txt", boxes(2))
    write_gt(root / "anno" / "UAV123" / "bird1_2.txt", boxes(2))
    with pytest.raises(ValueError, match=r"configSeqs\.m"):
        load_sequences(root, "uav123")


def test_uav20l_uses_full_uav123_folders(tmp_path: Path) -> None:
    root = _uav_root(tmp_path, "UAV20L", "UAV123")
    (seq,) = load_sequences(root, "uav20l")
    assert seq.name == "car1" and blue_levels(seq) == [1, 2, 3]


def test_uavdt_layout_with_attributes(tmp_path: Path) -> None:
    write_images(tmp_path / "data_seq" / "S0101", 3, "img{:06d}.jpg")
    write_gt(tmp_path / "anno" / "S0101_gt.txt", boxes(3))
    write_gt(tmp_path / "anno" / "att" / "S0101_att.txt", ["1,0,0,1,0,0,0,0,1"])
    assert detect_format(tmp_path) == "uavdt"
    (seq,) = load_sequences(tmp_path)
    assert seq.name == "S0101" and seq.attributes == ("BC", "SO", "LO")


def test_uavtrack112_and_long_term_annotations(tmp_path: Path) -> None:
    write_images(tmp_path / "data_seq" / "bike1", 4, "{:05d}.jpg")
    write_gt(tmp_path / "anno" / "bike1.txt", boxes(3))
    write_gt(tmp_path / "anno_l" / "bike1.txt", boxes(4))
    assert detect_format(tmp_path) == "uavtrack112"
    assert len(load_sequences(tmp_path)[0]) == 3
    assert len(load_sequences(tmp_path, "uavtrack112l")[0]) == 4


def test_lasot_occlusion_and_out_of_view_are_absent(tmp_path: Path) -> None:
    d = tmp_path / "airplane" / "airplane-1"
    write_images(d / "img", 4, "{:08d}.jpg")
    write_gt(d / "groundtruth.txt", boxes(4))
    write_gt(d / "full_occlusion.txt", ["0,1,0,0"])
    write_gt(d / "out_of_view.txt", ["0,0,0,1"])
    write_images(tmp_path / "airplane" / "airplane-2" / "img", 2, "{:08d}.jpg")
    write_gt(tmp_path / "airplane" / "airplane-2" / "groundtruth.txt", boxes(2))
    (tmp_path / "testing_set.txt").write_text("airplane-1\n")
    assert detect_format(tmp_path) == "lasot"
    (seq,) = load_sequences(tmp_path)
    assert seq.name == "airplane-1"
    assert np.isnan(seq.gt[1]).all() and np.isnan(seq.gt[3]).all() and not np.isnan(seq.gt[2]).any()
    # a flag file one short: named, not a numpy broadcast error (one long had been cut silently)
    for flags in ("0,1,0", "0,1,0,0,1"):
        write_gt(d / "out_of_view.txt", [flags])
        with pytest.raises(ValueError, match=r"airplane-1: out_of_view.txt has \d flags for 4 boxes"):
            load_sequences(tmp_path)


def test_got10k_val_with_absence_and_list(tmp_path: Path) -> None:
    val = tmp_path / "val"
    for name in ("GOT-10k_Val_000002", "GOT-10k_Val_000001"):
        write_images(val / name, 3, "{:08d}.jpg")
        write_gt(val / name / "groundtruth.txt", boxes(3))
        write_gt(val / name / "absence.label", ["0", "1", "0"])
    (val / "list.txt").write_text("GOT-10k_Val_000002\nGOT-10k_Val_000001\n")
    assert detect_format(tmp_path) == "got10k"
    seqs = load_sequences(tmp_path)
    assert [s.name for s in seqs] == ["GOT-10k_Val_000002", "GOT-10k_Val_000001"]
    assert np.isnan(seqs[0].gt[1]).all()


def test_bad_ground_truth_is_a_clear_error(tmp_path: Path) -> None:
    write_gt(tmp_path / "gt.txt", ["1,2,3,4", "1,2,x,4"])
    with pytest.raises(ValueError, match=r"gt\.txt:2"):
        read_boxes(tmp_path / "gt.txt")
    write_images(tmp_path / "short" / "img", 2)
    write_gt(tmp_path / "short" / "groundtruth.txt", boxes(3))
    with pytest.raises(ValueError, match="2 images but 3"):
        load_sequences(tmp_path, "clips")
    with pytest.raises(ValueError, match="cannot tell"):
        detect_format(tmp_path / "short" / "img")


def test_polygon_rows_become_their_bounding_rectangle(tmp_path: Path) -> None:
    write_gt(tmp_path / "gt.txt", ["334,128,438,188,396,260,292,200", "nan,1,2,3,4,5,6,7", "1\t2\t8\t6"])
    np.testing.assert_array_equal(
        read_boxes(tmp_path / "gt.txt")[[0, 2]], [[292, 128, 146, 132], [1, 2, 8, 6]]
    )
    assert np.isnan(read_boxes(tmp_path / "gt.txt")[1]).all()


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        (["1,2,3,4", "1,2,3,4,5"], r"gt\.txt:2: expected 4 values x,y,w,h or 8 \(a polygon\), got 5"),
        (["1,2,3"], r"gt\.txt:1: expected 4 values"),
        (["1,2,3,4", "1,,2,3,4"], r"gt\.txt:2: empty field"),
        (["1,2,3,4,"], r"gt\.txt:1: empty field"),
        (["1,2,3,4", "", "3,2,3,4"], r"gt\.txt:2: blank line before the box of line 3"),
        (["", "1,2,3,4"], r"gt\.txt:1: blank line"),
    ],
)
def test_malformed_box_rows_are_errors(tmp_path: Path, rows: list[str], message: str) -> None:
    write_gt(tmp_path / "gt.txt", rows)
    with pytest.raises(ValueError, match=message):
        read_boxes(tmp_path / "gt.txt")


def test_box_rows_separators_and_trailing_blank_lines(tmp_path: Path) -> None:
    write_gt(tmp_path / "gt.txt", ["\ufeff1, 2 ,3;4", "5  6\t7 8", "NaN,NaN,NaN,NaN", "", "  "])
    gt = read_boxes(tmp_path / "gt.txt")
    assert gt.shape == (3, 4) and np.isnan(gt[2]).all()
    np.testing.assert_array_equal(gt[:2], [[1, 2, 3, 4], [5, 6, 7, 8]])


def test_shared_clips_and_train_layouts(shared_dir: Path) -> None:
    clips = load_sequences(shared_dir / "clips")
    assert len(clips) == 10 and sum(len(s) for s in clips) == 1361
    by_name = {s.name: s for s in clips}
    assert by_name["car16_1"].attributes == ("SV", "LR", "FM", "POC", "OV", "VC", "CM")
    first = next(iter(by_name["S0601"].frames))
    assert first.shape == (540, 1024, 3)
    train = load_sequences(shared_dir / "train", names=["Skiing"])
    assert len(train[0]) == 81 and sum(1 for _ in train[0].frames) == 81


def test_attribute_files_in_both_shapes(tmp_path: Path) -> None:
    (tmp_path / "a.json").write_text(json.dumps({"s1": ["SV"], "s2": []}))
    (tmp_path / "b.json").write_text(json.dumps([{"name": "s1", "attributes": ["OCC", "SV"]}]))
    (tmp_path / "c.json").write_text(json.dumps({"s1": "SV"}))
    assert read_attributes(tmp_path / "a.json") == {"s1": ("SV",), "s2": ()}
    assert read_attributes(tmp_path / "b.json") == {"s1": ("OCC", "SV")}
    with pytest.raises(ValueError, match="list of codes"):
        read_attributes(tmp_path / "c.json")


def test_unpadded_frame_numbers_are_read_in_number_order(tmp_path: Path) -> None:
    # text order would be 1, 10, 11, 12, 2, …: frames 2-9 scored against the wrong boxes
    folder = tmp_path / "img"
    folder.mkdir()
    for i in range(1, 13):
        (folder / f"{i}.jpg").touch()
    (folder / "frame_b2.jpg").touch()
    (folder / "frame_a10.jpg").touch()
    names = [p.name for p in list_images(folder)]
    assert names[:12] == [f"{i}.jpg" for i in range(1, 13)]
    assert names[12:] == ["frame_a10.jpg", "frame_b2.jpg"]
