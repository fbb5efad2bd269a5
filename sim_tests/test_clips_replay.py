"""Recorded clips (``../shared/clips``: real drone footage with ground truth) replayed through the real
daemon against the fake autopilot, frame by frame on a stepped clock.

The vehicle is tethered (its airframe cannot move or turn), so the recorded view stays consistent
with the vehicle's attitude and every command can be checked against the footage: yaw-rate commands
must have the sign of the target's horizontal offset, and frames without the target (here a cut to
another clip, ground truth NaN) must lead to COASTING/HOLD, not to commands toward clutter.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.frames import Frame
from companion.sim import SimOptions, SimSession
from companion.trackers import FrameTracker, NetworkTracker
from sim_tests.fake_autopilot import VehicleParams
from tracker.eval.metrics import aggregate, score_sequence
from tracker.eval.readers import read_clips
from tracker.types import Box

TETHERED = VehicleParams(
    max_accel_xy_m_s2=1e-6, max_accel_z_m_s2=1e-6, max_yaw_rate_rad_s=1e-6, max_yaw_accel_rad_s2=1e-6
)
CLIP_FPS = 10.0  # UAV123@10fps


class ClipScene:
    """Serves recorded frames in order, one per simulated frame; NaN ground truth = no truth box."""

    def __init__(self, paths: list[Path], gt: np.ndarray, hfov_deg: float = 80.0) -> None:
        self.paths = paths
        self.gt = gt
        self.hfov_deg = hfov_deg
        self.mount_pitch_deg = -35.0
        first = cv2.imread(str(paths[0]))
        self.image_size = (first.shape[1], first.shape[0])
        self.index = 0

    def render(self, t_s: float, vehicle: object) -> tuple[np.ndarray, Box | None]:
        if self.index >= len(self.paths):
            raise EOFError("clip ended")
        i = self.index
        self.index += 1
        img = cv2.cvtColor(cv2.imread(str(self.paths[i])), cv2.COLOR_BGR2RGB)
        row = self.gt[i]
        return img, None if np.isnan(row).any() else Box(*(float(v) for v in row))


def load_clip(shared_dir: Path, name: str):
    root = shared_dir / "clips"
    if not root.is_dir():
        pytest.skip(f"recorded clips not found at {root}")
    seq = next((s for s in read_clips(root) if s.name == name), None)
    assert seq is not None, f"clip {name} missing from {root}"
    return seq


def replay(scene: ClipScene, tmp_path: Path, tracker: FrameTracker | None = None) -> SimSession:
    opts = SimOptions(fps=CLIP_FPS, out_dir=tmp_path, vehicle_params=TETHERED)
    session = SimSession(scene, opts, tracker=tracker)
    with session:
        session.run_for(0.5)  # engage (GUIDED) on the first frames
        session.step(len(scene.paths) - scene.index)
    return session


@pytest.mark.shared
@pytest.mark.parametrize("name", ["car16_1", "truck2"])
def test_yaw_rate_has_the_sign_of_the_target_offset(shared_dir: Path, name: str, tmp_path: Path) -> None:
    seq = load_clip(shared_dir, name)
    scene = ClipScene(seq.frames.paths, seq.gt)
    session = replay(scene, tmp_path)
    width = scene.image_size[0]
    checked = agree = 0
    for r in session.records:
        sp, box = r.get("setpoint"), r.get("box")
        if r.get("follow_state") != "tracking" or not sp or not sp["active"] or box is None:
            continue
        offset = (box[0] + box[2] / 2) - width / 2
        if abs(offset) < 0.05 * width or sp["yaw_rate_rad_s"] == 0.0:
            continue
        checked += 1
        agree += math.copysign(1.0, sp["yaw_rate_rad_s"]) == math.copysign(1.0, offset)
    assert checked >= 10, f"only {checked} frames with a clear offset"
    assert agree / checked >= 0.95, (agree, checked)
    wire = session.autopilot.received_of("SET_POSITION_TARGET_LOCAL_NED")
    assert any(m.fields["yaw_rate"] != 0.0 for m in wire)


@pytest.mark.shared
def test_absent_target_gives_coasting_then_hold_not_commands(shared_dir: Path, tmp_path: Path) -> None:
    seq = load_clip(shared_dir, "car16_1")
    clutter = load_clip(shared_dir, "truck2")
    cut_at, cut_len = 40, 40  # 4 s of a different street: the car is not there
    paths = seq.frames.paths[:cut_at] + clutter.frames.paths[:cut_len] + seq.frames.paths[cut_at:80]
    gt = np.concatenate([seq.gt[:cut_at], np.full((cut_len, 4), np.nan), seq.gt[cut_at:80]])
    scene = ClipScene(paths, gt)
    session = replay(scene, tmp_path)
    recs = [r for r in session.records if r.get("follow_state")]
    absent = [r for r in recs if r["truth_box"] is None]
    assert len(absent) == cut_len
    states = [r["follow_state"] for r in absent]
    assert "tracking" not in states[3:]  # after the supervisor's loss timeout
    assert "coasting" in states and "hold" in states
    hold_t = next(r["t_s"] for r in absent if r["follow_state"] == "hold")
    wire = [
        m
        for m in session.autopilot.received_of("SET_POSITION_TARGET_LOCAL_NED")
        if hold_t + 0.5 <= m.time_s <= absent[-1]["t_s"]
    ]
    velocities = [tuple(m.fields[k] for k in ("vx", "vy", "vz", "yaw_rate")) for m in wire]
    assert velocities
    assert set(velocities) == {(0.0, 0.0, 0.0, 0.0)}  # vx, vy, vz and yaw rate


@pytest.mark.shared
def test_network_in_the_daemon_tracks_as_offline(shared_dir: Path, tmp_path: Path) -> None:
    """The default T-SiamTPN model in the daemon gives the same boxes, hence the same success, as the
    tracker run offline on the same frames (the model card's protocol)."""
    seq = load_clip(shared_dir, "wakeboard7")
    n = 20
    network = NetworkTracker()  # one model for both runs (without shipped weights it is random)
    boxes = []
    for i, path in enumerate(seq.frames.paths[:n]):
        frame = Frame(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB), 0.0, i)
        if i == 0:
            network.initialize(frame, Box(*seq.gt[0]))
        boxes.append(network.track(frame).box.as_tuple())
    network.reset()
    scene = ClipScene(seq.frames.paths[:n], seq.gt[:n])
    session = replay(scene, tmp_path, tracker=network)
    online = {r["frame"]: r["box"] for r in session.records if r.get("box") is not None}
    daemon_boxes = [online.get(i) for i in range(n)]
    assert all(b is not None for b in daemon_boxes)
    diff = np.abs(np.asarray(daemon_boxes) - np.asarray(boxes))
    assert float(diff.max()) < 1.0, diff.max()
    s_online = score_sequence("online", np.asarray(daemon_boxes), seq.gt[:n]).success_auc
    s_offline = score_sequence("offline", np.asarray(boxes), seq.gt[:n]).success_auc
    assert abs(s_online - s_offline) < 0.01


def model_card_scores(preset: str) -> tuple[str, float, dict[str, float]]:
    """The shipped default model's success AUC with ``preset`` from its card: overall (evaluation
    table) and per clip (first column of the per-sequence table, which is for ``preset``)."""
    from tracker.model.weights import default_model_path

    path = default_model_path()
    assert path is not None, "no shipped default model"
    card = path.with_suffix(".md").read_text()
    row = re.search(rf"^\| \*\*{re.escape(path.stem)}\*\* \(`{preset}`[^|]*\| *([0-9.]+) *\|", card, re.M)
    assert row, f"{path.with_suffix('.md').name} has no evaluation row for the `{preset}` preset"
    header = re.search(rf"^\| sequence \(AUC / P@20\) \| {re.escape(path.stem)} `{preset}` \|", card, re.M)
    assert header, f"{path.with_suffix('.md').name} has no per-sequence table for `{preset}`"
    per_clip = {
        m.group(1): float(m.group(2))
        for m in re.finditer(r"^\| (\w+) \| ([0-9.]+) / [0-9.]+ \|", card[header.end() :], re.M)
    }
    return path.stem, float(row.group(1)), per_clip


@pytest.mark.shared
def test_replayed_clips_score_what_the_model_card_says(shared_dir: Path, tmp_path: Path) -> None:
    """Every dev clip through the daemon (default model, the daemon's `follow` preset, one thread):
    the success AUC is the model card's clip by clip, so the card describes what flies.

    The daemon selects the target through the camera protocol (float32 normalised box), so its
    first box differs from the card's by a fraction of a pixel; on a clip where the tracker is at
    the edge of a drift that can flip the outcome (measured with an earlier `follow` window:
    MountainBike6 56.5 in the card, 11.5 through the daemon). The int8 kernels also round
    differently from one CPU to another: the card was measured on an AMD EPYC, and the offline
    evaluation on an Intel Xeon with AMX matches it on 7 of 10 clips (Crossing 60.0 vs 44.6, S0601
    20.0 vs 34.4, truck2 20.0 vs 14.6; mean 56.5 vs 55.6). So: at least 6 of 10 clips within 2
    points, and the mean within 6."""
    name, card_auc, card_clips = model_card_scores("follow")
    root = shared_dir / "clips"
    if not root.is_dir():
        pytest.skip(f"recorded clips not found at {root}")
    network = NetworkTracker(preset="follow", threads=1)
    scores = []
    for seq in read_clips(root):
        network.reset()
        session = replay(ClipScene(seq.frames.paths, seq.gt), tmp_path / seq.name, tracker=network)
        online = {r["frame"]: r["box"] for r in session.records if r.get("box") is not None}
        boxes = [seq.gt[0]]  # the toolkit's protocol: the first line is the initial box
        for i in range(1, len(seq.gt)):
            assert i in online, f"{seq.name}: the daemon reported no box for frame {i}"
            boxes.append(online[i])
        scores.append(score_sequence(seq.name, np.asarray(boxes), seq.gt))
    daemon = {s.name: 100.0 * s.success_auc for s in scores}
    assert set(daemon) == set(card_clips), f"card clips {sorted(card_clips)} vs {sorted(daemon)}"
    agree = [n for n in daemon if abs(daemon[n] - card_clips[n]) <= 2.0]
    assert len(agree) >= len(daemon) - 4, {n: (round(daemon[n], 1), card_clips[n]) for n in daemon}
    auc = 100.0 * aggregate(scores).success_auc
    assert abs(auc - card_auc) <= 6.0, f"daemon {auc:.1f} AUC vs {card_auc:.1f} in the card of {name}"
