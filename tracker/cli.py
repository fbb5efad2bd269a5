"""``tsiamtpn``: the tracker's command line (info, eval, bench, probe, train, export)."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any

from .model import ConfigError, build_model, load_model_config
from .model.builder import CONFIG_DIR

logger = logging.getLogger("tsiamtpn")

#: subcommand → (module, add-arguments function, run function), imported only when used.
_DELEGATED = {
    "eval": ("tracker.eval.cli", "add_eval_arguments", "run_eval", "evaluate trackers on a dataset folder"),
    "bench": ("tracker.eval.cli", "add_bench_arguments", "run_bench", "tracker-only latency and FPS"),
    "probe": (
        "tracker.eval.cli",
        "add_probe_arguments",
        "run_probe",
        "how the network scores targets on their own frames",
    ),
    "compare": (
        "tracker.eval.cli",
        "add_compare_arguments",
        "run_compare",
        "is one evaluation run ahead of another: a paired bootstrap over sequences",
    ),
    "train": ("tracker.train.cli", "add_train_arguments", "run_train", "train the network"),
}


def _load_model(args: argparse.Namespace) -> Any:
    if args.weights:
        from .model.weights import load_model

        return load_model(args.weights)[0]
    return build_model(load_model_config(args.config))


def _cmd_info(args: argparse.Namespace) -> int:
    from .model.complexity import model_info

    info = model_info(_load_model(args))
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    p, m = info["params"], info["macs_per_frame_parts"]
    fusion = f"{info['fusion']} × {info['num_templates']}"
    print(f"model {info['name']}: backbone {info['backbone']}, fusion {fusion}")
    print(f"parameters: {info['params_total']:,} total, {info['params_trainable']:,} trainable")
    for part in ("backbone", "bottleneck", "tpn", "fusion", "head"):
        print(f"  {part:<10} {p[part]:>10,} params   {m[part] / 1e9:7.3f} GMACs/frame")
    print(f"MACs per tracked frame: {info['macs_per_frame'] / 1e9:.3f} G; per template: "
          f"{info['macs_per_template'] / 1e9:.3f} G")  # fmt: skip
    for name, shape in info["shapes"].items():
        print(f"  {name:<17} {tuple(shape)}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .model.export import export_onnx

    tpath, fpath = export_onnx(_load_model(args), args.out)
    print(f"wrote {tpath} and {fpath}")
    return 0


def _model_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=str(CONFIG_DIR / "tsiamtpn.yaml"), help="model config YAML")
    p.add_argument("--weights", default=None, help="safetensors weights (their own config is used)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tsiamtpn", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="parameters, MACs and shapes of a model config")
    _model_arguments(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_info)
    p = sub.add_parser("export", help="ONNX graphs for template encoding and the per-frame path")
    _model_arguments(p)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_cmd_export)
    for name, (module, add_fn, run_fn, help_text) in _DELEGATED.items():
        p = sub.add_parser(name, help=help_text)
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            p.set_defaults(func=_unavailable(name, exc))
            continue
        getattr(mod, add_fn)(p)
        p.set_defaults(func=getattr(mod, run_fn))
    return parser


def _unavailable(name: str, exc: Exception) -> Callable[[argparse.Namespace], int]:
    def run(_: argparse.Namespace) -> int:
        print(f"tsiamtpn {name}: not available in this installation ({exc})", file=sys.stderr)
        return 2

    return run


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.func(args))
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        print(f"tsiamtpn {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. --json naming a folder, a full disk: a line, not a traceback
        print(f"tsiamtpn {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
