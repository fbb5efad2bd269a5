"""The SiamTPN baseline without weights is one untrained network, the same every run."""

from __future__ import annotations

import torch

from tracker.eval.trackers import _load_network


def test_the_untrained_siamtpn_baseline_is_the_same_network_each_run() -> None:
    """Built unseeded, it scored differently on every run (wakeboard7 AUC 1.49, then 1.63)."""
    first = _load_network(None, baseline=True).state_dict()
    torch.rand(5)  # whatever the caller's random state
    second = _load_network(None, baseline=True).state_dict()
    assert all(torch.equal(first[k], second[k]) for k in first)
