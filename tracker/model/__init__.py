"""T-SiamTPN network (spec §1–§6): backbones, pooling attention, TPN, fusion, head."""

from .builder import build_model
from .config import ConfigError, ModelConfig, load_model_config, model_config_from_dict
from .tsiamtpn import TSiamTPN

__all__ = [
    "ConfigError",
    "ModelConfig",
    "TSiamTPN",
    "build_model",
    "load_model_config",
    "model_config_from_dict",
]
