"""How often pure exploration reaches each navigation test task's target: the share of 30-step episodes from
the task's start pose, acting at random (epsilon 1), that visit the target in the lower third of the view.

Plain epsilon-greedy (``--mu 0``) draws a new action every step; ez-greedy (``--mu 2``, the DQN jobs'
default) holds each random action for a zeta-distributed number of steps. Measures what a DQN run's early
episodes can find before it has learnt anything.

    python scripts/nav_random_reach.py --data data/nav --episodes 300 --mu 0 2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset
from common.explore import Explorer
from services.actors.envs.navigate import NavigateEnv

EPISODE_STEPS = 30


def reach_rate(env: NavigateEnv, options: dict, explorer: Explorer, episodes: int) -> float:
    hits = 0
    for _ in range(episodes):
        env.reset(options=options)
        explorer.reset()
        for _ in range(EPISODE_STEPS):
            env.step(explorer.choose(1.0, lambda: 0))
            if env.success():
                hits += 1
                break
    return hits / episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/nav")
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--mu", type=float, nargs="+", default=[0.0, 2.0], help="exponents to compare")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    env = NavigateEnv()
    tasks = Dataset.open(args.data).tasks("test")
    print("task  " + "  ".join(f"mu={mu:g}" for mu in args.mu))
    for index, task in enumerate(tasks):
        options = {"init": task.init, "goal": task.goal}
        rates = []
        for mu in args.mu:
            explorer = Explorer(4, np.random.default_rng(args.seed), mu=mu)
            rates.append(reach_rate(env, options, explorer, args.episodes))
        print(f"{index:4d}  " + "  ".join(f"{r:6.3f}" for r in rates), flush=True)
    env.close()


if __name__ == "__main__":
    main()
