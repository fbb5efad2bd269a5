"""``tsiamtpn eval`` / ``bench`` end to end on a generated clip, with OpenCV's MIL tracker."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tracker.eval.bench import synthetic_clip
from tracker.eval.cli import add_bench_arguments, add_eval_arguments, run_bench, run_eval
from tracker.eval.metrics import aggregate, score_sequence


def make_dataset(root: Path, n: int = 8) -> None:
    """Two sequences of a bright square sliding right on a dark textured background."""
    rng = np.random.default_rng(1)
    background = rng.integers(0, 60, (96, 128, 3), dtype=np.uint8)
    for name, step in (("slow", 2), ("fast", 4)):
        (root / name / "img").mkdir(parents=True)
        rows = []
        for i in range(n):
            img = background.copy()
            x = 20 + step * i
            img[30:54, x : x + 24] = (40, 200, 250)
            cv2.imwrite(str(root / name / "img" / f"{i + 1:06d}.jpg"), img)
            rows.append(f"{x},30,24,24" if i != 3 else "NaN,NaN,NaN,NaN")
        (root / name / "groundtruth.txt").write_text("\n".join(rows) + "\n")
    (root / "index.json").write_text(json.dumps([{"name": "fast", "attributes": ["FM"]}]))


def parse(add, argv: list[str]) -> argparse.Namespace:  # type: ignore[no-untyped-def]
    p = argparse.ArgumentParser()
    add(p)
    return p.parse_args(argv)


def test_eval_writes_results_json_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_dataset(tmp_path / "data")
    out = tmp_path / "out"
    argv = ["--root", str(tmp_path / "data"), "--tracker", "mil", "--results-dir", str(out), "--no-progress"]
    assert run_eval(parse(add_eval_arguments, [*argv, "--json", str(tmp_path / "r.json")])) == 0
    doc = json.loads((tmp_path / "r.json").read_text())
    overall = doc["overall"]
    for key in ("success_auc", "precision_20", "norm_precision", "fps"):
        assert isinstance(overall[key], float)
    assert 0 <= overall["success_auc"] <= 100 and overall["fps"] > 0
    # the figures are the written boxes' scores (a report of constants had passed every eval test)
    scores = []
    for name in ("slow", "fast"):
        pred = np.loadtxt(out / f"{name}.txt", delimiter=",")
        gt = np.loadtxt(tmp_path / "data" / name / "groundtruth.txt", delimiter=",")
        scores.append(score_sequence(name, pred, gt))
        reported = doc["sequences"][name]
        assert reported["success_auc"] == pytest.approx(100 * scores[-1].success_auc, abs=1e-3)
        assert reported["precision_20"] == pytest.approx(100 * scores[-1].precision_20, abs=1e-3)
        assert reported["norm_precision"] == pytest.approx(100 * scores[-1].norm_precision, abs=1e-3)
    mean = aggregate(scores)
    assert overall["success_auc"] == pytest.approx(100 * mean.success_auc, abs=1e-3)
    assert overall["precision_20"] == pytest.approx(100 * mean.precision_20, abs=1e-3)
    assert overall["norm_precision"] == pytest.approx(100 * mean.norm_precision, abs=1e-3)
    assert set(doc["sequences"]) == {"slow", "fast"}
    assert doc["sequences"]["slow"]["frames_counted"] == 7  # the NaN frame is left out
    assert set(doc["results"]["mil"]["attributes"]) == {"FM"}
    lines = (out / "slow.txt").read_text().splitlines()
    assert len(lines) == 8 and lines[0] == "20.0000,30.0000,24.0000,24.0000"
    for png in ("success_plot.png", "precision_plot.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    printed = capsys.readouterr().out
    assert "AUC" in printed and "slow" in printed and "FM" in printed


def test_eval_absent_frame_rule_is_applied_and_recorded(tmp_path: Path) -> None:
    make_dataset(tmp_path / "data")
    argv = ["--root", str(tmp_path / "data"), "--tracker", "mil", "--no-progress"]
    assert run_eval(parse(add_eval_arguments, [*argv, "--results-dir", str(tmp_path / "a")])) == 0
    default = json.loads((tmp_path / "a" / "eval.json").read_text())
    assert default["absent_frames"] == "exclude" and "frames excluded" in default["pooling"]
    argv += ["--results-dir", str(tmp_path / "b"), "--absent-frames", "pysot"]
    assert run_eval(parse(add_eval_arguments, argv)) == 0
    doc = json.loads((tmp_path / "b" / "eval.json").read_text())
    assert doc["absent_frames"] == "pysot" and "pysot" in doc["pooling"]
    assert doc["sequences"]["slow"]["frames_counted"] == 8  # the NaN frame counts
    with pytest.raises(SystemExit):
        parse(add_eval_arguments, [*argv, "--absent-frames", "ignore"])


def test_eval_several_trackers_get_their_own_folders(tmp_path: Path) -> None:
    make_dataset(tmp_path / "data", n=5)
    out = tmp_path / "out"
    (tmp_path / "att.json").write_text(json.dumps({"slow": ["LR"], "fast": ["LR", "FM"]}))
    argv = ["--root", str(tmp_path / "data"), "--tracker", "mil,tsiamtpn", "--backend", "pixel"]
    argv += ["--attributes", str(tmp_path / "att.json")]
    assert run_eval(parse(add_eval_arguments, [*argv, "--results-dir", str(out), "--no-progress"])) == 0
    doc = json.loads((out / "eval.json").read_text())
    assert doc["trackers"] == ["mil", "tsiamtpn"]
    assert doc["results"]["tsiamtpn"]["attributes"]["LR"]["sequences"] == 2
    assert (out / "mil" / "fast.txt").is_file() and (out / "tsiamtpn" / "fast.txt").is_file()


def test_eval_tre_scores_every_segment(tmp_path: Path) -> None:
    make_dataset(tmp_path / "data", n=40)
    out = tmp_path / "out"
    argv = ["--root", str(tmp_path / "data"), "--tracker", "mil", "--results-dir", str(out), "--no-progress"]
    assert run_eval(parse(add_eval_arguments, [*argv, "--tre", "2"])) == 0
    doc = json.loads((out / "eval.json").read_text())
    assert doc["tre_segments"] == 2
    assert set(doc["sequences"]) == {"slow@1", "slow@21", "fast@1", "fast@21"}
    assert len((out / "slow@21.txt").read_text().splitlines()) == 20
    assert set(doc["results"]["mil"]["attributes"]) == {"FM"}  # fast's attribute follows its segments
    fm = doc["results"]["mil"]["attributes"]["FM"]
    assert (fm["sequences"], fm["segments"]) == (1, 2)  # the table's "seqs" counts sequences
    assert (doc["overall"]["sequences"], doc["overall"]["segments"]) == (2, 4)


def test_eval_unavailable_tracker_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_dataset(tmp_path / "data", n=3)
    args = parse(add_eval_arguments, ["--root", str(tmp_path / "data"), "--tracker", "vittrack"])
    assert run_eval(args) == 2
    assert "--peer-models" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown tracker"):
        run_eval(parse(add_eval_arguments, ["--root", str(tmp_path / "data"), "--tracker", "foo"]))


def test_bench_reports_latency_per_tracker(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--tracker", "mil", "tsiamtpn", "--backend", "pixel", "--frames", "6"]
    argv += ["--warmup", "2", "--inits", "2", "--json", str(tmp_path / "b.json"), "--no-progress"]
    args = parse(add_bench_arguments, argv)
    assert run_bench(args) == 0
    doc = json.loads((tmp_path / "b.json").read_text())
    assert doc["input"] == "1280x720"
    for name in ("mil", "tsiamtpn"):
        r = doc["results"][name]
        assert r["fps"] > 0 and r["frames"] == 6 and r["inits"] == 2
        assert r["track_ms_p95"] >= r["track_ms_p50"] > 0
    assert "p50 ms" in capsys.readouterr().out


def test_synthetic_clip_is_720p_with_the_target_inside() -> None:
    frames, boxes = synthetic_clip(4)
    assert frames[0].shape == (720, 1280, 3)
    for f, (x, y, w, h) in zip(frames, boxes):
        assert x >= 0 and x + w <= 1280 and y >= 0 and y + h <= 720
        assert not np.array_equal(f[int(y) : int(y + h), int(x) : int(x + w)], frames[0][0:1, 0:1])


def test_main_cli_dispatches_eval(tmp_path: Path) -> None:
    from tracker.cli import main

    make_dataset(tmp_path / "data", n=3)
    out = tmp_path / "o"
    argv = ["eval", "--root", str(tmp_path / "data"), "--tracker", "mil", "--results-dir", str(out)]
    assert main(argv) == 0
    assert json.loads((out / "eval.json").read_text())["trackers"] == ["mil"]


def test_eval_a_sequence_absent_in_frame_1_starts_where_it_is_seen(tmp_path: Path) -> None:
    """One pass stopped with an error after the earlier sequences had run (no report at all)."""
    make_dataset(tmp_path / "data")
    gt = tmp_path / "data" / "slow" / "groundtruth.txt"
    rows = gt.read_text().splitlines()
    gt.write_text("\n".join(["NaN,NaN,NaN,NaN", *rows[1:]]) + "\n")
    out = tmp_path / "out"
    argv = ["--root", str(tmp_path / "data"), "--tracker", "mil", "--results-dir", str(out), "--no-progress"]
    assert run_eval(parse(add_eval_arguments, [*argv, "--json", str(tmp_path / "r.json")])) == 0
    assert set(json.loads((tmp_path / "r.json").read_text())["sequences"]) == {"slow@2", "fast"}


def test_a_json_report_naming_a_folder_or_no_tracker_fails_before_the_run(tmp_path: Path) -> None:
    from tracker.cli import main

    make_dataset(tmp_path / "data")
    base = ["eval", "--root", str(tmp_path / "data"), "--results-dir", str(tmp_path / "o"), "--no-progress"]
    assert main([*base, "--tracker", "mil", "--json", str(tmp_path)]) == 2  # was a traceback at the end
    assert not (tmp_path / "o").exists()  # nothing ran
    assert main([*base, "--tracker", ","]) == 2  # was StopIteration after decoding every frame
    assert main(["bench", "--tracker", ",", "--frames", "2"]) == 2  # was exit 0, an empty table


def test_eval_records_its_settings_and_warns_of_another_runs_results(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    make_dataset(tmp_path / "data", n=5)
    out = tmp_path / "out"
    argv = ["--root", str(tmp_path / "data"), "--results-dir", str(out), "--no-progress"]
    pixel = [*argv, "--tracker", "tsiamtpn", "--backend", "pixel", "--preset", "follow"]
    assert run_eval(parse(add_eval_arguments, pixel)) == 0
    settings = json.loads((out / "eval.json").read_text())["settings"]
    assert settings == {"backend": "pixel", "threads": 1, "preset": "follow", "weights": None}
    # "auto" is recorded as the backend it ran as (an int8 and a torch run had read the same)
    from tracker.eval.cli import _run_settings
    from tracker.runtime.backend import auto_backend_name

    auto = _run_settings(parse(add_eval_arguments, [*argv, "--backend", "auto"]), ["tsiamtpn"], None)
    assert auto["backend"] == auto_backend_name() != "auto"
    with caplog.at_level("WARNING", logger="tracker.eval.cli"):
        assert run_eval(parse(add_eval_arguments, [*argv, "--tracker", "mil", "--sequence", "slow"])) == 0
    assert "1 results file(s) of another run (fast.txt)" in caplog.text  # slow.txt is rewritten
    assert "mil" not in json.loads((out / "eval.json").read_text())["settings"].get("preset", "")


def test_weights_are_recorded_by_path_and_sha256(tmp_path: Path) -> None:
    from tracker.eval.cli import _weights_record
    from tracker.model.weights import default_model_path, expected_sha256

    shipped = default_model_path()
    assert shipped is not None
    record = _weights_record(None)
    assert record == {"path": str(shipped), "sha256": expected_sha256(shipped)}
    other = tmp_path / "w.safetensors"
    other.write_bytes(b"abc")
    assert _weights_record(other) == {
        "path": str(other),
        "sha256": "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad",
    }
