"""TRE segments: evenly spaced starts, moved on to a visible target, frames matching the original."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from tracker.eval.sequences import ImageFrames, Sequence, VideoFrames, temporal_segments


def _images(tmp_path: Path, n: int) -> ImageFrames:
    paths = []
    for i in range(n):
        p = tmp_path / f"{i:04d}.png"
        cv2.imwrite(str(p), np.full((8, 8, 3), i, dtype=np.uint8))
        paths.append(p)
    return ImageFrames(paths)


def _video(tmp_path: Path, n: int) -> VideoFrames:
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (16, 16))
    for i in range(n):
        writer.write(np.full((16, 16, 3), 4 * i, dtype=np.uint8))
    writer.release()
    return VideoFrames(path, n)


def _gt(n: int, absent: tuple[int, ...] = ()) -> np.ndarray:
    gt = np.tile([1.0, 1.0, 4.0, 4.0], (n, 1))
    gt[list(absent)] = np.nan
    return gt


@pytest.mark.parametrize("kind", ["images", "video"])
def test_segments_start_evenly_and_hold_the_original_frames(tmp_path: Path, kind: str) -> None:
    frames = _images(tmp_path, 60) if kind == "images" else _video(tmp_path, 60)
    seq = Sequence("s", frames, _gt(60), ("SV",))
    segs = temporal_segments(seq, 3)
    assert [s.name for s in segs] == ["s@1", "s@21", "s@41"]
    whole = list(seq.frames)
    for seg, start in zip(segs, (0, 20, 40), strict=True):
        assert len(seg) == 60 - start and seg.attributes == ("SV",)
        np.testing.assert_array_equal(seg.gt, seq.gt[start:])
        got = list(seg.frames)
        assert len(got) == len(seg)
        np.testing.assert_array_equal(got[0], whole[start])


def test_a_start_on_an_absent_target_moves_to_the_next_visible_frame(tmp_path: Path) -> None:
    seq = Sequence("s", _images(tmp_path, 60), _gt(60, absent=(20, 21, 22)))
    assert [s.name for s in temporal_segments(seq, 3)] == ["s@1", "s@24", "s@41"]


def test_short_tails_and_duplicate_starts_are_left_out(tmp_path: Path) -> None:
    seq = Sequence("s", _images(tmp_path, 60), _gt(60, absent=tuple(range(20, 45))))
    # the second start (21) moves to 46, too short to keep (15 < 20 frames); the third too
    assert [s.name for s in temporal_segments(seq, 3)] == ["s@1"]
    assert [s.name for s in temporal_segments(seq, 3, min_frames=10)] == ["s@1", "s@46"]
    with pytest.raises(ValueError, match="segment count"):
        temporal_segments(seq, 0)
