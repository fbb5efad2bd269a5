"""``companion demo`` / ``companion run`` in the simulator / ``companion soak``.

Fake autopilot + rendered world + the real daemon, closed loop over loopback UDP. Nothing here
touches the network or files outside the repository and the output folder.
"""

from __future__ import annotations

import json
import logging
import math
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from companion.config import Config, load_config
from companion.report import render_report
from companion.sim import SimOptions, SimSession
from companion.sim_world import WorldScene, demo_scene, loop_scene

log = logging.getLogger(__name__)

SETTLE_S = 8.0  # distance statistics start this long after the target was selected


@dataclass(frozen=True)
class DemoOptions:
    out_dir: Path = Path("demo-out")
    duration_s: float = 60.0
    personality: str = "arducopter"
    tracker: str = "tsiamtpn"
    scenario: str = "walker"
    speed: float = 1.0
    stepped: bool = False
    video: bool = True
    overrides: list[str] = field(default_factory=list)  # daemon config, "section.option=value"


def summarize(
    session: SimSession, scene: WorldScene, follow_distance_m: float, wall_s: float, simulated_s: float
) -> dict[str, Any]:
    """The numbers the demo prints: target in frame, follow-distance error, tracker rate, states;
    ``wall_s`` and ``simulated_s`` the flight's (the connection before it not counted)."""
    recs = [r for r in session.records if r.get("follow_state") is not None]
    if not recs:
        return {"completed": False, "error": "the target was never selected"}
    t_sel = recs[0]["t_capture_s"]
    in_frame = sum(r["truth_box"] is not None for r in recs) / len(recs)
    errors = []
    for r in recs:
        v = r.get("vehicle")
        if r["t_capture_s"] < t_sel + SETTLE_S or v is None:
            continue
        n, e, _ = scene.target_position_ned_m(r["t_capture_s"])
        errors.append(math.hypot(v["north_m"] - n, v["east_m"] - e) - follow_distance_m)
    # Stepped time stands still while the tracker runs: latencies there are 0 by construction.
    lat = [] if session.opts.stepped else [r["latency_ms"] for r in recs if r.get("latency_ms") is not None]
    d = session.daemon
    frames = d.frames_processed
    states = [text for _, text in d.state_changes]
    return {
        "completed": True,
        "tracker": session.running.tracker.name if session.running else "?",
        "personality": session.opts.personality,
        "simulated_s": round(simulated_s, 2),
        "wall_s": round(wall_s, 2),
        "frames_processed": frames,
        "in_frame_ratio": round(in_frame, 4),
        "distance_rms_m": round(math.sqrt(float(np.mean(np.square(errors)))), 3) if errors else None,
        "distance_max_m": round(float(np.max(np.abs(errors))), 3) if errors else None,
        "follow_distance_m": follow_distance_m,
        "tracker_fps": round(frames / wall_s, 2) if wall_s > 0 else None,
        "tracker_ms_mean": round(1000 * d.tracker_time_s / max(frames, 1), 1),
        "latency_ms_p50": round(float(np.percentile(lat, 50)), 1) if lat else None,
        "latency_ms_p95": round(float(np.percentile(lat, 95)), 1) if lat else None,
        "setpoints_sent": d.setpoints_sent,
        "zero_setpoints_sent": d.zero_setpoints_sent,
        "final_state": d.state.value,
        "state_changes": states,
    }


def print_summary(summary: dict[str, Any]) -> None:
    if not summary.get("completed"):
        print(f"demo did not complete: {summary.get('error')}")
        return
    lines = [
        f"tracker:            {summary.get('tracker')}",
        f"autopilot:          fake {summary.get('personality')}",
        f"simulated / wall:   {summary.get('simulated_s')} s / {summary.get('wall_s')} s",
        f"target in frame:    {100 * summary.get('in_frame_ratio', 0):.1f} %",
        f"distance error:     RMS {summary.get('distance_rms_m')} m, max {summary.get('distance_max_m')} m "
        f"(goal {summary.get('follow_distance_m')} m, after {SETTLE_S:.0f} s)",
        f"tracker rate:       {summary.get('tracker_fps')} frames/s, "
        f"{summary.get('tracker_ms_mean')} ms/frame",
        "capture->setpoint:  "
        + (
            f"p50 {summary['latency_ms_p50']} ms, p95 {summary['latency_ms_p95']} ms"
            if summary.get("latency_ms_p50") is not None
            else "not measured (stepped time stands still while the tracker runs)"
        ),
        "state changes:",
        *[f"  {s}" for s in summary.get("state_changes", [])],
    ]
    print("\n".join(lines))


def _run(session: SimSession, duration_s: float, progress: str) -> tuple[float, float]:
    """Fly ``duration_s`` simulated seconds (less if the daemon ends): (wall, simulated) seconds.
    Counted on the simulated clock: a stepped run advances in whole frames, 0.48 s per 0.5 s asked
    at 25 fps (a 30 s demo had flown 28.8 s)."""
    t0, sim_t0 = time.monotonic(), session.clock.now_s()

    def flown_s() -> float:
        return session.clock.now_s() - sim_t0

    with tqdm(total=round(duration_s), desc=progress, unit="sim s") as bar:
        while flown_s() < duration_s - 1e-6 and session.exit_code is None and session.daemon_alive:
            session.run_for(min(0.5, duration_s - flown_s()))
            bar.update(min(round(flown_s()), bar.total) - bar.n)
    return time.monotonic() - t0, flown_s()


def run_demo(opts: DemoOptions) -> dict[str, Any]:
    out = Path(opts.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    started = time.time() - 1.0  # file times can round down
    scene = demo_scene(opts.scenario)
    overrides = [] if opts.scenario == "walker" else ["control.range={default_class: car}"]
    overrides += opts.overrides
    sim = SimOptions(
        personality=opts.personality,
        tracker=opts.tracker,
        stepped=opts.stepped,
        speed=opts.speed,
        out_dir=out,
        video=opts.video,
        overrides=overrides,
    )
    with SimSession(scene, sim) as session:
        follow_m = session.config.control.get("follow", {}).get("follow_distance_m", 10.0)
        wall_s, simulated_s = _run(session, opts.duration_s, "demo")
    summary = summarize(session, scene, float(follow_m), wall_s, simulated_s)
    plots = (
        [str(p) for p in render_report(out / "frames.jsonl", out)] if (out / "frames.jsonl").is_file() else []
    )
    # this run's files only, once each (a folder used before had listed an earlier run's video,
    # and every plot twice)
    written = {str(p) for p in out.iterdir() if p.is_file() and p.stat().st_mtime >= started}
    summary["outputs"] = sorted(written | set(plots) | {str(out / "summary.json")})
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print_summary(summary)
    return summary


def run_sim(cfg: Config, install_signals: Callable[[Callable[[str], None]], None]) -> int:
    """``companion run`` with ``camera.source: sim`` / ``mavlink.url: sim``: the daemon with this
    config against the simulator, until ``daemon.duration_s`` or a signal."""
    scene = demo_scene(
        "walker",
        cfg.camera.width_px or 1280,
        cfg.camera.height_px or 720,
        hfov_deg=cfg.camera.hfov_deg,  # the simulated camera is the configured one
        mount_pitch_deg=cfg.camera.mount_pitch_deg,
    )
    sim = SimOptions(
        tracker=cfg.tracker.kind,
        stepped=False,
        out_dir=Path(cfg.output.dir),
        video=cfg.output.video,
        operator_url=cfg.mavlink.operator_url,
        auto_select=cfg.daemon.auto_select,
        fps=cfg.camera.fps,  # the option text says it paces the simulator: it does
        personality="px4" if cfg.mavlink.autopilot == "px4" else "arducopter",
    )
    print(
        "companion: camera.source/mavlink.url are 'sim': running against the simulator "
        "(fake autopilot + rendered world). Set them for a real vehicle (docs/deployment.md)."
    )
    with SimSession(scene, sim, base=cfg) as session:
        install_signals(session.daemon.request_stop)
        # a daemon thread that died of an exception sets no exit code: this loop had spun at
        # full CPU for ever, deaf to SIGTERM
        while session.exit_code is None and session.daemon_alive:
            session.run_for(0.5)
    if session.exit_code is None:
        log.error("the daemon thread ended without an exit code (see the traceback above)")
        return 1
    return session.exit_code


def rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_soak(
    minutes: float = 30.0, speed: float = 4.0, out_dir: Path = Path("runs/soak"), tracker: str = "oracle"
) -> dict[str, Any]:
    """A long flight after a walker going round an oval; memory and latency must not grow."""
    out_dir.mkdir(parents=True, exist_ok=True)
    duration_s = minutes * 60.0
    scene: WorldScene = loop_scene(duration_s + 10.0)
    # only recent per-frame records stay in memory, so the soak itself does not grow
    # and the fake autopilot's message records (test instrumentation, same process) stay small
    sim = SimOptions(
        tracker=tracker,
        stepped=False,
        speed=speed,
        out_dir=out_dir,
        records_limit=2000,
        autopilot_record_limit=2000,
    )
    samples: list[tuple[float, float]] = []
    # the first third's latencies, taken when it ends: the daemon keeps only the newest 100k (66 min
    # at 25 fps), and a longer soak compared two late stretches, blind to growth since the start
    first: list[float] = []
    with SimSession(scene, sim, base=_soak_config(out_dir)) as session:
        t0 = time.monotonic()
        with tqdm(total=round(minutes), desc="soak", unit="sim min") as bar:
            while session.clock.now_s() < duration_s and session.exit_code is None:
                session.run_for(10.0)
                samples.append((session.clock.now_s(), rss_mb()))
                if not first and session.clock.now_s() >= duration_s / 3:
                    first = list(session.daemon.latencies_ms)
                bar.update(int(session.clock.now_s() // 60) - bar.n)
        wall_s = time.monotonic() - t0
        lat = list(session.daemon.latencies_ms)
        frames = session.daemon.frames_processed
        state = session.daemon.state.value
    if not first:  # ended before its first third
        first = lat[: max(1, len(lat) // 3)]
    last = lat[-max(1, len(first)) :]
    mem = [m for _, m in samples]
    early_mem = float(np.median(mem[1 : max(2, len(mem) // 3)])) if len(mem) > 2 else mem[0]
    late_mem = float(np.median(mem[-max(1, len(mem) // 3) :]))
    result = {
        "simulated_min": round(session.clock.now_s() / 60.0, 2),
        "wall_min": round(wall_s / 60.0, 2),
        "tracker": tracker,
        "frames_processed": frames,
        "final_state": state,
        "latency_ms_p95_first_third": round(float(np.percentile(first, 95)), 2),
        "latency_ms_p95_last_third": round(float(np.percentile(last, 95)), 2),
        "rss_mb_early": round(early_mem, 1),
        "rss_mb_late": round(late_mem, 1),
        "rss_mb_max": round(max(mem), 1),
    }
    result["passed"] = bool(
        state == "following"
        and result["rss_mb_late"] - result["rss_mb_early"] < 25.0
        and result["latency_ms_p95_last_third"] <= 1.5 * result["latency_ms_p95_first_third"] + 2.0
    )
    (out_dir / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def _soak_config(out_dir: Path) -> Config:
    # no per-frame log or video: a 30 min log would itself be the memory/disk growth
    return load_config(None, ["output.jsonl=false", "output.video=false", f"output.dir={out_dir}"])
