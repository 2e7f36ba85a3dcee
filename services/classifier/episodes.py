"""Few-shot episodes drawn from a dataset: K support positives and a labelled query of the same task.

Meta-training queries hold ``query_positives`` held-out positives and as many negatives (balanced, as the
authors subsample a task's failures), drawn from ``Dataset.negatives(task)``. Evaluation queries hold
every remaining positive and an equal number of negatives.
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
    """Draws episodes for a fixed list of tasks; caches each task's negatives (they are unions)."""

    def __init__(self, ds: Dataset, tasks: Sequence[Task], k_shot: int) -> None:
        usable = [t for t in tasks if len(t.positives) > k_shot]
        if not usable:
            raise ValueError(f"no task has more than K={k_shot} positives")
        self.ds = ds
        self.tasks = usable
        self.skipped = len(tasks) - len(usable)
        self.k_shot = k_shot
        self._negatives: dict[str, np.ndarray] = {}

    def negatives(self, task: Task) -> np.ndarray:
        if task.task_id not in self._negatives:
            neg = self.ds.negatives(task)
            if len(neg) == 0:
                raise ValueError(f"task {task.task_id} has no negatives")
            self._negatives[task.task_id] = neg
        return self._negatives[task.task_id]

    def train_episode(
        self, task: Task, query_positives: int, query_negatives: int, rng: np.random.Generator
    ) -> Episode:
        """Fixed-size episode; query images are drawn with replacement only when a task has too few."""
        pos = rng.permutation(task.positives)
        support, rest = pos[: self.k_shot], pos[self.k_shot :]
        qpos = rng.choice(rest, query_positives, replace=len(rest) < query_positives)
        neg = self.negatives(task)
        qneg = rng.choice(neg, query_negatives, replace=len(neg) < query_negatives)
        query = np.concatenate([qpos, qneg])
        labels = np.concatenate([np.ones(len(qpos), np.int64), np.zeros(len(qneg), np.int64)])
        return Episode(task.task_id, support, query, labels)

    def meta_batch(
        self, size: int, query_positives: int, query_negatives: int, rng: np.random.Generator
    ) -> list[Episode]:
        """``size`` episodes of distinct tasks (with replacement only if there are fewer tasks)."""
        picks = rng.choice(len(self.tasks), size, replace=len(self.tasks) < size)
        return [self.train_episode(self.tasks[int(i)], query_positives, query_negatives, rng) for i in picks]

    def eval_episode(self, task: Task, rng: np.random.Generator) -> Episode:
        """K random support positives; query: all other positives and as many negatives (fewer when the task
        has fewer)."""
        pos = rng.permutation(task.positives)
        support, qpos = pos[: self.k_shot], pos[self.k_shot :]
        neg = self.negatives(task)
        n_neg = min(len(neg), max(1, len(qpos)))
        qneg = rng.choice(neg, n_neg, replace=False)
        query = np.concatenate([qpos, qneg])
        labels = np.concatenate([np.ones(len(qpos), np.int64), np.zeros(n_neg, np.int64)])
        return Episode(task.task_id, support, query, labels)

    def eval_episodes(self, rng: np.random.Generator, per_task: int = 1) -> list[Episode]:
        return [self.eval_episode(t, rng) for t in self.tasks for _ in range(per_task)]


def gather(images: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Images at ``indices`` (any shape) from a memory-mapped array, read in sorted order."""
    flat = np.asarray(indices, dtype=np.int64).reshape(-1)
    uniq, inverse = np.unique(flat, return_inverse=True)
    block = np.asarray(images[uniq])
    return block[inverse].reshape(*np.shape(indices), *images.shape[1:])
