"""Success and precision plots (OTB / UAV123 style), one curve per tracker, saved as PNG."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

# The object API without pyplot: no GUI backend, no global figure state.
from matplotlib.figure import Figure

from tracker.eval.metrics import (
    CENTER_THRESHOLDS_PX,
    IOU_THRESHOLDS,
    PRECISION_AT_PX,
    AggregateScores,
)


def save_plots(curves: Mapping[str, AggregateScores], out_dir: Path, title: str) -> list[Path]:
    """Write ``success_plot.png`` and ``precision_plot.png``; legends are sorted best first."""
    if not curves:
        raise ValueError("no curves to plot")
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    specs = [
        (
            "success_plot.png",
            "Success plot",
            "overlap threshold",
            IOU_THRESHOLDS,
            "success_curve",
            "success_auc",
        ),
        (
            "precision_plot.png",
            "Precision plot",
            "location error threshold (px)",
            CENTER_THRESHOLDS_PX,
            "precision_curve",
            "precision_20",
        ),
    ]
    for filename, kind, xlabel, xs, curve_attr, summary_attr in specs:
        fig = Figure(figsize=(5.5, 4.5), dpi=120)
        ax = fig.add_subplot()
        ranked = sorted(curves.items(), key=lambda kv: -getattr(kv[1], summary_attr))
        for name, agg in ranked:
            value = 100.0 * getattr(agg, summary_attr)
            ax.plot(xs, getattr(agg, curve_attr), linewidth=2, label=f"{name} [{value:.1f}]")
        if curve_attr == "precision_curve":
            ax.axvline(PRECISION_AT_PX, color="grey", linestyle=":", linewidth=1)
        ax.set_xlim(float(xs[0]), float(xs[-1]))
        ax.set_ylim(0.0, 1.0)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("success rate" if curve_attr == "success_curve" else "precision")
        ax.set_title(f"{kind} of OPE: {title}")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower left" if curve_attr == "success_curve" else "lower right", fontsize=8)
        fig.tight_layout()
        path = out_dir / filename
        fig.savefig(path)
        paths.append(path)
    return paths
