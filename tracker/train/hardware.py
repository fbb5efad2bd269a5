"""A one-line description of the machine a run trained on (for checkpoints and model cards)."""

from __future__ import annotations

import os

import torch

from tracker.eval.report import machine_name


def describe_hardware(device: torch.device, world_size: int = 1) -> str:
    """E.g. ``AMD EPYC (2 cores visible), cpu`` or ``… , 4 × NVIDIA H100 (cuda)``."""
    where = f"{machine_name()} ({os.cpu_count()} cores visible)"
    if device.type == "cuda":
        return f"{where}, {world_size} × {torch.cuda.get_device_name(device)} (cuda)"
    return f"{where}, cpu" + (f", {world_size} processes" if world_size > 1 else "")
