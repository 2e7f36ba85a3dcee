"""The on-disk meta-training dataset: written by the actors' datagen, read by classifier, learner, planner.

Layout of a dataset directory::

    manifest.json      format name + version, domain, generator version, seed, counts, tasks, pools
    images.npy         uint8 [N, 64, 64, 3], RGB, memory-mapped on read
    states.npy         float32 [N, D] ground-truth state per image (oracles and evaluation only)

Tasks hold global image indices. Every file is plain numpy or JSON: nothing is unpickled.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_NAME = "flo-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
IMAGES = "images.npy"
STATES = "states.npy"
SPLITS = ("train", "val", "test")
# Domains whose tasks are exclusive concepts: another task's positive is a failure for this one.
OTHER_POSITIVES_ARE_NEGATIVES = {"rope": True, "nav": True, "arrange": False}


class DatasetError(ValueError):
    """A dataset directory is missing, damaged, or of a format this reader does not understand."""


@dataclass(frozen=True)
class Task:
    """One goal: its positive images and its own negatives (indices into ``Dataset.images``)."""

    task_id: str
    split: str
    name: str
    positives: np.ndarray
    negatives: np.ndarray
    goal: Any = None
    init: Any = None
    meta: dict[str, Any] = field(default_factory=dict)


class Dataset:
    """Read-only view of a generated dataset."""

    def __init__(self, path: Path, manifest: dict[str, Any]) -> None:
        self.path = path
        self.manifest = manifest
        self.domain: str = manifest["domain"]
        self.version: str = manifest["dataset_id"]
        self.images: np.ndarray = np.load(path / IMAGES, mmap_mode="r", allow_pickle=False)
        self.states: np.ndarray = np.load(path / STATES, mmap_mode="r", allow_pickle=False)
        if len(self.images) != manifest["num_images"] or len(self.states) != manifest["num_images"]:
            raise DatasetError(f"{path}: image/state counts do not match the manifest; regenerate it")
        self._tasks = {
            split: [_task_from_json(t) for t in manifest["tasks"] if t["split"] == split] for split in SPLITS
        }
        self._pools = {
            split: np.asarray(manifest["pools"].get(split, []), dtype=np.int64) for split in SPLITS
        }

    @classmethod
    def open(cls, path: str | Path) -> Dataset:
        path = Path(path)
        manifest_path = path / MANIFEST
        if not manifest_path.is_file():
            raise DatasetError(f"{path} is not a flo dataset (no {MANIFEST}); create one with `flo datagen`")
        try:
            manifest = json.loads(manifest_path.read_text())
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{manifest_path}: unreadable manifest ({exc})") from exc
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
            raise DatasetError(f"{manifest_path}: not a {FORMAT_NAME} manifest")
        version = manifest.get("format_version")
        if version != FORMAT_VERSION:
            raise DatasetError(
                f"{manifest_path}: format version {version!r}, this reader understands {FORMAT_VERSION}; "
                "regenerate the dataset or use a matching flo release"
            )
        return cls(path, manifest)

    def tasks(self, split: str) -> list[Task]:
        if split not in self._tasks:
            raise DatasetError(f"unknown split {split!r}; expected one of {SPLITS}")
        return list(self._tasks[split])

    def pool(self, split: str) -> np.ndarray:
        return self._pools[split]

    def negatives(self, task: Task) -> np.ndarray:
        """All failures for ``task``: its own negatives, its split's pool and, where the domain's tasks are
        exclusive, the positives of the other tasks of its split, except tasks of the same ``meta["concept"]``
        (navigation: the same target object in another room is the same goal)."""
        parts = [task.negatives, self._pools[task.split]]
        if OTHER_POSITIVES_ARE_NEGATIVES.get(self.domain, False):
            concept = task.meta.get("concept")
            parts += [
                other.positives
                for other in self._tasks[task.split]
                if other.task_id != task.task_id and (concept is None or other.meta.get("concept") != concept)
            ]
        negatives = np.unique(np.concatenate(parts))
        return negatives[~np.isin(negatives, task.positives)]

    def __repr__(self) -> str:
        counts = {s: len(t) for s, t in self._tasks.items()}
        return f"Dataset({self.domain}, {len(self.images)} images, tasks {counts}, id {self.version})"


def _task_from_json(record: dict[str, Any]) -> Task:
    return Task(
        task_id=record["task_id"],
        split=record["split"],
        name=record["name"],
        positives=np.asarray(record["positives"], dtype=np.int64),
        negatives=np.asarray(record["negatives"], dtype=np.int64),
        goal=record.get("goal"),
        init=record.get("init"),
        meta=record.get("meta", {}),
    )
