"""A tiny real dataset in the ``common.dataset`` format, built without MuJoCo so classifier tests stay fast.

Images are 32x32: a grey textured table with one square of a random colour and size. A task is a place:
its positives have the square's centre within 3 px of the task's centre, its negatives at least 9 px away.
Train, val and test tasks have different centres, so held-out tasks are new goals of the same kind, and
colour and size are nuisances a goal classifier must ignore. The state is the square's centre (x, y).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common import dataset as fmt

SIZE = 32


def _image(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    img = np.full((SIZE, SIZE, 3), 110, np.int16) + rng.integers(-12, 13, (SIZE, SIZE, 1))
    half = int(rng.integers(2, 4))
    colour = rng.integers(150, 256, 3)
    colour[rng.integers(3)] = rng.integers(0, 60)
    cx, cy = np.round(centre).astype(int)
    img[max(cy - half, 0) : cy + half + 1, max(cx - half, 0) : cx + half + 1] = colour
    return np.clip(img, 0, 255).astype(np.uint8)


def _sample_point(rng: np.random.Generator, centre: np.ndarray, near: bool) -> np.ndarray:
    """Near: uniform in the 3 px disc around ``centre``; far: uniform on the image at least 9 px away."""
    while True:
        p = centre + rng.uniform(-3, 3, 2) if near else rng.uniform(3, SIZE - 4, 2)
        d = np.linalg.norm(p - centre)
        if (near and d <= 3.0) or (not near and d >= 9.0):
            return p


def write_squares_dataset(
    out: Path,
    tasks: dict[str, int] | None = None,
    positives: int = 12,
    negatives: int = 12,
    pool: int = 20,
    seed: int = 0,
    domain: str = "arrange",
) -> Path:
    """Write the dataset to ``out`` and return it (domain 'arrange': no other-task positives as negatives)."""
    tasks = tasks or {"train": 24, "val": 6, "test": 6}
    rng = np.random.default_rng(seed)
    images: list[np.ndarray] = []
    states: list[np.ndarray] = []
    records: list[dict[str, Any]] = []
    pools: dict[str, list[int]] = {s: [] for s in fmt.SPLITS}
    centres: dict[str, list[np.ndarray]] = {s: [] for s in fmt.SPLITS}

    def add(centre: np.ndarray) -> int:
        images.append(_image(rng, centre))
        states.append(centre.astype(np.float32))
        return len(images) - 1

    for split, n in tasks.items():
        for i in range(n):
            c = rng.uniform(7, SIZE - 8, 2)
            centres[split].append(c)
            pos = [add(_sample_point(rng, c, True)) for _ in range(positives)]
            neg = [add(_sample_point(rng, c, False)) for _ in range(negatives)]
            records.append(
                {
                    "task_id": f"{split}-task-{i:03d}",
                    "split": split,
                    "name": f"square at ({c[0]:.1f}, {c[1]:.1f})",
                    "positives": pos,
                    "negatives": neg,
                    "goal": {"centre": c.tolist()},
                    "init": None,
                    "meta": {},
                }
            )
        # Pool images (shared negatives of the split's tasks): a square far from all the split's centres.
        for _ in range(pool):
            p = rng.uniform(3, SIZE - 4, 2)
            if all(np.linalg.norm(p - c) >= 9 for c in centres[split]):
                pools[split].append(add(p))
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / fmt.IMAGES, np.stack(images))
    np.save(out / fmt.STATES, np.stack(states))
    manifest = {
        "format": fmt.FORMAT_NAME,
        "format_version": fmt.FORMAT_VERSION,
        "domain": domain,
        "dataset_id": f"squares-s{seed}-{sum(tasks.values())}",
        "num_images": len(images),
        "image_shape": [SIZE, SIZE, 3],
        "state_dim": 2,
        "pools": pools,
        "tasks": records,
    }
    (out / fmt.MANIFEST).write_text(json.dumps(manifest))
    return out


@pytest.fixture(scope="session")
def squares(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_squares_dataset(tmp_path_factory.mktemp("squares"))
