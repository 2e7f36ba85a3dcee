"""Sampling-based MPC over sequences of arrangement pushes, as pure numpy (no bus, no torch, no MuJoCo).

A candidate is ``horizon`` pushes, each ``[start x, start y, push x, push y]`` in [-1, 1] (the arrangement
env's action). CEM draws a population, a model predicts the frames each candidate leads to, the goal scores
every predicted frame, and the ``elites`` cheapest refit a diagonal Gaussian per action entry. Part of the
first population is aimed at the objects the observation shows (``MpcSettings.aimed_percent``), as the rope
CEM's first grasps are drawn near the rope. The planner executes the first push of the best candidate,
observes, and plans again (receding horizon), warm-starting from the rest of the previous plan.

The cost is the authors' (docs/design-notes.md, "Planner"): ``-log(p + 1e-5)`` of the goal's probability on
each predicted frame, the last frame weighted ``LAST_WEIGHT`` times the others, averaged. For the distance
goals (pixel, AE) the distance takes the place of ``-log p``; for the oracle, the true distance to the goal
region (only the simulator knows it).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

ACTION_DIM = 4
LAST_WEIGHT = 100.0
PROB_FLOOR = 1e-5
INIT_STD = 0.6  # the first population spreads over most of the table (actions are clipped to [-1, 1])
MIN_STD = 0.05
MAX_CONFIRM = 20
"""Firings an episode may wait on for a verdict (``MpcSettings.confirm``)."""
MAX_SETTLE = 5


@dataclass(frozen=True)
class MpcSettings:
    """One replanning step's budget (the authors': 3 iterations of 200 samples, 10 elites) and the episode's
    length."""

    iterations: int = 3
    population: int = 200
    elites: int = 10
    horizon: int = 3
    """Pushes per candidate sequence."""
    aimed_percent: int = 50
    """Per cent of each replanning step's first population whose pushes are aimed at the objects the
    observation shows (from behind one, through it; ``PushCem``'s ``proposals``), the rest drawn from the
    Gaussian as usual. Random pushes over the whole table mostly touch nothing (docs/design-notes.md,
    "Candidates aimed at the objects")."""
    steps: int = 24
    """Pushes executed per episode at most (per subgoal of a cascade it is shared). 24, where it was 12: a
    cascade of two relations needs about twice what one does (docs/design-notes.md, "24 pushes")."""
    stop_on_goal: int = 1
    """1: the episode ends once its last subgoal fires. 0: it plans on until ``steps`` pushes are spent
    (the goal still active, so the planner keeps pushing its probability up); the final frame is what is
    judged either way. Earlier subgoals of a cascade hand over when they fire in both."""
    settle: int = 1
    """With ``stop_on_goal``: pushes planned on once the last subgoal fires, before a frame that still fires
    ends the episode (a push whose frame no longer fires starts the count again). A goal first fires where
    the planner enters it, at its edge, which is where a goal is least sure (docs/design-notes.md, "Settling
    into the goal"); one more push at the goal's probability takes it further in. 0: stop on the first
    firing."""
    confirm: int = 0
    """Firings per episode that wait for a person's verdict before the episode acts on them (0: none). The
    job shows the frame in its progress (``awaiting``); a label sent to ``flo/classifier/feedback`` makes a
    new goal version, and the frame scored again under it decides: a firing corrected away is not acted
    on, and planning goes on against the corrected goal."""
    confirm_wait_s: int = 30
    """How long a firing waits for its verdict; unanswered, it is acted on, and no later firing waits."""

    @property
    def aimed(self) -> int:
        """Aimed candidates in a first population (the warm start keeps its place)."""
        return min(self.population * self.aimed_percent // 100, self.population - 1)

    def __post_init__(self) -> None:
        values = [getattr(self, f.name) for f in fields(self)]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
            raise ValueError(
                "MPC's iterations, population, elites, horizon, aimed_percent, steps, stop_on_goal, settle, "
                "confirm and confirm_wait_s are whole numbers"
            )
        if not (1 <= self.iterations <= 20 and 2 <= self.population <= 2048 and 1 <= self.horizon <= 10):
            raise ValueError("MPC needs 1-20 iterations, a population of 2-2048 and a horizon of 1-10")
        if not 0 <= self.aimed_percent <= 100:
            raise ValueError(f"aimed_percent is 0-100, got {self.aimed_percent}")
        if not 1 <= self.elites < self.population:
            raise ValueError("MPC needs at least one elite and fewer elites than its population")
        if not 1 <= self.steps <= 100:
            raise ValueError("an MPC episode executes 1-100 pushes")
        if self.stop_on_goal not in (0, 1):
            raise ValueError(f"stop_on_goal is 0 or 1, got {self.stop_on_goal}")
        if not 0 <= self.settle <= MAX_SETTLE:
            raise ValueError(f"settle is 0-{MAX_SETTLE} pushes, got {self.settle}")
        if not (0 <= self.confirm <= MAX_CONFIRM and 1 <= self.confirm_wait_s <= 600):
            raise ValueError(f"confirm is 0-{MAX_CONFIRM} firings and confirm_wait_s 1-600 seconds")


def frame_weights(horizon: int) -> np.ndarray:
    """float64 [horizon]: 1 for each predicted frame but the last, ``LAST_WEIGHT`` for the last."""
    weights = np.ones(horizon)
    weights[-1] = LAST_WEIGHT
    return weights


def probability_cost(probs: np.ndarray) -> np.ndarray:
    """[N, H] probabilities of the goal on each predicted frame -> float64 [N] costs."""
    p = np.asarray(probs, dtype=np.float64)
    return (-np.log(p + PROB_FLOOR) * frame_weights(p.shape[1])).mean(axis=1)


def distance_cost(distances: np.ndarray) -> np.ndarray:
    """[N, H] distances to the goal on each predicted frame -> float64 [N] costs."""
    d = np.asarray(distances, dtype=np.float64)
    return (d * frame_weights(d.shape[1])).mean(axis=1)


class PushCem:
    """CEM over push sequences for one replanning step: ``sample``, score, ``refit``; ``best`` at the end.
    ``proposals`` [n, horizon, 4] (at most ``settings.aimed`` are used) take places in the first population
    after the warm start."""

    def __init__(
        self,
        settings: MpcSettings,
        rng: np.random.Generator,
        warm_start: np.ndarray | None = None,
        proposals: np.ndarray | None = None,
    ) -> None:
        self.settings = settings
        self.rng = rng
        shape = (settings.horizon, ACTION_DIM)
        self.mean = np.zeros(shape)
        self.std = np.full(shape, INIT_STD)
        self.warm_start = None if warm_start is None else np.asarray(warm_start, np.float64).reshape(shape)
        self.proposals = (
            None
            if proposals is None
            else np.asarray(proposals, np.float64).reshape(-1, *shape)[: settings.aimed]
        )
        self.best_actions: np.ndarray | None = None
        self.best_cost = np.inf

    def sample(self) -> np.ndarray:
        """The next population, float32 [population, horizon, 4]; the first one holds the warm start and
        the proposals."""
        n = self.settings.population
        population = self.mean + self.std * self.rng.standard_normal((n, *self.mean.shape))
        first = 0
        if self.warm_start is not None:
            population[0] = self.warm_start
            self.warm_start, first = None, 1
        if self.proposals is not None:
            population[first : first + len(self.proposals)] = self.proposals  # aimed < population
            self.proposals = None
        return np.clip(population, -1.0, 1.0).astype(np.float32)

    def refit(self, actions: np.ndarray, costs: np.ndarray) -> None:
        """Fit the Gaussian to the ``elites`` cheapest candidates; remember the cheapest ever seen."""
        costs = np.asarray(costs, dtype=np.float64)
        if len(costs) != len(actions):
            raise ValueError(f"{len(costs)} costs for {len(actions)} candidates")
        order = np.argsort(costs, kind="stable")
        elite = np.asarray(actions, dtype=np.float64)[order[: self.settings.elites]]
        self.mean = elite.mean(axis=0)
        self.std = np.maximum(elite.std(axis=0), MIN_STD)
        if costs[order[0]] < self.best_cost:
            self.best_cost = float(costs[order[0]])
            self.best_actions = np.asarray(actions[order[0]], dtype=np.float32)


def shifted(plan: np.ndarray) -> np.ndarray:
    """A plan's remaining pushes after its first was executed, with a zero push (nothing moves) appended."""
    plan = np.asarray(plan, dtype=np.float32)
    return np.concatenate([plan[1:], np.zeros((1, plan.shape[1]), np.float32)])
