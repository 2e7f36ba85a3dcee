"""The shipped goal classifiers load, carry their card, and still classify: few-shot AUC on test tasks made
with a seed that no recipe uses (so neither training nor validation saw them)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.actors.datagen.runner import generate
from services.classifier.evaluate import eval_classifier
from services.classifier.service import AE_FILE, FLO_FILE, PRETRAINED

UNUSED_SEED = 4242
SHIPPED = {"rope": 0.90, "nav": 0.90, "arrange": 0.85}
"""Domain -> the few-shot AUC its shipped FLO checkpoint must reach on fresh test tasks."""
FRESH_TEST_TASKS = {
    "rope": {
        "train_tasks": 1,
        "val_tasks": 3,
        "test_tasks": 8,
        "pool_negatives": 5,
        "val_pool_negatives": 20,
        "test_pool_negatives": 40,
    },
    "nav": {
        "train_tasks": 1,
        "val_tasks": 3,
        "test_tasks": 9,
        "positives": 25,
        "negatives": 25,
        "pool_negatives": 5,
    },
    # held-out objects, 2 relations on each of 5 pairs
    "arrange": {"train_tasks": 1, "val_tasks": 1, "test_tasks": 10, "test_pairs": 5, "relations_per_pair": 2},
}


@pytest.mark.parametrize("domain", sorted(SHIPPED))
def test_shipped_classifier_classifies_fresh_test_tasks(domain: str, tmp_path: Path) -> None:
    checkpoint = PRETRAINED / domain / FLO_FILE
    assert checkpoint.is_file(), f"no shipped {domain} classifier at {checkpoint}"
    card = json.loads((PRETRAINED / domain / "card.json").read_text())
    assert card["domain"] == domain and FLO_FILE in card["files"] and card["test_auc"]
    data = generate(
        domain, tmp_path / domain, counts=FRESH_TEST_TASKS[domain], seed=UNUSED_SEED, progress=False
    )
    rows = eval_classifier(
        domain, checkpoint, data, seed=0, out_png=tmp_path / "roc.png", include_oracle=False
    )
    flo = next(r for r in rows if r.method == "flo")
    assert flo.auc >= SHIPPED[domain], f"{domain}: shipped FLO AUC {flo.auc:.3f} on fresh test tasks"
    # every domain ships its autoencoder baseline beside FLO; it loads (4-bit storage) and is evaluated too
    assert AE_FILE in card["files"] and (PRETRAINED / domain / AE_FILE).is_file(), f"no shipped {domain} AE"
    assert any(r.method == "ae" for r in rows)
    assert card["ae_storage"]["distance_rank_correlation"] >= 0.99  # 4 bits kept the baseline's distances


def test_shipped_checkpoints_fit_the_package_budget() -> None:
    files = [p for p in PRETRAINED.rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) <= 10 * 1024 * 1024, files


def test_evaluating_a_shipped_checkpoint_writes_nothing_into_the_package(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from flo.cli import main

    data = generate(
        "arrange", tmp_path / "arrange", counts=FRESH_TEST_TASKS["arrange"], seed=UNUSED_SEED, progress=False
    )
    before = sorted(PRETRAINED.rglob("*"))
    monkeypatch.chdir(tmp_path)
    argv = ["eval-classifier", "arrange", "--data", str(data), "--runs", str(PRETRAINED)]
    assert main(argv) == 0
    assert sorted(PRETRAINED.rglob("*")) == before
    assert (tmp_path / "runs" / "eval-classifier" / "arrange" / "roc-seed0.png").is_file()
