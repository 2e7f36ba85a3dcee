"""Sec. 4.2's thresholded reward and the threshold chosen on validation tasks."""

from __future__ import annotations

import numpy as np
import pytest

from services.classifier.reward import choose_threshold, thresholded_reward


def test_reward_is_zero_below_the_threshold_and_the_probability_above() -> None:
    p = np.array([0.1, 0.69, 0.7, 0.95], dtype=np.float32)
    r = thresholded_reward(p, 0.7)
    np.testing.assert_array_equal(r, np.array([0.0, 0.0, 0.7, 0.95], dtype=np.float32))
    assert r.dtype == np.float32


def test_threshold_separates_separable_tasks() -> None:
    rng = np.random.default_rng(0)
    scores, labels = [], []
    for _ in range(10):
        pos = rng.uniform(0.8, 1.0, 8)
        neg = rng.uniform(0.0, 0.6, 8)
        scores.append(np.concatenate([pos, neg]))
        labels.append(np.r_[np.ones(8), np.zeros(8)])
    choice = choose_threshold(scores, labels)
    lo = max(s[y == 0].max() for s, y in zip(scores, labels))
    hi = min(s[y == 1].min() for s, y in zip(scores, labels))
    assert lo < choice.threshold <= hi
    assert choice.score == 1.0 and choice.cv_score > 0.95


def test_threshold_works_on_negative_distances_and_cv_is_honest() -> None:
    rng = np.random.default_rng(1)
    scores, labels = [], []
    for _ in range(12):
        y = np.r_[np.ones(10), np.zeros(10)]
        d = np.where(y == 1, rng.normal(3.0, 1.0, 20), rng.normal(5.0, 1.0, 20))
        scores.append(-d)
        labels.append(y)
    choice = choose_threshold(scores, labels, criterion="balanced_accuracy", folds=4)
    assert -5.0 < choice.threshold < -3.0
    # Overlapping classes: neither perfect nor chance, and the held-out estimate is no better than the fit.
    assert 0.7 < choice.cv_score <= choice.score + 1e-9 < 1.0
    f1 = choose_threshold(scores, labels, criterion="f1")
    assert f1.criterion == "f1" and 0.6 < f1.score < 1.0


def test_threshold_needs_scores() -> None:
    with pytest.raises(ValueError):
        choose_threshold([], [])
    with pytest.raises(ValueError, match="criterion"):
        choose_threshold([np.array([0.1, 0.9])], [np.array([0, 1])], criterion="auc")
