"""``tsiamtpn train``: argument wiring for the training pipeline (also ``python -m tracker.train``)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", required=True, type=Path, help="training preset, configs/train/<preset>.yaml"
    )
    parser.add_argument("--resume", action="store_true", help="continue from <out>/last.pt when it exists")
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (default: output.dir of the config)"
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a preset value, e.g. data.distractor_prob=0.5 or epochs=12 (repeatable;"
        " values as YAML; resuming with other values than the checkpoint's logs a warning)",
    )
    parser.add_argument(
        "--max-steps", type=int, default=None, help="stop after this many steps (a smoke run)"
    )


def run_train(args: argparse.Namespace) -> int:
    """Train per ``args``; returns a process exit code."""
    from tracker.train.config import TrainConfigError, load_train_config, resolve_path
    from tracker.train.trainer import CHECKPOINT, Trainer

    try:
        cfg = load_train_config(args.config, args.overrides)
    except (OSError, TrainConfigError) as exc:
        log.error("%s", exc)
        return 2
    out_dir = Path(args.out) if args.out else resolve_path(cfg.output.dir)
    if not args.resume and (out_dir / CHECKPOINT).is_file():
        # a fresh start there would cut its train.csv/val.csv and overwrite its last.pt
        log.error("%s holds a run (%s): --resume to continue it, or --out another", out_dir, CHECKPOINT)
        return 2
    trainer = Trainer(cfg, out_dir=args.out, resume=args.resume)
    losses = trainer.run(max_steps=args.max_steps)
    if losses and trainer.is_main:
        log.info(
            "%d steps this run, last loss %.4f; %d samples in total",
            len(losses),
            losses[-1],
            trainer.samples_seen,
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tracker.train", description="Train T-SiamTPN (spec §9).")
    add_train_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run_train(args)
