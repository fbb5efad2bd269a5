"""The first-frame classifier fit: labels, the logistic regression, and the tracker's use of it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.runtime.fakes import Peak, ScriptedBackend
from tracker.runtime.backend import foreground_probability, sigmoid
from tracker.runtime.classifier_fit import fit_classifier, grid_labels
from tracker.runtime.config import TrackerConfig, TrackerConfigError, load_tracker_config, with_overrides
from tracker.runtime.tracker import TSiamTPNTracker
from tracker.types import TrackState

W, H = 320, 240
BOX = (100.0, 80.0, 40.0, 40.0)
BLIND = (np.zeros(2), -5.0)  # scores every point sigmoid(−5) ≈ 0.0067: a network blind to the target


def frame(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def test_grid_labels_mark_the_points_well_inside_the_box() -> None:
    # 4×4 grid, centres at 0.125, 0.375, 0.625, 0.875; box x 0.3–0.7, y 0.1–0.9.
    labels = grid_labels((0.3, 0.1, 0.7, 0.9), 4).reshape(4, 4)
    # Columns 1 and 2 (x 0.375, 0.625): centerness x = 0.075/0.325 ≈ 0.23; rows 0 and 3 (y 0.125,
    # 0.875): y = 0.025/0.775 ≈ 0.032, product 0.0074 ≤ 0.01 → 0; rows 1, 2: y = 0.275/0.525 → 1.
    expected = np.zeros((4, 4))
    expected[1:3, 1:3] = 1.0
    np.testing.assert_array_equal(labels, expected)
    assert grid_labels((1.2, 0.0, 1.5, 1.0), 4).sum() == 0  # a box outside the crop: no positives


def test_sigmoid_is_finite_for_large_logits() -> None:
    z = np.array([-1e4, -30.0, 0.0, 30.0, 1e4])
    p = sigmoid(z)
    assert np.isfinite(p).all() and p[0] == 0.0 and p[2] == 0.5 and p[-1] == 1.0


def test_sigmoid_of_a_non_finite_logit_is_nan_not_certainty() -> None:
    p = sigmoid(np.array([np.inf, -np.inf, np.nan, 1.0]))
    assert np.isnan(p[:3]).all() and p[3] == pytest.approx(0.731, abs=1e-3)
    probability = foreground_probability(np.array([[[[np.inf, 1.0]]]]))
    assert np.isnan(probability[0]) and np.isfinite(probability[1])


def test_infinite_hidden_features_are_a_miss_not_a_perfect_lock(monkeypatch: pytest.MonkeyPatch) -> None:
    """A backend gone numerically wrong after the fit (+inf features) read as confidence 1.0."""
    tracker = fitted({"steps": 300, "learning_rate": 0.05, "l2": 0.0})
    backend = tracker.backend
    assert isinstance(backend, ScriptedBackend)
    healthy = backend.track_features

    def broken(search_norm: np.ndarray, feats: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        score, ltrb, hidden = healthy(search_norm, feats)
        return score, ltrb, np.where(hidden > 0.5, np.inf, hidden).astype(np.float32)

    monkeypatch.setattr(backend, "track_features", broken)
    result = tracker.track(frame(1))
    assert result.confidence == 0.0 and result.state is not TrackState.TRACKING


def test_fit_separates_what_the_initial_layer_did_not() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 3))
    y = (x[:, 0] > 0.5).astype(float)

    def loss(w: np.ndarray, b: float) -> float:
        p = np.clip(sigmoid(x @ w + b), 1e-12, 1 - 1e-12)
        return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))

    w, b = fit_classifier(x, y, (np.zeros(3), -5.0), steps=200, learning_rate=0.05, l2=0.0)
    assert loss(w, b) < 0.5 * loss(np.zeros(3), -5.0)
    assert w[0] > 1.0 and abs(w[1]) < 0.5 * w[0] and abs(w[2]) < 0.5 * w[0]
    # A strong pull keeps the weights near the initial ones; the bias is not pulled.
    w_held, _ = fit_classifier(x, y, (np.zeros(3), -5.0), steps=200, learning_rate=0.05, l2=100.0)
    assert np.abs(w_held).max() < 0.05


def test_fit_rejects_mismatched_inputs() -> None:
    with pytest.raises(ValueError, match="hidden must be"):
        fit_classifier(np.zeros((5, 2)), np.zeros(4), (np.zeros(2), 0.0), 1, 0.01, 0.0)


def fitted(
    overrides: dict | None = None, classifier: tuple | None = BLIND, calibration: bool = False
) -> TSiamTPNTracker:
    backend = ScriptedBackend(classifier=classifier)
    # The scripted network puts its peak (channel 0 of the hidden features) on the target in
    # every crop, but its own final layer ignores that channel.
    backend.default = Peak(score=sigmoid(np.array(-5.0)).item() + 1e-3)
    cfg = with_overrides(
        TrackerConfig(),
        {
            "smoothing": {"enabled": False},
            "size_calibration": {"enabled": calibration},
            "classifier_fit": {"enabled": True, **(overrides or {})},
        },
    )
    tracker = TSiamTPNTracker(backend, cfg)
    tracker.initialize(frame(), BOX)
    return tracker


def test_the_fitted_layer_scores_the_target_the_network_missed() -> None:
    tracker = fitted({"steps": 300, "learning_rate": 0.05, "l2": 0.0})
    assert tracker._state is not None and tracker._state.classifier is not None
    weights, _ = tracker._state.classifier
    assert weights[0] > 1.0  # learnt that the peak channel marks the target
    result = tracker.track(frame(1))
    # The network's own score there is ~0.008; the fitted layer's is its sigmoid over the features.
    assert result.confidence > 0.3
    assert result.confidence == pytest.approx(
        float(sigmoid(np.array(weights[0] + weights[1] + tracker._state.classifier[1])))
    )
    # 7 calibration-geometry crops + 4 away crops of the first frame, then the tracked frame.
    assert isinstance(tracker.backend, ScriptedBackend) and len(tracker.backend.searches) == 12


def test_the_fit_is_skipped_where_it_cannot_or_need_not_run() -> None:
    # A backend without hidden features: the network's own scores, no extra crops.
    plain = fitted(classifier=None)
    assert plain._state is not None and plain._state.classifier is None
    assert isinstance(plain.backend, ScriptedBackend) and plain.backend.searches == []
    # A target the network already sees (selection score ≥ the limit) keeps the network's layer.
    sees = fitted({"max_selection_score": 0.005}, calibration=True)
    assert sees.selection_score is not None and sees.selection_score > 0.005
    assert sees._state is not None and sees._state.classifier is None
    assert isinstance(sees.backend, ScriptedBackend) and len(sees.backend.searches) == 7  # calibration only
    # Below the limit it is fitted.
    blind = fitted({"max_selection_score": 0.05}, calibration=True)
    assert blind._state is not None and blind._state.classifier is not None
    # The fit reuses the calibration's 7 crops and adds its 4 away crops.
    assert isinstance(blind.backend, ScriptedBackend) and len(blind.backend.searches) == 11


def test_max_selection_score_needs_the_calibration_that_measures_it() -> None:
    with pytest.raises(TrackerConfigError, match="classifier_fit.max_selection_score"):
        with_overrides(TrackerConfig(), {"classifier_fit": {"enabled": True, "max_selection_score": 0.05}})
    cfg = with_overrides(
        TrackerConfig(),
        {
            "size_calibration": {"enabled": True},
            "classifier_fit": {"enabled": True, "max_selection_score": 0.05},
        },
    )
    assert cfg.classifier_fit.max_selection_score == 0.05
    assert math.isfinite(cfg.classifier_fit.l2)


def test_follow_without_calibration_and_fit_loads() -> None:
    """`base: follow` with the calibration and the fit both off (BENCHMARKS.md's "without either"
    rows) had been refused for the fit's threshold, though the fit was off."""
    follow = load_tracker_config("follow")
    off = with_overrides(
        follow, {"size_calibration": {"enabled": False}, "classifier_fit": {"enabled": False}}
    )
    assert not off.size_calibration.enabled and not off.classifier_fit.enabled
    assert off.classifier_fit.max_selection_score == follow.classifier_fit.max_selection_score
