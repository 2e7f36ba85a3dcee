"""Actor throughput over the bus: what reaches a subscriber, against the raw in-process loop in the same run,
and two actor processes against one.

One mesh of two actor processes serves every window. Actors step only while someone subscribes to their
stream, so subscribing to one actor's key runs one, subscribing to all runs both, and subscribing to none
leaves the cores to the raw loop. This machine's speed drifts by tens of percent within a minute, so short
windows alternate over several rounds and each ratio is the median of the per-round ratios of neighbouring
windows."""

from __future__ import annotations

import statistics
import threading
import time

import zenoh

from benchmarks.envs import RawLoop
from common.bus import free_tcp_endpoint
from common.records import RolloutChunk
from flo.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig

ROUNDS = 30
WARMUP_S = 0.15  # an idle actor looks for subscribers every 50 ms
WINDOW_S = 0.4
IDLE_S = 0.15  # for the actors to notice nobody listens before the raw loop runs


class StepCounter:
    """A subscriber that decodes every chunk, as a consumer must, and counts its steps."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.steps = 0
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        rows = len(RolloutChunk.decode(sample.payload.to_bytes()))
        with self.lock:
            self.steps += rows

    def rate(self) -> float:
        time.sleep(WARMUP_S)  # the actors see the subscriber and start streaming
        with self.lock:
            start_steps, start = self.steps, time.perf_counter()
        time.sleep(WINDOW_S)
        with self.lock:
            steps, end = self.steps, time.perf_counter()
        self.sub.undeclare()
        if steps == start_steps:
            raise RuntimeError("no rollouts arrived")
        return (steps - start_steps) / (end - start)


def _wait_streaming(session: zenoh.Session, keys: list[str], timeout_s: float = 120.0) -> None:
    """Until every actor has streamed (processes take seconds to import and build their environments)."""
    counters = [StepCounter(session, key) for key in keys]
    deadline = time.monotonic() + timeout_s
    try:
        while not all(c.steps for c in counters):
            if time.monotonic() > deadline:
                raise RuntimeError(f"not every actor streamed within {timeout_s:.0f} s")
            time.sleep(0.1)
    finally:
        for c in counters:
            c.sub.undeclare()


def measure(domain: str) -> tuple[list[float], list[float], list[float]]:
    """Steps/s per round of the raw loop, one actor over the bus, and two actors over the bus."""
    specs = [
        ServiceSpec("actors", ActorConfig(domain=domain, seed=i), instance=f"bench{i}") for i in range(2)
    ]
    raw, one, two = [], [], []
    loop = RawLoop(domain)
    try:
        with (
            Mesh(specs, listen=(free_tcp_endpoint(),), procs=True) as mesh,
            zenoh.open(mesh.client_bus.to_zenoh()) as s,
        ):
            keys = mesh.client_bus.keys
            _wait_streaming(s, [keys.rollouts(f"bench{i}") for i in range(len(specs))])
            for _ in range(ROUNDS):
                time.sleep(IDLE_S)
                raw.append(loop.rate(WINDOW_S))
                one.append(StepCounter(s, keys.rollouts("bench0")).rate())
                two.append(StepCounter(s, keys.rollouts()).rate())
    finally:
        loop.close()
    return raw, one, two


def _ratios(num: list[float], den: list[float]) -> str:
    ratios = sorted(n / d for n, d in zip(num, den, strict=True))
    return f"{statistics.median(ratios):.2f} [{ratios[0]:.2f}-{ratios[-1]:.2f}]"


def run() -> None:
    for domain in ("nav", "rope"):
        raw, one, two = measure(domain)
        print(
            f"{domain:5s} raw in-process {statistics.median(raw):7.1f} steps/s | over the bus, 1 actor process "
            f"{statistics.median(one):7.1f} (ratio {_ratios(one, raw)}, goal >= 0.90) | 2 actor processes "
            f"{statistics.median(two):7.1f} (ratio {_ratios(two, one)}, goal >= 1.8)   "
            f"[medians of {ROUNDS} interleaved rounds, range in brackets]"
        )


if __name__ == "__main__":
    run()
