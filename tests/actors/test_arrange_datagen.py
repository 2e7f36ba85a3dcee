"""Arrangement datagen: plan splits and counts, labels checked by the ground truth, runner integration."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from common import dataset as fmt
from common.domains.arrange import RELATION_ANGLE, STATE_DIM, relation_holds
from services.actors.datagen.arrange import FAR_DIST, GENERATOR, SAMPLE_DIST, SAMPLE_HALF_ANGLE, unit_images
from services.actors.datagen.runner import UnitResult, generate
from services.actors.envs.arrange import TEST_OBJECTS, TRAIN_OBJECTS, ArrangeEnv

TINY = {
    "train_tasks": 3,
    "val_tasks": 2,
    "test_tasks": 2,
    "test_pairs": 1,
    "relations_per_pair": 2,
    "positives": 4,
    "negatives": 7,
}


def _pair(unit) -> frozenset:
    return frozenset((unit.params["a"], unit.params["b"]))


def test_default_plan_matches_the_paper() -> None:
    units = GENERATOR.plan(dict(GENERATOR.defaults), seed=0)
    by_split = {s: [u for u in units if u.split == s] for s in ("train", "val", "test")}
    tasks = {s: sum(len(u.params["relations"]) for u in us) for s, us in by_split.items()}
    assert tasks == {"train": 122, "val": 16, "test": 20}
    assert sum(unit_images(u.params) for u in by_split["train"]) == 5490  # the paper's unique image count
    assert len({_pair(u) for u in by_split["test"]}) == 10
    for u in by_split["test"]:
        assert {u.params["a"], u.params["b"], *u.params["distractors"]} <= set(TEST_OBJECTS)
    for u in by_split["train"] + by_split["val"]:
        assert {u.params["a"], u.params["b"], *u.params["distractors"]} <= set(TRAIN_OBJECTS)
        assert len(set(u.params["relations"])) == len(u.params["relations"])
    assert not {_pair(u) for u in by_split["val"]} & {_pair(u) for u in by_split["train"]}
    seeds = {s: {u.seed for u in us} for s, us in by_split.items()}
    assert not seeds["train"] & seeds["test"] and not seeds["train"] & seeds["val"]
    assert len({u.unit_id for u in units}) == len(units)
    assert GENERATOR.plan(dict(GENERATOR.defaults), seed=0) == units
    assert GENERATOR.plan(dict(GENERATOR.defaults), seed=1) != units


@pytest.fixture(scope="module")
def results() -> list:
    units = GENERATOR.plan(dict(TINY), seed=3)
    return [(u, GENERATOR.run(u)) for u in units]


def test_labels_agree_with_the_predicate(results) -> None:
    for unit, res in results:
        assert isinstance(res, UnitResult)
        assert res.images.dtype == np.uint8 and res.images.shape[1:] == (64, 64, 3)
        assert res.states.shape == (len(res.images), STATE_DIM) and res.states.dtype == np.float32
        assert len(res.images) == unit_images(unit.params)
        assert len(res.tasks) == len(unit.params["relations"])
        for task in res.tasks:
            rel = task["goal"]["relation"]
            assert task["goal"] == {"relation": rel, "a": unit.params["a"], "b": unit.params["b"]}
            assert len(task["positives"]) == TINY["positives"]
            assert len(task["negatives"]) == TINY["negatives"]
            assert not set(task["positives"]) & set(task["negatives"])
            for i in task["positives"]:
                assert relation_holds(rel, res.states[i, 0:2], res.states[i, 2:4])
            for i in task["negatives"]:
                assert not relation_holds(rel, res.states[i, 0:2], res.states[i, 2:4])
        # Each task's negatives come from the same unit's images: the pair in its other relations included
        # (with these counts 7 negatives from 6 negative-only images and 4 of the other relation's positives).
        used = set().union(*(set(t["positives"]) | set(t["negatives"]) for t in res.tasks))
        starts = {t["meta"]["start_image"] for t in res.tasks if t["init"] is not None}
        assert not used & starts and len(starts) == (len(res.tasks) if unit.params["init"] else 0)
        assert used | starts == set(range(len(res.images)))  # every rendered image serves some task
        if len(res.tasks) > 1:
            assert set(res.tasks[0]["negatives"]) & set(res.tasks[1]["positives"])


def test_every_sampled_pair_keeps_clear_of_label_boundaries(results) -> None:
    for _, res in results:
        labelled = res.states[sorted(set().union(*(t["positives"] + t["negatives"] for t in res.tasks)))]
        d = labelled[:, 0:2].astype(np.float64) - labelled[:, 2:4]
        dist = np.hypot(d[:, 0], d[:, 1])
        angle = np.arctan2(d[:, 1], d[:, 0])
        centres = np.array(list(RELATION_ANGLE.values()))
        off = np.abs((angle[:, None] - centres[None, :] + np.pi) % (2 * np.pi) - np.pi).min(axis=1)
        far = dist >= FAR_DIST[0] - 1e-6
        near = (
            (dist >= SAMPLE_DIST[0] - 1e-6)
            & (dist <= SAMPLE_DIST[1] + 1e-6)
            & (off <= SAMPLE_HALF_ANGLE + 1e-6)
        )
        assert np.all(far | near)
        assert far.any() and near.any()


def test_images_show_the_recorded_scene_and_arm_pose_varies(results) -> None:
    _, res = results[0]
    # Arm poses are random: pusher xy spreads over the table.
    assert np.ptp(res.states[:, 10]) > 0.2 and np.ptp(res.states[:, 11]) > 0.2
    assert len({img.tobytes() for img in res.images}) == len(res.images)
    unit, again = results[0][0], GENERATOR.run(results[0][0])
    assert np.array_equal(again.images, res.images) and again.tasks == res.tasks  # a unit is reproducible
    assert unit.split == "train" and all(t["init"] is None for t in res.tasks)


def test_test_tasks_start_where_the_relation_does_not_hold(results) -> None:
    env = ArrangeEnv()
    tested = 0
    for unit, res in results:
        if unit.split == "train":
            continue
        for task in res.tasks:
            image, info = env.reset(options={"init": task["init"], "goal": task["goal"]})
            assert not info["success"] and info["goal_distance"] > 0
            assert np.array_equal(image, res.images[task["meta"]["start_image"]])  # the start image
            ids = [o["id"] for o in task["init"]["objects"]]
            assert ids[:2] == [unit.params["a"], unit.params["b"]]
            if unit.split == "test":
                assert set(ids) <= set(TEST_OBJECTS)
            tested += 1
    env.close()
    assert tested == TINY["val_tasks"] + TINY["test_tasks"]


def test_distractors_in_about_a_third_of_images() -> None:
    counts = {**TINY, "train_tasks": 4, "relations_per_pair": 4, "positives": 25, "negatives": 45}
    unit = GENERATOR.plan(counts, seed=5)[0]
    res = GENERATOR.run(unit)
    with_distractors = float(np.mean(res.states[:, -1] > 0))
    assert len(res.images) == 180 and 0.22 < with_distractors < 0.45
    assert {len(t["positives"]) for t in res.tasks} == {25}


def test_runner_assembles_a_dataset(tmp_path) -> None:
    counts = {**TINY, "val_tasks": 0}
    out = generate("arrange", tmp_path / "ds", counts=counts, seed=0, workers=1, progress=False)
    ds = fmt.Dataset.open(out)
    train, test = ds.tasks("train"), ds.tasks("test")
    assert len(train) == 3 and len(test) == 2
    # Another pair in the same relation is not a failure: a task's negatives are its own list only.
    assert ds.manifest["negatives_rule"] == {"pool": True, "other_positives": False}
    assert all(set(ds.negatives(t)) == set(t.negatives) for t in train)
    for task in train + test:
        states = ds.states[task.positives]
        assert all(relation_holds(task.goal["relation"], s[0:2], s[2:4]) for s in states)
    assert all(t.init is not None for t in test)
    for task in test:  # a global index, the init's scene
        start = task.meta["start_image"]
        assert start not in set(task.positives) | set(task.negatives)
        np.testing.assert_allclose(ds.states[start][:2], task.init["objects"][0]["pos"], atol=1e-3)
