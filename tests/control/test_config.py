"""Control configuration: defaults file in sync, validation errors name the field and the range."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import pytest
import yaml

from control import ControlConfig, ControlConfigError, FollowController
from control.camera import CameraModel
from control.config import defaults_yaml

CONFIG_FILE = Path(__file__).resolve().parents[2] / "configs" / "control.yaml"


def test_defaults_file_matches_dataclasses():
    text = CONFIG_FILE.read_text()
    assert text == defaults_yaml(), "regenerate with: python -m control > configs/control.yaml"
    assert ControlConfig.from_dict(yaml.safe_load(text)["control"]) == ControlConfig()


def test_every_option_is_documented():
    cfg = ControlConfig()
    for section in dataclasses.fields(cfg):
        for f in dataclasses.fields(getattr(cfg, section.name)):
            assert f.metadata.get("doc"), f"{section.name}.{f.name} has no doc"


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (
            {"follow": {"follow_distance_m": -1}},
            "control.follow.follow_distance_m: -1.0 is outside the allowed range",
        ),
        ({"follow": {"speed": 3}}, "control.follow.speed: unknown option"),
        ({"filter": {"gate_sigma": "wide"}}, "control.filter.gate_sigma: expected a number"),
        ({"filter": {"gate_sigma": float("nan")}}, "control.filter.gate_sigma: expected a finite number"),
        ({"filter": {"gate_sigma": 10**400}}, "control.filter.gate_sigma: expected a finite number"),
        (
            {"supervisor": {"reacquire_frames": 2.5}},
            "control.supervisor.reacquire_frames: expected an integer",
        ),
        ({"supervisor": {"give_up_needs_confirm": "yes"}}, "expected true or false"),
        ({"range": {"prefer_on_disagreement": "coin"}}, "is not one of: filter, ground, size"),
        ({"range": {"targets": {"bike": {"axis": "diagonal"}}}}, "control.range.targets.bike.axis"),
        ({"camera": {"dist_coeffs": [0.1, 0.2]}}, "control.camera.dist_coeffs: expected 0, 4, 5, 8"),
        # barrel distortion too strong for the corners: they undistort to rays 216 px off
        (
            {"camera": {"fx_px": 500.0, "dist_coeffs": [-0.1, 0.0, 0.0, 0.0, 0.0]}},
            "control.camera.dist_coeffs: the distortion model does not invert over the image",
        ),
        ({"follow": {"min_height_m": 9.0, "follow_height_m": 8.0}}, "control.follow.min_height_m"),
        ({"supervisor": {"coast_time_s": 5.0, "give_up_time_s": 2.0}}, "give_up_time_s"),
        ({"range": {"default_class": "whale"}}, "control.range.default_class"),
        # stayed TRACKING, flying on prediction at full strength, until the loss timeout
        ({"supervisor": {"loss_timeout_s": 5.0, "coast_time_s": 1.5}}, "control.supervisor.loss_timeout_s"),
        (
            {"supervisor": {"coast_time_s": 0.0}},
            "control.supervisor.coast_time_s: 0.0 is outside the allowed range",
        ),
        ({"supervisor": {"loss_timeout_s": 0.02}}, "control.supervisor.loss_timeout_s: 0.02 is outside"),
        # every tick restarted the limits: zero commands while TRACKING, no reason given
        ({"follow": {"max_tick_s": 0.04}}, "control.follow.max_tick_s: 0.04 is outside the allowed range"),
        (
            {"follow": {"range_brake_accel_m_s2": 5.0, "max_horizontal_accel_m_s2": 4.0}},
            "control.follow.range_brake_accel_m_s2: must be at most",
        ),
        ({"camera": 3}, "control.camera: expected a mapping"),
        # range fusion divides by these
        ({"range": {"box_sigma_px": 0}}, "control.range.box_sigma_px: must be greater than 0"),
        ({"range": {"height_sigma_m": 0.0}}, "control.range.height_sigma_m: must be greater than 0"),
        ({"range": {"ground_rel_sigma": 0.0}}, "control.range.ground_rel_sigma: must be greater than 0"),
        (
            {"range": {"targets": {"person": {"size_rel_sigma": 0.0}}}},
            "control.range.targets.person.size_rel_sigma: must be greater than 0",
        ),
        (
            {"attitude": {"history_s": 0.1}, "camera": {"capture_latency_s": 0.25}},
            "control.attitude.history_s: 0.1 s is shorter than camera.capture_latency_s",
        ),
        ("follow", "control: expected a mapping, got str"),
        ([("follow", {})], "control: expected a mapping, got list"),
    ],
)
def test_validation_errors_name_the_field(raw, message):
    with pytest.raises(ControlConfigError, match=message.replace("(", r"\(").replace("[", r"\[")):
        ControlConfig.from_dict(raw)


def test_camera_section_must_be_a_mapping():
    with pytest.raises(ControlConfigError, match="camera: expected a mapping, got list"):
        ControlConfig.from_dict({}, camera=["width_px"])  # type: ignore[arg-type]


def test_camera_section_gives_defaults_and_control_camera_overrides():
    daemon_camera = {
        "source": "sim",
        "width_px": 640,
        "height_px": 480,
        "hfov_deg": 70.0,
        "mount_pitch_deg": -20.0,
    }
    cfg = ControlConfig.from_dict({"camera": {"mount_pitch_deg": -40.0}}, camera=daemon_camera)
    assert (cfg.camera.width_px, cfg.camera.hfov_deg, cfg.camera.mount_pitch_deg) == (640, 70.0, -40.0)
    cam = CameraModel(cfg.camera)
    assert cam.K[0, 2] == 320.0 and cam.fx_px == pytest.approx(320.0 / 0.7002075382, rel=1e-6)
    FollowController(cfg)  # builds


def test_extra_target_classes_extend_the_built_in_ones():
    cfg = ControlConfig.from_dict({"range": {"targets": {"bike": {"size_m": 1.6}}, "default_class": "bike"}})
    assert set(cfg.range.targets) == {"person", "car", "bike"}
    assert cfg.range.targets["bike"].size_m == 1.6


def test_changing_one_field_of_a_built_in_class_keeps_its_others():
    """``car: {size_m: 2.0}`` had built the car from the person's defaults (a 2 m height, 0.4 m
    deep), and ``car: null`` made it a 1.7 m person: the car's size-based range was wrong."""
    builtin = ControlConfig().range.targets["car"]
    cfg = ControlConfig.from_dict({"range": {"targets": {"car": {"size_m": 2.0}}}})
    assert cfg.range.targets["car"] == dataclasses.replace(builtin, size_m=2.0)
    assert ControlConfig.from_dict({"range": {"targets": {"car": None}}}).range.targets["car"] == builtin


def test_a_real_lens_calibration_is_accepted():
    """A typical wide-angle calibration (the bearing tests' intrinsics) inverts over the image."""
    intrinsics = {"fx_px": 700.0, "fy_px": 705.0, "cx_px": 652.0, "cy_px": 351.0}
    coeffs = [-0.28, 0.09, 0.0012, -0.0008, -0.012]
    cfg = ControlConfig.from_dict({"camera": {**intrinsics, "dist_coeffs": coeffs}})
    assert cfg.camera.dist_coeffs[0] == -0.28


def test_a_follow_position_outside_a_fixed_cameras_view_is_warned_about(caplog):
    """20 m above a target 5 m away is 76° down; the default camera (35° down, 59° vertical field)
    sees 6°–64° down: the vehicle closed in, lost the target out of the bottom edge and gave up,
    from a config that loaded without a word. A warning, since a gimbal may tilt the camera."""
    with caplog.at_level(logging.WARNING, logger="control.config"):
        ControlConfig.from_dict({})
        assert "outside a fixed camera's view" not in caplog.text
        ControlConfig.from_dict({"follow": {"follow_height_m": 20.0, "follow_distance_m": 5.0}})
    assert "76° below the horizon" in caplog.text


@pytest.mark.parametrize(
    ("key", "value"),
    [("follow_angle_gain_per_s", 10.0), ("follow_angle_min_speed_m_s", 0.0)],
)
def test_follow_angle_settings_that_fly_round_a_standing_person_are_refused(key: str, value: float) -> None:
    with pytest.raises(ControlConfigError, match=f"follow.{key}"):
        ControlConfig.from_dict({"follow": {"follow_angle_deg": 90.0, key: value}})
