"""The hard-example scenes of ``scripts/arrange_lookalike_negatives.py`` and ``arrange_pushed_examples.py``:
the geometry they promise, and the dataset version they make."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from common.dataset import Dataset, extend_examples
from common.domains.arrange import colour_of, relation_holds, state_pair
from services.actors.datagen.runner import generate
from services.actors.envs.arrange import ArrangeEnv, object_shape


@pytest.fixture
def negatives_script(monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[2] / "scripts"))
    import arrange_lookalike_negatives

    return arrange_lookalike_negatives


@pytest.fixture
def pushed_script(monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[2] / "scripts"))
    import arrange_pushed_examples

    return arrange_pushed_examples


@pytest.mark.parametrize("stand_in_for", ["a", "b"])
def test_a_midpoint_scene_straddles_the_relation_with_a_lookalike_and_neither_stands_in_it(
    negatives_script: ModuleType, stand_in_for: str
) -> None:
    goal = {"relation": "front_left", "a": "yellow_bar", "b": "purple_bar"}
    rng = np.random.default_rng(0)
    for _ in range(20):
        scene = negatives_script.midpoint_scene(rng, goal, stand_in_for)
        assert scene is not None
        (a, pa), (b, pb), (double, pd) = ((o["id"], np.array(o["pos"])) for o in scene["objects"])
        assert (a, b) == (goal["a"], goal["b"])
        assert colour_of(double) == colour_of(goal[stand_in_for]) and double not in (a, b)
        moved = pa if stand_in_for == "a" else pb
        middle = (moved + pd) / 2
        if stand_in_for == "a":
            assert relation_holds(goal["relation"], middle, pb)
            assert not relation_holds(goal["relation"], pa, pb) and not relation_holds(
                goal["relation"], pd, pb
            )
        else:
            assert relation_holds(goal["relation"], pa, middle)
            assert not relation_holds(goal["relation"], pa, pb) and not relation_holds(
                goal["relation"], pa, pd
            )
        assert 0.12 <= np.linalg.norm(moved - pd) <= 0.28


def test_no_lookalike_in_the_pool_gives_no_midpoint_scene(negatives_script: ModuleType) -> None:
    goal = {"relation": "left", "a": "blue_cylinder", "b": "yellow_cube"}
    assert negatives_script.midpoint_scene(np.random.default_rng(0), goal, "a", pool=("red_disc",)) is None


def test_a_shove_pushes_one_object_into_the_other_and_leaves_the_finger_behind_it(
    pushed_script: ModuleType,
) -> None:
    env = ArrangeEnv(distractor_prob=0.0)
    scene = {
        "objects": [
            {"id": "red_cube", "pos": [-0.08, 0.0], "yaw": 0.0},
            {"id": "blue_cylinder", "pos": [0.06, 0.02], "yaw": 0.0},
        ],
        "pusher": [0.0, -0.2, 0.09],
    }
    env.reset(options={"init": scene})
    before = env.object_xy("red_cube")
    pushed_script.shove(env, np.random.default_rng(0), "red_cube", "blue_cylinder")
    mover, target = env.object_xy("red_cube"), env.object_xy("blue_cylinder")
    finger = env.state()[10:12]
    env.close()
    touching = object_shape("red_cube").bound + object_shape("blue_cylinder").bound + 0.01
    assert np.linalg.norm(mover - before) > 0.05  # it moved most of the 0.1 m gap
    assert np.linalg.norm(mover - target) < touching
    assert np.linalg.norm(finger - mover) < object_shape("red_cube").bound + 0.03


def test_pushed_examples_hold_their_label_and_join_a_new_dataset_version(
    pushed_script: ModuleType, tmp_path: Path
) -> None:
    counts = {"train_tasks": 2, "val_tasks": 1, "test_tasks": 1, "test_pairs": 1, "relations_per_pair": 2}
    ds = Dataset.open(
        generate(
            "arrange",
            tmp_path / "ds",
            counts=counts | {"positives": 5, "negatives": 8},
            seed=3,
            progress=False,
        )
    )
    positives, negatives = pushed_script.render_pushed(ds, 3, 4, np.random.default_rng(0))
    train = ds.tasks("train")
    assert set(positives) == set(negatives) == {t.task_id for t in train}
    for task in train:
        for added, holds in ((positives, True), (negatives, False)):
            images, states = added[task.task_id]
            assert images.dtype == np.uint8 and images.shape[1:] == (64, 64, 3)
            assert all(relation_holds(task.goal["relation"], *state_pair(s)) == holds for s in states)
            assert all(s[-1] >= 1 for s in states)  # every pushed scene has distractors
    new = extend_examples(ds, tmp_path / "v2", negatives, positives, tag="pushed")
    assert new.version == f"{ds.version}-pushed" and len(new.images) == len(ds.images) + 2 * (3 + 4)
    for old, now in zip(train, new.tasks("train"), strict=True):
        images, _ = positives[old.task_id]
        added_pos = now.positives[len(old.positives) :]
        assert len(added_pos) == 3 and list(now.positives[: len(old.positives)]) == list(old.positives)
        np.testing.assert_array_equal(new.images[added_pos], images)
        assert len(now.negatives) == len(old.negatives) + 4
    for old, now in zip(ds.tasks("test"), new.tasks("test"), strict=True):
        assert np.array_equal(old.positives, now.positives) and np.array_equal(old.negatives, now.negatives)
