"""Actor throughput over the bus: what reaches a subscriber, against the raw in-process loop in the same run,
and two actor processes against one."""

from __future__ import annotations

import time

import zenoh

from benchmarks.envs import raw_steps_per_second
from common.bus import free_tcp_endpoint
from common.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig

WARMUP_S = 3.0
SECONDS = 5.0


def bus_steps_per_second(domain: str, actors: int, procs: bool) -> float:
    """Steps/s summed over ``actors`` actor instances, counted at one subscriber of every rollout stream."""
    specs = [
        ServiceSpec("actors", ActorConfig(domain=domain, seed=i), instance=f"bench{i}") for i in range(actors)
    ]
    with (
        Mesh(specs, listen=(free_tcp_endpoint(),), procs=procs) as mesh,
        zenoh.open(mesh.client_bus.to_zenoh()) as s,
    ):
        sub = s.declare_subscriber(mesh.client_bus.keys.rollouts(), zenoh.handlers.FifoChannel(256))
        count, start = 0, None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.0005)
                continue
            now = time.perf_counter()
            if start is None:
                start = now + WARMUP_S  # every actor is up and streaming by then
            elif now >= start:
                count += 1
                if now - start >= SECONDS:
                    break
        sub.undeclare()
        assert start is not None, "no rollouts arrived"
        return count / (time.perf_counter() - start)


def run() -> None:
    for domain in ("nav", "rope"):
        raw = raw_steps_per_second(domain)
        one = bus_steps_per_second(domain, actors=1, procs=True)
        two = bus_steps_per_second(domain, actors=2, procs=True)
        print(
            f"{domain:5s} raw in-process {raw:7.1f} steps/s | over the bus, 1 actor process {one:7.1f} "
            f"(ratio {one / raw:.2f}, goal >= 0.90) | 2 actor processes {two:7.1f} (ratio {two / one:.2f}, goal >= 1.8)"
        )


if __name__ == "__main__":
    run()
