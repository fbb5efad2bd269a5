"""Tracker presets: the spec's per-benchmark table, merging, and errors that name the field."""

from __future__ import annotations

from pathlib import Path

import pytest

from tracker.runtime.config import (
    PRESETS,
    TrackerConfig,
    TrackerConfigError,
    load_tracker_config,
    with_overrides,
)

# spec §8.2: benchmark → (U, smoothing, correction)
TABLE = {
    "uav123": (150, False, True),
    "uav123_10fps": (50, True, False),
    "uav20l": (150, True, True),
    "uavdt": (25, True, True),
    "uavtrack112": (150, True, True),
    "uavtrack112l": (150, True, True),
    "dtb70": (25, True, True),
    "got10k": (25, True, False),
    "lasot": (150, True, False),
    "otb100": (150, True, False),
}


@pytest.mark.parametrize("preset", sorted(TABLE))
def test_benchmark_presets_follow_the_spec_table(preset: str) -> None:
    cfg = load_tracker_config(preset)
    interval, smoothing, correction = TABLE[preset]
    assert cfg.name == preset
    assert cfg.update.interval_frames == interval
    assert cfg.smoothing.enabled is smoothing
    assert cfg.correction.enabled is correction
    # The paper's constants are shared by every benchmark preset, and none turns recovery on.
    assert (cfg.smoothing.alpha, cfg.correction.theta_d, cfg.correction.theta_s) == (0.9, 1.5, 2.0)
    assert (cfg.update.conf_th, cfg.hanning_factor, cfg.correction.max_corrections) == (0.75, 0.01, 1)
    assert (cfg.crops.template_factor, cfg.crops.search_factor) == (1.5, 5.0)
    assert cfg.recovery.enabled is False


def test_every_listed_preset_loads() -> None:
    for name in PRESETS:
        assert load_tracker_config(name).name == name


def test_default_file_equals_the_dataclass_defaults() -> None:
    assert load_tracker_config("default") == TrackerConfig()


def test_follow_and_siamtpn_presets() -> None:
    follow = load_tracker_config("follow")
    assert follow.recovery.enabled and follow.correction.enabled
    assert follow.correction.max_corrections is None
    base = load_tracker_config("siamtpn")
    assert not (base.smoothing.enabled or base.correction.enabled or base.update.enabled)


def test_file_with_relative_base_and_overrides(tmp_path: Path) -> None:
    (tmp_path / "parent.yaml").write_text("base: follow\nupdate: {interval_frames: 7}\n")
    (tmp_path / "child.yaml").write_text("base: parent.yaml\nrecovery: {widen_factors: [6, 9.5]}\n")
    cfg = load_tracker_config(tmp_path / "child.yaml")
    assert cfg.name == "child"
    assert cfg.update.interval_frames == 7
    assert cfg.recovery.enabled  # inherited from follow
    assert cfg.recovery.widen_factors == (6.0, 9.5)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("update: {intervall_frames: 3}", "intervall_frames"),
        ("smoothing: {alpha: 1.5}", "smoothing.alpha"),
        ("smoothing: {enabled: 1}", "smoothing.enabled"),
        ("update: {interval_frames: 2.5}", "update.interval_frames"),
        ("update: {interval_frames: 0}", "update.interval_frames"),
        ("hanning_factor: .nan", "hanning_factor"),
        ("recovery: {widen_factors: [4.0]}", "recovery.widen_factors"),
        ("correction: {theta_s: 0.5}", "correction.theta_s"),
        ("crops: 3", "crops"),
        ("network: {search_size: 256}", "network"),
        ("network: {template_size: 40, search_size: 256}", "network.template_size"),
        ("network: {template_size: 64, search_size: 250}", "network.search_size"),
        # 500 px reported every small target as a ≥ 500 px box, still 'tracking'
        ("crops: {clip_margin_px: 500}", "crops.clip_margin_px must be in \\[0, 64\\]"),
        ("crops: {clip_margin_px: -1}", "crops.clip_margin_px"),
    ],
)
def test_bad_values_name_the_field(tmp_path: Path, text: str, field: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(f"base: default\n{text}\n")
    with pytest.raises(TrackerConfigError, match=field.replace(".", r"\.")):
        load_tracker_config(path)


def test_unknown_preset_and_circular_base(tmp_path: Path) -> None:
    with pytest.raises(TrackerConfigError, match="unknown tracker preset"):
        load_tracker_config("uav999")
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(TrackerConfigError, match="circular"):
        load_tracker_config(tmp_path / "a.yaml")


def test_with_overrides_validates() -> None:
    cfg = with_overrides(TrackerConfig(), {"update": {"enabled": False}})
    assert cfg.update.enabled is False and cfg.update.interval_frames == 150
    with pytest.raises(TrackerConfigError):
        with_overrides(cfg, {"health": {"uncertain_conf_th": -0.1}})
