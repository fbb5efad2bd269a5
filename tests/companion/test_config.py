"""Config loading and validation: errors name the field and the allowed values."""

from __future__ import annotations

import pytest

from companion.config import ConfigError, config_from_dict, describe_options, load_config


def test_default_config_loads_and_runs_the_simulator() -> None:
    cfg = load_config()
    assert cfg.camera.source == "sim"
    assert cfg.mavlink.url == "sim"
    assert cfg.mavlink.compid == 191 and cfg.mavlink.camera_compid == 100
    assert cfg.mavlink.setpoint_rate_hz == 20.0


def test_every_option_is_documented() -> None:
    rows = describe_options()
    assert len(rows) > 40
    assert all(doc.strip() for _, _, doc in rows)


@pytest.mark.parametrize(
    ("raw", "fragment"),
    [
        (
            {"mavlink": {"backend": "dronekit"}},
            "mavlink.backend: 'dronekit' is not one of: pymavlink, mavsdk",
        ),
        ({"tracker": {"kind": "csrt"}}, "tracker.kind: 'csrt' is not one of: tsiamtpn, oracle"),
        ({"camera": {"fps": 0}}, "camera.fps: 0.0 is outside the allowed range [0.1, 240.0]"),
        ({"camera": {"fps": "fast"}}, "camera.fps: expected a number"),
        ({"camera": {"fsp": 30}}, "camera.fsp: unknown option"),
        ({"camara": {}}, "camara: unknown section"),
        ({"mavlink": {"camera": "yes"}}, "mavlink.camera: expected true or false"),
        ({"mavlink": {"setpoint_rate_hz": float("nan")}}, "expected a finite number"),
        ({"camera": {"reconnect_initial_s": 5.0, "reconnect_max_s": 1.0}}, "camera.reconnect_max_s"),
        (
            {"mavlink": {"heartbeat_timeout_s": 0.6}},
            "[1.5, 30.0] (autopilots send HEARTBEAT at 1 Hz: a shorter timeout declares a healthy link lost)",
        ),
        (
            {"camera": {"fps": 2.0}},  # the default 0.3 s setpoint timeout is shorter than a frame
            "mavlink.setpoint_timeout_s: 0.3 s must be longer than the frame period 1/camera.fps = 0.500 s",
        ),
    ],
)
def test_bad_values_name_the_field(raw: dict, fragment: str) -> None:
    with pytest.raises(ConfigError) as exc:
        config_from_dict(raw)
    assert fragment in str(exc.value)


def test_timeouts_that_fit_the_heartbeat_and_frame_rates_are_accepted() -> None:
    cfg = config_from_dict({"mavlink": {"heartbeat_timeout_s": 1.5}, "camera": {"fps": 5.0}})
    assert cfg.mavlink.heartbeat_timeout_s == 1.5 and cfg.mavlink.setpoint_timeout_s == 0.3


def test_overrides_parse_yaml_values_and_reject_bad_keys(tmp_path) -> None:
    cfg = load_config(None, ["camera.source=0", "mavlink.request_mode=false", "daemon.duration_s=12"])
    assert cfg.camera.source == "0"  # an integer becomes a camera index string
    assert cfg.mavlink.request_mode is False
    assert cfg.daemon.duration_s == 12.0
    with pytest.raises(ConfigError, match="expected section.option=value"):
        load_config(None, ["camera=0"])
    nested = load_config(
        None, ["control.supervisor.min_confidence=0.2", "control.follow.follow_distance_m=12"]
    )
    assert nested.control["supervisor"]["min_confidence"] == 0.2
    assert nested.control["follow"] == {"follow_distance_m": 12, "follow_height_m": 8.0}  # siblings kept
    assert "supervisor" not in load_config(None, []).control  # the shipped mapping is not changed
    with pytest.raises(ConfigError, match="camera.source is not a section"):
        load_config(None, ["camera.source.x=1"])
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)


def test_control_section_is_validated_by_control(tmp_path) -> None:
    from companion.app import control_config

    cfg = load_config(None, ["control.follow={follow_distance_m: 7.5}"])
    assert control_config(cfg, 640, 360).follow.follow_distance_m == 7.5
    cfg = load_config(None, ["control.follow={follow_distanse_m: 7.5}"])
    with pytest.raises(ValueError, match="follow_distanse_m"):
        control_config(cfg, 640, 360)
