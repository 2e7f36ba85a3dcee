"""common.dataset: a task's failures follow the manifest's negatives rule, or its domain's default."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common import dataset as fmt
from common.dataset import Dataset, DatasetError, NegativesRule


def _write(out: Path, domain: str, rule: Any = None) -> Dataset:
    """Three train tasks of 2 positives and 1 own negative each and a pool of 2; t0 has no concept, t1 and
    t2 share one. ``rule`` None writes a manifest as datagen wrote them before it recorded the rule."""
    n = 12
    out.mkdir()
    np.save(out / fmt.IMAGES, np.zeros((n, 2, 2, 3), np.uint8))
    np.save(out / fmt.STATES, np.zeros((n, 1), np.float32))

    def task(i: int, positives: list[int], negatives: list[int], concept: str | None) -> dict[str, Any]:
        meta = {} if concept is None else {"concept": concept}
        record = {"task_id": f"t{i}", "split": "train", "name": f"t{i}", "meta": meta}
        return {**record, "positives": positives, "negatives": negatives}

    manifest: dict[str, Any] = {
        "format": fmt.FORMAT_NAME,
        "format_version": fmt.FORMAT_VERSION,
        "domain": domain,
        "dataset_id": "tiny",
        "num_images": n,
        "pools": {"train": [10, 11]},
        "tasks": [task(0, [0, 1], [2], None), task(1, [3, 4], [5], "c"), task(2, [6, 7], [8], "c")],
    }
    if rule is not None:
        manifest["negatives_rule"] = rule
    (out / fmt.MANIFEST).write_text(json.dumps(manifest))
    return Dataset.open(out)


def _negatives(ds: Dataset) -> list[list[int]]:
    return [ds.negatives(t).tolist() for t in ds.tasks("train")]


def test_manifests_without_a_rule_take_their_domains_default(tmp_path: Path) -> None:
    rope = _write(tmp_path / "rope", "rope")
    assert rope.negatives_rule == NegativesRule(pool=True, other_positives=True)
    # Other tasks' positives count, except those of a task of the same concept (t1 and t2).
    assert _negatives(rope) == [[2, 3, 4, 6, 7, 10, 11], [0, 1, 5, 10, 11], [0, 1, 8, 10, 11]]
    arrange = _write(tmp_path / "arrange", "arrange")
    assert arrange.negatives_rule == NegativesRule(pool=True, other_positives=False)
    assert _negatives(arrange) == [[2, 10, 11], [5, 10, 11], [8, 10, 11]]
    unknown = _write(tmp_path / "squares", "squares")  # a domain common.domains does not know
    assert unknown.negatives_rule == NegativesRule(pool=True, other_positives=False)


def test_the_manifests_rule_wins_over_the_domains_default(tmp_path: Path) -> None:
    ds = _write(tmp_path / "a", "arrange", {"pool": True, "other_positives": True})
    assert _negatives(ds)[0] == [2, 3, 4, 6, 7, 10, 11]
    ds = _write(tmp_path / "b", "rope", {"pool": False, "other_positives": False})
    assert _negatives(ds) == [[2], [5], [8]]
    ds = _write(tmp_path / "c", "rope", {"other_positives": False})  # a key left out keeps its default
    assert _negatives(ds) == [[2, 10, 11], [5, 10, 11], [8, 10, 11]]


def test_a_task_never_counts_its_own_positives_as_failures(tmp_path: Path) -> None:
    ds = _write(tmp_path / "a", "rope")
    first = ds.tasks("train")[0]
    object.__setattr__(first, "negatives", np.array([0, 2]))  # a damaged task listing a positive
    assert 0 not in ds.negatives(first)


@pytest.mark.parametrize("rule", [{"pool": True, "others": True}, {"other_positives": 1}, [True], "all"])
def test_a_malformed_rule_is_a_dataset_error(tmp_path: Path, rule: Any) -> None:
    with pytest.raises(DatasetError, match="negatives_rule"):
        _write(tmp_path / "a", "rope", rule)


def test_rule_round_trip() -> None:
    for rule in (NegativesRule(), NegativesRule(pool=False, other_positives=True)):
        assert NegativesRule.from_json(json.loads(json.dumps(rule.to_json()))) == rule
    assert NegativesRule.default("nav").other_positives
    assert not NegativesRule.default("arrange").other_positives
