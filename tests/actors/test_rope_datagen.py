"""Rope datagen on real MuJoCo: the plan, and labels checked against the ground-truth pearl positions (a
task's own negatives: its start image and the shapes on its way to the goal)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common.dataset import Dataset
from common.domains.rope import (
    NUM_PEARLS,
    PEARL_SPACING,
    PLACE_HALF,
    TABLE_HALF,
    bend,
    cut_by_view,
    rope_distance,
)
from services.actors.datagen import runner
from services.actors.datagen.rope import (
    EDGE_OUT,
    FREEZE_DISPLACEMENT,
    GENERATOR,
    MIN_BEND,
    NEAR_MAX_DISTANCE,
    NEGATIVE_MARGIN,
    find_task_shape,
    turned,
)
from services.actors.datagen.runner import Unit, UnitResult
from services.actors.envs.rope import RopeEnv

TINY = {
    "train_tasks": 3,
    "positives": 6,
    "path_negatives": 4,
    "pool_negatives": 12,
    "val_tasks": 1,
    "val_pool_negatives": 0,
    "test_tasks": 2,
    "test_pool_negatives": 0,
}


def pearls_of(states: np.ndarray) -> np.ndarray:
    return states.reshape(len(states), NUM_PEARLS, 2)


@pytest.fixture(scope="module")
def units() -> list[Unit]:
    return GENERATOR.plan(TINY, seed=0)


@pytest.fixture(scope="module")
def task_result(units: list[Unit]) -> UnitResult:
    return GENERATOR.run(next(u for u in units if u.split == "train" and u.kind == "task"))


@pytest.fixture(scope="module")
def pool_result(units: list[Unit]) -> UnitResult:
    return GENERATOR.run(next(u for u in units if u.split == "train" and u.kind == "pool"))


@pytest.fixture(scope="module")
def env() -> Iterator[RopeEnv]:
    e = RopeEnv()
    yield e
    e.close()


def test_plan_counts_ids_and_disjoint_seeds(units: list[Unit]) -> None:
    tasks = [u for u in units if u.kind == "task"]
    assert [sum(u.split == s for u in tasks) for s in ("train", "val", "test")] == [3, 1, 2]
    assert sum(u.params["count"] for u in units if u.kind == "pool") == 12
    assert len({u.unit_id for u in units}) == len(units)
    assert len({u.seed for u in units}) == len(units)
    # Adding training tasks must not change the test tasks: each split has its own seed stream.
    bigger = GENERATOR.plan({**TINY, "train_tasks": 10}, seed=0)
    assert [u for u in bigger if u.split == "test"] == [u for u in units if u.split == "test"]
    assert GENERATOR.plan(TINY, seed=1)[0].seed != units[0].seed


def test_default_plan_has_the_papers_training_set() -> None:
    units = GENERATOR.plan(dict(GENERATOR.defaults), seed=0)
    train = [u for u in units if u.split == "train"]
    positives = GENERATOR.defaults["positives"] * sum(u.kind == "task" for u in train)
    pool = sum(u.params["count"] for u in train if u.kind == "pool")
    assert (positives, pool, positives + pool) == (10_800, 1000, 11_800)
    assert len({u.seed for u in units}) == len(units)


def test_task_positives_are_the_goal_shape_anywhere(task_result: UnitResult) -> None:
    (task,) = task_result.tasks
    assert task_result.images.dtype == np.uint8 and task_result.images.shape == (10, 64, 64, 3)
    assert task_result.states.dtype == np.float32 and task_result.states.shape == (10, GENERATOR.state_dim)
    assert task["positives"] == list(range(6)) and task["negatives"] == list(range(6, 10))
    images, states = task_result.images[:6], task_result.states[:6]
    goal = np.asarray(task["goal"]["pearls"])
    np.testing.assert_allclose(goal.mean(axis=0), 0.0, atol=1e-5)  # the goal is a centred shape
    assert bend(goal) >= MIN_BEND
    assert task["meta"]["max_displacement"] > FREEZE_DISPLACEMENT
    pearls = pearls_of(states)
    distances = [rope_distance(p, goal) for p in pearls]
    assert max(distances) < 0.025 and np.mean(distances) < 0.012  # the same shape, slightly perturbed
    for p in pearls:
        assert np.abs(p).max() <= PLACE_HALF + 1e-6
        np.testing.assert_allclose(np.linalg.norm(np.diff(p, axis=0), axis=1), PEARL_SPACING, atol=0.005)
    centres = pearls.mean(axis=1)
    assert np.ptp(centres, axis=0).max() > 0.1  # spread around the table, not in one place
    assert len({im.tobytes() for im in images}) == len(images)


def test_own_negatives_are_the_start_and_the_shapes_on_the_way(
    units: list[Unit], task_result: UnitResult, env: RopeEnv
) -> None:
    unit = next(u for u in units if u.split == "train" and u.kind == "task")
    (task,) = task_result.tasks
    goal = np.asarray(task["goal"]["pearls"])
    path, _ = find_task_shape(env, np.random.default_rng(unit.seed))  # the drags the unit took
    assert len(path) == task["meta"]["primitives"]
    negatives = pearls_of(task_result.states[task["negatives"]])
    # The first is the start image: the task's init exactly as the env shows it.
    start = task["meta"]["start_image"]
    assert start == task["negatives"][0]
    np.testing.assert_allclose(negatives[0], task["init"]["pearls"], atol=1e-6)
    image, _ = env.reset(options={"init": task["init"]})
    np.testing.assert_array_equal(image, task_result.images[start])
    assert rope_distance(negatives[0], path[0]) < 1e-5
    # The others: path shapes (a positive's small bend), anywhere, none within the margin of the goal.
    for pearls in negatives[1:]:
        assert min(rope_distance(pearls, shape) for shape in path) < 0.025
    assert min(rope_distance(p, goal) for p in negatives) >= NEGATIVE_MARGIN
    assert np.ptp(negatives.mean(axis=1), axis=0).max() > 0.05
    positives = [rope_distance(p, goal) for p in pearls_of(task_result.states[task["positives"]])]
    assert np.median([rope_distance(p, goal) for p in negatives]) > 2 * np.median(positives)


def test_twist_and_near_negatives_are_the_goal_turned_mirrored_or_bent_and_change_nothing_else(
    units: list[Unit], task_result: UnitResult
) -> None:
    unit = next(u for u in units if u.split == "train" and u.kind == "task")
    more = GENERATOR.run(
        Unit(
            unit.unit_id,
            unit.split,
            unit.kind,
            unit.seed,
            {**unit.params, "twist_negatives": 6, "near_negatives": 6},
        )
    )
    before = len(task_result.images)
    # the images a task had without them come first and are unchanged
    np.testing.assert_array_equal(more.images[:before], task_result.images)
    assert more.tasks[0]["negatives"] == list(range(more.tasks[0]["negatives"][0], before + 12))
    goal = np.asarray(more.tasks[0]["goal"]["pearls"])
    added = pearls_of(more.states[before:])
    distances = np.array([rope_distance(p, goal) for p in added])
    assert (distances >= NEGATIVE_MARGIN).all()
    assert (distances[6:] <= NEAR_MAX_DISTANCE).all()
    # a twist is the goal's shape up to a turn or a mirror image: turned back, it lies close to the goal
    for pearls in added[:6]:
        best = min(
            rope_distance(turned(pearls, a, mirrored=m), goal)
            for a in np.linspace(0.0, 2 * np.pi, 360, endpoint=False)
            for m in (False, True)
        )
        assert best < NEGATIVE_MARGIN


def test_edge_negatives_are_the_goal_shape_cut_by_the_view_and_change_nothing_else(
    units: list[Unit], task_result: UnitResult
) -> None:
    unit = next(u for u in units if u.split == "train" and u.kind == "task")
    more = GENERATOR.run(
        Unit(unit.unit_id, unit.split, unit.kind, unit.seed, {**unit.params, "edge_negatives": 8})
    )
    before = len(task_result.images)
    np.testing.assert_array_equal(more.images[:before], task_result.images)
    assert more.tasks[0]["negatives"][-8:] == list(range(before, before + 8))
    goal = np.asarray(more.tasks[0]["goal"]["pearls"])
    for image, pearls in zip(more.images[before:], pearls_of(more.states[before:]), strict=True):
        out = int((np.abs(pearls) > TABLE_HALF).any(axis=1).sum())
        assert EDGE_OUT[0] <= out < EDGE_OUT[1]
        assert rope_distance(pearls, goal) < NEGATIVE_MARGIN  # the goal's own shape, only cut off
        assert cut_by_view(image)


def test_counts_added_later_keep_the_id_of_a_dataset_made_without_them() -> None:
    counts = runner.resolve_counts(GENERATOR, TINY)
    assert counts["twist_negatives"] == 0
    old = runner.dataset_id("rope", GENERATOR.version, 0, TINY)
    assert runner.plan_dataset_id(GENERATOR, 0, counts) == old
    assert runner.plan_dataset_id(GENERATOR, 0, {**counts, "twist_negatives": 1}) != old


def test_pool_negatives_are_not_the_task_shape(task_result: UnitResult, pool_result: UnitResult) -> None:
    assert pool_result.tasks == []
    assert pool_result.images.shape == (12, 64, 64, 3)
    goal = np.asarray(task_result.tasks[0]["goal"]["pearls"])
    positive = max(rope_distance(p, goal) for p in pearls_of(task_result.states[:6]))
    negatives = np.array([rope_distance(p, goal) for p in pearls_of(pool_result.states)])
    assert np.median(negatives) > 2 * positive


def test_init_restores_in_the_env(units: list[Unit], env: RopeEnv) -> None:
    test_unit = next(u for u in units if u.split == "test")
    (task,) = GENERATOR.run(test_unit).tasks
    _, info = env.reset(options={"init": task["init"], "goal": task["goal"]})
    np.testing.assert_allclose(info["state"].reshape(NUM_PEARLS, 2), task["init"]["pearls"], atol=1e-6)
    assert info["colour"] == task["init"]["colour"]
    assert info["rope_distance"] == pytest.approx(task["meta"]["start_distance"], abs=1e-5)
    assert info["rope_distance"] > 0.01  # the test task starts away from its goal


def test_run_is_deterministic(units: list[Unit], task_result: UnitResult) -> None:
    again = GENERATOR.run(next(u for u in units if u.split == "train" and u.kind == "task"))
    np.testing.assert_array_equal(again.images, task_result.images)
    np.testing.assert_array_equal(again.states, task_result.states)
    assert again.tasks == task_result.tasks


def test_runner_writes_a_readable_dataset(tmp_path: Path) -> None:
    counts = {**TINY, "train_tasks": 2, "positives": 3, "path_negatives": 2, "pool_negatives": 4}
    counts |= {"val_tasks": 0, "test_tasks": 1}
    out = runner.generate("rope", tmp_path / "rope", counts=counts, seed=0, workers=1, progress=False)
    ds = Dataset.open(out)
    assert len(ds.images) == 2 * (3 + 2) + 4 + (3 + 2)
    (first, second) = ds.tasks("train")
    # Rope tasks are exclusive: the other task's positives and the pool are this task's negatives, beside its
    # own (start and path shapes).
    assert ds.manifest["negatives_rule"] == {"pool": True, "other_positives": True}
    assert len(first.negatives) == 2
    assert set(ds.negatives(first)) == set(second.positives) | set(ds.pool("train")) | set(first.negatives)
    (test,) = ds.tasks("test")
    # meta["start_image"] is a global index: the image of the task's init.
    assert test.meta["start_image"] == test.negatives[0]
    np.testing.assert_allclose(
        pearls_of(ds.states[[test.meta["start_image"]]])[0], test.init["pearls"], atol=1e-6
    )
