"""Scores of images the service has already scored against a goal, looked up by the image's content.

A DQN run on navigation starts every episode from the same pose and, once its exploration rate is low, walks
much the same path again and again: most of the frames it sends to be scored have been scored before
(``make bench BENCH=dqn`` prints the share). Every metric scores an image on its own (FLO's layer norms are
per image), so a score looked up is the score that would be computed, to the float rounding by which batches
of different sizes already differ. It is keyed by the goal, its version (feedback makes a new one), the
subgoal, the precision and a SHA-1 of the image's bytes (7 us for a 64x64 frame, against 0.2 ms for the
navigation FLO net and 1 ms for the AE), and it forgets the least recently used entries beyond its capacity.
"""

from __future__ import annotations

import hashlib
import struct
import threading
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from services.classifier.baselines import GoalScores

_ROW = struct.Struct("<fff")  # confidence, reward, distance (NaN: the metric gives none)


class ScoreCache:
    def __init__(self, capacity: int) -> None:
        if capacity < 0:
            raise ValueError("the score cache's capacity is 0 (off) or more entries")
        self.capacity = capacity
        self._rows: OrderedDict[bytes, bytes] = OrderedDict()
        self._lock = threading.Lock()  # the service loop and the bulk worker both score
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._rows)

    def score(
        self, scope: tuple[object, ...], images: np.ndarray, compute: Callable[[np.ndarray], GoalScores]
    ) -> GoalScores:
        """``compute(images)``'s scores, computing only for images not seen under ``scope`` (and each of
        those once, however often it repeats in ``images``)."""
        if not self.capacity or images.dtype != np.uint8 or images.ndim != 4:
            return compute(images)
        prefix = hashlib.sha1(repr(scope).encode(), usedforsecurity=False).digest()[:8]
        keys = [
            prefix + hashlib.sha1(np.ascontiguousarray(im).data, usedforsecurity=False).digest()
            for im in images
        ]
        confidence = np.empty(len(images), np.float32)
        reward = np.empty(len(images), np.float32)
        distance = np.empty(len(images), np.float32)
        missing: dict[bytes, list[int]] = {}
        with self._lock:
            for i, key in enumerate(keys):
                row = self._rows.get(key)
                if row is None:
                    missing.setdefault(key, []).append(i)
                else:
                    self._rows.move_to_end(key)
                    confidence[i], reward[i], distance[i] = _ROW.unpack(row)
            self.hits += len(images) - len(missing)  # repeats within the batch count: they are not computed
            self.misses += len(missing)
        if missing:
            first = [rows[0] for rows in missing.values()]
            new = compute(images[first])
            new_distance = np.full(len(first), np.nan, np.float32) if new.distance is None else new.distance
            with self._lock:
                for j, (key, rows) in enumerate(missing.items()):
                    confidence[rows], reward[rows], distance[rows] = (
                        new.confidence[j],
                        new.reward[j],
                        new_distance[j],
                    )
                    self._rows[key] = _ROW.pack(new.confidence[j], new.reward[j], new_distance[j])
                while len(self._rows) > self.capacity:
                    self._rows.popitem(last=False)
            has_distance = new.distance is not None
        else:
            has_distance = not np.isnan(distance[0])  # one scope, one metric: all rows have one or none
        return GoalScores(confidence, reward, distance if has_distance else None)

    def stats(self) -> dict[str, int]:
        return {"entries": len(self._rows), "hits": self.hits, "misses": self.misses}
