"""The rope env on real MuJoCo physics and rendering: API checks, determinism, the metric in info, moves."""

from __future__ import annotations

from collections.abc import Iterator

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import services.actors.envs  # noqa: F401  (registers flo/*)
from common.domains import DOMAINS
from common.domains.rope import (
    NUM_PEARLS,
    PEARL_SPACING,
    PLACE_HALF,
    TABLE_HALF,
    perturb_shape,
    rope_distance,
    straight_rope,
    world_to_pixel,
)
from services.actors.envs.rope import COLOURS, RopeEnv


@pytest.fixture(scope="module")
def env() -> Iterator[RopeEnv]:
    e = RopeEnv()
    yield e
    e.close()


def init(pearls: np.ndarray, colour: int = 0) -> dict[str, object]:
    return {"pearls": np.asarray(pearls).tolist(), "colour": colour}


def segment_lengths(pearls: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(np.asarray(pearls)[:, :2], axis=0), axis=1)


# ----- gymnasium API -----


def test_check_env_gymnasium_and_sb3() -> None:
    made = gymnasium.make(DOMAINS["rope"].env_id)
    try:
        gym_check_env(made.unwrapped)
        sb3_check_env(made)
    finally:
        made.close()


def test_registered_id_makes_the_env() -> None:
    made = gymnasium.make(DOMAINS["rope"].env_id, max_steps=2)
    try:
        obs, _ = made.reset(seed=0)
        assert obs.shape == (64, 64, 3)
        _, _, terminated, truncated, _ = made.step(made.action_space.sample())
        _, _, terminated, truncated, _ = made.step(made.action_space.sample())
        assert truncated and not terminated
    finally:
        made.close()


def test_seeded_episodes_are_identical() -> None:
    def run() -> tuple[list[np.ndarray], list[np.ndarray]]:
        e = RopeEnv()
        obs, info = e.reset(seed=7)
        images, states = [obs], [info["state"]]
        rng = np.random.default_rng(3)
        for _ in range(3):
            pearl = info["pearls"][rng.integers(NUM_PEARLS), :2] / TABLE_HALF
            obs, _, _, _, info = e.step(np.concatenate([pearl, rng.uniform(-1, 1, 2)]).astype(np.float32))
            images.append(obs)
            states.append(info["state"])
        e.close()
        return images, states

    (images_a, states_a), (images_b, states_b) = run(), run()
    for x, y in zip(images_a + states_a, images_b + states_b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(states_a[0], states_a[-1]), "grasping a pearl should move the rope"


def test_image_shows_the_rope_where_the_state_says(env: RopeEnv) -> None:
    pearls = straight_rope(np.array([0.15, -0.2]), 0.5)
    obs, info = env.reset(options={"init": init(pearls, colour=2)})
    assert obs.dtype == np.uint8 and obs.shape == (64, 64, 3)
    assert info["colour"] == 2 and info["grasped"] == -1
    np.testing.assert_allclose(info["state"].reshape(NUM_PEARLS, 2), pearls, atol=1e-6)
    for row, col in world_to_pixel(pearls):
        # Lit spheres vary in brightness; the hue must be the rope's (blue dominant), not the table's.
        r, g, b = obs[row, col].astype(int)
        assert b > r + 40 and b > g + 20, (row, col, r, g, b)
    row, col = world_to_pixel(np.array([-0.4, 0.4]))  # far from the rope: the warm-coloured table
    r, g, b = obs[row, col].astype(int)
    assert r > b + 30
    # Another colour, same state: the image changes, the state does not.
    obs_red, info_red = env.reset(options={"init": init(pearls, colour=0)})
    assert not np.array_equal(obs, obs_red)
    np.testing.assert_array_equal(info["state"], info_red["state"])


def test_init_and_goal_restore(env: RopeEnv) -> None:
    start = straight_rope(np.array([-0.1, 0.1]), 1.2)
    goal = perturb_shape(start, np.random.default_rng(0), 0.3) - start.mean(axis=0)  # a centred shape
    _, info = env.reset(options={"init": init(start, 4), "goal": {"pearls": goal.tolist()}})
    assert info["colour"] == 4
    assert info["rope_distance"] == pytest.approx(rope_distance(start, goal))
    # The goal shape itself, placed elsewhere, is at distance 0 and reward 0.
    elsewhere = init(goal + np.array([0.2, -0.1]))
    _, info = env.reset(options={"init": elsewhere, "goal": {"pearls": goal.tolist()}})
    assert info["rope_distance"] == pytest.approx(0.0, abs=1e-6)
    _, reward, _, _, info = env.step(np.array([-1, -1, 0, 0], dtype=np.float32))  # grasps nothing
    assert info["grasped"] == -1 and reward == pytest.approx(0.0, abs=1e-6)
    _, info = env.reset(seed=0)
    assert "rope_distance" not in info


def test_random_reset_is_a_straight_rope_on_the_table(env: RopeEnv) -> None:
    for seed in range(5):
        _, info = env.reset(seed=seed)
        xy = info["state"].reshape(NUM_PEARLS, 2)
        assert np.abs(xy).max() <= PLACE_HALF + 1e-6
        np.testing.assert_allclose(segment_lengths(xy), PEARL_SPACING, atol=1e-6)


# ----- physics of a primitive -----


def test_grasp_far_from_the_rope_does_nothing(env: RopeEnv) -> None:
    pearls = straight_rope(np.array([0.0, -0.3]), 0.0)
    _, before = env.reset(options={"init": init(pearls)})
    action = np.array([0.0, 0.6, 1.0, 0.0], dtype=np.float32)  # grasp at y=0.3, 0.6 m from the rope
    _, _, _, _, after = env.step(action)
    assert after["grasped"] == -1
    np.testing.assert_allclose(after["state"], before["state"], atol=1e-9)


def test_dragging_an_end_pearl_moves_it_there_and_the_rope_stays_inextensible(env: RopeEnv) -> None:
    pearls = straight_rope(np.zeros(2), 0.0)
    image_before, _ = env.reset(options={"init": init(pearls)})
    end = pearls[-1]
    # Grasp 2 cm off the end pearl, drag it 0.2 m in +y (0.8 of max_move).
    action = np.array([end[0] / TABLE_HALF, (end[1] + 0.02) / TABLE_HALF, 0.0, 0.8], dtype=np.float32)
    obs, _, _, _, after = env.step(action)
    assert after["grasped"] == NUM_PEARLS - 1
    xy = after["state"].reshape(NUM_PEARLS, 2)
    np.testing.assert_allclose(xy[-1], end + np.array([0.0, 0.2]), atol=0.03)
    np.testing.assert_allclose(segment_lengths(xy), PEARL_SPACING, atol=0.004)
    moved = np.linalg.norm(xy - pearls, axis=1)
    assert moved[-1] > moved[0]  # the grasped end moved most: the rope bent, it did not translate rigidly
    assert rope_distance(xy, pearls) > 0.02
    assert not np.array_equal(obs, image_before)


def test_rope_rests_after_a_primitive(env: RopeEnv) -> None:
    env.reset(seed=3)
    pearl = env.pearl_positions()[5, :2]
    env.step(np.array([*(pearl / TABLE_HALF), 0.6, -0.6], dtype=np.float32))
    rest = env.pearl_positions()
    env.settle(200)  # one more second: friction holds the bent shape against the bending springs
    assert np.linalg.norm(env.pearl_positions() - rest, axis=1).max() < 0.003


def test_helpers_translate_and_colour(env: RopeEnv) -> None:
    env.reset(seed=1)
    before = env.pearl_positions()
    env.translate(np.array([0.05, -0.02]))
    after = env.pearl_positions()
    shift = np.tile([0.05, -0.02], (NUM_PEARLS, 1))
    np.testing.assert_allclose(after[:, :2] - before[:, :2], shift, atol=1e-9)
    env.set_colour(3)
    assert env.colour == 3
    for i in range(NUM_PEARLS):
        np.testing.assert_allclose(env.model.geom(f"pearl_{i}").rgba[:3], COLOURS[3])
    with pytest.raises(ValueError):
        env.set_pearls(np.zeros((NUM_PEARLS - 1, 2)))
