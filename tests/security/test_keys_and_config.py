"""Signing key files (mode 0600, exact size, no symlinks) and the ``security:`` config section: every
error names the field and what it accepts; a failed load applies nothing."""

from __future__ import annotations

import os

import pytest

from companion.config import ConfigError, apply_overrides, config_from_dict, load_config
from companion.security import (
    SecurityConfig,
    SecurityError,
    load_signing_key,
    security_config_from_dict,
    signing_from_config,
    write_signing_key,
)

KEY = bytes(range(1, 33))


def test_hex_key_written_0600_loads(tmp_path) -> None:
    path = tmp_path / "key"
    write_signing_key(path, KEY)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert load_signing_key(path) == KEY


def test_raw_32_byte_key_loads(tmp_path) -> None:
    path = tmp_path / "key.bin"
    path.write_bytes(KEY)
    path.chmod(0o600)
    assert load_signing_key(path) == KEY


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o666])
def test_key_readable_by_others_is_refused(tmp_path, mode) -> None:
    path = tmp_path / "key"
    write_signing_key(path, KEY)
    path.chmod(mode)
    with pytest.raises(
        SecurityError, match=rf"security.signing_key_file: .* mode {mode:04o}; it must be 0600"
    ):
        load_signing_key(path)


def test_key_through_a_symlink_is_refused(tmp_path) -> None:
    real = tmp_path / "real"
    write_signing_key(real, KEY)
    link = tmp_path / "link"
    link.symlink_to(real)
    with pytest.raises(SecurityError, match="symlinks are refused"):
        load_signing_key(link)


@pytest.mark.parametrize(
    "content",
    [b"", b"short", KEY[:31], KEY + b"x", b"zz" * 32, ("0" * 64).encode(), bytes(32)],
    ids=["empty", "text", "31-bytes", "33-bytes", "bad-hex", "zero-hex", "zero-raw"],
)
def test_malformed_key_is_refused(tmp_path, content) -> None:
    path = tmp_path / "key"
    path.write_bytes(content)
    path.chmod(0o600)
    with pytest.raises(SecurityError, match="security.signing_key_file"):
        load_signing_key(path)


def test_missing_key_and_directory_are_refused(tmp_path) -> None:
    with pytest.raises(SecurityError, match="does not exist"):
        load_signing_key(tmp_path / "nope")
    d = tmp_path / "dir"
    d.mkdir(mode=0o700)
    with pytest.raises(SecurityError, match="security.signing_key_file"):
        load_signing_key(d)


def test_write_signing_key_never_overwrites(tmp_path) -> None:
    path = tmp_path / "key"
    write_signing_key(path, KEY)
    with pytest.raises(FileExistsError):
        write_signing_key(path, bytes(range(2, 34)))
    assert load_signing_key(path) == KEY


def test_security_section_defaults_and_values(tmp_path) -> None:
    assert load_config().security == SecurityConfig()
    assert SecurityConfig().gcs_sysids == (255,) and not SecurityConfig().signing
    key = tmp_path / "key"
    write_signing_key(key, KEY)
    cfg = load_config(
        None, ["security.gcs_sysids=[255, 42, 42]", f"security.signing_key_file={key}"]
    ).security
    assert cfg.gcs_sysids == (42, 255) and cfg.signing
    setup = signing_from_config(cfg)
    assert setup is not None and setup.key == KEY and not setup.unsigned_vehicle_telemetry
    assert signing_from_config(SecurityConfig()) is None


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"gcs_sysids": [0]}, r"security.gcs_sysids: 0 is not an integer in the allowed range \[1, 255\]"),
        (
            {"gcs_sysids": [256]},
            r"security.gcs_sysids: 256 is not an integer in the allowed range \[1, 255\]",
        ),
        ({"gcs_sysids": [True]}, r"security.gcs_sysids: True is not an integer"),
        ({"gcs_sysids": ["255"]}, r"security.gcs_sysids: '255' is not an integer"),
        ({"gcs_sysids": []}, r"security.gcs_sysids: expected a list of GCS system ids"),
        ({"gcs_sysids": 3.5}, r"security.gcs_sysids: expected a list"),
        ({"signing_key_file": 7}, r"security.signing_key_file: expected a path"),
        (
            {"unsigned_vehicle_telemetry": "yes"},
            r"security.unsigned_vehicle_telemetry: expected true or false",
        ),
        ({"gcs_sysid": [1]}, r"security.gcs_sysid: unknown option \(allowed: gcs_sysids"),
    ],
)
def test_security_errors_name_the_field_and_range(raw, message) -> None:
    with pytest.raises(SecurityError, match=message):
        security_config_from_dict(raw)
    with pytest.raises(ConfigError, match=message):  # the same message through the config loader
        config_from_dict({"security": raw})


def test_a_bad_override_applies_nothing() -> None:
    raw = {"mavlink": {"setpoint_rate_hz": 20.0}, "security": {"gcs_sysids": [255]}}
    good = config_from_dict(raw)
    with pytest.raises(ConfigError, match=r"mavlink.setpoint_rate_hz: 500.0 is outside the allowed range"):
        load_config(None, ["security.gcs_sysids=[7]", "mavlink.setpoint_rate_hz=500"])
    with pytest.raises(ConfigError, match="security.gcs_sysids"):
        config_from_dict(apply_overrides(raw, ["mavlink.setpoint_rate_hz=10", "security.gcs_sysids=[0]"]))
    # the input mapping and the config built from it are untouched
    assert raw == {"mavlink": {"setpoint_rate_hz": 20.0}, "security": {"gcs_sysids": [255]}}
    assert good.security.gcs_sysids == (255,) and good.mavlink.setpoint_rate_hz == 20.0


def test_security_options_are_listed() -> None:
    from companion.config import describe_options

    names = {name for name, _, _ in describe_options()}
    for option in ("gcs_sysids", "signing_key_file", "unsigned_vehicle_telemetry"):
        assert f"security.{option}" in names
