"""The cross-entropy method over sequences of rope primitives, as pure numpy (no bus, no MuJoCo).

A candidate is ``horizon`` primitives, each a rope action ``[grasp x, grasp y, drag x, drag y]`` in [-1, 1]
(grasp = action[:2] x the table's half width, drag = action[2:] x the env's largest move). Every iteration
draws a population, the caller scores each candidate by the final frame it leads to, and the ``elites`` best
refit a diagonal Gaussian per action entry.

Grasps drawn over the whole table hit the rope about 5 % of the time (its grasp radius is 5 cm), and then
even the oracle reward cannot steer CEM anywhere. So the first iteration draws every grasp near a pearl of
the start rope (within ``GRASP_NOISE``), and later iterations keep ``PRIOR_SHARE`` of the population from
that prior beside the Gaussian's samples, so a mode the Gaussian has averaged away can come back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.domains.rope import TABLE_HALF

ACTION_DIM = 4
GRASP_NOISE = 0.02  # metres around a pearl
PRIOR_SHARE = 0.25
MIN_STD = 0.02  # keeps the Gaussian from collapsing onto one sample before the last iteration


@dataclass(frozen=True)
class CemSettings:
    """One CEM run's budget; the same for every reward, so rewards are compared on equal terms."""

    iterations: int = 5
    population: int = 128
    elites: int = 10
    horizon: int = 3
    """Primitives per candidate sequence."""

    def __post_init__(self) -> None:
        if not all(isinstance(v, int) for v in (self.iterations, self.population, self.elites, self.horizon)):
            raise ValueError("CEM's iterations, population, elites and horizon are whole numbers")
        if not (1 <= self.iterations <= 50 and 2 <= self.population <= 1024 and 1 <= self.horizon <= 64):
            raise ValueError("CEM needs 1-50 iterations, a population of 2-1024 and a horizon of 1-64")
        if not 1 <= self.elites < self.population:
            raise ValueError("CEM needs at least one elite and fewer elites than its population")


class RopeCem:
    """CEM state for one rope task: sample, then ``refit`` with the scores of what was sampled."""

    def __init__(self, settings: CemSettings, start_pearls: np.ndarray, rng: np.random.Generator) -> None:
        self.settings = settings
        self.pearls = np.asarray(start_pearls, dtype=np.float64).reshape(-1, 2)
        self.rng = rng
        self.mean: np.ndarray | None = None  # [horizon, 4]; None until the first refit
        self.std: np.ndarray | None = None
        self.best_actions: np.ndarray | None = None
        self.best_score = -np.inf

    def _prior(self, n: int) -> np.ndarray:
        """Grasps near random pearls of the start rope, drags uniform."""
        h = self.settings.horizon
        pearls = self.pearls[self.rng.integers(len(self.pearls), size=(n, h))]
        grasp = (pearls + self.rng.normal(0.0, GRASP_NOISE, size=(n, h, 2))) / TABLE_HALF
        drag = self.rng.uniform(-1.0, 1.0, size=(n, h, 2))
        return np.clip(np.concatenate([grasp, drag], axis=2), -1.0, 1.0)

    def sample(self) -> np.ndarray:
        """The next population, float32 [population, horizon, 4]."""
        n = self.settings.population
        if self.mean is None or self.std is None:
            return self._prior(n).astype(np.float32)
        n_prior = round(n * PRIOR_SHARE)
        gauss = self.mean + self.std * self.rng.standard_normal((n - n_prior, *self.mean.shape))
        return np.clip(np.concatenate([gauss, self._prior(n_prior)]), -1.0, 1.0).astype(np.float32)

    def refit(self, actions: np.ndarray, scores: np.ndarray) -> None:
        """Fit the Gaussian to the ``elites`` highest-scoring candidates; remember the best ever seen."""
        scores = np.asarray(scores, dtype=np.float64)
        if len(scores) != len(actions):
            raise ValueError(f"{len(scores)} scores for {len(actions)} candidates")
        order = np.argsort(-scores, kind="stable")
        elite = np.asarray(actions, dtype=np.float64)[order[: self.settings.elites]]
        self.mean = elite.mean(axis=0)
        self.std = np.maximum(elite.std(axis=0), MIN_STD)
        if scores[order[0]] > self.best_score:
            self.best_score = float(scores[order[0]])
            self.best_actions = np.asarray(actions[order[0]], dtype=np.float32)
