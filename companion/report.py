"""``companion report LOG``: PNG plots of a run from its frames.jsonl."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from companion.logs import iter_jsonl

log = logging.getLogger(__name__)

FOLLOW_STATES = ["disengaged", "acquiring", "tracking", "coasting", "hold", "give_up"]


# the plotted fields of a frames.jsonl record: (column, path of keys)
COLUMNS = {
    "vx": ("setpoint", "vx_m_s"),
    "vy": ("setpoint", "vy_m_s"),
    "vz": ("setpoint", "vz_m_s"),
    "yaw_rate": ("setpoint", "yaw_rate_rad_s"),
    "confidence": ("confidence",),
    "range_m": ("range_m",),
    "brg_deg": ("brg_deg",),
    "latency_ms": ("latency_ms",),
}


def _number(record: dict[str, Any], keys: tuple[str, ...]) -> float:
    v: Any = record
    for k in keys:
        v = v.get(k) if isinstance(v, dict) else None
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def read_columns(log_path: Path) -> tuple[list[float], dict[str, list[float]], list[Any]]:
    """Times, the plotted numbers and the follow states of a log, read line by line and kept as
    numbers only (the whole parsed log of a 15-minute run took 400 MB). Records without a finite
    ``t_s`` (not written by the daemon) are skipped, counted in one warning."""
    t: list[float] = []
    columns: dict[str, list[float]] = {name: [] for name in COLUMNS}
    states: list[Any] = []
    skipped = 0
    for _, record in iter_jsonl(log_path):
        t_s = _number(record, ("t_s",)) if isinstance(record, dict) else math.nan
        if not math.isfinite(t_s):
            skipped += 1
            continue
        t.append(t_s)
        for name, keys in COLUMNS.items():
            columns[name].append(_number(record, keys))
        states.append(record.get("follow_state"))
    if skipped:
        log.warning("%s: %d records without a time skipped", log_path, skipped)
    return t, columns, states


def render_report(log_path: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write setpoints.png, tracking.png and latency.png next to the log (or into ``out_dir``)."""
    log_path = Path(log_path)
    times, columns, states = read_columns(log_path)
    if not times:
        raise ValueError(f"{log_path} holds no records")
    out = Path(out_dir) if out_dir is not None else log_path.parent
    out.mkdir(parents=True, exist_ok=True)
    t = [v - times[0] for v in times]
    written = []

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    axes[0].plot(t, columns["vx"], label="vx forward")
    axes[0].plot(t, columns["vy"], label="vy right")
    axes[0].plot(t, columns["vz"], label="vz down")
    axes[0].set_ylabel("m/s")
    axes[0].legend(loc="upper right")
    axes[1].plot(t, [math.degrees(v) for v in columns["yaw_rate"]], color="C3")
    axes[1].set_ylabel("yaw rate deg/s")
    axes[2].plot(t, [FOLLOW_STATES.index(s) if s in FOLLOW_STATES else math.nan for s in states], ".", ms=2)
    axes[2].set_yticks(range(len(FOLLOW_STATES)), FOLLOW_STATES)
    axes[2].set_xlabel("time s")
    fig.suptitle("control setpoints and follow state")
    fig.tight_layout()
    written.append(out / "setpoints.png")
    fig.savefig(written[-1], dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    axes[0].plot(t, columns["confidence"], ".", ms=2)
    axes[0].set_ylabel("confidence")
    axes[0].set_ylim(-0.05, 1.05)
    axes[1].plot(t, columns["range_m"], label="range estimate")
    axes[1].set_ylabel("m")
    axes[1].legend(loc="upper right")
    axes[2].plot(t, columns["brg_deg"], label="bearing (filtered azimuth)")
    axes[2].set_ylabel("deg")
    axes[2].legend(loc="upper right")
    axes[2].set_xlabel("time s")
    fig.suptitle("tracking and estimates")
    fig.tight_layout()
    written.append(out / "tracking.png")
    fig.savefig(written[-1], dpi=90)
    plt.close(fig)

    lat = [v for v in columns["latency_ms"] if math.isfinite(v)]
    fig, ax = plt.subplots(figsize=(8, 4))
    if lat:
        ax.hist(lat, bins=50)
    else:  # a stepped simulation's clock stands still while the daemon computes: none is logged
        ax.text(
            0.5, 0.5, "no latency logged (not measured in stepped time)", ha="center", transform=ax.transAxes
        )
    ax.set_xlabel("capture-to-setpoint latency (ms)")
    ax.set_ylabel("frames")
    fig.tight_layout()
    written.append(out / "latency.png")
    fig.savefig(written[-1], dpi=90)
    plt.close(fig)
    log.info("wrote %s", ", ".join(str(p) for p in written))
    return written
