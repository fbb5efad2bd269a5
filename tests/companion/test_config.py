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
        # float() of it raised OverflowError: a traceback and exit 1, a service restart loop
        ({"daemon": {"duration_s": 10**400}}, "expected a finite number, got a 401-digit integer"),
        # an empty source read the working folder as the camera (exit 1 after the vehicle link)
        ({"camera": {"source": " "}}, "camera.source: must not be empty"),
        # found when the link was made: that start had pruned an old flight's logs first
        (
            {"mavlink": {"backend": "mavsdk"}, "security": {"signing_key_file": "/etc/key"}},
            "signing needs mavlink.backend pymavlink",
        ),
        ({"camera": {"reconnect_initial_s": 5.0, "reconnect_max_s": 1.0}}, "camera.reconnect_max_s"),
        (
            {"mavlink": {"heartbeat_timeout_s": 0.6}},
            "[1.5, 30.0] (autopilots send HEARTBEAT at 1 Hz: a shorter timeout declares a healthy link lost)",
        ),
        # found only once the vehicle link was up, and as exit 1 (systemd restarted it in vain)
        (
            {"mavlink": {"operator_url": "udpin:127.0.0.1"}},
            "mavlink.operator_url: 'udpin:127.0.0.1' must be udpin:HOST:PORT with a port in 1..65535",
        ),
        (
            {"mavlink": {"url": "udpout:host:99999"}},
            "mavlink.url: 'udpout:host:99999' must be udpout:HOST:PORT",
        ),
        # the operator endpoint is pymavlink's whatever the backend: this failed at start, exit 1
        (
            {"mavlink": {"backend": "mavsdk", "operator_url": "udpin://127.0.0.1:14590"}},
            "mavlink.operator_url: 'udpin://127.0.0.1:14590' is MAVSDK's style",
        ),
        (
            {"mavlink": {"url": "udpin:0.0.0.0:14590", "operator_url": "udpin:127.0.0.1:14590"}},
            "listens on the port of mavlink.operator_url",
        ),
        (
            {"mavlink": {"backend": "mavsdk", "url": "udpin://127.0.0.1:14590"}},
            "listens on the port of mavlink.operator_url",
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


@pytest.mark.parametrize(
    ("mavlink", "fragment"),
    [
        ({"compid": 1}, "mavlink.compid: 1 is the autopilot's component"),
        ({"compid": 100}, "mavlink.compid: 100 equals mavlink.camera_compid"),
        ({"compid": 102, "camera_compid": 102}, "mavlink.compid: 102 equals mavlink.camera_compid"),
    ],
)
def test_component_ids_that_collide_are_refused(mavlink: dict, fragment: str) -> None:
    with pytest.raises(ConfigError) as exc:
        config_from_dict({"mavlink": mavlink})
    assert fragment in str(exc.value)


def test_distinct_component_ids_are_accepted() -> None:
    cfg = config_from_dict({"mavlink": {"compid": 101, "camera_compid": 100}})
    assert (cfg.mavlink.compid, cfg.mavlink.camera_compid) == (101, 100)
    # no camera component: its id is unused, so the link may take it
    assert config_from_dict({"mavlink": {"compid": 100, "camera": False}}).mavlink.compid == 100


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


def test_a_repeated_section_is_an_error_not_a_silent_replacement(tmp_path) -> None:
    """PyYAML keeps the last copy of a key: a second ``security:`` section turned signing off and a
    second ``mavlink:`` dropped the speed clamp, without a word."""
    from tracker.runtime.config import TrackerConfigError, load_tracker_config

    twice = tmp_path / "vehicle.yaml"
    twice.write_text(
        "security: {signing_key_file: /etc/key.bin}\n"
        "mavlink: {url: /dev/ttyAMA0}\n"
        "security: {gcs_sysids: [255]}\n"
    )
    with pytest.raises(ConfigError, match=r"(?s)key 'security' repeated.*line 3"):
        load_config(twice)
    nested = tmp_path / "nested.yaml"
    nested.write_text("mavlink:\n  max_horizontal_m_s: 3.0\n  max_horizontal_m_s: 12.0\n")
    with pytest.raises(ConfigError, match="max_horizontal_m_s' repeated"):
        load_config(nested)
    preset = tmp_path / "preset.yaml"
    preset.write_text("window_weight: 0.5\nwindow_weight: 0.1\n")
    with pytest.raises(TrackerConfigError, match="repeated"):
        load_tracker_config(str(preset))


def test_an_override_into_a_section_left_empty_works(tmp_path) -> None:
    """``output:`` with every option commented out reads as null: the service unit's
    ``output.dir=`` override failed ("output is not a section", exit 2, never restarted)."""
    empty = tmp_path / "vehicle.yaml"
    empty.write_text("output:\n  # dir: /var/lib/tsiamtpn-follow\ndaemon:\n")
    cfg = load_config(empty, ["output.dir=/tmp/runs", "daemon.duration_s=5"])
    assert cfg.output.dir == "/tmp/runs" and cfg.daemon.duration_s == 5.0


def test_a_leading_tilde_in_a_path_option_is_the_home_folder(tmp_path, monkeypatch) -> None:
    """``output.dir: ~/runs`` made a folder named ``~`` in the service's working folder, and
    ``signing_key_file: ~/key.bin`` was "does not exist"."""
    monkeypatch.setenv("HOME", str(tmp_path))
    cfg = load_config(
        None,
        [
            "output.dir=~/runs",
            "camera.source=~/clip.mp4",
            "tracker.weights=~/w.safetensors",
            "tracker.preset=~/p.yaml",
            "security.signing_key_file=~/key.bin",
            "mavlink.video_uri=rtsp://h/~x",
        ],
    )
    assert cfg.output.dir == str(tmp_path / "runs") and cfg.camera.source == str(tmp_path / "clip.mp4")
    assert cfg.tracker.weights == str(tmp_path / "w.safetensors")
    assert cfg.tracker.preset == str(tmp_path / "p.yaml")
    assert cfg.security.signing_key_file == str(tmp_path / "key.bin")
    assert cfg.mavlink.video_uri == "rtsp://h/~x"  # not a path: as written
    assert load_config(None, ["camera.source=0"]).camera.source == "0"


def test_control_section_is_validated_by_control(tmp_path) -> None:
    from companion.app import control_config

    cfg = load_config(None, ["control.follow={follow_distance_m: 7.5}"])
    assert control_config(cfg, 640, 360).follow.follow_distance_m == 7.5
    with pytest.raises(ConfigError, match="follow_distanse_m"):  # found as the config is read
        load_config(None, ["control.follow={follow_distanse_m: 7.5}"])


# -- `companion options` lists control.* too ---------------------------------------------------------
def test_options_list_every_control_key_grouped(capsys) -> None:
    import dataclasses

    from companion.cli import main
    from control.config import ControlConfig

    names = {name for name, _, _ in describe_options()}
    defaults = ControlConfig()
    for sec in dataclasses.fields(defaults):
        for f in dataclasses.fields(getattr(defaults, sec.name)):
            assert f"control.{sec.name}.{f.name}" in names
    rows = {name: (default, doc) for name, default, doc in describe_options()}
    assert rows["control.follow.follow_distance_m"][0] == defaults.follow.follow_distance_m
    assert "default: camera.hfov_deg" in rows["control.camera.hfov_deg"][1]
    assert "person" in rows["control.range.targets"][0]
    assert main(["options"]) == 0
    out = capsys.readouterr().out
    assert (
        "\n[control.supervisor]\ncontrol.supervisor." in out and "control.supervisor.coast_time_s = " in out
    )
    assert "[mavlink]\n" in out and "[security]\n" in out


# -- camera.source and mavlink.url: both 'sim' or neither ---------------------------------------------
def test_builtin_defaults_match_the_shipped_config() -> None:
    from companion.config import uses_simulator

    builtin = config_from_dict({})
    shipped = load_config()
    assert (builtin.camera.source, builtin.mavlink.url) == (shipped.camera.source, shipped.mavlink.url)
    assert uses_simulator(builtin) and uses_simulator(shipped)
    real = config_from_dict({"camera": {"source": "/dev/video0"}, "mavlink": {"url": "/dev/ttyAMA0"}})
    assert not uses_simulator(real)


@pytest.mark.parametrize(
    "raw",
    [
        {"mavlink": {"url": "udpin:0.0.0.0:14550"}},  # only the vehicle set: camera.source stays 'sim'
        {"camera": {"source": "/dev/video0"}},  # only the camera set: mavlink.url stays 'sim'
    ],
)
def test_exactly_one_of_camera_and_vehicle_sim_is_refused(raw: dict, tmp_path, capsys) -> None:
    from companion.cli import main
    from companion.config import uses_simulator

    with pytest.raises(ConfigError, match="camera.source and mavlink.url: both 'sim'"):
        uses_simulator(config_from_dict(raw))
    # a hand-written config (not the shipped one): before, this ran the simulator for 1 s, exit 0
    path = tmp_path / "vehicle.yaml"
    section, values = next(iter(raw.items()))
    key, value = next(iter(values.items()))
    path.write_text(f"{section}:\n  {key}: '{value}'\ndaemon:\n  duration_s: 1\n")
    assert main(["run", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("config error: camera.source and mavlink.url") and "'sim'" in err


# -- control and tracker config errors: one line, exit code 2 ---------------------------------------
BAD_PARTS = [
    ("control.follow.follow_distanse_m=3", "control.follow.follow_distanse_m: unknown option"),
    ("control.supervisor.coast_time_s=-1", "control.supervisor.coast_time_s"),
    ("tracker.preset=no-such-preset", "unknown tracker preset or file 'no-such-preset'"),
]


@pytest.mark.parametrize(("override", "fragment"), BAD_PARTS)
def test_run_reports_bad_control_and_tracker_values_as_config_errors(override, fragment, capsys) -> None:
    from companion.cli import main

    for config in (["camera.source=0", "mavlink.url=udpin:127.0.0.1:9"], []):  # vehicle, simulator
        assert main(["run", *config, override]) == 2
        err = capsys.readouterr().err
        assert err.startswith("config error: ") and fragment in err and "Traceback" not in err


@pytest.mark.parametrize(("override", "fragment"), BAD_PARTS[:1] + BAD_PARTS[2:])
def test_demo_and_benchmark_report_bad_control_and_tracker_values(
    override, fragment, tmp_path, capsys
) -> None:
    from companion.cli import main

    tracker = "tsiamtpn" if override.startswith("tracker.") else "oracle"  # the preset needs the network
    demo = [
        "demo",
        "--stepped",
        "--no-video",
        "--duration",
        "1",
        "--tracker",
        tracker,
        "--out",
        str(tmp_path),
    ]
    for command in (demo, ["benchmark", "--frames", "5", "--tracker", tracker]):
        assert main([*command, override]) == 2
        err = capsys.readouterr().err
        assert err.startswith("config error: ") and fragment in err


def test_operator_commands_report_config_errors_with_exit_code_2(tmp_path, capsys) -> None:
    from companion.cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("mavlink:\n  sysid: 0\n")
    with pytest.raises(SystemExit) as exit_info:
        main(["status", "--config", str(bad), "--timeout", "1"])
    assert exit_info.value.code == 2
    assert "config error: mavlink.sysid" in capsys.readouterr().err


@pytest.mark.parametrize(
    "url",
    [
        "sim",
        "",
        "udpin:0.0.0.0:14550",
        "udpin::14550",
        "udpout:10.0.0.2:14550",
        "tcp:127.0.0.1:5760",
        "/dev/ttyAMA0",
    ],
)
def test_valid_link_urls_are_accepted(url: str) -> None:
    cfg = config_from_dict({"mavlink": {"operator_url": url}})
    assert cfg.mavlink.operator_url == url


@pytest.mark.parametrize(
    ("given", "client"),
    [
        ("udpin:0.0.0.0:14590", "udpout:127.0.0.1:14590"),  # the daemon's side: the client sends there
        ("udpin::14590", "udpout:127.0.0.1:14590"),
        ("127.0.0.1:14590", "udpout:127.0.0.1:14590"),
        ("udpout:10.0.0.2:14590", "udpout:10.0.0.2:14590"),
        ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760"),
        ("udpbcast:255.255.255.255:14550", "udpbcast:255.255.255.255:14550"),
        ("COM3:57600", "COM3:57600"),
        ("/dev/ttyUSB0:921600", "/dev/ttyUSB0:921600"),
    ],
)
def test_the_client_talks_to_the_daemons_endpoint(given: str, client: str) -> None:
    from companion.client import client_url

    assert client_url(given) == client


def test_a_vehicle_and_an_operator_port_on_different_addresses_do_not_clash() -> None:
    cfg = config_from_dict(
        {"mavlink": {"url": "udpin:127.0.0.1:14590", "operator_url": "udpin:10.0.0.2:14590"}}
    )
    assert cfg.mavlink.url == "udpin:127.0.0.1:14590"


@pytest.mark.parametrize(
    ("overrides", "fragment"),
    [
        (
            ["camera.fps=5", "control.follow.max_tick_s=0.1"],
            "control.follow.max_tick_s: 0.1 s must be longer",
        ),
        (["camera.fps=2", "mavlink.setpoint_timeout_s=1.0"], "daemon.frame_timeout_s: 0.5 s must be longer"),
        (
            [
                "camera.fps=2",
                "mavlink.setpoint_timeout_s=1.0",
                "daemon.frame_timeout_s=1.0",
                "control.follow.max_tick_s=1.0",
            ],
            "control.supervisor.loss_timeout_s: 0.3 s must be longer",
        ),
    ],
)
def test_timeouts_a_frame_gap_would_reach_are_refused(overrides: list[str], fragment: str) -> None:
    """At 5 fps with max_tick_s 0.1 every frame restarted the limits (487 of 491 setpoints zero); at
    1 fps the camera was "silent" between frames and the follow flapped to holding."""
    with pytest.raises(ConfigError, match=fragment.replace(".", r"\.")):
        load_config(None, overrides)


def test_control_camera_angles_that_differ_from_the_camera_sections_are_refused(tmp_path) -> None:
    """configs/control.yaml merged into a config set -35° over camera's -20° for the bearings
    while the ground station was told -20°."""
    with pytest.raises(ConfigError, match=r"control\.camera\.mount_pitch_deg: -35.0 differs from camera"):
        config_from_dict(
            {"camera": {"mount_pitch_deg": -20.0}, "control": {"camera": {"mount_pitch_deg": -35.0}}}
        )
    same = config_from_dict({"camera": {"hfov_deg": 60}, "control": {"camera": {"hfov_deg": 60.0}}})
    assert same.camera.hfov_deg == 60.0


def test_odd_keys_and_documents_are_config_errors(tmp_path) -> None:
    """A number or null beside a name as a key gave a TypeError traceback (exit 1); a file of a
    list with an override an AttributeError."""
    odd = tmp_path / "odd.yaml"
    odd.write_text("camera: {1: x, fooo: y}\n")
    with pytest.raises(ConfigError, match=r"camera\.1: unknown option"):
        load_config(odd)
    listed = tmp_path / "list.yaml"
    listed.write_text("- a\n")
    with pytest.raises(ConfigError, match="expected a mapping of sections, got list"):
        load_config(listed, ["camera.fps=30"])


def test_numbers_read_as_yaml_1_2_and_strings_stay_strings(tmp_path) -> None:
    """PyYAML's YAML 1.1: `010` was 8 (octal), `1e3` a string, `1:30` 90, `2024_05` 202405 (then
    made the folder name "202405"); and a zero vertical clamp was taken."""
    cfg = load_config(None, ["mavlink.sysid=010", "camera.fps=1.5e1", "output.dir=2024_05"])
    assert (cfg.mavlink.sysid, cfg.camera.fps, cfg.output.dir) == (10, 15.0, "2024_05")
    with pytest.raises(ConfigError, match="daemon.duration_s: expected a number, got '1:30'"):
        load_config(None, ["daemon.duration_s=1:30"])
    with pytest.raises(ConfigError, match="output.dir: expected a string, got 2024"):
        load_config(None, ["output.dir=2024"])
    with pytest.raises(ConfigError, match="mavlink.max_vertical_m_s"):
        load_config(None, ["mavlink.max_vertical_m_s=0"])


def test_the_view_checks_at_load_use_the_configured_camera(caplog) -> None:
    """The frame-period check built the control section with the default camera (90°, -35°) and
    warned of a follow position "outside a fixed camera's view" for a camera pitched -75°."""
    with caplog.at_level("WARNING"):
        load_config(
            None,
            [
                "camera.mount_pitch_deg=-75",
                "control.follow.follow_height_m=20",
                "control.follow.follow_distance_m=5",
            ],
        )
    assert "view" not in caplog.text, caplog.text
