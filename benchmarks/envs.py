"""Raw environment steps/s with a rendered frame each, one process, against the issue's goals."""

from __future__ import annotations

import time

import gymnasium

import services.actors.envs  # noqa: F401  (registers flo/*)
from common.domains import DOMAINS, IMAGE_SHAPE

GOALS = {"nav": 800.0, "arrange": 300.0, "rope": 50.0}
SECONDS = 3.0


class RawLoop:
    """One environment stepped with random actions, a frame each step; kept open across timing windows."""

    def __init__(self, domain: str) -> None:
        self.env = gymnasium.make(DOMAINS[domain].env_id).unwrapped
        self.env.reset(seed=0)
        self.env.action_space.seed(0)

    def rate(self, seconds: float) -> float:
        env, steps, start = self.env, 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            obs, _r, term, trunc, info = env.step(env.action_space.sample())
            image = info["image"] if "image" in info else obs  # rope and arrangement observe the frame
            assert image.shape == IMAGE_SHAPE
            steps += 1
            if term or trunc:
                env.reset()
        return steps / (time.perf_counter() - start)

    def close(self) -> None:
        self.env.close()


def raw_steps_per_second(domain: str, seconds: float = SECONDS) -> float:
    loop = RawLoop(domain)
    try:
        return loop.rate(seconds)
    finally:
        loop.close()


def run() -> None:
    for domain, goal in GOALS.items():
        rate = raw_steps_per_second(domain)
        print(
            f"{domain:8s} raw env steps/s with a frame: {rate:8.1f}   goal {goal:.0f}   ratio {rate / goal:.2f}"
        )


if __name__ == "__main__":
    run()
