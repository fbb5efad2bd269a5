"""Export a training checkpoint to shipped weights (fp16 safetensors) and write its model card.

    python -m tracker.train.export runs/local-mnv2/best.pt --name tsiamtpn-mnv2-local \
        [--eval-table eval.md] [--notes notes.md]

The card records data, samples seen, wall time, hardware, throughput, held-out validation and the
SHA-256 that ``tracker.model.weights.load_default_model`` checks.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
from pathlib import Path
from typing import Any

import torch
import yaml

from tracker.model import build_model, model_config_from_dict
from tracker.model.weights import WEIGHTS_DIR, save_weights
from tracker.train.config import PhaseConfig, active_phase
from tracker.train.hardware import describe_hardware
from tracker.train.lineage import LINEAGE_KEY, roots_of_checkpoint

log = logging.getLogger(__name__)


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def trained_crop_sizes(state: dict[str, Any]) -> tuple[int, int] | None:
    """(template, search) crop sizes of the curriculum phase the checkpoint's last step ran in."""
    phases = [PhaseConfig(**p) for p in state.get("config", {}).get("phases") or []]
    if not phases:
        return None
    phase = active_phase(phases, last_trained_epoch(state))
    return phase.template_size, phase.search_size


def last_trained_epoch(state: dict[str, Any]) -> int:
    """The epoch of the checkpoint's last step: ``epoch`` itself when steps of it were taken (a
    mid-epoch save), else the one before (an epoch's end advances ``epoch`` and zeroes the step)."""
    epoch = int(state["epoch"])
    return epoch if int(state["step_in_epoch"]) > 0 else max(epoch - 1, 0)


def load_checkpoint_model(path: Path) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The model of a training checkpoint (its own config, no ImageNet reload) and the raw state.

    The model config records the crop sizes the weights were last trained at (the run-time
    default for them), which a curriculum may have changed from the model file's."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    mcfg = dict(state["model_config"])
    mcfg["backbone"] = {**mcfg["backbone"], "pretrained": None}
    sizes = trained_crop_sizes(state)
    if sizes is not None:
        mcfg["template_size"], mcfg["search_size"] = sizes
    model = build_model(model_config_from_dict(mcfg))
    model.load_state_dict(state["model"])
    return model.eval(), state


def _phase_rates(rows: list[dict[str, str]], cfg: dict[str, Any]) -> list[str]:
    """Median logged samples/s per curriculum phase."""
    out = []
    phases = cfg["phases"]
    for i, ph in enumerate(phases):
        end = phases[i + 1]["start_epoch"] if i + 1 < len(phases) else 10**9
        rates = sorted(float(r["samples_per_s"]) for r in rows if ph["start_epoch"] <= int(r["epoch"]) < end)
        if rates:
            out.append(
                f"| {ph['start_epoch']} | {ph['template_size']}/{ph['search_size']} | {ph['batch_size']} | "
                f"{'frozen' if ph['freeze_backbone'] else 'trained'} | {rates[len(rates) // 2]:.2f} |"
            )
    return out


def model_card(
    name: str,
    sha256: str,
    size_bytes: int,
    ckpt: Path,
    state: dict[str, Any],
    n_params: int,
    eval_table: str | None,
    notes: str | None,
) -> str:
    cfg = state["config"]
    mcfg = state["model_config"]
    # the sizes the weights were last trained at, as load_checkpoint_model builds them
    crops = trained_crop_sizes(state) or (mcfg["template_size"], mcfg["search_size"])
    run_dir = ckpt.parent
    # The run's current config: its phases are the ones the logged throughput rows ran under.
    run_yaml = run_dir / "config.yaml"
    run_cfg = yaml.safe_load(run_yaml.read_text()) if run_yaml.is_file() else cfg
    train_rows = _read_csv(run_dir / "train.csv")
    val_rows = _read_csv(run_dir / "val.csv")
    threads = cfg["runtime"]["threads"] or torch.get_num_threads()
    datasets = "\n".join(
        f"  - `{d['kind']}` `{d['root']}` ratio {d['ratio']}"
        + (f", excluding {', '.join(d['exclude'])}" if d["exclude"] else "")
        for d in cfg["data"]["datasets"]
    )
    held_out = ", ".join(n for d in cfg["val"]["datasets"] for n in (d["include"] or [])) or "none"
    lines = [
        f"# {name}",
        "",
        f"T-SiamTPN ({mcfg['fusion']['kind']} fusion, {mcfg['fusion']['num_templates']} templates, "
        f"{mcfg['tpn']['blocks']} TPN blocks) with a `{mcfg['backbone']['name']}` backbone, "
        f"{n_params:,} parameters, crops {crops[0]}/{crops[1]}.",
        "",
        f"- File: `{name}.safetensors`, fp16, {size_bytes / 1e6:.1f} MB",
        f"- SHA-256: {sha256}",
        f"- Checkpoint: `{ckpt}` (after {state['epoch']} epochs, step {state['global_step']})",
        "",
        "## Training",
        "",
        f"- Run: `{cfg['name']}`; sampler `{cfg['data']['sampler']}` (gap {cfg['data']['max_gap']}); "
        f"AdamW lr {cfg['optim']['lr']:g} (backbone ×{cfg['optim']['backbone_lr_scale']:g}), "
        f"weight decay {cfg['optim']['weight_decay']:g}, grad clip {cfg['optim']['grad_clip']:g}, "
        f"AMP {cfg['runtime']['amp']}.",
        "- Data (never `../shared/clips`, the evaluation set):",
        datasets,
        f"- Held out for validation: {held_out}",
        f"- Samples seen: {state['samples_seen']:,}",
        (
            f"- Wall time: {state['wall_seconds'] / 3600:.2f} h "
            f"({state['train_seconds'] / 3600:.2f} h in optimisation steps)"
            if "wall_seconds" in state
            else f"- Time in optimisation steps: {state['train_seconds'] / 3600:.2f} h "
            "(wall clock not recorded by the code version that wrote this checkpoint)"
        ),
        f"- Hardware: {state.get('hardware') or describe_hardware(torch.device('cpu'))}; {threads} torch "
        f"threads + {cfg['runtime']['num_workers']} data worker(s)",
        "",
        "Throughput of the whole run (median of logged windows, samples/s):",
        "",
        "| from epoch | template/search | batch | backbone | samples/s |",
        "| ---: | --- | ---: | --- | ---: |",
        *_phase_rates(train_rows, run_cfg),
        "",
        "## Held-out validation of the whole run (held-out training sequences, crops as in training)",
        "",
        "| epoch | samples | loss | mean IoU of top box | IoU > 0.5 | mean IoU, templates swapped |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
        *(
            f"| {r['epoch']} | {int(r['samples']):,} | {float(r['loss']):.3f} | {float(r['iou']):.3f} | "
            f"{float(r['sr50']):.3f} | {_cell(r.get('iou_swapped'))} |"
            for r in val_rows
        ),
        "",
        "## Evaluation on `../shared/clips`",
        "",
        eval_table.strip() if eval_table else "Not measured for this file yet.",
        "",
    ]
    if notes:
        lines += ["## Notes", "", notes.strip(), ""]
    return "\n".join(lines)


def _cell(value: str | None) -> str:
    """A CSV value as a table cell: 3 decimals, or "–" where the run did not log it."""
    return f"{float(value):.3f}" if value else "–"


def export(
    ckpt: Path,
    name: str,
    out_dir: Path = WEIGHTS_DIR,
    eval_table: str | None = None,
    notes: str | None = None,
) -> tuple[Path, str]:
    """Write ``<out_dir>/<name>.safetensors`` (fp16) and ``<name>.md``; returns (path, SHA-256)."""
    model, state = load_checkpoint_model(ckpt)
    path = out_dir / f"{name}.safetensors"
    extra = {"samples_seen": str(state["samples_seen"]), "checkpoint": str(ckpt)}
    roots = roots_of_checkpoint(state)
    if roots is not None:  # no record stays no record (an empty list would read as clean)
        extra[LINEAGE_KEY] = json.dumps(roots)
    # Weights and card are both made before either replaces an earlier export: a card that fails
    # to render must not leave new weights beside an old card (its SHA-256 would refuse them).
    staged = path.with_name(path.name + ".new")
    card_path = path.with_suffix(".md")
    staged_card = card_path.with_name(card_path.name + ".new")
    try:
        sha = save_weights(model, staged, dtype=torch.float16, extra=extra)  # type: ignore[arg-type]
        n_params = sum(p.numel() for p in model.parameters())
        card = model_card(name, sha, staged.stat().st_size, ckpt, state, n_params, eval_table, notes)
        staged_card.write_text(card, encoding="utf-8")
        os.replace(staged, path)
        os.replace(staged_card, card_path)
    finally:
        staged.unlink(missing_ok=True)
        staged_card.unlink(missing_ok=True)
    log.info("wrote %s (%.1f MB, SHA-256 %s) and its card", path, path.stat().st_size / 1e6, sha)
    return path, sha


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Export a training checkpoint to fp16 safetensors + card.")
    parser.add_argument("checkpoint", type=Path, help="e.g. runs/local-mnv2/best.pt")
    parser.add_argument("--name", required=True, help="weights name, e.g. tsiamtpn-mnv2-local")
    parser.add_argument("--out-dir", type=Path, default=WEIGHTS_DIR)
    parser.add_argument("--eval-table", type=Path, default=None, help="markdown table for the card")
    parser.add_argument("--notes", type=Path, default=None, help="markdown notes for the card")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    export(
        args.checkpoint,
        args.name,
        args.out_dir,
        args.eval_table.read_text() if args.eval_table else None,
        args.notes.read_text() if args.notes else None,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
