"""``companion report LOG``: PNG plots of a run from its frames.jsonl."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from companion.logs import read_jsonl

log = logging.getLogger(__name__)

FOLLOW_STATES = ["disengaged", "acquiring", "tracking", "coasting", "hold", "give_up"]


def _series(records: list[dict[str, Any]], *keys: str) -> list[float]:
    out = []
    for r in records:
        v: Any = r
        for k in keys:
            v = v.get(k) if isinstance(v, dict) else None
        out.append(float(v) if isinstance(v, int | float) else math.nan)
    return out


def render_report(log_path: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write setpoints.png, tracking.png and latency.png next to the log (or into ``out_dir``)."""
    log_path = Path(log_path)
    records = read_jsonl(log_path)
    if not records:
        raise ValueError(f"{log_path} holds no records")
    out = Path(out_dir) if out_dir is not None else log_path.parent
    out.mkdir(parents=True, exist_ok=True)
    t0 = records[0]["t_s"]
    t = [r["t_s"] - t0 for r in records]
    written = []

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    axes[0].plot(t, _series(records, "setpoint", "vx_m_s"), label="vx forward")
    axes[0].plot(t, _series(records, "setpoint", "vy_m_s"), label="vy right")
    axes[0].plot(t, _series(records, "setpoint", "vz_m_s"), label="vz down")
    axes[0].set_ylabel("m/s")
    axes[0].legend(loc="upper right")
    axes[1].plot(t, [math.degrees(v) for v in _series(records, "setpoint", "yaw_rate_rad_s")], color="C3")
    axes[1].set_ylabel("yaw rate deg/s")
    states = [r.get("follow_state") for r in records]
    axes[2].plot(t, [FOLLOW_STATES.index(s) if s in FOLLOW_STATES else math.nan for s in states], ".", ms=2)
    axes[2].set_yticks(range(len(FOLLOW_STATES)), FOLLOW_STATES)
    axes[2].set_xlabel("time s")
    fig.suptitle("control setpoints and follow state")
    fig.tight_layout()
    written.append(out / "setpoints.png")
    fig.savefig(written[-1], dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    axes[0].plot(t, _series(records, "confidence"), ".", ms=2)
    axes[0].set_ylabel("confidence")
    axes[0].set_ylim(-0.05, 1.05)
    axes[1].plot(t, _series(records, "range_m"), label="range estimate")
    axes[1].set_ylabel("m")
    axes[1].legend(loc="upper right")
    axes[2].plot(t, _series(records, "brg_deg"), label="bearing (filtered azimuth)")
    axes[2].set_ylabel("deg")
    axes[2].legend(loc="upper right")
    axes[2].set_xlabel("time s")
    fig.suptitle("tracking and estimates")
    fig.tight_layout()
    written.append(out / "tracking.png")
    fig.savefig(written[-1], dpi=90)
    plt.close(fig)

    lat = [v for v in _series(records, "latency_ms") if math.isfinite(v)]
    fig, ax = plt.subplots(figsize=(8, 4))
    if lat:
        ax.hist(lat, bins=50)
    ax.set_xlabel("capture-to-setpoint latency (ms)")
    ax.set_ylabel("frames")
    fig.tight_layout()
    written.append(out / "latency.png")
    fig.savefig(written[-1], dpi=90)
    plt.close(fig)
    log.info("wrote %s", ", ".join(str(p) for p in written))
    return written
