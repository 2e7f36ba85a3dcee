"""Meta-training episodes: a share of each query's negatives comes from the task's own negatives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.dataset import Dataset
from services.classifier.episodes import EpisodeSampler
from tests.classifier.conftest import write_squares_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    """Squares whose failures also hold the other tasks' positives (the rope rule), so a task's own 12
    negatives are a few among about 300."""
    tasks = {"train": 20, "val": 1, "test": 1}
    return Dataset.open(write_squares_dataset(tmp_path_factory.mktemp("sq"), tasks=tasks, domain="rope"))


def _own_counts(sampler: EpisodeSampler, query_negatives: int, episodes: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    counts = []
    for _ in range(episodes):
        task = sampler.tasks[int(rng.integers(len(sampler.tasks)))]
        ep = sampler.train_episode(task, 5, query_negatives, rng)
        negatives = ep.query[ep.labels == 0]
        assert len(ep.query) == 5 + query_negatives and len(negatives) == query_negatives
        assert not np.isin(negatives, task.positives).any()
        assert np.isin(negatives, sampler.negatives(task)).all()
        counts.append(int(np.isin(negatives, task.negatives).sum()))
    return np.array(counts)


def test_half_of_each_querys_negatives_are_the_tasks_own(ds: Dataset) -> None:
    task = ds.tasks("train")[0]
    assert len(task.negatives) == 12 and len(ds.negatives(task)) > 200
    half = EpisodeSampler(ds, ds.tasks("train"), 5, own_negatives_fraction=0.5)
    ep = half.train_episode(task, 5, 6, np.random.default_rng(1))
    assert np.isin(ep.query[5:8], task.negatives).all()  # the own ones come first among the negatives
    assert (ep.labels == np.array([1] * 5 + [0] * 6)).all()
    counts = _own_counts(half, 6, 200)
    assert counts.min() >= 3 and counts.mean() < 3.5  # 3 own, rarely one more drawn among the rest
    # 2.5 of 5 on average: 2 or 3 in each query.
    counts = _own_counts(half, 5, 400)
    assert counts.min() >= 2 and 2.3 < counts.mean() < 2.9
    # Without the fraction the own negatives are as rare as among all failures.
    assert _own_counts(EpisodeSampler(ds, ds.tasks("train"), 5), 6, 200).mean() < 0.5
    assert (_own_counts(EpisodeSampler(ds, ds.tasks("train"), 5, 1.0), 6, 20) == 6).all()


def test_fraction_zero_draws_as_sampling_did_before_it(ds: Dataset) -> None:
    sampler = EpisodeSampler(ds, ds.tasks("train"), 5, own_negatives_fraction=0.0)
    task = ds.tasks("train")[2]
    ep = sampler.train_episode(task, 5, 5, np.random.default_rng(7))
    rng = np.random.default_rng(7)  # the code before the fraction existed
    pos = rng.permutation(task.positives)
    qpos = rng.choice(pos[5:], 5, replace=False)
    qneg = rng.choice(ds.negatives(task), 5, replace=False)
    np.testing.assert_array_equal(ep.support, pos[:5])
    np.testing.assert_array_equal(ep.query, np.concatenate([qpos, qneg]))


def test_tasks_without_own_negatives_and_bad_fractions(tmp_path: Path, ds: Dataset) -> None:
    squares = Dataset.open(write_squares_dataset(tmp_path, {"train": 3}, negatives=0, domain="rope"))
    sampler = EpisodeSampler(squares, squares.tasks("train"), 5, own_negatives_fraction=1.0)
    ep = sampler.train_episode(squares.tasks("train")[0], 5, 5, np.random.default_rng(0))
    assert (ep.labels == 0).sum() == 5  # all from the other failures
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="own_negatives_fraction"):
            EpisodeSampler(ds, ds.tasks("train"), 5, own_negatives_fraction=bad)
