"""Few-shot episodes drawn from a dataset: K support positives and a labelled query of the same task.

Meta-training queries hold ``query_positives`` held-out positives and as many negatives (balanced, as the
authors subsample a task's failures), drawn from ``Dataset.negatives(task)``; with an
``own_negatives_fraction``, that share of them comes from the task's own ``negatives`` (rope: its start and
the shapes on the way to its goal), which are otherwise a few among its thousands of failures; with a
``similar_negatives_fraction``, that share comes from the positives of look-alike concepts
(``Dataset.similar_negatives``; navigation: kinds of the target's colour or shape). With a
``focus_fraction``, that share of each meta-batch's tasks comes from the ``focus`` tasks (arrangement: pairs
of one colour), which are otherwise drawn only as often as they occur. Evaluation queries hold every
remaining positive and an equal number of negatives, drawn from all its failures (with an ``own_fraction``,
that share from its own).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.dataset import Dataset, Task


@dataclass(frozen=True)
class Episode:
    task_id: str
    support: np.ndarray
    """int64 [K] positive image indices the classifier adapts to."""
    query: np.ndarray
    """int64 [Q] held-out image indices."""
    labels: np.ndarray
    """int64 [Q], 1 = goal."""


class EpisodeSampler:
    """Draws episodes for a fixed list of tasks; caches each task's negatives (they are unions).

    ``own_negatives_fraction`` of each training query's negatives are drawn from the task's own negatives
    (where it has some): a fraction f of n negatives is floor(f n) of them, plus one with probability
    f n - floor(f n), so that on average exactly f of them are; ``similar_negatives_fraction`` likewise
    draws from the positives of look-alike concepts; the rest come from all its failures (own and similar
    ones included), as without them. Evaluation episodes ignore both (``eval_episode`` takes its own
    ``own_fraction``)."""

    def __init__(
        self,
        ds: Dataset,
        tasks: Sequence[Task],
        k_shot: int,
        own_negatives_fraction: float = 0.0,
        similar_negatives_fraction: float = 0.0,
        focus: Sequence[str] = (),
        focus_fraction: float = 0.0,
    ) -> None:
        usable = [t for t in tasks if len(t.positives) > k_shot]
        if not usable:
            raise ValueError(f"no task has more than K={k_shot} positives")
        if not 0.0 <= own_negatives_fraction <= 1.0:
            raise ValueError(f"own_negatives_fraction must be in [0, 1], got {own_negatives_fraction}")
        if not 0.0 <= similar_negatives_fraction <= 1.0 - own_negatives_fraction:
            raise ValueError(
                f"similar_negatives_fraction must be in [0, 1 - own_negatives_fraction], got "
                f"{similar_negatives_fraction} beside {own_negatives_fraction}"
            )
        if not 0.0 <= focus_fraction <= 1.0:
            raise ValueError(f"focus_fraction must be in [0, 1], got {focus_fraction}")
        chosen = set(focus)
        self._focus = np.array([i for i, t in enumerate(usable) if t.task_id in chosen], np.int64)
        self._unfocused = np.setdiff1d(np.arange(len(usable)), self._focus)
        if focus_fraction and not len(self._focus):
            raise ValueError("focus_fraction is set but no usable task is in focus")
        if focus_fraction < 1.0 and focus_fraction and not len(self._unfocused):
            raise ValueError("focus_fraction is below 1 but every usable task is in focus")
        self.focus_fraction = focus_fraction
        self.ds = ds
        self.tasks = usable
        self.skipped = len(tasks) - len(usable)
        self.k_shot = k_shot
        self.own_negatives_fraction = own_negatives_fraction
        self.similar_negatives_fraction = similar_negatives_fraction
        self._negatives: dict[str, np.ndarray] = {}
        self._own: dict[str, np.ndarray] = {}
        self._similar: dict[str, np.ndarray] = {}

    def negatives(self, task: Task) -> np.ndarray:
        if task.task_id not in self._negatives:
            neg = self.ds.negatives(task)
            if len(neg) == 0:
                raise ValueError(f"task {task.task_id} has no negatives")
            self._negatives[task.task_id] = neg
        return self._negatives[task.task_id]

    def own_negatives(self, task: Task) -> np.ndarray:
        """The task's own ``negatives`` (never one of its positives); may be empty."""
        if task.task_id not in self._own:
            own = np.unique(task.negatives)
            self._own[task.task_id] = own[~np.isin(own, task.positives)]
        return self._own[task.task_id]

    def similar_negatives(self, task: Task) -> np.ndarray:
        """Positives of look-alike concepts (``Dataset.similar_negatives``); may be empty."""
        if task.task_id not in self._similar:
            self._similar[task.task_id] = self.ds.similar_negatives(task)
        return self._similar[task.task_id]

    @staticmethod
    def _share_count(fraction: float, available: int, query_negatives: int, rng: np.random.Generator) -> int:
        """How many of ``query_negatives`` to draw from a part holding ``available`` images (no draw at
        fraction 0, so the random stream is the one sampling had before the fraction existed)."""
        if fraction == 0.0 or available == 0:
            return 0
        share = fraction * query_negatives
        count = int(np.floor(share))
        if share > count and rng.random() < share - count:
            count += 1
        return count

    def train_episode(
        self, task: Task, query_positives: int, query_negatives: int, rng: np.random.Generator
    ) -> Episode:
        """Fixed-size episode; query images are drawn with replacement only when a task has too few. Its
        own negatives come first among the query's negatives, then the similar ones."""
        pos = rng.permutation(task.positives)
        support, rest = pos[: self.k_shot], pos[self.k_shot :]
        qpos = rng.choice(rest, query_positives, replace=len(rest) < query_positives)
        own = self.own_negatives(task)
        n_own = self._share_count(self.own_negatives_fraction, len(own), query_negatives, rng)
        similar = self.similar_negatives(task) if self.similar_negatives_fraction else np.zeros(0, np.int64)
        n_similar = self._share_count(self.similar_negatives_fraction, len(similar), query_negatives, rng)
        neg = self.negatives(task)
        n_rest = query_negatives - n_own - n_similar
        qneg = rng.choice(neg, n_rest, replace=len(neg) < n_rest)
        if n_similar:
            qneg = np.concatenate([rng.choice(similar, n_similar, replace=len(similar) < n_similar), qneg])
        if n_own:
            qneg = np.concatenate([rng.choice(own, n_own, replace=len(own) < n_own), qneg])
        query = np.concatenate([qpos, qneg])
        labels = np.concatenate([np.ones(len(qpos), np.int64), np.zeros(len(qneg), np.int64)])
        return Episode(task.task_id, support, query, labels)

    def meta_batch(
        self, size: int, query_positives: int, query_negatives: int, rng: np.random.Generator
    ) -> list[Episode]:
        """``size`` episodes of distinct tasks (with replacement only if there are fewer tasks); with a
        ``focus_fraction`` f, floor(f size) of them, or one more with probability of the rest, are focus tasks
        and the others are not."""
        if self.focus_fraction == 0.0:  # the random stream sampling had before the focus existed
            picks = rng.choice(len(self.tasks), size, replace=len(self.tasks) < size)
        else:
            n_focus = self._share_count(self.focus_fraction, len(self._focus), size, rng)
            parts = [(self._focus, n_focus), (self._unfocused, size - n_focus)]
            picks = np.concatenate([rng.choice(pool, n, replace=len(pool) < n) for pool, n in parts if n])
        return [self.train_episode(self.tasks[int(i)], query_positives, query_negatives, rng) for i in picks]

    def eval_episode(self, task: Task, rng: np.random.Generator, own_fraction: float = 0.0) -> Episode:
        """K random support positives; query: all other positives and as many negatives (fewer when the task
        has fewer). With an ``own_fraction``, that share of the negatives (rounded, at most all of them) are
        the task's own, the shapes an optimiser reaches; among all its failures they are a few in hundreds."""
        if not 0.0 <= own_fraction <= 1.0:
            raise ValueError(f"own_fraction must be in [0, 1], got {own_fraction}")
        pos = rng.permutation(task.positives)
        support, qpos = pos[: self.k_shot], pos[self.k_shot :]
        neg = self.negatives(task)
        n_neg = min(len(neg), max(1, len(qpos)))
        own = self.own_negatives(task) if own_fraction else np.zeros(0, np.int64)
        n_own = min(len(own), round(own_fraction * n_neg))
        if n_own:
            chosen = rng.choice(own, n_own, replace=False)
            rest = np.setdiff1d(neg, chosen)
            qneg = np.concatenate([chosen, rng.choice(rest, min(len(rest), n_neg - n_own), replace=False)])
        else:  # the random stream evaluation had before the fraction existed
            qneg = rng.choice(neg, n_neg, replace=False)
        query = np.concatenate([qpos, qneg])
        labels = np.concatenate([np.ones(len(qpos), np.int64), np.zeros(len(qneg), np.int64)])
        return Episode(task.task_id, support, query, labels)

    def eval_episodes(
        self, rng: np.random.Generator, per_task: int = 1, own_fraction: float = 0.0
    ) -> list[Episode]:
        return [self.eval_episode(t, rng, own_fraction) for t in self.tasks for _ in range(per_task)]


def gather(images: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Images at ``indices`` (any shape) from a memory-mapped array, read in sorted order."""
    flat = np.asarray(indices, dtype=np.int64).reshape(-1)
    uniq, inverse = np.unique(flat, return_inverse=True)
    block = np.asarray(images[uniq])
    return block[inverse].reshape(*np.shape(indices), *images.shape[1:])
