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


def test_evaluation_episodes_can_hold_a_share_of_the_tasks_own_negatives(ds: Dataset) -> None:
    """The episodes a threshold is chosen on (``threshold_own_negatives``): at least that share of the
    negatives are the task's own, the rest any other failures, none twice; fraction 0 draws as evaluation
    did before it."""
    sampler = EpisodeSampler(ds, ds.tasks("train"), 5)
    task = ds.tasks("train")[0]
    n_neg = len(task.positives) - 5
    for fraction in (0.5, 1.0):
        ep = sampler.eval_episode(task, np.random.default_rng(3), own_fraction=fraction)
        negatives = ep.query[ep.labels == 0]
        assert len(negatives) == n_neg == int((ep.labels == 1).sum())
        assert len(np.unique(negatives)) == n_neg and np.isin(negatives, ds.negatives(task)).all()
        own = int(np.isin(negatives, task.negatives).sum())
        assert own >= min(len(task.negatives), round(fraction * n_neg))
    ep = sampler.eval_episode(task, np.random.default_rng(3))
    rng = np.random.default_rng(3)  # the code before the fraction existed
    pos = rng.permutation(task.positives)
    np.testing.assert_array_equal(
        ep.query, np.concatenate([pos[5:], rng.choice(ds.negatives(task), n_neg, replace=False)])
    )
    assert int(np.isin(ep.query[ep.labels == 0], task.negatives).sum()) < round(0.5 * n_neg)
    with pytest.raises(ValueError, match="own_fraction"):
        sampler.eval_episode(task, np.random.default_rng(3), own_fraction=1.5)


def test_tasks_without_own_negatives_and_bad_fractions(tmp_path: Path, ds: Dataset) -> None:
    squares = Dataset.open(write_squares_dataset(tmp_path, {"train": 3}, negatives=0, domain="rope"))
    sampler = EpisodeSampler(squares, squares.tasks("train"), 5, own_negatives_fraction=1.0)
    ep = sampler.train_episode(squares.tasks("train")[0], 5, 5, np.random.default_rng(0))
    assert (ep.labels == 0).sum() == 5  # all from the other failures
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="own_negatives_fraction"):
            EpisodeSampler(ds, ds.tasks("train"), 5, own_negatives_fraction=bad)


def test_similar_concepts_share_a_colour_or_a_shape() -> None:
    from common.domains import nav, similar_concepts

    assert nav.similar_concepts("green-ball", "green-drum") and nav.similar_concepts("green-ball", "red-ball")
    assert not nav.similar_concepts("green-ball", "red-drum")
    assert not nav.similar_concepts("green-ball", "green-ball")  # the same concept is no failure at all
    assert similar_concepts("nav", "blue-pill", "blue-cube") and not similar_concepts("rope", "a-b", "a-c")


def test_a_share_of_negatives_comes_from_look_alike_concepts(tmp_path: Path) -> None:
    """On real navigation tasks: the look-alikes are the positives of other kinds of the target's colour or
    shape, and a similar fraction of 0.4 draws 2 of each query's 5 negatives from them."""
    from common.domains.nav import similar_concepts
    from services.actors.datagen import runner

    counts = {"train_tasks": 16, "val_tasks": 1, "test_tasks": 1, "positives": 3, "negatives": 2}
    counts |= {"pool_negatives": 2, "eval_pool_negatives": 1}
    nav = Dataset.open(
        runner.generate("nav", tmp_path / "nav", counts=counts, seed=3, workers=1, progress=False)
    )
    train = nav.tasks("train")
    task = next(
        t for t in train if any(similar_concepts(t.meta["concept"], o.meta["concept"]) for o in train)
    )
    similar = nav.similar_negatives(task)
    expected = [o.positives for o in train if similar_concepts(task.meta["concept"], o.meta["concept"])]
    np.testing.assert_array_equal(similar, np.unique(np.concatenate(expected)))
    assert np.isin(similar, nav.negatives(task)).all() and not np.isin(similar, task.positives).any()

    sampler = EpisodeSampler(nav, train, 2, own_negatives_fraction=0.2, similar_negatives_fraction=0.4)
    rng = np.random.default_rng(0)
    for _ in range(50):
        ep = sampler.train_episode(task, 1, 5, rng)
        negatives = ep.query[ep.labels == 0]
        assert len(negatives) == 5 and np.isin(negatives, nav.negatives(task)).all()
        assert np.isin(negatives[:1], task.negatives).all()  # own first, then the look-alikes
        assert np.isin(negatives[1:3], similar).all()
    with pytest.raises(ValueError, match="similar_negatives_fraction"):
        EpisodeSampler(nav, train, 2, own_negatives_fraction=0.7, similar_negatives_fraction=0.4)


def test_a_share_of_each_meta_batch_comes_from_the_focus_tasks(ds: Dataset) -> None:
    train = ds.tasks("train")
    focus = [t.task_id for t in train[:5]]
    sampler = EpisodeSampler(ds, train, 5, focus=focus, focus_fraction=0.5)
    rng = np.random.default_rng(0)
    shares = []
    for _ in range(100):
        batch = sampler.meta_batch(8, 5, 5, rng)
        ids = [ep.task_id for ep in batch]
        assert len(set(ids)) == 8  # distinct tasks, as without a focus
        shares.append(sum(i in focus for i in ids))
    assert set(shares) == {4}
    sampler = EpisodeSampler(ds, train, 5, focus=focus, focus_fraction=0.3)
    shares = [sum(ep.task_id in focus for ep in sampler.meta_batch(5, 5, 5, rng)) for _ in range(300)]
    assert set(shares) == {1, 2} and 1.35 < np.mean(shares) < 1.65  # 1.5 on average
    # Without the fraction the draw is the one before the focus existed.
    plain = EpisodeSampler(ds, train, 5, focus=focus).meta_batch(8, 5, 5, np.random.default_rng(4))
    rng = np.random.default_rng(4)
    picks = rng.choice(len(train), 8, replace=False)
    assert [ep.task_id for ep in plain] == [train[int(i)].task_id for i in picks]
    with pytest.raises(ValueError, match="no usable task is in focus"):
        EpisodeSampler(ds, train, 5, focus=["nope"], focus_fraction=0.5)
    with pytest.raises(ValueError, match="focus_fraction"):
        EpisodeSampler(ds, train, 5, focus=focus, focus_fraction=1.5)
