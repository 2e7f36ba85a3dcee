"""Navigation datagen on real rendering, tiny counts: labels checked against the ground-truth geometry."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common.dataset import Dataset
from common.domains.nav import in_lower_third
from services.actors.datagen import runner
from services.actors.datagen.nav import (
    GENERATOR,
    NEGATIVE_RANGE,
    POSITIVE_RANGE,
    choose_kinds,
    held_out,
    occluded,
)
from services.actors.envs.navigate import KINDS, NUM_KINDS, Layout, NavigateEnv, pose_free

COUNTS = {
    "train_tasks": 2,
    "val_tasks": 1,
    "test_tasks": 2,
    "positives": 6,
    "negatives": 6,
    "pool_negatives": 6,
    "eval_pool_negatives": 3,
}


@pytest.fixture(scope="module")
def units() -> list[runner.Unit]:
    return GENERATOR.plan(COUNTS, seed=5)


@pytest.fixture(scope="module")
def env() -> Iterator[NavigateEnv]:
    e = NavigateEnv()
    yield e
    e.close()


def layout_of(state: np.ndarray) -> Layout:
    return Layout([int(k) for k in state[13:18]], state[3:13].reshape(5, 2).astype(float))


def facing_offset_deg(state: np.ndarray) -> float:
    x, y, yaw, tx, ty = (float(v) for v in state[:5])
    return math.degrees((yaw - math.atan2(ty - y, tx - x) + math.pi) % (2 * math.pi) - math.pi)


def test_plan_units_splits_and_seeds(units: list[runner.Unit]) -> None:
    ids = [u.unit_id for u in units]
    assert len(set(ids)) == len(ids)
    by = {
        (s, k): [u for u in units if u.split == s and u.kind == k]
        for s in ("train", "val", "test")
        for k in ("task", "pool")
    }
    assert [len(by[s, "task"]) for s in ("train", "val", "test")] == [2, 1, 2]
    assert sum(u.params["count"] for u in by["train", "pool"]) == 6
    assert sum(u.params["count"] for u in by["test", "pool"]) == 3
    train_seeds = {u.seed for u in units if u.split == "train"}
    assert not train_seeds & {u.seed for u in units if u.split == "test"}
    assert GENERATOR.plan(COUNTS, seed=5) == units and GENERATOR.plan(COUNTS, seed=6) != units


def test_task_labels_match_geometry(units: list[runner.Unit], env: NavigateEnv) -> None:
    unit = units[0]
    result = GENERATOR.run(unit)
    assert result.images.shape == (13, 64, 64, 3) and result.images.dtype == np.uint8
    assert result.states.shape == (13, GENERATOR.state_dim) and result.states.dtype == np.float32
    (task,) = result.tasks
    assert task["positives"] == list(range(6)) and task["negatives"] == list(range(6, 12))
    assert task["meta"]["start_image"] == 12  # the view from init, after the labelled frames
    layout = layout_of(result.states[0])
    assert all(np.array_equal(s[3:], result.states[0][3:]) for s in result.states)  # one room per task
    for i, s in enumerate(result.states[:12]):
        x, y = float(s[0]), float(s[1])
        dist = math.hypot(float(s[3]) - x, float(s[4]) - y)
        success = in_lower_third(x, y, float(s[2]), float(s[3]), float(s[4]))
        assert pose_free(layout, x, y) and abs(facing_offset_deg(s)) <= 30.0 + 1e-3
        if i in task["positives"]:
            assert POSITIVE_RANGE[0] <= dist <= POSITIVE_RANGE[1] and success and not occluded(layout, x, y)
        else:
            assert NEGATIVE_RANGE[0] <= dist <= NEGATIVE_RANGE[1] and not success
    assert len({im.tobytes() for im in result.images}) == 13
    # goal and init describe the same room; init's agent starts away from success
    assert task["goal"] == task["init"]["target"] and task["goal"]["kind"] == KINDS[layout.kinds[0]]
    assert np.allclose(task["goal"]["pos"], layout.xy[0], atol=1e-3)
    _, info = env.reset(options={"init": task["init"], "goal": task["goal"]})
    assert np.allclose(info["state"][3:], result.states[0][3:]) and not info["success"]
    assert 150 <= info["target_distance"] <= 300
    assert np.array_equal(info["image"], result.images[12]) and np.allclose(info["state"], result.states[12])
    # the env restored from init renders the dataset's frames exactly
    x, y, yaw = (float(v) for v in result.states[7][:3])
    _, info = env.reset(options={"init": {**task["init"], "agent": {"pos": [x, y], "yaw": yaw}}})
    assert np.array_equal(info["image"], result.images[7])
    assert np.array_equal(GENERATOR.run(unit).images, result.images)  # deterministic


def test_pool_images_are_negatives_for_any_target(units: list[runner.Unit]) -> None:
    pool = next(u for u in units if u.split == "train" and u.kind == "pool")
    result = GENERATOR.run(pool)
    assert result.tasks == [] and len(result.images) == pool.params["count"]
    for s in result.states:
        layout, pose = layout_of(s), (float(s[0]), float(s[1]), float(s[2]))
        assert pose_free(layout, pose[0], pose[1])
        assert not any(in_lower_third(*pose, float(p[0]), float(p[1])) for p in layout.xy)
    assert len({tuple(s[3:5]) for s in result.states}) == len(result.states)  # a fresh room per image


def test_test_split_holds_out_target_distractor_pairs(units: list[runner.Unit]) -> None:
    rng = np.random.default_rng(0)
    for _ in range(300):
        for split in ("train", "val", "test"):
            kinds = choose_kinds(rng, split)
            assert len(set(kinds)) == 5 and all(0 <= k < NUM_KINDS for k in kinds)
            assert bool(held_out(kinds[0]) & set(kinds[1:])) == (split == "test")
    test_task = next(u for u in units if u.split == "test" and u.kind == "task")
    (task,) = GENERATOR.run(test_task).tasks
    assert task["meta"]["held_out_pair"] and task["init"]["agent"]


def test_runner_assembles_a_readable_dataset(tmp_path: Path) -> None:
    out = runner.generate("nav", tmp_path / "nav", counts=COUNTS, seed=1, workers=1, progress=False)
    ds = Dataset.open(out)
    assert len(ds.images) == (2 + 1 + 2) * 13 + 6 + 3 + 3
    train = ds.tasks("train")
    assert len(train) == 2 and len(ds.pool("train")) == 6
    # the reader adds the other train task's positives and the pool to a task's own negatives
    negatives = ds.negatives(train[0])
    assert set(train[1].positives) <= set(negatives) and set(ds.pool("train")) <= set(negatives)
    assert not set(train[0].positives) & set(negatives)
    # meta["start_image"] is a global index, in neither the task's positives nor its negatives
    for task in ds.tasks("test"):
        start = task.meta["start_image"]
        assert start not in set(task.positives) | set(ds.negatives(task))
        np.testing.assert_allclose(ds.states[start][:2], task.init["agent"]["pos"], atol=1e-3)
