"""Tracker-only latency at 1280×720: warm ``track`` latency (p50, p95), FPS, and initialisation
(template encoding) latency reported separately.

Frames are synthetic (a textured target gliding over a textured background), made before timing
starts, so decoding and I/O never enter the numbers. Trackers run in interleaved blocks of frames,
so a slow spell of a shared machine hits all of them alike and their ratio holds.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from tqdm import tqdm

from tracker.eval.trackers import Tracker

log = logging.getLogger(__name__)

FRAME_W, FRAME_H = 1280, 720
TARGET_W, TARGET_H = 96, 64


@dataclass(frozen=True)
class BenchResult:
    """Latency figures of one tracker, in milliseconds."""

    frames: int
    track_ms_p50: float
    track_ms_p95: float
    track_ms_mean: float
    init_ms_p50: float
    init_ms_p95: float
    inits: int

    @property
    def fps(self) -> float:
        return 1000.0 / self.track_ms_mean


def synthetic_clip(
    n_frames: int, seed: int = 0
) -> tuple[list[np.ndarray], list[tuple[float, float, float, float]]]:
    """RGB 1280×720 frames with a textured target on a smooth path, and the target's boxes."""
    if n_frames < 2:
        raise ValueError("need at least 2 frames")
    rng = np.random.default_rng(seed)
    background = cv2.GaussianBlur(rng.integers(0, 256, (FRAME_H, FRAME_W, 3), dtype=np.uint8), (0, 0), 3)
    cells = rng.integers(0, 256, (TARGET_H // 8, TARGET_W // 8, 3), dtype=np.uint8)
    target = cv2.resize(cells, (TARGET_W, TARGET_H), interpolation=cv2.INTER_NEAREST)
    frames, boxes = [], []
    for i in range(n_frames):
        phase = 2.0 * np.pi * i / n_frames
        x = int(FRAME_W / 2 - TARGET_W / 2 + 200 * np.sin(phase))
        y = int(FRAME_H / 2 - TARGET_H / 2 + 100 * np.sin(2 * phase))
        frame = background.copy()
        frame[y : y + TARGET_H, x : x + TARGET_W] = target
        frames.append(frame)
        boxes.append((float(x), float(y), float(TARGET_W), float(TARGET_H)))
    return frames, boxes


def _percentile_ms(samples_s: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples_s) * 1000.0, q))


def bench(
    trackers: Mapping[str, Tracker],
    frames: int = 200,
    warmup: int = 20,
    inits: int = 10,
    block: int = 10,
    clip_frames: int = 60,
    show_progress: bool = True,
) -> dict[str, BenchResult]:
    """Time each tracker on the same synthetic clip; ``frames`` timed ``track`` calls each."""
    if frames < 1 or warmup < 0 or inits < 1 or block < 1:
        raise ValueError("frames, inits and block must be positive and warmup non-negative")
    clip, boxes = synthetic_clip(clip_frames)
    built = dict(trackers)
    init_times: dict[str, list[float]] = {n: [] for n in built}
    track_times: dict[str, list[float]] = {n: [] for n in built}
    cursor = dict.fromkeys(built, 0)

    def next_frame(name: str) -> np.ndarray:
        cursor[name] = (cursor[name] + 1) % clip_frames
        return clip[cursor[name]]

    with tqdm(total=len(built) * (inits + warmup + frames), desc="bench", disable=not show_progress) as bar:
        for _ in range(inits):
            for name, trk in built.items():
                t0 = time.perf_counter()
                trk.initialize(clip[0], boxes[0])
                init_times[name].append(time.perf_counter() - t0)
                cursor[name] = 0
                bar.update(1)
        for name, trk in built.items():
            for _ in range(warmup):
                trk.track(next_frame(name))
                bar.update(1)
        done = 0
        while done < frames:
            n = min(block, frames - done)
            for name, trk in built.items():
                for _ in range(n):
                    frame = next_frame(name)
                    t0 = time.perf_counter()
                    trk.track(frame)
                    track_times[name].append(time.perf_counter() - t0)
                    bar.update(1)
            done += n
    return {
        name: BenchResult(
            frames=len(track_times[name]),
            track_ms_p50=_percentile_ms(track_times[name], 50),
            track_ms_p95=_percentile_ms(track_times[name], 95),
            track_ms_mean=float(np.mean(track_times[name]) * 1000.0),
            init_ms_p50=_percentile_ms(init_times[name], 50),
            init_ms_p95=_percentile_ms(init_times[name], 95),
            inits=len(init_times[name]),
        )
        for name in built
    }
