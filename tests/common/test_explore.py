"""ez-greedy exploration: held actions, plain epsilon-greedy at mu 0, a held action dropped at reset."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from common.explore import Explorer


def run_lengths(actions: list[int]) -> list[int]:
    lengths, count = [], 1
    for a, b in itertools.pairwise(actions):
        if a == b:
            count += 1
        else:
            lengths.append(count)
            count = 1
    return [*lengths, count]


def test_exploratory_actions_are_held_for_zeta_durations() -> None:
    held = Explorer(4, np.random.default_rng(0), mu=2.0)
    plain = Explorer(4, np.random.default_rng(0), mu=0)
    held_actions = [held.choose(1.0, lambda: 0) for _ in range(4000)]
    plain_actions = [plain.choose(1.0, lambda: 0) for _ in range(4000)]
    # Uniform single steps over 4 actions repeat by chance: mean run 4/3. Held ones run much longer.
    assert np.mean(run_lengths(plain_actions)) == pytest.approx(4 / 3, abs=0.1)
    assert np.mean(run_lengths(held_actions)) > 2.2
    assert max(run_lengths(held_actions)) <= 4 * held.cap  # capped durations (merged runs at most a few)


def test_greedy_between_explorations_and_reset_drops_the_held_action() -> None:
    explorer = Explorer(4, np.random.default_rng(1), mu=2.0, cap=30)
    assert [explorer.choose(0.0, lambda: 2) for _ in range(50)] == [2] * 50
    while explorer.choose(1.0, lambda: 2) == 2 or explorer._left == 0:  # hold something other than greedy
        pass
    explorer.reset()
    assert explorer.choose(0.0, lambda: 2) == 2


def test_bad_exponent() -> None:
    with pytest.raises(ValueError, match="mu"):
        Explorer(4, np.random.default_rng(0), mu=0.5)
