"""The paired comparison of two evaluation reports (tsiamtpn compare)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tracker.cli import main
from tracker.eval.compare import paired_difference, read_sequence_scores


def _scores(values: dict[str, float]) -> dict[str, dict[str, float]]:
    return {n: {"success_auc": v, "precision_20": v + 10, "norm_precision": v + 5} for n, v in values.items()}


def _report(path, trackers: dict[str, dict[str, float]], **fields):
    results = {t: {"overall": {}, "sequences": _scores(v)} for t, v in trackers.items()}
    path.write_text(json.dumps({"results": results, **fields}))
    return path


def test_a_constant_lead_has_a_point_interval():
    b = _scores({"x": 40.0, "y": 60.0, "z": 10.0})
    a = _scores({"x": 45.0, "y": 65.0, "z": 15.0})
    d = paired_difference(a, b)
    assert d.difference == pytest.approx(5.0) and (d.low, d.high) == pytest.approx((5.0, 5.0))
    assert (d.mean_a, d.mean_b, d.wins, d.losses) == (pytest.approx(125 / 3), pytest.approx(110 / 3), 3, 0)


def test_one_big_win_among_losses_gives_an_interval_across_zero():
    b = _scores({f"s{i}": 50.0 for i in range(8)})
    a = _scores({**{f"s{i}": 48.0 for i in range(7)}, "s7": 80.0})
    d = paired_difference(a, b, resamples=4000)
    assert d.difference == pytest.approx((30 - 14) / 8)
    assert d.low < 0 < d.high and (d.wins, d.losses) == (1, 7)


def test_segments_of_one_sequence_are_resampled_together():
    # Two sequences, the first with 3 TRE segments all +10, the second with one at −10: the pooled
    # mean is +5, and a resample holds either sequence with all its segments.
    b = _scores({"p@1": 0.0, "p@10": 0.0, "p@20": 0.0, "q@1": 0.0})
    a = _scores({"p@1": 10.0, "p@10": 10.0, "p@20": 10.0, "q@1": -10.0})
    d = paired_difference(a, b, resamples=2000)
    assert d.difference == pytest.approx(5.0)
    assert d.per_sequence == {"p": pytest.approx(10.0), "q": pytest.approx(-10.0)}
    # Resampling the 4 segments one by one would reach −10 only when all 4 picks are q's (1/256).
    assert d.low == pytest.approx(-10.0) and d.high == pytest.approx(10.0)


def test_runs_on_other_sequences_or_bad_values_are_refused():
    a = _scores({"x": 1.0, "y": 2.0})
    with pytest.raises(ValueError, match="different sequences"):
        paired_difference(a, _scores({"x": 1.0}))
    with pytest.raises(ValueError, match="not finite"):
        paired_difference(a, _scores({"x": 1.0, "y": float("nan")}))
    with pytest.raises(ValueError, match="metric"):
        paired_difference(a, a, metric="fps")


def test_reports_with_several_trackers_need_a_name(tmp_path):
    path = _report(tmp_path / "r.json", {"t1": {"x": 1.0}, "t2": {"x": 2.0}})
    with pytest.raises(ValueError, match="several trackers"):
        read_sequence_scores(path)
    assert read_sequence_scores(path, "t2")["x"]["success_auc"] == 2.0
    with pytest.raises(ValueError, match="no tracker"):
        read_sequence_scores(path, "t3")
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not a tsiamtpn eval"):
        read_sequence_scores(tmp_path / "bad.json")


def test_cli_prints_the_difference_and_its_interval(tmp_path, capsys):
    values = {f"s{i}": float(v) for i, v in enumerate(np.linspace(20, 80, 6))}
    path = _report(tmp_path / "both.json", {"new": {k: v + 3 for k, v in values.items()}, "old": values})
    assert main(["compare", f"{path}:new", f"{path}:old", "--metric", "success_auc"]) == 0
    out = capsys.readouterr().out
    assert "success_auc: A 53.0 − B 50.0 = +3.0 (95% interval +3.0 … +3.0" in out
    assert "A ahead on 6, behind on 0" in out
    assert main(["compare", str(path), f"{path}:old"]) == 2  # several trackers and none named


def test_cli_refuses_runs_scored_under_other_absent_frame_rules(tmp_path, capsys):
    values = {"s0": 40.0, "s1": 60.0}
    old = _report(tmp_path / "old.json", {"t": values})  # written before the rule was recorded
    pysot = _report(tmp_path / "pysot.json", {"t": values}, absent_frames="pysot")
    assert main(["compare", str(pysot), str(old)]) == 2
    assert "absent-target frames differently (exclude and pysot)" in capsys.readouterr().err
    excl = _report(tmp_path / "excl.json", {"t": values}, absent_frames="exclude")
    assert main(["compare", str(excl), str(old)]) == 0


def test_cli_refuses_runs_on_other_data_of_the_same_names(tmp_path, capsys):
    # UAV123 and UAV123@10fps share their sequence names; a difference between them is no result
    values = {"bike1": 40.0, "boat1": 60.0}
    full = _report(tmp_path / "full.json", {"t": values}, format="uav123", tre_segments=1)
    tenfps = _report(tmp_path / "10fps.json", {"t": values}, format="uav123_10fps", tre_segments=1)
    assert main(["compare", str(full), str(tenfps)]) == 2
    assert "different dataset layouts (uav123 and uav123_10fps)" in capsys.readouterr().err
    tre = _report(tmp_path / "tre.json", {"t": values}, format="uav123", tre_segments=3)
    assert main(["compare", str(full), str(tre)]) == 2
    assert "different TRE splits (1 and 3)" in capsys.readouterr().err
    counted = {"t": {"overall": {}, "sequences": _scores(values)}}
    counted["t"]["sequences"]["bike1"]["frames"] = 3085
    other = json.loads(json.dumps(counted))
    other["t"]["sequences"]["bike1"]["frames"] = 1029
    (tmp_path / "a.json").write_text(json.dumps({"results": counted, "format": "clips"}))
    (tmp_path / "b.json").write_text(json.dumps({"results": other, "format": "clips"}))
    assert main(["compare", str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 2
    assert "sequence bike1 has 3085 frames in one run and 1029 in the other" in capsys.readouterr().err
    assert main(["compare", str(tmp_path / "a.json"), str(tmp_path / "a.json")]) == 0
    older = _report(tmp_path / "older.json", {"t": values}, format="uav123")  # no tre_segments yet
    assert main(["compare", str(full), str(older)]) == 0
