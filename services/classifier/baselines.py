"""Goal metrics behind one interface: FLO and the paper's baselines (Sec. 5).

Every metric turns K examples of success into a goal (``adapt``) and scores observations against it
(``score`` -> :class:`GoalScores`). ``confidence`` is higher for more goal-like observations (what ROC
curves and thresholds use); ``reward`` is what RL or planning maximises:

- FLO: confidence = P(goal); reward = thresholded probability (Sec. 4.2).
- Pixel distance: min over the K goal images of the L2 distance between [0, 1] pixel vectors.
- Autoencoder latent distance: min over K of the L2 distance between 50-d codes of an autoencoder trained
  on the meta-training images (:mod:`services.classifier.autoencoder`).
- Oracle: ground-truth state distance (rope: ``rope_distance`` to the nearest goal shape; arrangement:
  distance of object a to the region where the goal relation holds, 0 inside). Its inputs are states.

For the distance metrics reward = confidence = -distance: monotone, 0 at a perfect match, and it keeps
the scale of the distance so a planner's cost is the distance itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from common.domains.arrange import RELATIONS, relation_distance, relation_holds, state_pair
from common.domains.rope import rope_distance, state_pearls
from services.classifier.autoencoder import Autoencoder, encode
from services.classifier.flo import FloClassifier, FloEnsemble


@dataclass(frozen=True)
class GoalScores:
    confidence: np.ndarray
    """float32 [N], higher = more goal-like."""
    reward: np.ndarray
    """float32 [N], the reward an RL agent or planner gets."""
    distance: np.ndarray | None = None
    """float32 [N] for distance metrics, else None."""


class GoalMetric(Protocol):
    name: str

    def adapt(self, examples: np.ndarray) -> Any:
        """A goal from K examples of success (uint8 images [K,64,64,3]; states for the oracle)."""
        ...

    def score(self, goal: Any, observations: np.ndarray) -> GoalScores: ...


def _distance_scores(d: np.ndarray) -> GoalScores:
    d = np.asarray(d, dtype=np.float32)
    return GoalScores(confidence=-d, reward=-d, distance=d)


def _min_l2(goal: torch.Tensor, x: torch.Tensor) -> np.ndarray:
    """[N] min over the K rows of ``goal`` of the L2 distance to each row of ``x``."""
    return torch.cdist(x[None], goal[None])[0].min(dim=1).values.numpy()


class FloMetric:
    name = "flo"

    def __init__(self, classifier: FloClassifier | FloEnsemble, steps: int | None = None) -> None:
        self.classifier = classifier
        self.steps = steps

    def adapt(self, examples: np.ndarray) -> Any:
        return self.classifier.adapt(examples, self.steps)

    def score(self, goal: Any, observations: np.ndarray) -> GoalScores:
        probs = self.classifier.score(goal, observations)
        return GoalScores(confidence=probs, reward=self.classifier.reward(probs))


class PixelMetric:
    name = "pixel"

    @staticmethod
    def _flat(images: np.ndarray) -> torch.Tensor:
        flat = (
            np.asarray(images).reshape(len(images), -1).astype(np.float32)
        )  # a copy: inputs may be read-only
        return torch.from_numpy(flat).div_(255.0)

    def adapt(self, examples: np.ndarray) -> torch.Tensor:
        return self._flat(examples)

    def score(self, goal: torch.Tensor, observations: np.ndarray, batch: int = 1024) -> GoalScores:
        d = np.concatenate(
            [
                _min_l2(goal, self._flat(observations[i : i + batch]))
                for i in range(0, len(observations), batch)
            ]
        )
        return _distance_scores(d)


class AEMetric:
    name = "ae"

    def __init__(self, autoencoder: Autoencoder) -> None:
        self.autoencoder = autoencoder

    def adapt(self, examples: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(encode(self.autoencoder, examples))

    def score(self, goal: torch.Tensor, observations: np.ndarray) -> GoalScores:
        return _distance_scores(_min_l2(goal, torch.from_numpy(encode(self.autoencoder, observations))))


class RopeOracle:
    """Min over the K goal states of ``rope_distance`` (state = 12 pearls' x, y)."""

    name = "oracle"

    def adapt(self, examples: np.ndarray) -> np.ndarray:
        return state_pearls(examples)

    def score(self, goal: np.ndarray, observations: np.ndarray) -> GoalScores:
        pearls = state_pearls(observations)
        d = np.array([min(rope_distance(p, g) for g in goal) for p in pearls])
        return _distance_scores(d)


class ArrangeOracle:
    """Distance of object a to the goal relation's region around b (state[0:2] = a, state[2:4] = b).

    The relation is the task's (``relation=``) or, from K goal states alone, the one that holds in most.
    """

    name = "oracle"

    def __init__(self, relation: str | None = None) -> None:
        self.relation = relation

    def adapt(self, examples: np.ndarray) -> str:
        if self.relation is not None:
            return self.relation
        a, b = state_pair(examples)
        votes = [sum(relation_holds(r, pa, pb) for pa, pb in zip(a, b, strict=True)) for r in RELATIONS]
        return RELATIONS[int(np.argmax(votes))]

    def score(self, goal: str, observations: np.ndarray) -> GoalScores:
        a, b = state_pair(observations)
        d = [relation_distance(goal, pa, pb) for pa, pb in zip(a, b, strict=True)]
        return _distance_scores(np.array(d))


def oracle_for(domain: str, task_goal: Any = None) -> GoalMetric:
    """The domain's ground-truth metric; navigation has none (the paper judged it by hand)."""
    if domain == "rope":
        return RopeOracle()
    if domain == "arrange":
        relation = task_goal.get("relation") if isinstance(task_goal, dict) else None
        return ArrangeOracle(relation)
    raise ValueError(f"no oracle for domain {domain!r}")
