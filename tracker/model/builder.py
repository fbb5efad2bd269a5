"""Build the network from a config object or a config file."""

from __future__ import annotations

from pathlib import Path

from .config import ModelConfig, load_model_config
from .tsiamtpn import TSiamTPN

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def build_model(cfg: ModelConfig | str | Path | None = None) -> TSiamTPN:
    """A fresh network: ``cfg`` is a :class:`ModelConfig`, a YAML path, or None for the default."""
    if cfg is None:
        cfg = ModelConfig()
    elif not isinstance(cfg, ModelConfig):
        cfg = load_model_config(cfg)
    return TSiamTPN(cfg)
