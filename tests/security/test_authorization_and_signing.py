"""Who may command the drone, over real pymavlink endpoints on loopback UDP: only configured GCS
system ids start/stop tracking; with signing on, unsigned, wrongly signed and replayed commands are
refused (no ACK, no action), the CLI client signs its commands, and the daemon signs what it sends."""

from __future__ import annotations

import json
import socket
import struct
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

import companion.link  # noqa: F401  (MAVLink 2)
from companion.camera_component import CameraComponent, TrackingStatus
from companion.client import ClientError, OperatorClient
from companion.operator import (
    ACCEPTED,
    DENIED,
    MAV_CMD_CAMERA_STOP_TRACKING,
    MAV_CMD_CAMERA_TRACK_POINT,
    MAV_CMD_CAMERA_TRACK_RECTANGLE,
    MAV_CMD_IMAGE_START_CAPTURE,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    Action,
    ActionKind,
    CommandIn,
    OperatorContext,
)
from companion.security import (
    SIGNING_STATE_FILE,
    CommandPolicy,
    SigningSetup,
    SigningState,
    signing_timestamp_now,
)
from tests.companion.test_camera_component import serving

mavlink = mavutil.mavlink
KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
PARAMS7 = (0.4, 0.4, 0.6, 0.6, 0.0, 0.0, 0.0)


# -- the policy itself ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "command",
    [
        MAV_CMD_CAMERA_TRACK_RECTANGLE,
        MAV_CMD_CAMERA_TRACK_POINT,
        MAV_CMD_CAMERA_STOP_TRACKING,
        MAV_CMD_IMAGE_START_CAPTURE,
        MAV_CMD_SET_MESSAGE_INTERVAL,
    ],
)
def test_control_commands_only_from_configured_gcs(command) -> None:
    policy = CommandPolicy.of([255, 42])
    for sysid in (255, 42):
        assert policy.refusal(CommandIn(command, PARAMS7, source_system=sysid), signed=False) is None
    for sysid in (1, 2, 41, 43, 254):
        why = policy.refusal(CommandIn(command, PARAMS7, source_system=sysid), signed=False)
        assert why is not None and f"from system {sysid}" in why and "security.gcs_sysids" in why


def test_read_only_requests_from_anyone_but_signed_when_signing() -> None:
    cmd = CommandIn(MAV_CMD_REQUEST_MESSAGE, (259.0, 0, 0, 0, 0, 0, 0), source_system=7)
    assert CommandPolicy.of([255]).refusal(cmd, signed=False) is None
    strict = CommandPolicy.of([255], require_signed=True)
    assert "unsigned command" in (strict.refusal(cmd, signed=False) or "")
    track = CommandIn(MAV_CMD_CAMERA_TRACK_RECTANGLE, PARAMS7, source_system=255)
    assert strict.refusal(track, signed=True) is None
    assert strict.refusal(track, signed=False) is not None


# -- the parser-level signing policy --------------------------------------------------------------
def _encoder(sysid: int, compid: int, key: bytes | None) -> Any:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        SigningSetup(key).apply_to_encoder(mav)
    return mav


def _decode(parser: Any, data: bytes) -> Any:
    try:
        msgs = parser.parse_buffer(data) or []
    except mavlink.MAVError:
        return None
    return next((m for m in msgs if m.get_type() != "BAD_DATA"), None)


def _heartbeat(mav: Any) -> bytes:
    return bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav))


def _command(mav: Any, command: int = MAV_CMD_CAMERA_TRACK_RECTANGLE) -> bytes:
    params = PARAMS7 if command == MAV_CMD_CAMERA_TRACK_RECTANGLE else (0.0,) * 7
    return bytes(mavlink.MAVLink_command_long_message(1, 100, command, 0, *params).pack(mav))


@pytest.mark.parametrize("telemetry_ok", [False, True])
def test_parser_refuses_unsigned_commands_and_accepts_unsigned_telemetry_only_if_allowed(telemetry_ok):
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = False
    SigningSetup(KEY, unsigned_vehicle_telemetry=telemetry_ok).apply_to_encoder(parser)
    unsigned = _encoder(1, 1, None)
    assert (_decode(parser, _heartbeat(unsigned)) is not None) is telemetry_ok
    assert _decode(parser, _command(_encoder(255, 190, None))) is None
    assert _decode(parser, _command(_encoder(255, 191, OTHER_KEY))) is None  # wrong key
    good = _decode(parser, _command(_encoder(255, 192, KEY)))
    assert good is not None and good.get_signed()


@pytest.mark.parametrize("robust_parsing", [False, True])  # True: the link's parser (a BAD_DATA)
def test_parser_refuses_a_replayed_signed_command(robust_parsing: bool) -> None:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = robust_parsing
    SigningSetup(KEY).apply_to_encoder(parser)
    sender = _encoder(255, 190, KEY)
    packet = _command(sender)
    assert _decode(parser, packet) is not None
    # same timestamp again: a replay (the link's robust parser hands it on as BAD_DATA)
    if robust_parsing:
        assert [m.get_type() for m in parser.parse_buffer(packet)] == ["BAD_DATA"]
    else:
        assert _decode(parser, packet) is None
    assert _decode(parser, _command(sender)) is not None  # the sender's next one is fine


# -- over UDP: the camera component on an operator endpoint ---------------------------------------
@contextmanager
def camera_endpoint(
    policy: CommandPolicy, signing: SigningSetup | None
) -> Iterator[tuple[int, list[Action]]]:
    actions: list[Action] = []

    def apply(action: Action) -> tuple[int, str]:
        actions.append(action)
        return ACCEPTED, "ok"

    ctx = OperatorContext(camera_compid=100, image_width_px=640, image_height_px=360)
    cam = CameraComponent(ctx, apply, TrackingStatus, sysid=1, hfov_deg=90.0, policy=policy)
    with serving(cam, signing) as port:
        yield port, actions


def _client(port: int, sysid: int = 255, key: bytes | None = None, timeout_s: float = 1.5) -> OperatorClient:
    signing = SigningSetup(key) if key is not None else None
    return OperatorClient(f"udpout:127.0.0.1:{port}", sysid=sysid, timeout_s=timeout_s, signing=signing)


def test_only_configured_gcs_may_track_or_stop_over_udp() -> None:
    with camera_endpoint(CommandPolicy.of([255]), None) as (port, actions):
        intruder = _client(port, sysid=42)
        try:
            intruder.connect()
            assert intruder.track_rectangle(0.4, 0.4, 0.6, 0.6) == DENIED
            assert intruder.track_point(0.5, 0.5) == DENIED
            assert intruder.stop() == DENIED
            assert intruder.camera_resolution() == (640, 360)  # read-only requests still answered
        finally:
            intruder.close()
        assert actions == []
        gcs = _client(port, sysid=255)
        try:
            gcs.connect()
            assert gcs.track_rectangle(0.4, 0.4, 0.6, 0.6) == ACCEPTED
            assert gcs.stop() == ACCEPTED
        finally:
            gcs.close()
        assert [a.kind for a in actions] == [ActionKind.SELECT, ActionKind.STOP]


def test_signed_cli_commands_accepted_unsigned_and_wrong_key_refused() -> None:
    setup = SigningSetup(KEY)
    with camera_endpoint(CommandPolicy.of([255], require_signed=True), setup) as (port, actions):
        signed = _client(port, key=KEY)
        try:
            signed.connect()  # the camera's heartbeats are signed, or this client would not see them
            assert signed.track_rectangle(0.4, 0.4, 0.6, 0.6) == ACCEPTED
        finally:
            signed.close()
        assert [a.kind for a in actions] == [ActionKind.SELECT]
        refused_before = setup.refused
        for key in (None, OTHER_KEY):
            client = _client(port, key=key)
            try:
                # the endpoint drops these commands unparsed: no ACK comes back, nothing happens
                with pytest.raises(ClientError, match="no COMMAND_ACK"):
                    client.command(MAV_CMD_CAMERA_STOP_TRACKING, 0.0)
            finally:
                client.close()
        assert [a.kind for a in actions] == [ActionKind.SELECT]
        assert setup.refused >= refused_before + 2


def test_replayed_signed_packet_over_udp_is_refused() -> None:
    with camera_endpoint(CommandPolicy.of([255], require_signed=True), SigningSetup(KEY)) as (port, actions):
        packet = _command(_encoder(255, 190, KEY), MAV_CMD_CAMERA_STOP_TRACKING)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(packet, ("127.0.0.1", port))
            deadline = time.monotonic() + 3.0
            while not actions and time.monotonic() < deadline:
                time.sleep(0.01)
            assert [a.kind for a in actions] == [ActionKind.STOP]
            for _ in range(3):
                sock.sendto(packet, ("127.0.0.1", port))
            time.sleep(0.5)
        assert len(actions) == 1


def test_a_forged_future_timestamp_cannot_lock_out_the_genuine_stream() -> None:
    """pymavlink alone stores a packet's timestamp before checking its signature: one forged packet
    dated far ahead makes the genuine sender's next packets look like replays. Ours does not."""
    genuine = _encoder(255, 190, KEY)
    forger = _encoder(255, 190, OTHER_KEY)
    genuine.signing.link_id = forger.signing.link_id = 5
    forger.signing.timestamp = genuine.signing.timestamp + 10**9  # about 3 hours ahead
    first, forged, second = _command(genuine), _command(forger), _command(genuine)

    plain = mavlink.MAVLink(None)
    plain.robust_parsing = False
    plain.signing.secret_key = KEY  # pymavlink's own check
    assert _decode(plain, first) is not None
    assert _decode(plain, forged) is None
    assert _decode(plain, second) is None  # locked out: the weakness exists

    ours = mavlink.MAVLink(None)
    ours.robust_parsing = False
    SigningSetup(KEY).apply_to_encoder(ours)
    assert _decode(ours, first) is not None
    assert _decode(ours, forged) is None
    assert _decode(ours, second) is not None


def test_a_signed_timestamp_at_the_fields_end_is_refused_so_ours_never_wraps() -> None:
    """A key holder's packet dated at the 48-bit field's end was accepted, our clock followed it,
    and our next packets went out stamped 0, 1, ...: the vehicle refused every one until a restart."""
    setup = SigningSetup(KEY)
    ours = mavlink.MAVLink(None)
    ours.robust_parsing = False
    setup.apply_to_encoder(ours)
    late = _encoder(255, 190, KEY)
    late.signing.timestamp = (1 << 48) - 1
    assert _decode(ours, _command(late)) is None
    sender = mavlink.MAVLink(None, 1, 191)
    setup.apply_to_encoder(sender)
    for _ in range(2):
        packet = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(sender)
        low, high = struct.unpack("<IH", packet[-12:-6])
        assert 0 < low + (high << 32) < 1 << 47  # about now, not at the field's end or past it


def test_the_cli_signs_with_the_key_named_in_its_config(tmp_path, capsys) -> None:
    from companion.cli import main
    from companion.security import write_signing_key

    key_file = tmp_path / "signing.key"
    write_signing_key(key_file, KEY)
    signed_cfg = tmp_path / "signed.yaml"
    signed_cfg.write_text(f"security:\n  signing_key_file: {key_file}\n")
    bad_key = tmp_path / "open.key"
    write_signing_key(bad_key, OTHER_KEY)
    bad_key.chmod(0o644)
    open_cfg = tmp_path / "open.yaml"
    open_cfg.write_text(f"security:\n  signing_key_file: {bad_key}\n")
    policy = CommandPolicy.of([255], require_signed=True)
    with camera_endpoint(policy, SigningSetup(KEY)) as (port, actions):
        url = f"udpout:127.0.0.1:{port}"
        args = ["track", "--url", url, "--norm", "--box", "0.4,0.4,0.2,0.2", "--timeout", "2"]
        assert main([*args, "--config", str(signed_cfg)]) == 0
        assert "ACCEPTED" in capsys.readouterr().out
        assert [a.kind for a in actions] == [ActionKind.SELECT]
        # without the key the unsigned command is dropped unanswered: a clear error, nothing happens
        assert main(["stop", "--url", url, "--timeout", "2"]) == 1
        assert "no COMMAND_ACK" in capsys.readouterr().err
        # a key file others can read is refused before anything is sent
        with pytest.raises(SystemExit, match="mode 0644; it must be 0600"):
            main(["stop", "--url", url, "--config", str(open_cfg)])
        assert [a.kind for a in actions] == [ActionKind.SELECT]


# -- replay state kept across restarts ------------------------------------------------------------
def _restarted_parser(state_file: Path) -> tuple[Any, SigningSetup]:
    setup = SigningSetup(KEY, state=SigningState(state_file))
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = False
    setup.apply_to_encoder(parser)
    return parser, setup


def test_a_command_captured_before_a_restart_is_refused_after_it(tmp_path: Path) -> None:
    state_file = tmp_path / SIGNING_STATE_FILE
    parser, setup = _restarted_parser(state_file)
    sender = _encoder(255, 190, KEY)
    captured = _command(sender)
    assert _decode(parser, captured) is not None
    deadline = time.monotonic() + 2.0  # saved at once after a command, by the state's own thread
    while not state_file.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert state_file.exists()
    setup.close()
    assert oct(state_file.stat().st_mode & 0o777) == "0o600"
    fresh = mavlink.MAVLink(None)
    fresh.robust_parsing = False
    SigningSetup(KEY).apply_to_encoder(fresh)
    assert _decode(fresh, captured) is not None  # what a restart without the state accepted
    parser, setup = _restarted_parser(state_file)
    assert _decode(parser, captured) is None
    assert _decode(parser, _command(sender)) is not None  # the operator's next command is fine
    setup.close()


def test_a_clock_back_at_1970_does_not_open_the_door_to_old_commands(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import companion.security as security

    state_file = tmp_path / SIGNING_STATE_FILE
    parser, setup = _restarted_parser(state_file)
    assert _decode(parser, _heartbeat(_encoder(255, 190, KEY))) is not None
    setup.close()
    month_old = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)  # pymavlink's own signer
    month_old.signing.secret_key = KEY
    month_old.signing.sign_outgoing = True
    month_old.signing.timestamp = security.signing_timestamp_now() - 30 * 86400 * 100_000
    packet = _command(month_old)
    monkeypatch.setattr(security, "signing_timestamp_now", lambda: 0)  # no RTC, no NTP yet
    fresh = mavlink.MAVLink(None)
    fresh.robust_parsing = False
    SigningSetup(KEY).apply_to_encoder(fresh)
    assert _decode(fresh, packet) is not None  # without the saved state: accepted
    parser, setup = _restarted_parser(state_file)
    assert _decode(parser, packet) is None
    setup.close()


def test_an_unreadable_signing_state_is_warned_about_and_replaced(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    state_file = tmp_path / SIGNING_STATE_FILE
    state_file.write_text('{"wall": "soon"')
    with caplog.at_level("WARNING", logger="companion.security"):
        parser, setup = _restarted_parser(state_file)
    assert "unreadable" in caplog.text
    assert _decode(parser, _command(_encoder(255, 190, KEY))) is not None
    setup.close()
    assert json.loads(state_file.read_text())["wall"] > 0


def test_a_signer_running_ahead_does_not_lock_out_a_gcs_after_a_restart(tmp_path: Path) -> None:
    # the vehicle's clock a day ahead: saved as "the newest accepted", it made every new GCS stream
    # at the right time "from long ago" after each restart, until the file was deleted
    state_file = tmp_path / SIGNING_STATE_FILE
    vehicle_parser, setup = _restarted_parser(state_file)
    ahead = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    ahead.signing.secret_key, ahead.signing.sign_outgoing = KEY, True
    ahead.signing.timestamp = signing_timestamp_now() + 86_400 * 100_000
    assert _decode(vehicle_parser, _heartbeat(ahead)) is not None
    setup.close()
    gcs_parser, setup = _restarted_parser(state_file)
    assert _decode(gcs_parser, _command(_encoder(255, 190, KEY))) is not None
    setup.close()


@pytest.mark.parametrize("saved", [{"sent": 2**48 + 5}, {"sent": 2**64}, {"wall": 2**48}])
def test_a_corrupt_signing_state_never_reaches_the_wire(tmp_path: Path, saved: dict[str, int]) -> None:
    # sent = 2**48 + 5 signed with timestamp 5 (the field wraps): the vehicle refused everything;
    # 2**64 made every send raise
    state_file = tmp_path / SIGNING_STATE_FILE
    now = signing_timestamp_now()
    state_file.write_text(json.dumps({"wall": now, "sent": now, "streams": [], **saved}))
    setup = SigningSetup(KEY, state=SigningState(state_file))
    sender = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    setup.apply_to_encoder(sender)
    packet = _heartbeat(sender)
    t_low, t_high = struct.unpack("<IH", packet[-12:-6])
    assert abs((t_low + (t_high << 32)) - now) < 60 * 100_000  # our clock, not the file's
    setup.close()


def test_replay_protection_survives_a_restart_on_a_clock_days_behind(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # no NTP: our clock a week behind the GCS's; saved streams "more than a day ahead" of it
    # were dropped, and a command captured before the restart was accepted after it
    import companion.security as security

    week = 7 * 86_400 * 100_000
    real = security.signing_timestamp_now
    monkeypatch.setattr(security, "signing_timestamp_now", lambda: real() - week)
    state_file = tmp_path / SIGNING_STATE_FILE
    parser, setup = _restarted_parser(state_file)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)  # pymavlink's signer, right time
    gcs.signing.secret_key, gcs.signing.sign_outgoing = KEY, True
    gcs.signing.timestamp = real()
    captured = _command(gcs)
    assert _decode(parser, captured) is not None
    setup.close()
    parser, setup = _restarted_parser(state_file)
    assert _decode(parser, captured) is None
    setup.close()
