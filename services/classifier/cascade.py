"""Cascaded goal classifiers for compound tasks (paper Sec. 4.3), the one implementation.

A compound goal is an ordered list of subgoals, each inferred from its own K examples of success. Only the
active one gives reward; when it fires on the current observation, the next becomes active, until all have
fired. The position belongs to the episode, never to the goal: :func:`advance` is a pure function of it,
which the classifier service applies to the position each score request carries, and :class:`Cascade`
holds one episode's position for in-process callers.

One threshold convention everywhere: a probability fires at or above the threshold (for FLO exactly when the
thresholded reward is positive), a distance at or below it (the threshold is a distance bound).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.classifier.baselines import GoalMetric, GoalScores
from services.classifier.reward import thresholded_reward


def hits(scores: GoalScores, threshold: float) -> np.ndarray:
    """Which observations of ``scores`` count as reaching the goal (bool [N])."""
    if scores.distance is not None:
        return np.asarray(scores.distance) <= threshold
    return np.asarray(scores.confidence) >= threshold


def fires(scores: GoalScores, threshold: float, index: int = -1) -> bool:
    """Whether observation ``index`` of ``scores`` counts as reaching the goal."""
    if scores.distance is not None:
        return bool(scores.distance[index] <= threshold)
    return bool(scores.confidence[index] >= threshold)


@dataclass(frozen=True)
class CascadeStep:
    active: int
    """The subgoal that scored the observation (the last one once every subgoal is done)."""
    next_active: int
    """The episode's position after this observation."""
    subgoals: int
    advanced: bool
    """The active subgoal fired, so the position moved on."""
    done: bool
    """Every subgoal of a compound goal has fired."""


def scoring_subgoal(position: int, subgoals: int) -> int:
    """The subgoal that scores observations at ``position`` (the last one once all have fired)."""
    return min(position, subgoals - 1)


def advance(position: int, subgoals: int, fired: bool) -> CascadeStep:
    """The cascade after an observation at ``position`` that ``fired`` (or not) on its scoring subgoal.

    A single goal never advances and is never done; a compound one moves on by one per firing."""
    moves = subgoals > 1 and position < subgoals and fired
    nxt = position + 1 if moves else position
    return CascadeStep(
        active=scoring_subgoal(position, subgoals),
        next_active=nxt,
        subgoals=subgoals,
        advanced=moves,
        done=subgoals > 1 and nxt >= subgoals,
    )


def goal_rewards(scores: GoalScores, threshold: float | None) -> np.ndarray:
    """What a learner maximises: a probability cut at the goal's threshold (Sec. 4.2), or minus a distance."""
    if scores.distance is None and threshold is not None:
        return thresholded_reward(scores.confidence, threshold)
    return np.asarray(scores.reward, np.float32)


def cascade_rewards(position: int, subgoals: int, rewards: np.ndarray) -> np.ndarray:
    """Rewards at ``position``: the scoring subgoal's, or zeros once every subgoal has fired."""
    return rewards if position < subgoals else np.zeros_like(rewards)


class Cascade:
    """One episode's position in a compound goal, scored in-process with a :class:`GoalMetric`."""

    def __init__(self, metric: GoalMetric, goals: Sequence[Any], threshold: float) -> None:
        if not goals:
            raise ValueError("a cascade needs at least one goal")
        self.metric = metric
        self.goals = list(goals)
        self.threshold = float(threshold)
        self.position = 0

    @classmethod
    def from_examples(cls, metric: GoalMetric, examples: Sequence[np.ndarray], threshold: float) -> Cascade:
        """Adapt one goal per entry of ``examples`` (each K images of that subgoal's success)."""
        return cls(metric, [metric.adapt(e) for e in examples], threshold)

    @property
    def done(self) -> bool:
        return len(self.goals) > 1 and self.position >= len(self.goals)

    def reset(self) -> None:
        self.position = 0

    def observe(self, observation: np.ndarray) -> tuple[CascadeStep, float]:
        """Score one observation (e.g. uint8 [64,64,3]) at the current position and move on if it fires;
        returns the step and the observation's reward."""
        n = len(self.goals)
        scores = self.metric.score(
            self.goals[scoring_subgoal(self.position, n)], np.asarray(observation)[None]
        )
        reward = float(cascade_rewards(self.position, n, goal_rewards(scores, self.threshold))[0])
        step = advance(self.position, n, fires(scores, self.threshold))
        self.position = step.next_active
        return step, reward
