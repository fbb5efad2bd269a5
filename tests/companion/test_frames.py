"""Frame sources, the one-slot mailbox and the capture thread (bad frames, end of file, reconnects)."""

from __future__ import annotations

import itertools
import math
import time

import cv2
import numpy as np
import pytest

from companion.frames import (
    CaptureThread,
    Frame,
    ImageFolderReader,
    Mailbox,
    OpenCVReader,
    RawFrame,
    is_live_source,
    make_reader,
)
from tests.security.mavlink_fuzz import ManualClock


def frame(i: int) -> Frame:
    return Frame(np.zeros((32, 32, 3), np.uint8), float(i), i)


def test_mailbox_keeps_only_the_newest_frame() -> None:
    box = Mailbox()
    for i in range(3):
        box.put(frame(i))
    got = box.get(0.01)
    assert got is not None and got.index == 2
    assert box.dropped == 2
    assert box.get(0.01) is None
    box.close()
    assert box.get(1.0) is None and box.closed


def write_images(folder, n: int) -> None:
    folder.mkdir()
    for i in range(n):
        img = np.full((48, 64, 3), 20 * i, np.uint8)
        cv2.imwrite(str(folder / f"{i:04d}.png"), img)


def test_folder_in_lockstep_skips_and_counts_corrupt_files(tmp_path) -> None:
    folder = tmp_path / "img"
    write_images(folder, 5)
    (folder / "0002b.jpg").write_bytes(b"not a jpeg")
    assert isinstance(make_reader(str(folder)), ImageFolderReader)
    box = Mailbox()
    cap = CaptureThread(make_reader(str(folder)), box, lockstep=True)
    cap.start()
    got = []
    while (f := box.get(1.0)) is not None:
        got.append(f)
    cap.join(2.0)
    assert [f.index for f in got] == [0, 1, 2, 3, 4]
    assert cap.stats.bad == 1 and cap.stats.ended
    assert all(a.t_capture_s <= b.t_capture_s for a, b in itertools.pairwise(got))
    assert got[3].image_rgb[0, 0, 0] == 60  # RGB, in order, the corrupt one skipped


def test_a_folder_of_unpadded_frame_names_plays_in_number_order(tmp_path) -> None:
    """frame1, frame10, frame2 played in that order: the picture jumped back as the clock ran on."""
    folder = tmp_path / "img"
    folder.mkdir()
    for i in (1, 2, 10, 11):
        cv2.imwrite(str(folder / f"frame{i}.png"), np.full((48, 64, 3), i, np.uint8))
    reader = ImageFolderReader(folder)
    reader.open()
    shown = [int(reader.read().image[0, 0, 0]) for _ in range(4)]
    assert shown == [1, 2, 10, 11]


def test_a_looped_folder_without_a_usable_image_ends_with_a_failure(tmp_path) -> None:
    """Looped, it was reread for ever: 110k bad reads a second, a core busy, no frame ever."""
    folder = tmp_path / "img"
    folder.mkdir()
    for name in ("a.jpg", "b.jpg"):
        (folder / name).write_bytes(b"not a jpeg")
    box = Mailbox()
    cap = CaptureThread(make_reader(str(folder)), box, loop=True, period_s=0.01)
    cap.start()
    cap.join(2.0)
    assert cap.stats.ended and "no usable frame" in cap.stats.failure
    assert cap.stats.bad == 2 and cap.stats.captured == 0


def test_a_gstreamer_source_without_gstreamer_is_a_clear_error(capsys) -> None:
    """This OpenCV (PyPI's headless build) has no GStreamer: the pipeline was retried for ever."""
    from companion.cli import main
    from companion.frames import CameraSourceError

    if cv2.videoio_registry.hasBackend(cv2.CAP_GSTREAMER):
        pytest.skip("this OpenCV has GStreamer")
    with pytest.raises(CameraSourceError, match="no GStreamer support"):
        OpenCVReader("gst:videotestsrc ! appsink")
    assert main(["run", "camera.source=gst:videotestsrc ! appsink", "mavlink.url=udpin:127.0.0.1:9"]) == 2
    assert "no GStreamer support" in capsys.readouterr().err


def test_video_file_is_read_to_its_end(tmp_path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for i in range(6):
        writer.write(np.full((48, 64, 3), 30 * i, np.uint8))
    writer.release()
    reader = make_reader(str(path))
    assert isinstance(reader, OpenCVReader) and not reader.live
    box = Mailbox()
    cap = CaptureThread(reader, box, lockstep=True)
    cap.start()
    n = 0
    while box.get(1.0) is not None:
        n += 1
    cap.join(2.0)
    assert n == 6 and cap.stats.ended


@pytest.mark.parametrize(
    ("spec", "live"),
    [
        ("0", True),
        ("/dev/video0", True),
        ("gst:v4l2src ! appsink", True),
        ("rtsp://10.0.0.2:8554/cam", True),
        ("RTSP://10.0.0.2/cam", True),
        ("rtsps://cam.local/live", True),
        ("tcp://192.168.2.1:5600", True),
        ("udp://@:5600", True),
        ("srt://10.0.0.2:9000", True),
        ("rtmp://server/live/drone", True),
        ("/etc/tsiamtpn-follow/rtp-5600.sdp", True),  # an RTP stream described by SDP
        ("/data/flight.mp4", False),
        ("file:///data/flight.mp4", False),
        ("clip.avi", False),
    ],
)
def test_network_streams_are_cameras_not_files(spec: str, live: bool) -> None:
    # a tcp:// or udp:// stream read as a file was paced at camera.fps, fell seconds behind a
    # faster camera with every frame stamped fresh, and ended the run at its first failed read
    assert is_live_source(spec) is live


def test_missing_camera_is_retried_with_backoff_until_stopped() -> None:
    reader = OpenCVReader("/dev/video-does-not-exist")
    assert reader.live
    cap = CaptureThread(reader, Mailbox(), reconnect_initial_s=0.01, reconnect_max_s=0.04)
    cap.start()
    time.sleep(0.5)
    assert cap.is_alive() and cap.stats.reconnects >= 4
    cap.stop()
    cap.join(2.0)
    assert not cap.is_alive()


class FlakyCamera:
    """A live camera that returns empty reads for a while, then drops out, then comes back."""

    live = True

    def __init__(self) -> None:
        self.reads = 0
        self.opens = 0

    def open(self) -> None:
        self.opens += 1
        if self.opens == 2:
            raise OSError("unplugged")

    def read(self) -> RawFrame:
        self.reads += 1
        if self.reads > 200:
            raise EOFError("test over")
        if self.reads % 4 == 0:
            return RawFrame(np.zeros((0, 0, 3), np.uint8))  # empty frame
        if 40 <= self.reads < 75:
            return RawFrame(None)  # the camera stopped delivering
        return RawFrame(np.zeros((24, 24, 3), np.uint8))

    def close(self) -> None:
        pass


def test_empty_frames_counted_and_silent_camera_reopened() -> None:
    cam = FlakyCamera()
    box = Mailbox()
    cap = CaptureThread(cam, box, lockstep=True, reconnect_initial_s=0.01)
    cap.start()
    while box.get(1.0) is not None:
        pass
    cap.join(2.0)
    assert cap.stats.bad >= 35 + 40
    assert cam.opens >= 3 and cap.stats.reconnects >= 1  # reopened after 30 bad reads; one open failed
    assert cap.stats.captured > 100


class GreyCamera:
    """A live camera that opens fine and only ever gives frames the tracker cannot take."""

    live = True

    def __init__(self) -> None:
        self.opens = 0
        self.reads = 0

    def open(self) -> None:
        self.opens += 1

    def read(self) -> RawFrame:
        self.reads += 1
        return RawFrame(None)

    def close(self) -> None:
        pass


def test_a_camera_giving_only_unusable_frames_is_reopened_with_backoff() -> None:
    """It was reopened at once every 30 reads, ~4,900 times (and warning lines) a second."""
    cam = GreyCamera()
    cap = CaptureThread(cam, Mailbox(), reconnect_initial_s=0.05, reconnect_max_s=0.2)
    cap.start()
    time.sleep(1.0)
    cap.stop()
    cap.join(2.0)
    assert 2 <= cam.opens <= 10 and cap.stats.reconnects >= cam.opens - 1, (cam.opens, cam.reads)


class FrozenCamera(GreyCamera):
    """A USB camera that froze: each read times out (V4L2 waits 10 s) and gives nothing."""

    def __init__(self, clock: ManualClock) -> None:
        super().__init__()
        self.clock = clock

    def read(self) -> RawFrame:
        self.clock.t_s += 10.0
        return super().read()


def test_a_frozen_camera_is_reopened_after_one_timed_out_read_not_thirty() -> None:
    """Reopened only after 30 bad reads, a frozen camera (10 s per read) came back after 5 min."""
    clock = ManualClock()
    cam = FrozenCamera(clock)
    cap = CaptureThread(cam, Mailbox(), clock=clock, reconnect_initial_s=0.01, reconnect_max_s=0.01)
    cap.start()
    deadline = time.monotonic() + 2.0
    while cam.opens < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    cap.stop()
    cap.join(2.0)
    assert cam.opens >= 3 and cam.reads <= cam.opens + 1, (cam.opens, cam.reads)  # a read per open


def test_lockstep_frames_are_stamped_when_taken_not_a_tracker_period_before() -> None:
    """In lockstep a frame was read (and stamped) while the previous one was still being tracked,
    so every replayed latency counted one more tracker period."""
    clock = ManualClock()
    cap = CaptureThread(GreyCameraOfFrames(), box := Mailbox(), clock=clock, lockstep=True)
    cap.start()
    ages = []
    for _ in range(5):
        frame = box.get(2.0)
        assert frame is not None
        ages.append(clock.now_s() - frame.t_read_s)
        clock.t_s += 0.05  # the tracker's 50 ms
        time.sleep(0.05)  # (the capture thread, if it reads ahead, does so meanwhile)
    cap.stop()
    cap.join(2.0)
    assert max(ages) < 0.025, ages


class GreyCameraOfFrames(GreyCamera):
    """A file-like source of grey frames."""

    live = False

    def read(self) -> RawFrame:
        self.reads += 1
        return RawFrame(np.full((24, 24, 3), 128, np.uint8))


def test_grey_bgra_and_16_bit_captures_become_rgb() -> None:
    from companion.frames import to_rgb8

    grey = np.full((20, 30), 77, np.uint8)
    assert to_rgb8(grey).shape == (20, 30, 3) and (to_rgb8(grey) == 77).all()
    assert to_rgb8(grey[..., None]).shape == (20, 30, 3)
    bgra = np.zeros((20, 30, 4), np.uint8)
    bgra[..., 0] = 255  # blue
    assert (to_rgb8(bgra)[..., 2] == 255).all() and (to_rgb8(bgra)[..., 0] == 0).all()
    deep = np.full((20, 30, 3), 40000, np.uint16)
    assert to_rgb8(deep).dtype == np.uint8 and int(to_rgb8(deep)[0, 0, 0]) == 40000 >> 8
    assert to_rgb8(np.zeros((20, 30, 3), np.float32)) is None and to_rgb8(None) is None


class StampingCamera:
    """A source that stamps its frames itself (read in lockstep, as the simulator's camera): NaN,
    then a time after the read, then a good one."""

    live = False

    def __init__(self) -> None:
        self.stamps = iter([math.nan, time.monotonic() + 5.0, time.monotonic() - 0.05])

    def open(self) -> None:
        pass

    def read(self) -> RawFrame:
        stamp = next(self.stamps, None)
        if stamp is None:
            raise EOFError("done")
        return RawFrame(np.full((48, 64, 3), 90, np.uint8), exposure_t_s=stamp)

    def close(self) -> None:
        pass


def test_a_cameras_own_stamps_are_never_non_finite_or_after_the_read() -> None:
    # a NaN or future exposure time would reach the controller as the frame's time
    box = Mailbox()
    cap = CaptureThread(StampingCamera(), box, lockstep=True)
    cap.start()
    frames = list(iter(lambda: box.get(1.0), None))
    cap.join(2.0)
    assert len(frames) == 3
    assert all(math.isfinite(f.t_capture_s) and f.t_capture_s <= f.t_read_s for f in frames)
    assert frames[2].t_read_s - frames[2].t_capture_s > 0.04  # a good stamp is kept
