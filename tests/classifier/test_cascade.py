"""The one cascade implementation: a pure position update, and the in-process Cascade built on it."""

from __future__ import annotations

import numpy as np

from services.classifier.baselines import GoalScores, PixelMetric
from services.classifier.cascade import Cascade, advance, fires


def _square(x: int, y: int, size: int = 32) -> np.ndarray:
    img = np.zeros((size, size, 3), np.uint8)
    img[y : y + 4, x : x + 4] = 255
    return img


def test_one_threshold_convention_for_probabilities_and_distances() -> None:
    probs = GoalScores(confidence=np.array([0.4, 0.7], np.float32), reward=np.zeros(2, np.float32))
    assert fires(probs, 0.7) and not fires(probs, 0.7, index=0)  # p >= threshold
    d = np.array([0.5, 2.0], np.float32)
    distances = GoalScores(confidence=-d, reward=-d, distance=d)
    assert fires(distances, 0.5, index=0) and not fires(distances, 0.5)  # distance <= threshold


def test_advance_is_a_pure_function_of_the_position() -> None:
    assert advance(0, 2, fired=True).next_active == 1
    assert advance(0, 2, fired=False).next_active == 0
    last = advance(1, 2, fired=True)
    assert last.advanced and last.done and last.next_active == 2 and last.active == 1
    after = advance(2, 2, fired=True)  # done stays done, scored by the last subgoal
    assert not after.advanced and after.done and after.active == 1
    single = advance(0, 1, fired=True)  # a single goal never advances
    assert not single.advanced and not single.done and single.next_active == 0


def test_cascade_advances_through_subgoals_in_order() -> None:
    first, second = _square(2, 2), _square(20, 20)
    # pixel distances: the threshold is a distance bound
    cascade = Cascade.from_examples(PixelMetric(), [np.stack([first]), np.stack([second])], threshold=1.0)
    assert cascade.position == 0 and not cascade.done
    step, _ = cascade.observe(second)  # the second goal is not active yet
    assert step.active == 0 and not step.advanced and cascade.position == 0
    step, _ = cascade.observe(first)
    assert step.advanced and step.active == 0 and cascade.position == 1 and not step.done
    step, _ = cascade.observe(first)  # the first no longer counts
    assert not step.advanced and step.active == 1
    step, reward = cascade.observe(second)
    assert step.advanced and step.done and cascade.done and reward == 0.0
    assert cascade.observe(second)[1] == 0.0  # no reward once done
    cascade.reset()
    assert cascade.position == 0
