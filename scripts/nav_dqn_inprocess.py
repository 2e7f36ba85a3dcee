"""Navigation DQN in one process (SB3's own ``learn()``), no bus: the reference the bus job is compared with.

For each task of ``--data``'s ``--split`` (default test): a DQN run with the job's settings (``DqnSettings``: n-step returns, and the
actors' ez-greedy exploration in place of SB3's epsilon-greedy), every episode from the task's start pose, rewarded by the true success (the oracle), then the greedy episode that ``flo eval nav``
judges, and ``--episodes`` episodes at the final exploration rate. Prints one line per task and the totals,
and writes them as JSON to ``--out``.

    python scripts/nav_dqn_inprocess.py --data data/nav --out runs/nav-inprocess.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import services.actors.envs  # noqa: F401  (registers the envs)
from common.dataset import Dataset
from common.explore import Explorer
from services.learner.dqn import DqnSettings, sb3_kwargs
from services.learner.reward import FixedScene

EPISODE_STEPS = 30


def _episode(
    env: Any, model: Any, options: dict[str, Any], epsilon: float, rng: np.random.Generator
) -> tuple[bool, list[int], int | None]:
    """Success, the actions taken, and the step from which a greedy episode repeats a pose (None: never)."""
    obs, info = env.reset(options=options)
    visited = bool(info["success"])
    actions: list[int] = []
    seen = {tuple(np.round(obs, 4))}
    stuck_at = None
    for step in range(EPISODE_STEPS):
        if rng.random() < epsilon:
            action = int(rng.integers(env.action_space.n))
        else:
            action = int(model.predict(obs, deterministic=True)[0])
        obs, _r, _term, trunc, info = env.step(action)
        actions.append(action)
        visited |= bool(info["success"])
        pose = tuple(np.round(obs, 4))
        if pose in seen and stuck_at is None and epsilon == 0:
            stuck_at = step  # a deterministic policy in a deterministic env loops from here on
        seen.add(pose)
        if trunc:
            break
    return visited, actions, stuck_at


def _dqn(env: Any, settings: DqnSettings, args: argparse.Namespace) -> Any:
    """SB3's DQN with the actors' exploration: ez-greedy instead of its own epsilon-greedy."""
    from stable_baselines3 import DQN

    class ExtendedDQN(DQN):
        explorer = Explorer(env.action_space.n, np.random.default_rng(args.seed), mu=settings.explore_mu)

        def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1) -> Any:
            epsilon = 1.0 if self.num_timesteps < learning_starts else self.exploration_rate
            obs = self._last_obs
            assert obs is not None
            action = self.explorer.choose(
                epsilon, lambda: int(self.policy.predict(obs, deterministic=True)[0][0])
            )
            return np.array([action]), np.array([action])

    return ExtendedDQN(
        "MlpPolicy", _ResetHook(env, ExtendedDQN.explorer), **sb3_kwargs(settings, seed=args.seed)
    )


class _ResetHook(gymnasium.Wrapper[Any, Any, Any, Any]):
    """Drops the explorer's held action when an episode starts, as an actor does."""

    def __init__(self, env: Any, explorer: Explorer) -> None:
        super().__init__(env)
        self.explorer = explorer

    def reset(self, **kwargs: Any) -> Any:
        self.explorer.reset()
        return self.env.reset(**kwargs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/nav")
    parser.add_argument("--steps", type=int, default=DqnSettings.steps)
    parser.add_argument("--learning-rate", type=float, default=DqnSettings.learning_rate)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gamma", type=float, default=DqnSettings.gamma)
    parser.add_argument("--n-steps", type=int, default=DqnSettings.n_steps, help="n-step returns")
    parser.add_argument("--exploration-fraction", type=float, default=DqnSettings.exploration_fraction)
    parser.add_argument(
        "--explore-mu",
        type=float,
        default=DqnSettings.explore_mu,
        help="ez-greedy's exponent (0: epsilon-greedy)",
    )
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--tasks", type=int, nargs="*", help="task indices in --split (default: all)")
    parser.add_argument("--episodes", type=int, default=20, help="episodes at the final exploration rate")
    parser.add_argument("--out", type=Path, default=Path("runs/nav-inprocess.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    settings = DqnSettings(
        steps=args.steps,
        learning_rate=args.learning_rate,
        n_steps=args.n_steps,
        explore_mu=args.explore_mu,
        gamma=args.gamma,
        exploration_fraction=args.exploration_fraction,
    )
    tasks = Dataset.open(args.data).tasks(args.split)
    picks = args.tasks if args.tasks else range(len(tasks))
    results: dict[str, Any] = {"settings": vars(args) | {"out": str(args.out)}, "tasks": {}}
    for index in picks:
        task = tasks[index]
        options = {"init": task.init, "goal": task.goal}
        # The oracle reward needs no frame: render nothing.
        env = FixedScene(gymnasium.make("flo/Navigate-v0", render_mode=None), options)
        model = _dqn(env, settings, args)
        started = time.perf_counter()
        model.learn(settings.steps)
        seconds = time.perf_counter() - started
        rng = np.random.default_rng(args.seed)
        greedy, actions, stuck_at = _episode(env.unwrapped, model, options, 0.0, rng)
        noisy = [
            _episode(env.unwrapped, model, options, settings.final_epsilon, rng)[0]
            for _ in range(args.episodes)
        ]
        row = {
            "greedy": greedy,
            "final_epsilon_success": float(np.mean(noisy)),
            "greedy_actions": "".join("FLRN"[a] for a in actions),
            "greedy_loops_from": stuck_at,
            "seconds": round(seconds, 1),
        }
        results["tasks"][task.task_id] = row
        print(task.task_id, row, flush=True)
        env.close()
    rows = results["tasks"].values()
    results["greedy_success"] = float(np.mean([r["greedy"] for r in rows]))
    results["final_epsilon_success"] = float(np.mean([r["final_epsilon_success"] for r in rows]))
    looping = sum(r["greedy_loops_from"] is not None and not r["greedy"] for r in rows)
    print(
        f"greedy success {results['greedy_success']:.1%} over {len(rows)} tasks; "
        f"at final epsilon {results['final_epsilon_success']:.1%}; failed greedy episodes that loop: {looping}"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
