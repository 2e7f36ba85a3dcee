"""n-step returns on transitions fed from the bus: a return stops where the job says the next one does not follow."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from services.learner.dqn import DqnSettings, QLearner


def test_an_n_step_return_stops_at_a_cut_and_bootstraps_there() -> None:
    spaces = gymnasium.spaces.Box(-1, 1, (4,), np.float32), gymnasium.spaces.Discrete(4)
    settings = DqnSettings(steps=100, n_steps=3)
    learner = QLearner(settings, *spaces)
    obs = np.arange(6 * 4, dtype=np.float32).reshape(6, 4) / 100
    rewards = np.array([0, 0, 0, 1, 0, 0], np.float32)
    cuts = np.array([0, 0, 1, 0, 0, 1], bool)  # transitions 0-2 and 3-5 come from two chunks
    learner.add(obs[:6], np.zeros(6, np.int64), rewards, obs[:6] + 1, np.zeros(6, bool), cuts)
    buffer = learner.model.replay_buffer
    assert buffer is not None and buffer.timeouts[:6, 0].tolist() == cuts.tolist()
    samples = buffer._get_samples(np.array([0, 1, 2, 3]))
    # 0 and 1 stop at the cut (2) and never see transition 3's reward; 3 starts there.
    assert samples.rewards[:, 0].tolist() == pytest.approx([0, 0, 0, 1])
    np.testing.assert_allclose(samples.next_observations[0], obs[2] + 1)  # bootstraps from the cut's next obs
    np.testing.assert_allclose(samples.discounts[:, 0], settings.gamma ** np.array([3, 2, 1, 3]), rtol=1e-6)
    assert samples.dones[:, 0].tolist() == [0, 0, 0, 0]  # a cut is not an episode's end


def test_rewards_overwritten_after_a_goal_correction_are_what_later_samples_return() -> None:
    spaces = gymnasium.spaces.Box(-1, 1, (4,), np.float32), gymnasium.spaces.Discrete(4)
    settings = DqnSettings(steps=100, n_steps=3, gamma=0.5)
    learner = QLearner(settings, *spaces)
    obs = np.zeros((4, 4), np.float32)
    assert learner.next_row == 0
    learner.add(obs, np.zeros(4, np.int64), np.array([0, 0, 1, 0], np.float32), obs, np.zeros(4, bool))
    assert learner.next_row == 4
    buffer = learner.model.replay_buffer
    assert buffer is not None
    assert buffer._get_samples(np.array([0])).rewards[0, 0] == pytest.approx(0.25)  # 0.5^2 x the reward at 2
    learner.set_rewards(np.array([2]), np.array([0.0]))  # the correction took that reward back
    learner.set_rewards(np.array([1]), np.array([0.8]))
    assert buffer._get_samples(np.array([0])).rewards[0, 0] == pytest.approx(0.4)
