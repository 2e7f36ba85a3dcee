"""Rope CEM over the bus: one job (the learner's default budget, 5 iterations x 128 candidates x 3
primitives, oracle reward) with 1 rope actor, then with 2, on one mesh of processes. Goals: 2 actors at least
1.7x as fast as 1, and the job within 15 s."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import zenoh

from common.bus import free_tcp_endpoint
from common.client import AliveWatcher, request
from common.domains.rope import straight_rope
from common.keys import Keys
from flo.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig
from services.learner.service import LearnerConfig

ROUNDS = 2  # per actor count, alternating


def _task() -> dict[str, Any]:
    init = {"pearls": straight_rope(np.array([0.0, 0.05]), 0.3).tolist(), "colour": 1}
    goal = {"pearls": straight_rope(np.zeros(2), 1.2).tolist()}
    return {"init": init, "goal": goal}


def _job_seconds(session: zenoh.Session, keys: Keys, seed: int) -> float:
    job = {"domain": "rope", "reward": {"method": "oracle"}, "task": _task(), "seed": seed}
    started = time.perf_counter()
    job_id = request(session, keys.endpoint("learner", "jobs"), job)["job_id"]
    while (status := request(session, keys.endpoint("learner", "status"), {"job_id": job_id}))[
        "state"
    ] == "running":
        time.sleep(0.05)
    assert status["state"] == "done", status
    return time.perf_counter() - started


def run() -> None:
    endpoint = free_tcp_endpoint()
    actors = [
        ServiceSpec("actors", ActorConfig(domain="rope", stream=False), instance=f"bench-{i}") for i in (1, 2)
    ]
    times: dict[int, list[float]] = {1: [], 2: []}
    with Mesh(
        [ServiceSpec("learner", LearnerConfig(runs_dir="/tmp/flo-bench-learner"))], listen=(endpoint,)
    ) as mesh:
        with zenoh.open(mesh.client_bus.to_zenoh()) as session:
            keys = mesh.client_bus.keys
            watcher = AliveWatcher(session, keys)
            # One actor process, then a second joining the same mesh; the learner splits over what is alive.
            with Mesh([actors[0]], connect=(endpoint,), procs=True):
                assert watcher.wait_for(["actors", "learner"], timeout=120)
                time.sleep(1.0)  # the learner has the actor's info
                for r in range(ROUNDS):
                    times[1].append(_job_seconds(session, keys, r))
                with Mesh([actors[1]], connect=(endpoint,), procs=True):
                    assert watcher.wait_for(["actors", "actors"], timeout=120)
                    time.sleep(1.0)
                    for r in range(ROUNDS):
                        times[2].append(_job_seconds(session, keys, r))
            watcher.close()
    one, two = float(np.median(times[1])), float(np.median(times[2]))
    print(f"rope CEM job (5 x 128 x 3, oracle): 1 actor {one:.1f} s, 2 actors {two:.1f} s")
    print(f"speed-up with 2 actors {one / two:.2f}x   goal >= 1.7x; 2-actor job {two:.1f} s   goal <= 15 s")
