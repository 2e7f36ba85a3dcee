"""Rewards from classifier scores (paper Sec. 4.2) and the threshold chosen on validation tasks.

The reward is 0 below the threshold and the predicted probability above it, so RL and planning only
get credit for confident successes. The threshold maximises a classification criterion of the adapted
classifiers over the validation tasks; ``choose_threshold`` also reports a K-fold cross-validated
estimate (threshold picked on the other folds' tasks, scored on the held-out fold) so the number that
describes it was not fitted on the same tasks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

CRITERIA = ("balanced_accuracy", "f1")


def thresholded_reward(probs: np.ndarray, threshold: float) -> np.ndarray:
    """0 where ``probs < threshold``, else ``probs`` (float32)."""
    p = np.asarray(probs, dtype=np.float32)
    return np.where(p >= threshold, p, np.float32(0.0)).astype(np.float32)


def _criterion(scores: np.ndarray, labels: np.ndarray, thresholds: np.ndarray, criterion: str) -> np.ndarray:
    """The criterion of ``score >= t`` as a goal predictor for every t (vectorised)."""
    pred = scores[None, :] >= thresholds[:, None]
    pos = labels.astype(bool)[None, :]
    tp = (pred & pos).sum(1)
    fp = (pred & ~pos).sum(1)
    fn = (~pred & pos).sum(1)
    tn = (~pred & ~pos).sum(1)
    if criterion == "balanced_accuracy":
        tpr = tp / np.maximum(tp + fn, 1)
        tnr = tn / np.maximum(tn + fp, 1)
        return np.asarray(0.5 * (tpr + tnr), dtype=np.float64)
    if criterion == "f1":
        return np.asarray(2 * tp / np.maximum(2 * tp + fp + fn, 1), dtype=np.float64)
    raise ValueError(f"unknown criterion {criterion!r}; expected one of {CRITERIA}")


def _mean_over_tasks(
    scores: Sequence[np.ndarray], labels: Sequence[np.ndarray], thresholds: np.ndarray, criterion: str
) -> np.ndarray:
    return np.mean(
        [_criterion(s, y, thresholds, criterion) for s, y in zip(scores, labels, strict=True)], axis=0
    )


@dataclass(frozen=True)
class ThresholdChoice:
    threshold: float
    """Chosen on all validation tasks."""
    score: float
    """The criterion (mean over tasks) at that threshold, on the tasks it was chosen on."""
    cv_score: float
    """K-fold estimate: threshold chosen on the other folds, criterion on the held-out fold."""
    criterion: str


def choose_threshold(
    scores: Sequence[np.ndarray],
    labels: Sequence[np.ndarray],
    criterion: str = "balanced_accuracy",
    folds: int = 5,
    seed: int = 0,
) -> ThresholdChoice:
    """Threshold on per-task scores (higher = more goal-like) maximising the mean per-task criterion.

    Candidates are the midpoints between the distinct observed scores, so any monotone score works
    (probabilities, negative distances).
    """
    if len(scores) != len(labels) or not scores:
        raise ValueError("need the same, non-zero number of score and label arrays")
    scores = [np.asarray(s, dtype=np.float64) for s in scores]
    labels = [np.asarray(y).astype(int) for y in labels]
    allv = np.unique(np.concatenate(scores))
    if len(allv) > 512:
        allv = np.unique(np.quantile(allv, np.linspace(0, 1, 512)))
    cands = np.concatenate([[allv[0] - 1e-6], (allv[1:] + allv[:-1]) / 2, [allv[-1] + 1e-6]])

    def best(idx: Sequence[int]) -> tuple[float, float]:
        vals = _mean_over_tasks([scores[i] for i in idx], [labels[i] for i in idx], cands, criterion)
        j = int(np.argmax(vals))
        return float(cands[j]), float(vals[j])

    threshold, fitted = best(range(len(scores)))
    k = min(folds, len(scores))
    if k < 2:
        return ThresholdChoice(threshold, fitted, fitted, criterion)
    order = np.random.default_rng(seed).permutation(len(scores))
    held_scores = []
    for fold in np.array_split(order, k):
        rest = [int(i) for i in order if i not in set(fold.tolist())]
        t, _ = best(rest)
        t_arr = np.array([t])
        held_scores += [float(_criterion(scores[i], labels[i], t_arr, criterion)[0]) for i in fold]
    return ThresholdChoice(threshold, fitted, float(np.mean(held_scores)), criterion)
