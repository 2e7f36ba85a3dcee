"""DQN fed from outside its env (Ape-X style): stable-baselines3's ``DQN``, trained on transitions that arrive
from actors over the bus, with its weights handed out as an MLP the actors evaluate in numpy.

``learn()`` insists on driving an env itself, so :class:`QLearner` does what ``learn()`` does around each
env step: ``replay_buffer.add``, ``_on_step`` (the target network's update every ``target_update_interval``
steps and the exploration schedule), and one gradient step per ``train_freq`` steps once
``learning_starts`` steps are in, so the bus job trains like SB3's own loop (``benchmarks/dqn.py`` compares
it with ``learn()`` in one process, same settings).

Checkpoints are no-pickle: tensors through ``torch.save`` (read back with ``weights_only=True``), the replay
buffer as ``.npz`` (read back with ``allow_pickle=False``), counters as JSON.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.logger import Logger, configure

from common.explore import DEFAULT_MU
from common.files import atomic_write_bytes

BATCH_SIZE = 32
POLICY_KWARGS = {"optimizer_kwargs": {"fused": True}}
"""SB3's default Q-network (64-64 MLP) and Adam, fused: the same update in fewer kernel calls, which is
most of a gradient step's cost on a network this small (3.1 -> 2.3 ms a step on our 2-core machines)."""


MAX_KEPT_FALSE_POSITIVES = 256  # 3 MB of frames in a result
MAX_SNAPSHOTS = 32  # greedy episodes played at a job's end


@dataclass(frozen=True)
class DqnSettings:
    """One DQN run. Defaults: the paper's 50K env steps of 30-step episodes; SB3's DQN with the schedule that
    reached a fixed-start navigation target 10/10 with the true reward (exploration over the first 30 %)."""

    steps: int = 50_000
    """Env steps (transitions into the replay buffer) the run trains on."""
    learning_starts: int = 1_000
    train_freq: int = 4
    """Env steps per gradient step (batch 32)."""
    target_update_interval: int = 500
    exploration_fraction: float = 0.3
    final_epsilon: float = 0.05
    explore_mu: float = DEFAULT_MU
    """The actors' ez-greedy exponent: an exploratory action is held for a zeta(mu)-distributed number of
    steps (0: SB3's plain epsilon-greedy, one step each). See :mod:`common.explore`."""
    learning_rate: float = 1e-4
    gamma: float = 0.9
    """0.9, not SB3's 0.99: with the true reward on 10 training tasks (``scripts/nav_dqn_inprocess.py --split
    train``) the greedy policy reached 8/10 targets against 5/10, and the policy at the final epsilon 86.5 %
    of episodes against 50.5 %. A 30-step episode needs no longer horizon, and the smaller values leave wider
    gaps between the best action and the rest (at 0.99 the greedy policy more often turned in place)."""
    n_steps: int = 3
    """n-step returns (SB3's ``NStepReplayBuffer``); a return never runs past an episode's or a chunk's end."""
    publish_every: int = 250
    """Env steps between two published weight versions (SB3's own actor would use new weights every step)."""
    max_policy_lag: int = 8
    """Versions: a step acted with a policy more than this many versions older than the current one is
    dropped (and counted), so the replay buffer holds no experience from a policy ~2,000 steps stale."""
    checkpoint_every: int = 10_000
    """Env steps between checkpoints (weights, optimiser, replay buffer, counters)."""
    snapshots: int = 8
    """Weight snapshots whose greedy episodes the job plays at its end, the final weights the last of them;
    it keeps the one its own reward scores best (1: the final weights only). A greedy policy can end in a
    loop (turn left, turn right, ...) short of a target its exploring actors reach most episodes."""
    snapshot_every: int = 2_500
    """Env steps between two snapshots (8 x 2,500: the last 17,500 of the default 50K steps)."""
    keep_false_positives: int = 0
    """Frames the reward fired on while the true success did not, kept as a uniform sample and returned in the
    result (hard negatives for the classifier when the job runs on a training task; see scripts/nav_mine_dqn.py)."""

    def __post_init__(self) -> None:
        ints = (
            self.steps,
            self.learning_starts,
            self.train_freq,
            self.target_update_interval,
            self.publish_every,
            self.max_policy_lag,
            self.checkpoint_every,
            self.n_steps,
            self.keep_false_positives,
            self.snapshots,
            self.snapshot_every,
        )
        if not all(isinstance(v, int) for v in ints):
            raise ValueError(
                "steps, learning_starts, train_freq, target_update_interval, publish_every, "
                "max_policy_lag, checkpoint_every, n_steps, keep_false_positives, snapshots and "
                "snapshot_every are whole numbers"
            )
        if not 0 <= self.keep_false_positives <= MAX_KEPT_FALSE_POSITIVES:
            raise ValueError(f"keep_false_positives is 0 to {MAX_KEPT_FALSE_POSITIVES} frames")
        if not (1 <= self.steps <= 1_000_000 and 0 <= self.learning_starts and self.train_freq >= 1):
            raise ValueError("DQN needs 1 to 1,000,000 steps, learning_starts >= 0 and train_freq >= 1")
        if min(self.target_update_interval, self.publish_every, self.checkpoint_every) < 1:
            raise ValueError("target_update_interval, publish_every and checkpoint_every must be >= 1")
        if not (1 <= self.snapshots <= MAX_SNAPSHOTS and self.snapshot_every >= 1):
            raise ValueError(f"snapshots must be in [1, {MAX_SNAPSHOTS}] and snapshot_every >= 1")
        if not 1 <= self.n_steps <= 30:
            raise ValueError("n_steps must be in [1, 30]")
        if self.max_policy_lag < 0:
            raise ValueError("max_policy_lag must be >= 0")
        if not (0 < self.exploration_fraction <= 1 and 0 <= self.final_epsilon <= 1):
            raise ValueError("exploration_fraction must be in (0, 1] and final_epsilon in [0, 1]")
        if not (self.explore_mu == 0 or 1 < self.explore_mu <= 10):
            raise ValueError("explore_mu must be 0 (plain epsilon-greedy) or in (1, 10]")
        if not 0 < self.gamma < 1:
            raise ValueError("gamma must be in (0, 1)")
        if not 0 < self.learning_rate < 1:
            raise ValueError("learning_rate must be in (0, 1)")


def sb3_kwargs(settings: DqnSettings, seed: int) -> dict[str, Any]:
    """SB3 ``DQN`` arguments for ``settings``: what the bus job and the in-process baseline both build."""
    return {
        "learning_rate": settings.learning_rate,
        "buffer_size": settings.steps,
        "learning_starts": settings.learning_starts,
        "batch_size": BATCH_SIZE,
        "gamma": settings.gamma,
        "train_freq": settings.train_freq,
        "target_update_interval": settings.target_update_interval,
        "exploration_fraction": settings.exploration_fraction,
        "exploration_final_eps": settings.final_epsilon,
        "seed": seed,
        "device": "cpu",
        "policy_kwargs": POLICY_KWARGS,
        "n_steps": settings.n_steps,
    }


class _SpacesOnly(gymnasium.Env[np.ndarray, np.int64]):
    """What SB3 needs of an env to build a DQN: its spaces. The transitions come from elsewhere."""

    def __init__(self, observation_space: gymnasium.Space[Any], action_space: gymnasium.Space[Any]) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        raise RuntimeError("this DQN is fed transitions from actors; it has no env to reset")

    def step(self, action: Any) -> Any:
        raise RuntimeError("this DQN is fed transitions from actors; it has no env to step")


class QLearner:
    """SB3 DQN trained on transitions handed to :meth:`add`."""

    def __init__(
        self,
        settings: DqnSettings,
        observation_space: gymnasium.Space[Any],
        action_space: gymnasium.Space[Any],
        seed: int = 0,
        log_dir: Path | None = None,
    ) -> None:
        self.settings = settings
        self.model = DQN(
            "MlpPolicy", _SpacesOnly(observation_space, action_space), **sb3_kwargs(settings, seed)
        )
        # TensorBoard as SB3 writes it, or nothing.
        formats = ["tensorboard"] if log_dir is not None else []
        self.logger: Logger = configure(str(log_dir) if log_dir is not None else None, formats)
        self.model.set_logger(self.logger)
        self.model.exploration_rate = 1.0
        self.steps = 0
        """Transitions added."""

    @property
    def epsilon(self) -> float:
        return float(self.model.exploration_rate)

    @property
    def updates(self) -> int:
        return int(self.model._n_updates)

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        cuts: np.ndarray | None = None,
    ) -> None:
        """Transitions ``obs[i] --actions[i]--> next_obs[i]`` with ``rewards[i]``, in the order they were acted.

        ``cuts[i]``: transition ``i + 1`` does not follow ``i`` (an episode's or a chunk's end, a gap), so no
        n-step return runs on past ``i``; by default only the last one. Stored as SB3's timeout flag, which
        bootstraps from ``next_obs[i]`` like any transition that is not terminal."""
        model, buffer = self.model, self.model.replay_buffer
        assert buffer is not None
        if cuts is None:
            cuts = np.arange(len(actions)) == len(actions) - 1
        for i in range(len(actions)):
            cut = bool(cuts[i]) and not bool(terminated[i])
            buffer.add(
                obs[i : i + 1],
                next_obs[i : i + 1],
                np.asarray(actions[i : i + 1]).reshape(1, -1),
                np.asarray(rewards[i : i + 1], np.float32),
                np.asarray(terminated[i : i + 1], np.float32),
                [{"TimeLimit.truncated": cut}],
            )
            self.steps += 1
            model.num_timesteps = self.steps
            model._current_progress_remaining = 1.0 - min(self.steps / self.settings.steps, 1.0)
            model._on_step()

    @property
    def next_row(self) -> int:
        """The replay buffer row the next transition goes to (the buffer holds the whole run: no wrap)."""
        buffer = self.model.replay_buffer
        assert buffer is not None
        return int(buffer.pos)

    def set_rewards(self, rows: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        """Overwrite the rewards of stored transitions (a corrected goal's); returns the old ones. SB3's
        n-step buffer sums the rewards when it samples a batch, so the returns follow."""
        buffer = self.model.replay_buffer
        assert buffer is not None
        rows = np.asarray(rows)
        before = buffer.rewards[rows, 0].copy()
        buffer.rewards[rows, 0] = np.asarray(rewards, np.float32)
        return before

    def gradient_steps_due(self) -> int:
        """Gradient steps SB3's ``learn()`` would have run by now and this learner has not."""
        if self.steps < self.settings.learning_starts:
            return 0
        return max(0, (self.steps - self.settings.learning_starts) // self.settings.train_freq - self.updates)

    def train(self, most: int | None = None) -> int:
        """Run the gradient steps due (at most ``most``); returns how many ran."""
        n = self.gradient_steps_due()
        if most is not None:
            n = min(n, most)
        if n > 0:
            self.model.train(gradient_steps=n, batch_size=BATCH_SIZE)
        return n

    def weights(self) -> list[np.ndarray]:
        """The online Q-network as ``[W0, b0, W1, b1, ...]`` with ``x @ W + b`` (what actors evaluate)."""
        layers = [m for m in self.model.q_net.q_net if isinstance(m, torch.nn.Linear)]
        out: list[np.ndarray] = []
        for layer in layers:
            out += [layer.weight.detach().numpy().T.copy(), layer.bias.detach().numpy().copy()]
        return out

    def greedy(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            q = self.model.q_net(torch.as_tensor(np.asarray(obs, np.float32)))
        return q.argmax(dim=-1).numpy()

    def log(self, values: dict[str, float]) -> None:
        """Record ``values`` (TensorBoard tags) with SB3's own (loss, exploration rate) and write them out."""
        for key, value in values.items():
            self.logger.record(key, value)
        self.logger.record("train/n_updates", self.updates)
        self.logger.dump(step=self.steps)

    # ---- checkpoints --------------------------------------------------------------------------------
    def save(self, folder: Path, counters: dict[str, Any]) -> None:
        """Write a checkpoint under ``folder`` (``latest.json`` names the complete one; older ones go)."""
        folder.mkdir(parents=True, exist_ok=True)
        name = f"ckpt-{self.steps:07d}"
        target = folder / name
        shutil.rmtree(target, ignore_errors=True)
        target.mkdir()
        policy = self.model.policy
        torch.save(
            {"policy": policy.state_dict(), "optimizer": policy.optimizer.state_dict()}, target / "weights.pt"
        )
        buffer = self.model.replay_buffer
        assert buffer is not None
        size = buffer.size()
        np.savez(
            target / "replay.npz",
            observations=buffer.observations[:size],
            next_observations=buffer.next_observations[:size],
            actions=buffer.actions[:size],
            rewards=buffer.rewards[:size],
            dones=buffer.dones[:size],
            timeouts=buffer.timeouts[:size],
        )
        state = {
            "steps": self.steps,
            "updates": self.updates,
            "n_calls": self.model._n_calls,
            "buffer_pos": buffer.pos,
            "buffer_full": buffer.full,
            "settings": asdict(self.settings),
            "counters": counters,
        }
        (target / "state.json").write_text(json.dumps(state))
        atomic_write_bytes(folder / "latest.json", json.dumps({"checkpoint": name}).encode())
        for old in folder.glob("ckpt-*"):
            if old.name != name:
                shutil.rmtree(old, ignore_errors=True)

    def load(self, folder: Path) -> dict[str, Any]:
        """Restore the checkpoint ``latest.json`` names; returns the counters saved with it."""
        name = json.loads((folder / "latest.json").read_text())["checkpoint"]
        source = folder / name
        state = json.loads((source / "state.json").read_text())
        tensors = torch.load(source / "weights.pt", weights_only=True)
        policy = self.model.policy
        policy.load_state_dict(tensors["policy"])
        policy.optimizer.load_state_dict(tensors["optimizer"])
        buffer = self.model.replay_buffer
        assert buffer is not None
        with np.load(source / "replay.npz", allow_pickle=False) as replay:
            size = len(replay["actions"])
            for key in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
                getattr(buffer, key)[:size] = replay[key]
        buffer.pos, buffer.full = int(state["buffer_pos"]), bool(state["buffer_full"])
        self.steps = int(state["steps"])
        self.model.num_timesteps = self.steps
        self.model._n_updates = int(state["updates"])
        self.model._n_calls = int(state["n_calls"])
        self.model._current_progress_remaining = 1.0 - min(self.steps / self.settings.steps, 1.0)
        self.model.exploration_rate = self.model.exploration_schedule(self.model._current_progress_remaining)
        return dict(state["counters"])
