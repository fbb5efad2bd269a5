"""Packing the local training data into a byte budget for a GPU machine (tracker.train.pack)."""

from __future__ import annotations

import json

import pytest

from tests.train import fixtures
from tracker.train.pack import MANIFEST, main, pack, plan_pack
from tracker.train.readers import read_local_videos


def test_plan_keeps_the_named_sequences_then_the_smallest():
    sizes = {"big": 50, "held": 40, "a": 10, "b": 20, "c": 30}
    assert plan_pack(sizes, 100, always=["held"]) == (["held", "a", "b", "c"], ["big"])
    assert plan_pack(sizes, 75, always=["held"]) == (["held", "a", "b"], ["c", "big"])
    with pytest.raises(ValueError, match="over the budget"):
        plan_pack(sizes, 30, always=["held"])


def test_pack_copies_whole_sequences_within_the_budget(tmp_path):
    root = tmp_path / "train"
    for name, n in (("short", 8), ("held", 12), ("long", 40)):
        fixtures.write_local_video(root, name, n=n)
    fixtures.write_detection(root / "det")
    size = {p.name: sum(f.stat().st_size for f in p.iterdir()) for p in root.iterdir() if p.name != "det"}
    det = sum(f.stat().st_size for f in (root / "det").rglob("*") if f.is_file())
    index = fixtures.write_index(root, {"short": "seq/walk", "held": "seq/walk", "long": "seq/long"})
    budget = index.stat().st_size + det + size["short"] + size["held"] + size["long"] // 2  # no "long"
    out = tmp_path / "packed"
    manifest = pack(root, out, budget, always=["held"])
    assert manifest["kept"] == ["held", "short"] and manifest["dropped"] == ["long"]
    assert manifest["bytes"] <= budget
    assert json.loads((out / MANIFEST).read_text())["dropped"] == ["long"]
    assert (out / "det" / "SRC" / "img1.jpg").read_bytes() == (root / "det" / "SRC" / "img1.jpg").read_bytes()
    ds = read_local_videos(out, tmp_path / "cache")  # the packed tree reads like the original
    assert sorted(ds.sequence(i).name for i in range(len(ds))) == ["held", "short"]
    assert {ds.sequence(i).group for i in range(len(ds))} == {"UAV123@10fps:seq/walk"}  # one video
    with pytest.raises(FileExistsError):
        pack(root, out, budget, always=["held"])


def test_pack_carries_the_clips_index_so_shared_frames_stay_out(tmp_path):
    """On the GPU machine only the pack exists: without the clips' index the frames a training
    sequence shares with a clip (car16_2's first) were trained on there."""
    root = tmp_path / "shared" / "train"
    fixtures.write_local_video(root, "held", n=12)
    (tmp_path / "shared" / "clips").mkdir(parents=True)
    (tmp_path / "shared" / "clips" / "index.json").write_text('[{"name": "c1", "source_path": "seq/walk"}]')
    pack(root, tmp_path / "burst" / "train", 10**9, always=["held"])
    assert (tmp_path / "burst" / "clips" / "index.json").read_text() == (
        tmp_path / "shared" / "clips" / "index.json"
    ).read_text()
    assert [p.name for p in (tmp_path / "burst" / "clips").iterdir()] == ["index.json"]  # no frames


def test_cli_refuses_missing_sequences_and_roots(tmp_path, capsys):
    fixtures.write_local_video(tmp_path / "train", "only", n=10)
    assert main(["--root", str(tmp_path / "train"), "--out", str(tmp_path / "o"), "--always", "nope"]) == 2
    assert "nope" in capsys.readouterr().err
    assert main(["--root", str(tmp_path / "none"), "--out", str(tmp_path / "o2")]) == 2
    assert main(["--root", str(tmp_path / "train"), "--out", str(tmp_path / "o3"), "--always", "only"]) == 0
