"""Cascaded goal classifiers for compound tasks (paper Sec. 4.3).

A compound goal is an ordered list of goals, each inferred from its own K examples of success. Only the
active one gives reward; when it fires on an observation, the next becomes active, until all have fired.
"Fires" means ``confidence >= threshold``: for FLO that is the probability at or above the reward
threshold (so exactly when the thresholded reward is positive); for a distance metric pass
``threshold = -max_distance``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.classifier.baselines import GoalMetric


@dataclass(frozen=True)
class CascadeStep:
    active: int
    """Index of the subgoal that scored this observation."""
    reward: float
    """That subgoal's reward for the observation (0 once every subgoal is done)."""
    confidence: float
    fired: bool
    """Whether the active subgoal fired, so the cascade advanced."""
    done: bool
    """Whether every subgoal has now fired."""


class Cascade:
    def __init__(self, metric: GoalMetric, goals: Sequence[Any], threshold: float) -> None:
        if not goals:
            raise ValueError("a cascade needs at least one goal")
        self.metric = metric
        self.goals = list(goals)
        self.threshold = float(threshold)
        self.active = 0

    @classmethod
    def from_examples(cls, metric: GoalMetric, examples: Sequence[np.ndarray], threshold: float) -> Cascade:
        """Adapt one goal per entry of ``examples`` (each K images of that subgoal's success)."""
        return cls(metric, [metric.adapt(e) for e in examples], threshold)

    @property
    def done(self) -> bool:
        return self.active >= len(self.goals)

    def reset(self) -> None:
        self.active = 0

    def observe(self, observation: np.ndarray) -> CascadeStep:
        """Score one observation (e.g. uint8 [64,64,3]) with the active subgoal; advance if it fires."""
        if self.done:
            return CascadeStep(self.active, 0.0, 0.0, False, True)
        index = self.active
        scores = self.metric.score(self.goals[index], np.asarray(observation)[None])
        confidence = float(scores.confidence[0])
        fired = confidence >= self.threshold
        if fired:
            self.active += 1
        return CascadeStep(index, float(scores.reward[0]), confidence, fired, self.done)
