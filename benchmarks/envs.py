"""Raw environment steps/s with a rendered frame each, one process, against the issue's goals."""

from __future__ import annotations

import time

import gymnasium
import numpy as np

from services.actors.envs import DOMAINS

GOALS = {"nav": 800.0, "arrange": 300.0, "rope": 50.0}
SECONDS = 3.0


def raw_steps_per_second(domain: str, seconds: float = SECONDS) -> float:
    env = gymnasium.make(DOMAINS[domain]).unwrapped
    env.reset(seed=0)
    env.action_space.seed(0)
    steps = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        obs, _r, term, trunc, info = env.step(env.action_space.sample())
        image = info["image"] if "image" in info else obs  # rope and arrangement observe the frame
        assert np.asarray(image).shape == (64, 64, 3)
        steps += 1
        if term or trunc:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def run() -> None:
    for domain, goal in GOALS.items():
        rate = raw_steps_per_second(domain)
        print(
            f"{domain:8s} raw env steps/s with a frame: {rate:8.1f}   goal {goal:.0f}   ratio {rate / goal:.2f}"
        )


if __name__ == "__main__":
    run()
