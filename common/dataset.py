"""The on-disk meta-training dataset: written by the actors' datagen, read by classifier, learner, planner.

Layout of a dataset directory::

    manifest.json      format name + version, domain, generator version, seed, counts, negatives rule,
                       tasks, pools
    images.npy         uint8 [N, 64, 64, 3], RGB, memory-mapped on read
    states.npy         float32 [N, D] ground-truth state per image (oracles and evaluation only)

Tasks hold global image indices. Every file is plain numpy or JSON: nothing is unpickled.

A task's failures (:meth:`Dataset.negatives`) are its own ``negatives`` plus what the manifest's
``negatives_rule`` adds (:class:`NegativesRule`), for example::

    "negatives_rule": {"pool": true, "other_positives": true}

- ``pool``: the images of its split's pool (shared negatives);
- ``other_positives``: the positives of the other tasks of its split, except tasks with the same
  ``meta["concept"]`` (navigation: the same target object in another room is the same goal). Set where a
  domain's tasks are exclusive concepts (rope shapes, navigation targets), not where they overlap
  (arrangement: another pair of objects in the same relation is not this task's failure).

Datagen writes the rule of the domain it generated. A manifest written before the rule was recorded is read
with its domain's default (``common.domains``: pool, and other positives where
``other_positives_are_negatives``), so older datasets open unchanged.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.domains import DOMAINS, similar_concepts

FORMAT_NAME = "flo-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
IMAGES = "images.npy"
STATES = "states.npy"
SPLITS = ("train", "val", "test")


class DatasetError(ValueError):
    """A dataset directory is missing, damaged, or of a format this reader does not understand."""


@dataclass(frozen=True)
class NegativesRule:
    """Which images beside a task's own negatives are its failures (the manifest's ``negatives_rule``)."""

    pool: bool = True
    """Its split's pool."""
    other_positives: bool = False
    """The positives of the other tasks of its split, except those of the same ``meta["concept"]``."""

    @classmethod
    def default(cls, domain: str) -> NegativesRule:
        """The rule of ``domain``'s datasets (other positives off for a domain ``common.domains`` lacks)."""
        known = DOMAINS.get(domain)
        return cls(other_positives=known is not None and known.other_positives_are_negatives)

    @classmethod
    def from_json(cls, record: Any) -> NegativesRule:
        names = {"pool", "other_positives"}
        if not isinstance(record, dict) or set(record) - names:
            raise DatasetError(f"negatives_rule must be an object with keys {sorted(names)}, got {record!r}")
        if not all(isinstance(v, bool) for v in record.values()):
            raise DatasetError(f"negatives_rule values must be true or false, got {record!r}")
        return cls(**record)

    def to_json(self) -> dict[str, bool]:
        return {"pool": self.pool, "other_positives": self.other_positives}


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
        rule = manifest.get("negatives_rule")
        self.negatives_rule = (
            NegativesRule.default(self.domain) if rule is None else NegativesRule.from_json(rule)
        )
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
        """All failures for ``task``: its own negatives and what the dataset's :class:`NegativesRule` adds
        (its split's pool; the positives of the other tasks of its split, except tasks of the same
        ``meta["concept"]``). Never one of its positives."""
        rule = self.negatives_rule
        parts = [task.negatives]
        if rule.pool:
            parts.append(self._pools[task.split])
        if rule.other_positives:
            concept = task.meta.get("concept")
            parts += [
                other.positives
                for other in self._tasks[task.split]
                if other.task_id != task.task_id and (concept is None or other.meta.get("concept") != concept)
            ]
        negatives = np.unique(np.concatenate(parts))
        return negatives[~np.isin(negatives, task.positives)]

    def similar_negatives(self, task: Task) -> np.ndarray:
        """The positives of the other tasks of ``task``'s split whose concept looks like its own
        (:func:`common.domains.similar_concepts`; navigation: a kind of the same colour or shape). They are
        among its failures when the negatives rule adds other positives, and empty otherwise."""
        concept = task.meta.get("concept")
        if concept is None or not self.negatives_rule.other_positives:
            return np.zeros(0, np.int64)
        parts = [
            other.positives
            for other in self._tasks[task.split]
            if other.meta.get("concept") is not None
            and similar_concepts(self.domain, concept, other.meta["concept"])
        ]
        if not parts:
            return np.zeros(0, np.int64)
        similar = np.unique(np.concatenate(parts))
        return similar[~np.isin(similar, task.positives)]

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


def extend_negatives(
    ds: Dataset,
    out: str | Path,
    added: dict[str, tuple[np.ndarray, np.ndarray]],
    tag: str,
    record: dict[str, Any] | None = None,
) -> Dataset:
    """A new version of ``ds`` at ``out`` whose *training* tasks named in ``added`` have more negatives
    (:func:`extend_examples` without positives)."""
    return extend_examples(ds, out, added, {}, tag, record)


def extend_examples(
    ds: Dataset,
    out: str | Path,
    negatives: dict[str, tuple[np.ndarray, np.ndarray]],
    positives: dict[str, tuple[np.ndarray, np.ndarray]],
    tag: str,
    record: dict[str, Any] | None = None,
) -> Dataset:
    """A new version of ``ds`` at ``out`` whose *training* tasks named in ``negatives`` or ``positives`` have
    more of them.

    Each maps a train task id to ``(images uint8 [n, H, W, 3], states float32 [n, D])``, appended after
    ``ds``'s images and listed among that task's own ``negatives`` or ``positives``. Val and test tasks are
    never touched: a task of another split is an error. The new ``dataset_id`` is ``ds``'s with ``-<tag>``
    added; the manifest keeps its ``parent`` and ``record`` (what made the additions, counts per task)."""
    tasks = {t["task_id"]: t for t in ds.manifest["tasks"]}
    for task_id, (images, states) in [*negatives.items(), *positives.items()]:
        if task_id not in tasks:
            raise DatasetError(f"no task {task_id!r} in {ds.path}")
        if tasks[task_id]["split"] != "train":
            raise DatasetError(
                f"{task_id} is a {tasks[task_id]['split']} task: only training tasks get examples added"
            )
        if images.dtype != np.uint8 or images.shape[1:] != ds.images.shape[1:] or len(states) != len(images):
            raise DatasetError(
                f"{task_id}: images must be uint8 {list(ds.images.shape[1:])} with one state each"
            )
        if states.shape[1:] != ds.states.shape[1:]:
            raise DatasetError(f"{task_id}: states must be [n, {ds.states.shape[1]}]")
    out = Path(out)
    if out.resolve() == ds.path.resolve():
        raise DatasetError("extending a dataset writes a new one; give it another directory")
    out.mkdir(parents=True, exist_ok=True)
    n_old = len(ds.images)
    manifest = json.loads(json.dumps(ds.manifest))
    offset = n_old
    parts: list[tuple[np.ndarray, np.ndarray]] = []  # in the order written: the manifest's, like the indices
    for task in manifest["tasks"]:
        for key, added in (("negatives", negatives), ("positives", positives)):
            if task["task_id"] in added:
                images, states = added[task["task_id"]]
                task[key] = task[key] + list(range(offset, offset + len(images)))
                offset += len(images)
                parts.append((images, np.asarray(states, ds.states.dtype)))
    n_new = offset
    manifest["num_images"] = n_new
    manifest["dataset_id"] = f"{ds.version}-{tag}"
    manifest["parent"] = ds.version
    counts = {task_id: len(images) for task_id, (images, _) in negatives.items()}
    manifest["added_negatives"] = (record or {}) | {"tasks": counts}
    if positives:
        manifest["added_positives"] = {
            "tasks": {task_id: len(images) for task_id, (images, _) in positives.items()}
        }
    for name, old, column in ((IMAGES, ds.images, 0), (STATES, ds.states, 1)):
        tmp = out / f".{name}.tmp.npy"
        array = np.lib.format.open_memmap(tmp, mode="w+", dtype=old.dtype, shape=(n_new, *old.shape[1:]))
        for start in range(0, n_old, 4096):  # in blocks: the old images are memory-mapped
            stop = min(start + 4096, n_old)
            array[start:stop] = old[start:stop]
        if parts:
            array[n_old:] = np.concatenate([part[column] for part in parts])
        array.flush()
        del array
        tmp.replace(out / name)
    tmp = out / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest))
    tmp.replace(out / MANIFEST)  # last: a directory with a manifest is a whole dataset
    return Dataset.open(out)
