"""The navigation env on real MuJoCo rendering: API checks, determinism, projection vs render, kinematics."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import services.actors.envs  # noqa: F401  (registers flo/*)
from common.domains import DOMAINS
from common.domains.nav import OBJECT_CENTRE, target_view_uv
from services.actors.envs.navigate import (
    COLOURS,
    FORWARD,
    FORWARD_STEP,
    HALF_ROOM,
    KINDS,
    NOOP,
    SHAPES,
    TURN_LEFT,
    TURN_RIGHT,
    TURN_STEP_DEG,
    Layout,
    NavigateEnv,
    pose_free,
    random_walk_poses,
)

# The target at the origin; distractors (no red among them) in the corners.
LAYOUT = {
    "target": {"kind": "red-ball", "pos": [0.0, 0.0]},
    "distractors": [
        {"kind": k, "pos": p}
        for k, p in zip(
            ["green-cube", "blue-drum", "yellow-pill", "green-pillar"],
            [[220.0, 220.0], [-220.0, 220.0], [220.0, -220.0], [-220.0, -220.0]],
        )
    ],
}


@pytest.fixture(scope="module")
def env() -> Iterator[NavigateEnv]:
    e = NavigateEnv()
    yield e
    e.close()


def facing(distance: float, bearing_deg: float, offset_deg: float = 0.0) -> dict[str, Any]:
    """An agent pose ``distance`` units from the origin at ``bearing_deg``, turned ``offset_deg`` off it."""
    b = math.radians(bearing_deg)
    x, y = distance * math.cos(b), distance * math.sin(b)
    return {"pos": [x, y], "yaw": math.atan2(-y, -x) + math.radians(offset_deg)}


def red_mask(image: np.ndarray) -> np.ndarray:
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (r > 80) & (r > 2 * g) & (r > 2 * b)


def test_check_env_gymnasium_and_sb3() -> None:
    env = gymnasium.make(DOMAINS["nav"].env_id)
    gym_check_env(env.unwrapped, skip_render_check=False)
    sb3_check_env(env)
    env.close()


def test_spaces_image_and_state(env: NavigateEnv) -> None:
    obs, info = env.reset(seed=1)
    assert env.action_space == gymnasium.spaces.Discrete(4)
    assert env.observation_space.contains(obs)
    assert info["image"].shape == (64, 64, 3) and info["image"].dtype == np.uint8
    assert info["state"].shape == (18,) and info["state"].dtype == np.float32
    assert np.array_equal(env.render(), info["image"])
    x, y, yaw = info["state"][:3]
    assert np.allclose(obs, [x / HALF_ROOM, y / HALF_ROOM, math.cos(yaw), math.sin(yaw)], atol=1e-6)
    # a real room: walls, floor and objects give many colours
    assert len(np.unique(info["image"].reshape(-1, 3), axis=0)) > 50


def test_seeded_determinism() -> None:
    a, b = NavigateEnv(), NavigateEnv()
    actions = np.random.default_rng(0).integers(0, 4, size=30)
    for env in (a, b):
        env.action_space.seed(0)
    outs = []
    for env in (a, b):
        obs, info = env.reset(seed=7)
        trace = [(obs, info["image"], info["state"])]
        for act in actions:
            obs, _, _, _, info = env.step(act)
            trace.append((obs, info["image"], info["state"]))
        outs.append(trace)
    for (o1, i1, s1), (o2, i2, s2) in zip(*outs):
        assert np.array_equal(o1, o2) and np.array_equal(i1, i2) and np.array_equal(s1, s2)
    _, info_other = a.reset(seed=8)
    assert not np.array_equal(info_other["state"], outs[0][0][2])
    a.close()
    b.close()


def test_without_rendering_the_same_poses_and_rewards() -> None:
    """render_mode=None (the oracle's fast path) skips the frame and changes nothing else."""
    rendered, bare = NavigateEnv(), NavigateEnv(render_mode=None)
    actions = np.random.default_rng(3).integers(0, 4, size=30)
    traces = []
    for env in (rendered, bare):
        obs, info = env.reset(seed=5)
        trace = [(obs, 0.0, info["success"])]
        for act in actions:
            obs, reward, _, _, info = env.step(act)
            trace.append((obs, reward, info["success"]))
        traces.append(trace)
    for (o1, r1, s1), (o2, r2, s2) in zip(*traces):
        assert np.array_equal(o1, o2) and r1 == r2 and s1 == s2
    assert not bare.render().any() and rendered.render().any()
    rendered.close()
    bare.close()


def test_a_pose_seen_before_gives_the_frame_a_render_gives() -> None:
    """Frames are kept by pose: episodes from one start repeat poses, and each repeat is the render's frame."""
    walker = NavigateEnv()
    actions = np.random.default_rng(4).integers(0, 4, size=30)
    poses, frames = [], []
    for _episode in range(3):  # the same start and actions: every pose of episodes 2 and 3 is a repeat
        _obs, start = walker.reset(
            options={"init": {**LAYOUT, "agent": {"pos": [100.0, 0.0], "yaw": math.pi}}}
        )
        for act in actions:
            _obs, _r, _t, _tr, info = walker.step(act)
            poses.append(walker.pose)
            frames.append(info["image"])
    assert len(walker._frames) < len(poses) / 3 + 1
    assert frames[0] is not frames[30]  # each step owns its frame
    fresh = NavigateEnv()
    fresh.reset(options={"init": LAYOUT})
    for pose, frame in zip(poses, frames, strict=True):
        fresh._frames.clear()
        assert np.array_equal(fresh.set_pose(*pose), frame)
    # the start pose again with the target moved nearer: rendered anew, not taken from the old layout
    moved = {
        **LAYOUT,
        "target": {"kind": "red-ball", "pos": [40.0, 0.0]},
        "agent": {"pos": [100.0, 0.0], "yaw": math.pi},
    }
    _obs, again = walker.reset(options={"init": moved})
    _obs, expected = fresh.reset(options={"init": moved})
    assert np.array_equal(again["image"], expected["image"])
    assert red_mask(again["image"]).sum() > red_mask(start["image"]).sum()
    walker.close()
    fresh.close()


def test_truncates_at_30_steps(env: NavigateEnv) -> None:
    env.reset(seed=0)
    for t in range(1, 31):
        _, _, terminated, truncated, _ = env.step(NOOP)
        assert not terminated and truncated == (t == 30)


@pytest.mark.parametrize(
    ("distance", "bearing", "offset"),
    [(80, 0, 0), (70, 120, 25), (60, -70, -20), (120, 30, 0)],
)
def test_projection_matches_render(env: NavigateEnv, distance: float, bearing: float, offset: float) -> None:
    """The pure projection puts the target where MuJoCo draws it (centroid of the red pixels)."""
    _, info = env.reset(options={"init": {**LAYOUT, "agent": facing(distance, bearing, offset)}})
    x, y, yaw = info["state"][:3]
    uv = target_view_uv(float(x), float(y), float(yaw), 0.0, 0.0, OBJECT_CENTRE)
    assert uv is not None
    rows, cols = np.nonzero(red_mask(info["image"]))
    assert len(rows) > 10
    assert abs((cols.mean() + 0.5) / 64 - uv[0]) < 0.03
    assert abs((rows.mean() + 0.5) / 64 - uv[1]) < 0.03


def test_success_in_info_and_reward(env: NavigateEnv) -> None:
    _, info = env.reset(options={"init": {**LAYOUT, "agent": facing(130, 0)}})
    assert not info["success"] and info["target_distance"] == pytest.approx(130)
    _, reward, _, _, info = env.step(FORWARD)  # 105 units: still short of the lower third
    assert not info["success"] and reward == 0.0
    _, reward, _, _, info = env.step(FORWARD)  # 80 units
    assert info["success"] and reward == 1.0
    assert red_mask(info["image"])[43:].sum() > red_mask(info["image"])[:43].sum()  # drawn low in the view
    _, reward, _, _, info = env.step(TURN_LEFT)
    for _ in range(5):
        _, reward, _, _, info = env.step(TURN_LEFT)  # 90 deg away: out of view
    assert not info["success"] and reward == 0.0 and red_mask(info["image"]).sum() == 0


def test_kinematics_walls_and_objects(env: NavigateEnv) -> None:
    _, info = env.reset(options={"init": {**LAYOUT, "agent": {"pos": [-150.0, 0.0], "yaw": 0.0}}})
    _, _, _, _, info = env.step(FORWARD)
    assert np.allclose(info["state"][:3], [-150 + FORWARD_STEP, 0, 0], atol=1e-4)
    _, _, _, _, info = env.step(TURN_LEFT)
    assert info["state"][2] == pytest.approx(math.radians(TURN_STEP_DEG), abs=1e-6)
    _, _, _, _, info = env.step(TURN_RIGHT)
    _, _, _, _, info = env.step(TURN_RIGHT)
    assert info["state"][2] == pytest.approx(-math.radians(TURN_STEP_DEG), abs=1e-6)
    # walking into the target: blocked before overlapping it
    env.reset(options={"init": {**LAYOUT, "agent": {"pos": [-100.0, 0.0], "yaw": 0.0}}})
    for _ in range(6):
        _, _, _, _, info = env.step(FORWARD)
    assert info["state"][0] == pytest.approx(-50)  # -25 would overlap the ball (radii 15 + 15)
    # walking into the east wall: clamped inside it
    env.reset(options={"init": {**LAYOUT, "agent": {"pos": [200.0, 0.0], "yaw": 0.0}}})
    for _ in range(10):
        _, _, _, _, info = env.step(FORWARD)
    assert 270 <= info["state"][0] < HALF_ROOM


def test_init_restores_layout_and_pose(env: NavigateEnv) -> None:
    _, info = env.reset(seed=3)
    init = {**env.layout.to_json(), "agent": {"pos": [float(v) for v in info["state"][:2]], "yaw": 0.5}}
    other = NavigateEnv()
    _, restored = other.reset(seed=99, options={"init": init})
    _, again = env.reset(options={"init": init})
    assert np.array_equal(restored["image"], again["image"])
    assert np.allclose(restored["state"][3:], info["state"][3:])
    assert restored["state"][2] == pytest.approx(0.5)
    assert Layout.from_json(init).to_json() == env.layout.to_json()
    # a goal makes that object the target
    goal: dict[str, Any] = {"kind": "blue-ball", "pos": [10.0, -20.0]}
    _, g = other.reset(options={"init": init, "goal": goal})
    assert np.allclose(g["state"][3:5], goal["pos"]) and KINDS[int(g["state"][13])] == "blue-ball"
    other.close()


def test_catalogue_is_distinct() -> None:
    assert len(KINDS) == len(set(KINDS)) == len(SHAPES) * len(COLOURS) >= 8


def test_random_walk_poses_start_from_the_start(env: NavigateEnv) -> None:
    start = {"pos": [-100.0, 0.0], "yaw": 0.0}
    init = {**LAYOUT, "agent": start}
    poses = random_walk_poses(env, init, {}, 65, np.random.default_rng(0))
    assert len(poses) == 65
    # 30-step walks: each walk's first pose is one step from the start; no pose overlaps an object
    for first in (poses[0], poses[30], poses[60]):
        assert math.dist(first[:2], start["pos"]) <= FORWARD_STEP + 1e-6
    assert all(pose_free(env.layout, x, y) for x, y, _ in poses)
    assert len({(round(x), round(y), round(yaw, 3)) for x, y, yaw in poses}) > 10  # it moves and turns
