"""A rope CEM job across hosts against the same job on one host, in the same run.

Across: the three network namespaces of ``tests/common/test_multihost.py`` (router; classifier; actors,
learner and the client), services started with ``--connect`` as on separate machines. Loopback: the same
services as processes on 127.0.0.1. The job (pixel reward, so every iteration's scores cross to the
classifier's host) runs ``RUNS`` times on each; printed: median seconds and their ratio (goal: across <= 1.2x
loopback). Needs root and ``ip``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from common.bus import free_tcp_endpoint
from flo.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig
from services.classifier.service import ClassifierConfig
from services.learner.service import LearnerConfig
from tests.common.test_multihost import ROOT, Hosts, _usable

RUNS = 5
CLIENT = """
import json, time, numpy as np
from common.bus import BusConfig, open_session
from common.client import AliveWatcher, request
from tests.learner.test_cem import _task
bus = BusConfig(mode="client", connect=("{endpoint}",))
with open_session(bus) as s:
    w = AliveWatcher(s, bus.keys)
    assert w.wait_for(["classifier", "actors", "actors", "learner"], timeout=90), sorted(w.alive)
    w.close()
    time.sleep(1.0)
    scene, image = _task()
    job = {{"domain": "rope", "reward": {{"method": "pixel", "images": np.repeat(image[None], 5, 0)}},
           "task": scene, "budget": {{"iterations": 5, "population": 64, "elites": 8, "horizon": 3}}}}
    seconds = []
    for _ in range({runs}):
        started = time.monotonic()
        job_id = request(s, bus.keys.endpoint("learner", "jobs"), job)["job_id"]
        while request(s, bus.keys.endpoint("learner", "status"), {{"job_id": job_id}})["state"] == "running":
            time.sleep(0.05)
        seconds.append(time.monotonic() - started)
    print(json.dumps(seconds))
"""


def _loopback(scratch: Path) -> list[float]:
    endpoint = free_tcp_endpoint()
    specs = [
        ServiceSpec(
            "classifier", ClassifierConfig(checkpoint_dir=str(scratch / "none"), goals_dir=str(scratch / "g"))
        ),
        ServiceSpec("actors", ActorConfig(domain="rope", stream=False)),
        ServiceSpec("actors", ActorConfig(domain="rope", stream=False)),
        ServiceSpec("learner", LearnerConfig(runs_dir=str(scratch / "jobs"))),
    ]
    with Mesh(specs, listen=(endpoint,), procs=True):
        return _client([], endpoint)


def _client(prefix: list[str], endpoint: str) -> list[float]:
    """Run the client (after ``prefix``, e.g. ``ip netns exec NS``); its job times."""
    done = subprocess.run(
        [*prefix, sys.executable, "-c", CLIENT.format(endpoint=endpoint, runs=RUNS)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def _across(scratch: Path) -> list[float]:
    scratch.mkdir(parents=True, exist_ok=True)
    h = Hosts()
    try:
        h.up()
        h.start_mesh(scratch, actors=(("--no-stream",), ("--no-stream",)))
        return _client(["ip", "netns", "exec", h.ns["workers"]], h.router_endpoint("workers"))
    finally:
        h.down()


def run() -> None:
    reason = _usable()
    if reason:
        print(f"skipped: {reason}")
        return
    import numpy as np

    with tempfile.TemporaryDirectory(prefix="flo-bench-hosts-") as scratch:
        loop = _loopback(Path(scratch) / "loop")
        across = _across(Path(scratch) / "across")
    print(f"rope CEM job (5 x 64 rollouts, pixel reward), loopback: median {np.median(loop):.2f} s of {loop}")
    print(f"across 3 namespaces: median {np.median(across):.2f} s of {[round(x, 2) for x in across]}")
    print(f"across / loopback: {np.median(across) / np.median(loop):.2f}x   goal <= 1.2x")
