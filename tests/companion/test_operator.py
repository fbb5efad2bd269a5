"""The operator command handler: one pure function for GCS and CLI commands (and fuzzable)."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.operator import (
    ACCEPTED,
    DENIED,
    MAV_CMD_CAMERA_STOP_TRACKING,
    MAV_CMD_CAMERA_TRACK_POINT,
    MAV_CMD_CAMERA_TRACK_RECTANGLE,
    MAV_CMD_IMAGE_START_CAPTURE,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    UNSUPPORTED,
    ActionKind,
    CommandIn,
    OperatorContext,
    denial_reason,
    handle_command,
)

CTX = OperatorContext(camera_compid=100, image_width_px=1280, image_height_px=720)
NAN = math.nan


def cmd(command: int, *params: float) -> CommandIn:
    p = [*params, *([0.0] * (7 - len(params)))]
    return CommandIn(command=command, params=tuple(p))  # type: ignore[arg-type]


def test_rectangle_accepted_with_its_box() -> None:
    result, action = handle_command(cmd(MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.4, 0.3, 0.6, 0.7, 0), CTX)
    assert result == ACCEPTED and action is not None
    assert action.kind == ActionKind.SELECT and action.tracking_mode == 2
    got = action.box.to_pixels(1280, 720)
    assert all(math.isclose(a, b) for a, b in zip(got, (512.0, 216.0, 256.0, 288.0)))


def test_invalid_rectangles_denied() -> None:
    for params in [
        (0.6, 0.3, 0.4, 0.7),  # inverted x
        (0.4, 0.7, 0.6, 0.3),  # inverted y
        (-0.1, 0.3, 0.6, 0.7),  # outside the image
        (0.4, 0.3, 1.2, 0.7),
        (0.4, 0.3, 0.401, 0.7),  # thinner than min_box_px
        (NAN, 0.3, 0.6, 0.7),
        (0.4, 0.3, math.inf, 0.7),
    ]:
        result, action = handle_command(cmd(MAV_CMD_CAMERA_TRACK_RECTANGLE, *params, 0), CTX)
        assert (result, action) == (DENIED, None), params


def test_rectangle_for_another_camera_denied_nan_camera_id_accepted() -> None:
    assert handle_command(cmd(MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.1, 0.1, 0.2, 0.2, 101), CTX)[0] == DENIED
    assert handle_command(cmd(MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.1, 0.1, 0.2, 0.2, NAN), CTX)[0] == ACCEPTED
    assert handle_command(cmd(MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.1, 0.1, 0.2, 0.2, 100), CTX)[0] == ACCEPTED


def test_point_seeds_a_square_box_clipped_to_the_image() -> None:
    result, action = handle_command(cmd(MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, 0.05), CTX)
    assert result == ACCEPTED and action is not None and action.tracking_mode == 1
    x, y, w, h = action.box.to_pixels(1280, 720)
    assert math.isclose(w, 128.0) and math.isclose(h, 128.0)
    assert math.isclose(x + w / 2, 640.0) and math.isclose(y + h / 2, 360.0)
    # radius 0 ("one pixel") uses the default seed size rather than a useless 1-px box
    _, action = handle_command(cmd(MAV_CMD_CAMERA_TRACK_POINT, 0.0, 0.0, 0.0), CTX)
    x, y, w, h = action.box.to_pixels(1280, 720)
    assert x == 0.0 and y == 0.0 and w > 10
    assert handle_command(cmd(MAV_CMD_CAMERA_TRACK_POINT, 1.5, 0.5, 0.05), CTX)[0] == DENIED
    assert handle_command(cmd(MAV_CMD_CAMERA_TRACK_POINT, 0.5, NAN, 0.05), CTX)[0] == DENIED
    # the smallest box at a corner is moved inside, not cut below the smallest tracked (DENIED)
    for corner in ((0.0, 0.0), (1.0, 1.0)):
        result, action = handle_command(cmd(MAV_CMD_CAMERA_TRACK_POINT, *corner, 0.001), CTX)
        assert result == ACCEPTED and action is not None
        x, y, w, h = action.box.to_pixels(1280, 720)
        assert w >= CTX.min_box_px and h >= CTX.min_box_px and x + w <= 1280 and y + h <= 720


def test_stop_messages_and_intervals() -> None:
    assert handle_command(cmd(MAV_CMD_CAMERA_STOP_TRACKING, 0), CTX)[1].kind == ActionKind.STOP
    result, action = handle_command(cmd(MAV_CMD_REQUEST_MESSAGE, 259), CTX)
    assert result == ACCEPTED and action.message_id == 259
    assert handle_command(cmd(MAV_CMD_REQUEST_MESSAGE, 33), CTX) == (UNSUPPORTED, None)
    result, action = handle_command(cmd(MAV_CMD_SET_MESSAGE_INTERVAL, 275, 500_000), CTX)
    assert result == ACCEPTED and action.interval_us == 500_000
    assert handle_command(cmd(MAV_CMD_SET_MESSAGE_INTERVAL, 275, -1), CTX)[1].interval_us == -1
    assert handle_command(cmd(MAV_CMD_SET_MESSAGE_INTERVAL, 275, 1000), CTX)[0] == DENIED  # 1 kHz
    # no reason line of the track commands' (it had said "camera id 275 is not this camera")
    assert denial_reason(cmd(MAV_CMD_SET_MESSAGE_INTERVAL, 275, 1000), CTX) == ""
    assert denial_reason(cmd(MAV_CMD_CAMERA_STOP_TRACKING, 101), CTX) == "camera id 101 is not this camera"
    for meaningless in (-0.5, 0.5):  # had been taken for 0: the default rate
        assert handle_command(cmd(MAV_CMD_SET_MESSAGE_INTERVAL, 275, meaningless), CTX)[0] == DENIED
    result, action = handle_command(cmd(MAV_CMD_SET_MESSAGE_INTERVAL, 275, 1e6 / 30), CTX)
    assert result == ACCEPTED and action.interval_us == 33_333  # 30 Hz, as a script may ask
    assert handle_command(cmd(MAV_CMD_SET_MESSAGE_INTERVAL, 30, 1000), CTX)[0] == UNSUPPORTED
    assert handle_command(cmd(MAV_CMD_IMAGE_START_CAPTURE, 0, 0, 1), CTX)[1].kind == ActionKind.SNAPSHOT
    assert handle_command(cmd(MAV_CMD_IMAGE_START_CAPTURE, 0, 0, 0), CTX)[0] == UNSUPPORTED
    assert handle_command(cmd(400, 1), CTX) == (UNSUPPORTED, None)  # arming is not ours


floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 0.5, 1.0, -1.0]))


@settings(max_examples=300, deadline=None)
@given(
    command=st.sampled_from(
        [
            MAV_CMD_CAMERA_TRACK_RECTANGLE,
            MAV_CMD_CAMERA_TRACK_POINT,
            MAV_CMD_CAMERA_STOP_TRACKING,
            MAV_CMD_SET_MESSAGE_INTERVAL,
            MAV_CMD_REQUEST_MESSAGE,
            MAV_CMD_IMAGE_START_CAPTURE,
            0,
            65535,
        ]
    ),
    params=st.tuples(floats, floats, floats, floats, floats, floats, floats),
)
def test_fuzz_never_raises_and_selections_are_inside_the_image(command: int, params: tuple) -> None:
    result, action = handle_command(CommandIn(command=command, params=params), CTX)
    assert result in (0, 1, 2, 3, 4)
    if action is not None and action.kind == ActionKind.SELECT:
        b = action.box
        assert 0.0 <= b.x0 < b.x1 <= 1.0 and 0.0 <= b.y0 < b.y1 <= 1.0
        assert (b.x1 - b.x0) * 1280 >= CTX.min_box_px and (b.y1 - b.y0) * 720 >= CTX.min_box_px
    if result != ACCEPTED:
        assert action is None
