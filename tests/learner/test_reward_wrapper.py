"""FloReward: an env's reward from a few-shot goal, in-process or through the classifier service."""

from __future__ import annotations

from pathlib import Path

import gymnasium
import numpy as np
import pytest
import zenoh

import services.actors.envs  # noqa: F401  (registers the domains)
from common.client import AliveWatcher
from flo.launcher import Mesh, ServiceSpec
from services.classifier.baselines import PixelMetric
from services.classifier.service import ClassifierConfig
from services.learner.reward import FloReward


def _goal_frames() -> np.ndarray:
    env = gymnasium.make("flo/Navigate-v0")
    _obs, info = env.reset(seed=3)
    env.close()
    return np.repeat(info["image"][None], 5, axis=0)


def _rewards(env: gymnasium.Env, steps: int = 6) -> tuple[list[float], list[float]]:
    env.reset(seed=3)
    goal, own = [], []
    for action in [1] * steps:
        _obs, reward, _term, _trunc, info = env.step(action)
        goal.append(float(reward))
        own.append(float(info["env_reward"]))
    env.close()
    return goal, own


def test_in_process_and_bus_rewards_agree_and_follow_the_goal(router, tmp_path: Path) -> None:
    frames = _goal_frames()  # the start view: turning away from it lowers the pixel reward
    local, own = _rewards(FloReward(gymnasium.make("flo/Navigate-v0"), frames, metric=PixelMetric()))
    assert local[0] > local[-1] and all(r <= 0 for r in local)
    config = ClassifierConfig(
        checkpoint_dir=str(tmp_path / "c"), goals_dir=str(tmp_path / "g"), pretrained=False
    )
    with Mesh([ServiceSpec("classifier", config)], connect=router.listen) as mesh:
        with zenoh.open(mesh.client_bus.to_zenoh()) as s:
            watcher = AliveWatcher(s, mesh.client_bus.keys)
            assert watcher.wait_for(["classifier"], timeout=30)
            watcher.close()
        env = FloReward(
            gymnasium.make("flo/Navigate-v0"), frames, method="pixel", endpoint=mesh.client_bus.connect[0]
        )
        remote, own_remote = _rewards(env)
    np.testing.assert_allclose(remote, local, rtol=1e-5, atol=1e-5)
    assert own_remote == own  # the env's own reward is kept in info


def test_bad_arguments_are_refused() -> None:
    env = gymnasium.make("flo/Navigate-v0")
    with pytest.raises(ValueError, match="exactly one"):
        FloReward(env, _goal_frames())
    with pytest.raises(ValueError, match="uint8"):
        FloReward(env, np.zeros((5, 32, 32, 3), np.uint8), metric=PixelMetric())
    env.close()
