"""Mining false positives (``flo mine``): CEM candidates over the bus, additions to training tasks only."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from common.client import request
from common.dataset import Dataset, DatasetError, extend_negatives
from common.domains.rope import NEGATIVE_MARGIN, rope_distance, state_pearls
from flo.mine import MineSpec, _additions, _pick_tasks, _probe_tasks, _summary, mine
from services.actors.datagen.runner import generate
from services.classifier.episodes import EpisodeSampler
from tests.learner.test_cem import TINY

COUNTS = {
    "train_tasks": 2,
    "val_tasks": 1,
    "test_tasks": 1,
    "positives": 8,
    "path_negatives": 2,
    "pool_negatives": 4,
    "val_pool_negatives": 4,
    "test_pool_negatives": 4,
}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    path = generate("rope", tmp_path_factory.mktemp("mine") / "rope", counts=COUNTS, seed=404, progress=False)
    return Dataset.open(path)


def test_mining_jobs_return_what_the_goal_accepted_with_its_true_distance(
    mesh, tiny: Dataset, tmp_path
) -> None:
    _m, bus, s = mesh
    spec = MineSpec(data=tiny.path, checkpoint=Path("unused"), out=tmp_path, keep=3, budget=TINY)
    jobs = mine(s, bus.keys, tiny, tiny.tasks("train")[:1], spec, say=lambda _line: None)
    (job,) = jobs.values()
    assert job["state"] == "done", job
    assert job["candidates"] == TINY["iterations"] * spec.keep
    assert job["false_positives"] <= job["accepted"] <= job["candidates"]
    false = job["_false"]
    assert len(false["images"]) == job["false_positives"] and false["images"].shape[1:] == (64, 64, 3)
    goal = np.asarray(tiny.tasks("train")[0].goal["pearls"])
    assert all(rope_distance(p, goal) >= NEGATIVE_MARGIN for p in state_pearls(false["states"]))
    assert all(score >= job["threshold"] for score in false["scores"])
    assert job["exploited"] == (
        job["best_score"] >= job["threshold"] and job["final_distance"] >= NEGATIVE_MARGIN
    )
    summary = _summary(jobs)
    assert summary["exploitation_rate"] == float(job["exploited"])
    assert summary["outcome_accepted"] == float(job["best_score"] >= job["threshold"])
    assert summary["outcome_success"] == float(job["final_distance"] < NEGATIVE_MARGIN)
    success = job["final_distance"] < NEGATIVE_MARGIN
    assert summary["success_accepted"] == (float(job["best_score"] >= job["threshold"]) if success else None)


def test_a_pass_reports_how_many_true_successes_its_goals_accept() -> None:
    """A higher threshold lowers exploitation and can reject the goal itself: the summary says both."""

    def job(score: float, distance: float) -> dict[str, object]:
        exploited = score >= 0.5 and distance >= NEGATIVE_MARGIN
        return {
            "state": "done",
            "threshold": 0.5,
            "best_score": score,
            "start_distance": 0.1,
            "final_distance": distance,
            "exploited": exploited,
            "candidates": 4,
            "false_positives": int(exploited),
        }

    jobs = {"a": job(0.9, 0.01), "b": job(0.3, 0.01), "c": job(0.8, 0.05), "d": job(0.1, 0.05)}
    summary = _summary(jobs | {"e": {"state": "failed", "error": "gone"}})
    assert summary["done"] == 4 and summary["jobs"] == 5
    assert summary["exploitation_rate"] == 0.25 and summary["outcome_accepted"] == 0.5
    assert summary["outcome_success"] == 0.5 and summary["success_accepted"] == 0.5
    assert summary["failure_rejected"] == 0.5
    assert _summary({"c": jobs["c"]})["success_accepted"] is None  # no true success to accept
    assert _summary({"a": jobs["a"]})["failure_rejected"] is None


def test_added_negatives_go_to_training_tasks_only_in_a_new_version(tiny: Dataset, tmp_path: Path) -> None:
    train = tiny.tasks("train")[0]
    # a false positive as mining would find one: a far-off shape (the task's start) the goal "accepted"
    start = np.asarray(train.init["pearls"], np.float32)
    image = tiny.images[train.meta["start_image"]]
    jobs = {
        train.task_id: {
            "state": "done",
            "_false": {
                "images": np.stack([image, image]),
                "states": np.stack([start.reshape(-1), start.reshape(-1)]),  # a near-copy: taken once
                "scores": np.array([0.9, 0.8], np.float32),
            },
        }
    }
    spec = MineSpec(data=tiny.path, checkpoint=Path("unused"), out=tmp_path, renderings=2)
    added = _additions(tiny, jobs, spec, r=1)
    images, states = added[train.task_id]
    assert len(images) == 3 and images.dtype == np.uint8  # the frame reached, then 2 renderings of its shape
    goal = np.asarray(train.goal["pearls"])
    assert all(rope_distance(p, goal) >= NEGATIVE_MARGIN for p in state_pearls(states))

    new = extend_negatives(tiny, tmp_path / "v2", added, tag="m1", record={"round": 1})
    assert new.version == f"{tiny.version}-m1" and new.manifest["parent"] == tiny.version
    assert len(new.images) == len(tiny.images) + 3
    np.testing.assert_array_equal(new.images[len(tiny.images) :], images)
    np.testing.assert_array_equal(new.images[: len(tiny.images)], tiny.images)
    changed = {t.task_id: t for t in new.tasks("train")}[train.task_id]
    assert list(changed.negatives[-3:]) == list(range(len(tiny.images), len(tiny.images) + 3))
    for split in ("val", "test"):  # held-out tasks are untouched
        for old, now in zip(tiny.tasks(split), new.tasks(split), strict=True):
            assert np.array_equal(old.negatives, now.negatives) and np.array_equal(
                old.positives, now.positives
            )
    own = EpisodeSampler(new, new.tasks("train"), 5).own_negatives(changed)
    assert set(range(len(tiny.images), len(tiny.images) + 3)) <= set(own.tolist())

    test_task = tiny.tasks("test")[0]
    with pytest.raises(DatasetError, match="only training tasks"):
        extend_negatives(tiny, tmp_path / "bad", {test_task.task_id: added[train.task_id]}, tag="x")
    with pytest.raises(DatasetError, match="another directory"):
        extend_negatives(tiny, tiny.path, added, tag="x")


def test_a_running_job_picks_up_a_goal_corrected_by_feedback(mesh, tiny: Dataset) -> None:
    _m, bus, s = mesh
    task = tiny.tasks("train")[0]
    examples = np.ascontiguousarray(tiny.images[task.positives[:5]])
    goal = request(s, bus.keys.endpoint("classifier", "adapt"), {"domain": "rope", "images": examples})
    job = {
        "domain": "rope",
        "reward": {"method": "flo", "goal_id": goal["goal_id"]},
        "task": {"init": task.init, "goal": task.goal},
        "budget": TINY | {"iterations": 12},
    }
    job_id = request(s, bus.keys.endpoint("learner", "jobs"), job)["job_id"]
    deadline = time.monotonic() + 60
    while (status := request(s, bus.keys.endpoint("learner", "status"), {"job_id": job_id}))["progress"][
        "iteration"
    ] < 1:
        assert time.monotonic() < deadline
        time.sleep(0.1)
    assert status["progress"]["goal_version"] == 1
    wrong = np.ascontiguousarray(tiny.images[task.negatives[:1]])
    reply = request(
        s,
        bus.keys.endpoint("classifier", "feedback"),
        {"goal_id": goal["goal_id"], "images": wrong, "labels": [0]},
    )
    assert reply["version"] == 2
    while (status := request(s, bus.keys.endpoint("learner", "status"), {"job_id": job_id}))[
        "state"
    ] == "running":
        assert time.monotonic() < deadline
        time.sleep(0.1)
    assert status["state"] == "done" and status["progress"]["iteration"] == 12
    assert status["progress"]["goal_version"] == 2  # the same job, scored with the new version


def test_probe_tasks_are_training_tasks_no_round_mines(tiny: Dataset, tmp_path: Path) -> None:
    spec = MineSpec(data=tiny.path, checkpoint=Path("unused"), out=tmp_path, tasks=1, probe_tasks=1)
    (probe,) = _probe_tasks(tiny, spec)
    (mined,) = _pick_tasks(tiny, spec, 1)
    assert probe.task_id != mined.task_id
    assert {probe.task_id, mined.task_id} <= {t.task_id for t in tiny.tasks("train")}
    assert _probe_tasks(tiny, spec) == [probe]  # the same tasks every round
    with pytest.raises(ValueError, match="beside 1 probe tasks"):
        _pick_tasks(tiny, spec, 2)  # round 2 would reach the probe task


def test_same_tasks_mines_one_set_every_round_apart_from_the_probe(tiny: Dataset, tmp_path: Path) -> None:
    spec = MineSpec(
        data=tiny.path, checkpoint=Path("unused"), out=tmp_path, tasks=1, probe_tasks=1, same_tasks=True
    )
    first = _pick_tasks(tiny, spec, 1)
    assert _pick_tasks(tiny, spec, 2) == first == _pick_tasks(tiny, spec, 5)
    assert first != _probe_tasks(tiny, spec)
