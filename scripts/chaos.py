"""Chaos: SIGKILL a random service process every few seconds while a navigation DQN job runs.

    python scripts/chaos.py [--every 3] [--steps 30000] [--kills 50]

Starts a supervised mesh of processes (``flo up --procs``'s launcher: classifier, 2 nav actors, learner,
each started again after it exits), adapts a FLO goal from a nav task's 5 images, starts a DQN job with it,
and kills one service at random every ``--every`` seconds until ``--kills`` kills (then lets the job finish).
Prints the kills survived, restarts, the job's gaps, retries, resumptions and result, and whether the goal
is still held by the classifier at the end. Exits 1 if the job did not finish or the goal was lost.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.bus import free_tcp_endpoint, open_session
from common.client import AliveWatcher, ServiceError, request
from common.dataset import Dataset
from flo.launcher import Mesh, ServiceSpec
from services.actors.datagen.runner import generate
from services.actors.service import ActorConfig
from services.classifier.service import ClassifierConfig
from services.learner.service import LearnerConfig

COUNTS = {"train_tasks": 1, "val_tasks": 1, "test_tasks": 1, "positives": 10, "negatives": 5}
COUNTS |= {"pool_negatives": 5, "eval_pool_negatives": 5}


def _ask(session: zenoh.Session, key: str, fields: dict[str, Any], patience_s: float = 120) -> dict[str, Any]:
    """A request that waits out a restarting service."""
    deadline = time.monotonic() + patience_s
    while True:
        try:
            return request(session, key, fields, timeout=10)
        except ServiceError as exc:
            if exc.code != "unavailable" or time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--every", type=float, default=3.0, help="seconds between kills")
    parser.add_argument("--kills", type=int, default=50, help="kills before the mesh is left alone")
    parser.add_argument("--steps", type=int, default=30_000, help="the DQN job's env steps")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    os.environ.setdefault("MUJOCO_GL", "egl")
    with tempfile.TemporaryDirectory(prefix="flo-chaos-") as scratch:
        root = Path(scratch)
        ds = Dataset.open(generate("nav", root / "nav", counts=COUNTS, seed=91, workers=1, progress=False))
        task = ds.tasks("test")[0]
        specs = [
            ServiceSpec("classifier", ClassifierConfig(goals_dir=str(root / "goals"))),
            ServiceSpec("actors", ActorConfig(domain="nav")),
            ServiceSpec("actors", ActorConfig(domain="nav")),
            ServiceSpec("learner", LearnerConfig(runs_dir=str(root / "jobs"))),
        ]
        endpoint = free_tcp_endpoint()
        with (
            Mesh(specs, listen=(endpoint,), procs=True, restart=True) as mesh,
            open_session(mesh.client_bus) as s,
        ):
            keys = mesh.client_bus.keys
            watcher = AliveWatcher(s, keys)
            assert watcher.wait_for(["classifier", "actors", "actors", "learner"], timeout=120)
            watcher.close()
            time.sleep(1.0)
            images = np.ascontiguousarray(ds.images[task.positives[:5]])
            goal = _ask(s, keys.endpoint("classifier", "adapt"), {"domain": "nav", "images": images})
            job = {
                "domain": "nav",
                "algorithm": "dqn",
                "reward": {"method": "flo", "goal_id": goal["goal_id"]},
                "task": {"init": task.init, "goal": task.goal},
                "budget": {"steps": args.steps, "checkpoint_every": 1000},
            }
            job_id = _ask(s, keys.endpoint("learner", "jobs"), job)["job_id"]
            started = time.monotonic()
            kills: dict[str, int] = {}
            next_kill = time.monotonic() + args.every
            status: dict[str, Any] = {"state": "running"}
            while status["state"] == "running":
                for line in mesh.supervise():
                    print(f"  {line}", flush=True)
                now = time.monotonic()
                alive = [p for p in mesh.status() if p["alive"]]
                if sum(kills.values()) < args.kills and now >= next_kill and alive:
                    victim = rng.choice(alive)
                    os.kill(victim["pid"], signal.SIGKILL)
                    kills[victim["name"]] = kills.get(victim["name"], 0) + 1
                    next_kill = now + args.every
                try:
                    status = request(s, keys.endpoint("learner", "status"), {"job_id": job_id}, timeout=2)
                except ServiceError:
                    pass  # the learner is down or busy: the next round asks again
                if time.monotonic() - started > 3600:
                    print("chaos: the job did not finish within an hour", file=sys.stderr)
                    return 1
                time.sleep(0.2)
            goals = _ask(s, keys.endpoint("classifier", "goals"), {})["goals"]
            kept = any(g["goal_id"] == goal["goal_id"] for g in goals)
            progress = status["progress"]
            restarts = sum(p["restarts"] for p in mesh.status())
    print(
        f"chaos: {sum(kills.values())} kills survived ({kills}), {restarts} restarts, "
        f"job {status['state']} in {time.monotonic() - started:.0f} s; resumed {progress['resumed']} times, "
        f"gaps {progress['gaps']}, retries {progress['retries']}, stalls {progress['stalls']}, "
        f"dropped for lag {progress['dropped_stale']}, env steps {progress['env_steps']}; goal kept: {kept}"
    )
    if status["state"] == "done":
        print(f"chaos: greedy success {status['result']['success']}")
    return 0 if status["state"] == "done" and kept else 1


if __name__ == "__main__":
    sys.exit(main())
