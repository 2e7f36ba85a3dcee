"""The generic datagen runner on the navigation domain (the cheapest to render): generation, resumption,
refusals, contact sheet."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.dataset import Dataset, DatasetError
from services.actors.datagen.runner import CHUNKS, DatagenError, contact_sheet, generate

TINY = {
    "train_tasks": 3,
    "val_tasks": 1,
    "test_tasks": 2,
    "pool_negatives": 6,
    "positives": 4,
    "negatives": 4,
}


def test_tiny_generation_then_interrupted_run_resumed(tmp_path: Path) -> None:
    whole = Dataset.open(generate("nav", tmp_path / "whole", TINY, seed=5, workers=1, progress=False))
    part = tmp_path / "part"
    generate("nav", part, TINY, seed=5, workers=1, progress=False, max_units=3)
    assert not (part / "manifest.json").exists()
    chunks = sorted(p.name for p in (part / CHUNKS).glob("*.npz"))
    assert len(chunks) == 3
    (part / CHUNKS / "train-task-00002.tmp.npz").write_bytes(b"half a chunk from a crash")
    resumed = Dataset.open(generate("nav", part, TINY, seed=5, workers=2, progress=False))
    assert not (part / CHUNKS).exists()
    np.testing.assert_array_equal(np.asarray(resumed.images), np.asarray(whole.images))
    assert resumed.manifest["tasks"] == whole.manifest["tasks"]
    assert len(resumed.images) == len(
        np.unique(np.asarray(resumed.images).reshape(len(resumed.images), -1), axis=0)
    )


def test_dataset_contents(tmp_path: Path) -> None:
    ds = Dataset.open(generate("nav", tmp_path / "d", TINY, seed=1, workers=1, progress=False))
    assert ds.images.dtype == np.uint8 and ds.images.shape[1:] == (64, 64, 3)
    assert [len(ds.tasks(s)) for s in ("train", "val", "test")] == [3, 1, 2]
    assert len(ds.pool("train")) == 6
    task = ds.tasks("train")[0]
    negatives = ds.negatives(task)
    others = np.concatenate(
        [t.positives for t in ds.tasks("train")[1:] if t.meta["concept"] != task.meta["concept"]]
        + [np.zeros(0, int)]
    )
    same = [t.positives for t in ds.tasks("train")[1:] if t.meta["concept"] == task.meta["concept"]]
    assert not any(set(p) & set(negatives) for p in same)
    assert set(others) <= set(negatives) and not set(task.positives) & set(negatives)
    assert set(ds.pool("train")) <= set(negatives)
    assert all(t.init is not None for t in ds.tasks("test"))
    png = contact_sheet(tmp_path / "d", task.task_id, tmp_path / "sheet.png")
    assert png.stat().st_size > 1000


def test_refusals(tmp_path: Path) -> None:
    out = tmp_path / "d"
    generate("nav", out, TINY, seed=1, workers=1, progress=False, max_units=1)
    with pytest.raises(DatagenError, match="other settings"):
        generate("nav", out, TINY, seed=2, workers=1, progress=False)
    with pytest.raises(DatagenError, match="unknown count"):
        generate("nav", tmp_path / "e", {"bogus": 1}, workers=1, progress=False)
    with pytest.raises(DatagenError, match="unknown domain"):
        generate("chess", tmp_path / "f", {}, workers=1, progress=False)
    generate("nav", out, TINY, seed=1, workers=1, progress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({**manifest, "format_version": 99}))
    with pytest.raises(DatasetError, match="format version 99"):
        Dataset.open(out)
    with pytest.raises(DatasetError, match="not a flo dataset"):
        Dataset.open(tmp_path)


def test_cli_datagen_and_bad_count(tmp_path: Path) -> None:
    counts = [f"--count={k}={v}" for k, v in TINY.items()]
    cmd = [
        sys.executable,
        "-m",
        "flo.cli",
        "datagen",
        "nav",
        "--out",
        str(tmp_path / "c"),
        "--workers",
        "1",
    ]
    done = subprocess.run([*cmd, *counts], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "Dataset(nav" in done.stdout
    bad = subprocess.run([*cmd, "--count", "train_tasks=lots"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "KEY=INT" in bad.stderr
