"""Generic meta-training data generation: parallel workers, progress bar, resumable, versioned output.

A domain module (``rope``, ``arrange``, ``nav``) supplies a :class:`DomainGenerator` that splits the work into
small :class:`Unit` s. Each unit runs in a worker process and is written as one chunk file, atomically
(:mod:`common.files`), so an interrupted run resumes by skipping the chunks already there and never sees half
a chunk. When every chunk exists, they are assembled into the format of :mod:`common.dataset`; its manifest,
which records the domain's negatives rule, is written last, so a dataset with a manifest is complete.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import multiprocessing
import os
import shutil
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from common import dataset as fmt
from common.domains import NAMES
from common.files import atomic_path, atomic_write_bytes, write_png

log = logging.getLogger(__name__)

GENERATOR_MODULES = {name: f"services.actors.datagen.{name}" for name in NAMES}
IMAGE_META = ("start_image",)
"""Keys of a task's ``meta`` that hold an image index (local in a unit's result, global in the manifest):
``start_image`` is the image of the task's ``init`` as its env renders it."""
CHUNKS = ".chunks"
PLAN = "plan.json"


@dataclass(frozen=True)
class Unit:
    """One independent piece of generation work (a task, a few tasks sharing images, or pool negatives)."""

    unit_id: str
    split: str
    kind: str  # "task" or "pool"
    seed: int
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class UnitResult:
    """What a unit produced; task indices are local to ``images``."""

    images: np.ndarray
    states: np.ndarray
    tasks: list[dict[str, Any]]


class DomainGenerator:
    """The domain side of data generation. Subclasses set the class attributes and implement both methods."""

    domain: str = ""
    version: str = "1"
    defaults: dict[str, int] = {}
    unversioned: frozenset[str] = frozenset()
    """Counts added after datasets were made without them: left out of the dataset id when 0, so a dataset
    made before they existed keeps its id."""
    state_dim: int = 0

    def plan(self, counts: dict[str, int], seed: int) -> list[Unit]:
        raise NotImplementedError

    def run(self, unit: Unit) -> UnitResult:
        raise NotImplementedError


class DatagenError(RuntimeError):
    """Generation cannot proceed (bad counts, a directory holding another run, a malformed unit result)."""


def load_generator(domain: str) -> DomainGenerator:
    if domain not in GENERATOR_MODULES:
        raise DatagenError(f"unknown domain {domain!r}; expected one of {sorted(GENERATOR_MODULES)}")
    generator: DomainGenerator = importlib.import_module(GENERATOR_MODULES[domain]).GENERATOR
    return generator


def resolve_counts(generator: DomainGenerator, overrides: dict[str, int] | None) -> dict[str, int]:
    counts = dict(generator.defaults)
    for key, value in (overrides or {}).items():
        if key not in counts:
            raise DatagenError(f"{generator.domain}: unknown count {key!r}; known: {sorted(counts)}")
        if int(value) < 0:
            raise DatagenError(f"{generator.domain}: count {key} must be >= 0, got {value}")
        counts[key] = int(value)
    return counts


def dataset_id(domain: str, version: str, seed: int, counts: dict[str, int]) -> str:
    digest = hashlib.sha256(json.dumps(counts, sort_keys=True).encode()).hexdigest()[:8]
    return f"{domain}-g{version}-s{seed}-{digest}"


def plan_dataset_id(generator: DomainGenerator, seed: int, counts: dict[str, int]) -> str:
    """The id of ``generator``'s dataset with these (resolved) counts; see ``DomainGenerator.unversioned``."""
    kept = {k: v for k, v in counts.items() if v or k not in generator.unversioned}
    return dataset_id(generator.domain, generator.version, seed, kept)


def generate(
    domain: str,
    out_dir: str | Path,
    counts: dict[str, int] | None = None,
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    max_units: int | None = None,
) -> Path:
    """Generate (or resume generating) ``domain``'s dataset into ``out_dir``; returns the directory.

    ``max_units`` stops after that many new chunks without assembling (used to test resumption)."""
    generator = load_generator(domain)
    counts = resolve_counts(generator, counts)
    out = Path(out_dir)
    plan_record = {
        "domain": domain,
        "generator_version": generator.version,
        "seed": seed,
        "counts": counts,
        "dataset_id": plan_dataset_id(generator, seed, counts),
    }
    if (out / fmt.MANIFEST).exists():
        existing = fmt.Dataset.open(out)
        if existing.version != plan_record["dataset_id"]:
            raise DatagenError(f"{out} already holds dataset {existing.version}; choose another --out")
        log.info("%s is already complete (%s)", out, existing.version)
        return out
    chunks = out / CHUNKS
    chunks.mkdir(parents=True, exist_ok=True)
    _check_plan(chunks / PLAN, plan_record)

    units = generator.plan(counts, seed)
    if len({u.unit_id for u in units}) != len(units):
        raise DatagenError(f"{domain}: generator planned duplicate unit ids")
    todo = [u for u in units if not (chunks / f"{u.unit_id}.npz").exists()]
    if max_units is not None:
        todo = todo[:max_units]
    if len(todo) < len(units):
        log.info("resuming: %d of %d units already done", len(units) - len(todo), len(units))
    for _ in tqdm(
        _run_units(domain, todo, chunks, workers),
        total=len(todo),
        desc=f"datagen {domain}",
        unit="unit",
        disable=not progress,
    ):
        pass
    if any(not (chunks / f"{u.unit_id}.npz").exists() for u in units):
        return out  # stopped early on purpose (max_units); a rerun resumes
    _assemble(out, units, plan_record, generator.state_dim)
    shutil.rmtree(chunks)
    return out


def _check_plan(path: Path, plan_record: dict[str, Any]) -> None:
    if path.exists():
        previous = json.loads(path.read_text())
        if previous != plan_record:
            raise DatagenError(
                f"{path.parent.parent} holds an unfinished run with other settings "
                f"({previous['dataset_id']}, seed {previous['seed']}); resume it with the same arguments "
                "or choose another --out"
            )
    else:
        atomic_write_bytes(path, json.dumps(plan_record, indent=1).encode())


def _run_units(domain: str, units: list[Unit], chunks: Path, workers: int) -> Iterator[str]:
    jobs = [(domain, asdict(u), str(chunks)) for u in units]
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield _run_unit(job)
        return
    # spawn: workers build their own MuJoCo contexts; fork would share a GL/tokio state that does not survive.
    with multiprocessing.get_context("spawn").Pool(workers, initializer=_worker_init) as pool:
        yield from pool.imap_unordered(_run_unit, jobs)


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")


def _run_unit(job: tuple[str, dict[str, Any], str]) -> str:
    domain, unit_fields, chunks = job
    unit = Unit(**unit_fields)
    result = load_generator(domain).run(unit)
    _validate(unit, result)
    tasks_json = np.frombuffer(json.dumps(result.tasks).encode(), dtype=np.uint8)
    with atomic_path(Path(chunks) / f"{unit.unit_id}.npz", suffix=".npz") as tmp:
        np.savez(tmp, images=result.images, states=result.states, tasks=tasks_json)
    return unit.unit_id


def _validate(unit: Unit, result: UnitResult) -> None:
    images, states = result.images, result.states
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[3] != 3:
        raise DatagenError(
            f"{unit.unit_id}: images must be uint8 [n,H,W,3], got {images.dtype} {images.shape}"
        )
    if states.ndim != 2 or len(states) != len(images):
        raise DatagenError(f"{unit.unit_id}: states must be [n, D] with n = {len(images)}")
    for task in result.tasks:
        for key in ("positives", "negatives"):
            idx = np.asarray(task[key], dtype=np.int64)
            if idx.size and (idx.min() < 0 or idx.max() >= len(images)):
                raise DatagenError(f"{unit.unit_id}: task {task.get('name')} has {key} out of range")
        for key in IMAGE_META:
            index = task.get("meta", {}).get(key)
            if index is not None and not 0 <= int(index) < len(images):
                raise DatagenError(f"{unit.unit_id}: task {task.get('name')} has meta {key} out of range")


def _assemble(out: Path, units: list[Unit], plan_record: dict[str, Any], state_dim: int) -> None:
    chunks = out / CHUNKS
    sizes = []
    for unit in units:
        with np.load(chunks / f"{unit.unit_id}.npz", allow_pickle=False) as z:
            sizes.append(len(z["images"]))
    total = int(sum(sizes))
    first_shape = None
    with np.load(chunks / f"{units[0].unit_id}.npz", allow_pickle=False) as z:
        first_shape = z["images"].shape[1:]
    tasks: list[dict[str, Any]] = []
    pools: dict[str, list[int]] = {s: [] for s in fmt.SPLITS}
    with (
        atomic_path(out / fmt.IMAGES, suffix=".npy") as images_tmp,
        atomic_path(out / fmt.STATES, suffix=".npy") as states_tmp,
    ):
        images = np.lib.format.open_memmap(images_tmp, mode="w+", dtype=np.uint8, shape=(total, *first_shape))
        states = np.lib.format.open_memmap(states_tmp, mode="w+", dtype=np.float32, shape=(total, state_dim))
        offset = 0
        for unit, size in zip(units, sizes, strict=True):
            with np.load(chunks / f"{unit.unit_id}.npz", allow_pickle=False) as z:
                images[offset : offset + size] = z["images"]
                states[offset : offset + size] = z["states"]
                unit_tasks = json.loads(z["tasks"].tobytes().decode())
            if unit.kind == "pool":
                pools[unit.split].extend(range(offset, offset + size))
            for i, task in enumerate(unit_tasks):
                meta = dict(task.get("meta", {}))
                for key in IMAGE_META:
                    if meta.get(key) is not None:
                        meta[key] = offset + int(meta[key])
                tasks.append(
                    {
                        "task_id": f"{unit.unit_id}-{i}" if len(unit_tasks) > 1 else unit.unit_id,
                        "split": unit.split,
                        "name": task["name"],
                        "positives": [offset + int(j) for j in task["positives"]],
                        "negatives": [offset + int(j) for j in task["negatives"]],
                        "goal": task.get("goal"),
                        "init": task.get("init"),
                        "meta": {**meta, "unit": unit.unit_id, "seed": unit.seed},
                    }
                )
            offset += size
        images.flush()
        states.flush()
        del images, states
    manifest = {
        "format": fmt.FORMAT_NAME,
        "format_version": fmt.FORMAT_VERSION,
        **plan_record,
        "num_images": total,
        "image_shape": list(first_shape),
        "state_dim": state_dim,
        "split_sizes": {s: sum(1 for t in tasks if t["split"] == s) for s in fmt.SPLITS},
        "negatives_rule": fmt.NegativesRule.default(plan_record["domain"]).to_json(),
        "pools": pools,
        "tasks": tasks,
    }
    atomic_write_bytes(out / fmt.MANIFEST, json.dumps(manifest).encode())


def contact_sheet(dataset_dir: str | Path, task_id: str, out_png: str | Path, per_row: int = 10) -> Path:
    """Write a PNG grid: the task's positives on top, its negatives below, 2x enlarged."""
    ds = fmt.Dataset.open(dataset_dir)
    task = next((t for s in fmt.SPLITS for t in ds.tasks(s) if t.task_id == task_id), None)
    if task is None:
        raise DatagenError(f"no task {task_id!r} in {dataset_dir}")
    rng = np.random.default_rng(0)
    negatives = ds.negatives(task)
    picks = [task.positives[:per_row], rng.permutation(negatives)[:per_row]]
    h, w = ds.images.shape[1:3]
    pad = 4
    sheet = np.full((2 * (h + pad) + pad, per_row * (w + pad) + pad, 3), 255, np.uint8)
    for row, indices in enumerate(picks):
        for col, index in enumerate(indices):
            y, x = pad + row * (h + pad), pad + col * (w + pad)
            sheet[y : y + h, x : x + w] = ds.images[int(index)]
    return write_png(out_png, sheet)
