"""A one-line description of the machine a run trained on (for checkpoints and model cards)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def describe_hardware(device: torch.device, world_size: int = 1) -> str:
    """E.g. ``AMD EPYC (2 cores visible), cpu`` or ``… , 4 × NVIDIA H100 (cuda)``."""
    where = f"{cpu_name()} ({os.cpu_count()} cores visible)"
    if device.type == "cuda":
        return f"{where}, {world_size} × {torch.cuda.get_device_name(device)} (cuda)"
    return f"{where}, cpu" + (f", {world_size} processes" if world_size > 1 else "")
