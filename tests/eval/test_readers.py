"""Readers on tiny sequences written into tmp_path in each standard layout."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from tracker.eval.readers import detect_format, load_sequences, parse_config_seqs, read_attributes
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


def test_otb_layout_two_targets_offset_and_tabs(tmp_path: Path) -> None:
    write_images(tmp_path / "Jogging" / "img", 3, "{:04d}.jpg")
    write_gt(tmp_path / "Jogging" / "groundtruth_rect.1.txt", boxes(3, "\t"))
    write_gt(tmp_path / "Jogging" / "groundtruth_rect.2.txt", boxes(3, " "))
    # Tiger1's annotation starts at image 6 (OTB configSeqs)
    write_images(tmp_path / "Tiger1" / "img", 8, "{:04d}.jpg")
    write_gt(tmp_path / "Tiger1" / "groundtruth_rect.txt", boxes(3))
    assert detect_format(tmp_path) == "otb"
    seqs = {s.name: s for s in load_sequences(tmp_path)}
    assert sorted(seqs) == ["Jogging-1", "Jogging-2", "Tiger1"]
    assert blue_levels(seqs["Tiger1"]) == [6, 7, 8]
    np.testing.assert_array_equal(seqs["Jogging-1"].gt[1], [1, 2, 8, 6])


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
