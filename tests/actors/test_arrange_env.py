"""The object-arrangement env: checkers, determinism, labels, pushing, scene restore."""

from __future__ import annotations

import os
from collections.abc import Iterator

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import services.actors.envs  # noqa: F401  (registers flo/*)
from common.domains.arrange import STATE_DIM, relation_holds
from services.actors.envs.arrange import CATALOGUE, COLOURS, SHAPES, TEST_OBJECTS, TRAIN_OBJECTS, ArrangeEnv


@pytest.fixture(scope="module")
def env() -> Iterator[ArrangeEnv]:
    e = ArrangeEnv()
    yield e
    e.close()


def _scene(a: tuple[str, float, float], b: tuple[str, float, float], pusher=(0.2, 0.2, 0.09)) -> dict:
    return {
        "objects": [{"id": o, "pos": [x, y], "yaw": 0.0} for o, x, y in (a, b)],
        "pusher": list(pusher),
    }


def test_checkers_pass() -> None:
    e = gymnasium.make("flo/Arrange-v0")
    gym_check_env(e.unwrapped, skip_render_check=False)
    sb3_check_env(e)
    e.close()


def test_catalogue_split_holds_out_new_combinations_of_seen_attributes() -> None:
    assert len(CATALOGUE) >= 16 and set(TRAIN_OBJECTS) | set(TEST_OBJECTS) == set(CATALOGUE)
    assert not set(TRAIN_OBJECTS) & set(TEST_OBJECTS)
    for attr in (*SHAPES, *COLOURS):
        assert any(attr in o.split("_") for o in TRAIN_OBJECTS), attr


def test_seeded_determinism() -> None:
    actions = np.random.default_rng(1).uniform(-1, 1, (6, 4)).astype(np.float32)
    runs = []
    for _ in range(2):
        e = ArrangeEnv()
        obs, info = e.reset(seed=7)
        frames, states = [obs], [info["state"]]
        for a in actions:
            obs, _, _, _, info = e.step(a)
            frames.append(obs)
            states.append(info["state"])
        runs.append((np.stack(frames), np.stack(states)))
        e.close()
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][0][0], runs[0][0][-1])  # the pushes changed the picture


def test_image_and_state_layout(env: ArrangeEnv) -> None:
    scene = _scene(("red_cube", -0.1, 0.0), ("blue_disc", 0.05, 0.02))
    scene["objects"].append({"id": "green_prism", "pos": [0.0, 0.15], "yaw": 1.0})
    obs, info = env.reset(options={"init": scene})
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8 and np.array_equal(obs, info["image"])
    state = info["state"]
    assert state.shape == (STATE_DIM,) and state.dtype == np.float32
    np.testing.assert_allclose(state[:6], [-0.1, 0.0, 0.05, 0.02, 0.0, 0.15], atol=1e-6)
    assert np.all(state[6:10] == 0) and state[-1] == 1  # two empty distractor slots, one distractor
    np.testing.assert_allclose(state[10:13], [0.2, 0.2, 0.09], atol=1e-6)


def test_init_restore_goal_and_arm_visibility(env: ArrangeEnv) -> None:
    scene = _scene(("yellow_bar", -0.12, 0.0), ("purple_cube", 0.02, 0.0))
    goal = {"relation": "left", "a": "yellow_bar", "b": "purple_cube"}
    obs, info = env.reset(options={"init": scene, "goal": goal})
    assert info["success"] and info["goal_distance"] == 0.0
    other = ArrangeEnv()
    obs2, info2 = other.reset(seed=123, options={"init": scene, "goal": {**goal, "relation": "right"}})
    assert np.array_equal(obs, obs2) and np.array_equal(info["state"], info2["state"])
    assert not info2["success"] and info2["goal_distance"] > 0.1
    # Only the arm moves: the image changes, the success label does not.
    moved = _scene(("yellow_bar", -0.12, 0.0), ("purple_cube", 0.02, 0.0), pusher=(-0.2, -0.15, 0.004))
    obs3, info3 = other.reset(options={"init": moved, "goal": goal})
    assert info3["success"] and np.abs(obs3.astype(int) - obs.astype(int)).sum(-1).astype(bool).sum() > 20
    other.close()
    with pytest.raises(ValueError):
        env.reset(options={"init": scene, "goal": {**goal, "a": "red_cube"}})


def test_push_moves_object_along_push(env: ArrangeEnv) -> None:
    scene = _scene(("orange_cube", 0.0, 0.0), ("green_disc", 0.0, 0.18))
    env.reset(options={"init": scene})
    # Start 7 cm left of the cube, sweep 10 cm right: the finger ends 3 cm past the cube's old centre.
    _, _, _, _, info = env.step(np.array([-0.07 / 0.24, 0.0, 1.0, 0.0], np.float32))
    cube = info["state"][:2]
    assert 0.04 < cube[0] < 0.09 and abs(cube[1]) < 0.01
    np.testing.assert_allclose(info["state"][2:4], [0.0, 0.18], atol=1e-3)  # the other object stays put
    # A push that starts on top of an object rests on it and does not fling it off the table.
    _, _, _, _, info = env.step(np.array([0.0, 0.18 / 0.24, 0.0, -1.0], np.float32))
    assert np.all(np.abs(info["state"][:4]) < 0.26)


def test_success_after_a_push_makes_the_relation_hold(env: ArrangeEnv) -> None:
    scene = _scene(("red_cylinder", 0.0, 0.0), ("blue_cube", 0.0, 0.12))
    goal = {"relation": "front_left", "a": "red_cylinder", "b": "blue_cube"}
    _, info = env.reset(options={"init": scene, "goal": goal})
    assert not info["success"]
    # Push the (front) cylinder left: it ends ~9 cm left of and 12 cm in front of the cube.
    _, reward, _, _, info = env.step(np.array([0.045 / 0.24, 0.0, -1.0, 0.0], np.float32))
    pa, pb = info["state"][:2], info["state"][2:4]
    assert info["success"] == relation_holds("front_left", pa, pb) and reward == float(info["success"])
    assert info["success"], (pa, pb)
