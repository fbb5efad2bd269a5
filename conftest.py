"""Test-wide settings: one quiet torch thread, and the location of ../shared data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO_ROOT = Path(__file__).resolve().parent


def shared_root() -> Path:
    """``$TSIAMTPN_SHARED`` or ``../shared`` beside the repository."""
    return Path(os.environ.get("TSIAMTPN_SHARED", REPO_ROOT.parent / "shared"))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    root = shared_root()
    if not root.is_dir():
        pytest.skip(f"shared data not found at {root} (set TSIAMTPN_SHARED to its location)")
    return root


@pytest.fixture(autouse=True, scope="session")
def _torch_one_thread() -> None:
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)
