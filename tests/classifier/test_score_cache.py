"""The classifier's score cache: a looked-up score is the one the metric computes, for each scope apart."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.client import request, request_all
from services.classifier.baselines import GoalScores, PixelMetric
from services.classifier.score_cache import ScoreCache
from tests.classifier.test_service import Classifier, key

RNG = np.random.default_rng(3)


class Counted:
    """A real pixel metric that counts the images it computed."""

    def __init__(self) -> None:
        self.metric = PixelMetric()
        self.goal = self.metric.adapt(RNG.integers(0, 256, (5, 64, 64, 3), dtype=np.uint8))
        self.computed = 0

    def __call__(self, images: np.ndarray) -> GoalScores:
        self.computed += len(images)
        return self.metric.score(self.goal, images)


def frames(n: int) -> np.ndarray:
    return RNG.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)


def test_repeated_images_are_computed_once_and_score_as_computed() -> None:
    metric, cache = Counted(), ScoreCache(100)
    seen = frames(6)
    batch = np.concatenate([seen, seen[:3], seen])  # 15 images, 6 of them different
    first = cache.score(("g", 1), batch, metric)
    assert metric.computed == 6
    again = cache.score(("g", 1), batch[::-1].copy(), metric)
    assert metric.computed == 6 and cache.stats() == {"entries": 6, "hits": 24, "misses": 6}
    exact = metric(batch)
    for got, order in ((first, slice(None)), (again, slice(None, None, -1))):
        assert np.array_equal(got.confidence, exact.confidence[order])
        assert np.array_equal(got.reward, exact.reward[order])
        assert got.distance is not None and got.distance.dtype == np.float32
        assert np.array_equal(got.distance, exact.distance[order])


def test_another_scope_is_computed_anew() -> None:
    """A goal's next version (after feedback), another subgoal or precision never takes an older score."""
    metric, cache = Counted(), ScoreCache(100)
    batch = frames(4)
    for scope in (("g", 1), ("g", 2), ("h", 1), ("g", 1)):
        cache.score(scope, batch, metric)
    assert metric.computed == 12


def test_the_least_recently_used_are_forgotten_beyond_capacity() -> None:
    metric, cache = Counted(), ScoreCache(4)
    old, new = frames(2), frames(3)
    cache.score(("g",), old, metric)
    cache.score(("g",), old[:1], metric)  # old[0] used again: old[1] is now the oldest
    cache.score(("g",), new, metric)
    assert len(cache) == 4 and metric.computed == 5
    cache.score(("g",), old, metric)
    assert metric.computed == 6  # only old[1] had gone


def test_off_or_not_images_computes_everything() -> None:
    metric = Counted()
    batch = frames(3)
    ScoreCache(0).score(("g",), np.concatenate([batch, batch]), metric)
    assert metric.computed == 6
    with pytest.raises(ValueError):
        ScoreCache(-1)


def test_the_service_answers_a_repeated_frame_from_its_cache(router, tmp_path: Path) -> None:
    mesh = Classifier(router, tmp_path, pretrained=True).start()
    bus = mesh.client_bus
    try:
        with zenoh.open(bus.to_zenoh()) as s:
            goal = request(s, key(bus, "adapt"), {"domain": "nav", "method": "flo", "images": frames(5)})
            shown = frames(8)
            replies = [
                request(s, key(bus, "score"), {"goal_id": goal["goal_id"], "images": shown}) for _ in range(2)
            ]
            assert np.array_equal(replies[0]["probs"], replies[1]["probs"])
            (info,) = [r for r in request_all(s, bus.keys.info_all("classifier")) if r.get("ok")]
            assert info["config"]["cached_scores"] == {"entries": 8, "hits": 8, "misses": 8}
    finally:
        mesh.close()
