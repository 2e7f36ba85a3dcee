"""Temporally extended epsilon-greedy ("ez-greedy", Dabney, Ostrovski and Barreto, ICLR 2021).

Plain epsilon-greedy draws a fresh random action every step, and a random walk of single steps rarely gets
far: from the navigation test tasks' start poses, 300 uniformly random 30-step episodes reached the target
on 0 of 300 for four of the nine tasks. Holding each exploratory action for a duration drawn from a zeta
distribution (exponent ``mu``; mostly 1-2 steps, sometimes many) makes exploration travel and turn in
sweeps, the way a navigating agent has to. ``epsilon`` is the chance to start one where none is held, so
the share of exploratory steps is larger than epsilon (about 2.4x at ``mu`` 2 with durations capped at 30).

An actor keeps one :class:`Explorer` per environment and resets it at every episode's start.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

DEFAULT_MU = 2.0
"""The paper's default exponent: durations 1, 2, 3 ... with probabilities proportional to 1/n^2."""


class Explorer:
    """Chooses each step's action: greedy, a new exploratory action, or the one being held.

    ``mu`` 0 is plain epsilon-greedy (every exploratory action lasts one step)."""

    def __init__(self, num_actions: int, rng: np.random.Generator, mu: float = DEFAULT_MU, cap: int = 30):
        if mu != 0 and mu <= 1:
            raise ValueError(f"the zeta exponent mu must be 0 (plain epsilon-greedy) or > 1, got {mu}")
        self.num_actions = num_actions
        self.rng = rng
        self.mu = mu
        self.cap = cap
        self._action = 0
        self._left = 0

    def reset(self) -> None:
        """Drop the held action (a new episode starts)."""
        self._left = 0

    def duration(self) -> int:
        if self.mu == 0:
            return 1
        while True:  # a zeta draw capped by rejection, so short durations keep their odds
            n = int(self.rng.zipf(self.mu))
            if n <= self.cap:
                return n

    def choose(self, epsilon: float, greedy: Callable[[], int]) -> int:
        """The next action: ``greedy()`` unless exploring (probability ``epsilon`` when nothing is held)."""
        if self._left == 0 and self.rng.random() < epsilon:
            self._action = int(self.rng.integers(self.num_actions))
            self._left = self.duration()
        if self._left > 0:
            self._left -= 1
            return self._action
        return greedy()
