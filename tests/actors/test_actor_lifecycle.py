"""An actor's life around the learner: it starts with the policy already published, and a stop during the
longest evaluation it accepts ends it in time, answering the evaluation."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
import zenoh

from common.bus import BusConfig
from common.client import AliveWatcher, ServiceError, request
from common.entry import run_service
from common.keys import RELIABLE
from common.messages import MAX_EVAL_ROLLOUTS, MAX_EVAL_STEPS
from common.records import PolicyUpdate
from common.runtime import UNAVAILABLE, Service
from services.actors.service import ActorConfig, ActorService


class PolicySource(Service[None]):
    """Publishes nav policy versions the way the learner does: with a publication cache for late joiners."""

    name = "learner"

    def setup(self) -> None:
        self.policy = self.latest_publisher(self.keys.policy(), RELIABLE)
        self.queryable(self.keys.endpoint("learner", "publish"), self.publish)

    def publish(self, request: dict[str, Any]) -> dict[str, Any]:
        weights = [np.zeros((4, 4), np.float32), np.array([0, 5, 0, 0], np.float32)]
        update = PolicyUpdate(
            version=request["version"],
            domain="nav",
            kind="mlp",
            weights=weights,
            source=request.get("source", "a"),
        )
        self.policy.put(update.encode())
        return {}


def _policy_version(session: zenoh.Session, bus: BusConfig) -> int:
    return int(request(session, bus.keys.info("actors", "late"))["config"]["policy_version"])


def test_an_actor_that_starts_after_the_policy_was_published_acts_with_it(
    bus: BusConfig, session: zenoh.Session
) -> None:
    stop = threading.Event()
    threads = [threading.Thread(target=run_service, args=(PolicySource, bus, None, stop, "l1"))]
    threads[0].start()
    watcher = AliveWatcher(session, bus.keys)
    try:
        assert watcher.wait_for(["learner"], timeout=10)
        for version in (2, 7):
            request(session, bus.keys.endpoint("learner", "publish"), {"version": version})
        config = ActorConfig(domain="nav", stream=False)
        threads.append(threading.Thread(target=run_service, args=(ActorService, bus, config, stop, "late")))
        threads[1].start()
        assert watcher.wait_for(["actors"], timeout=30)
        deadline = time.monotonic() + 10
        while _policy_version(session, bus) != 7:  # nothing was published since the actor started
            assert time.monotonic() < deadline, "the late actor never got the current policy"
            time.sleep(0.05)
        request(session, bus.keys.endpoint("learner", "publish"), {"version": 8})
        deadline = time.monotonic() + 10
        while _policy_version(session, bus) != 8:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        # A restarted learner (a new source) counts from 1 again: the actor follows it, not the old maximum.
        request(session, bus.keys.endpoint("learner", "publish"), {"version": 1, "source": "b"})
        deadline = time.monotonic() + 10
        while _policy_version(session, bus) != 1:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        watcher.close()
        stop.set()
        for t in threads:
            t.join(10)


def test_sigterm_during_a_maximal_evaluation_stops_the_actor_within_5_s(
    bus: BusConfig, session: zenoh.Session
) -> None:
    env = {**os.environ, "FLO_ZENOH_CONNECT": bus.connect[0], "FLO_INSTANCE": "busy"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.actors", "--domain", "rope", "--no-stream"],
        env=env,
        stderr=subprocess.PIPE,
    )
    watcher = AliveWatcher(session, bus.keys)
    try:
        assert watcher.wait_for(["actors"], timeout=60)
        # 256 rollouts x 64 rope primitives: minutes of work, the most one request may ask for.
        actions = np.zeros((MAX_EVAL_ROLLOUTS, MAX_EVAL_STEPS, 4), np.float32)
        outcome: list[Any] = []

        def evaluate() -> None:
            try:
                outcome.append(
                    request(session, bus.keys.endpoint("actors", "evaluate"), {"actions": actions}, 60)
                )
            except ServiceError as exc:
                outcome.append(exc)

        threading.Thread(target=evaluate, daemon=True).start()
        time.sleep(2.0)  # well into the evaluation
        assert not outcome
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert time.monotonic() - started < 5
        deadline = time.monotonic() + 5
        while not outcome and time.monotonic() < deadline:
            time.sleep(0.05)
        assert outcome and isinstance(outcome[0], ServiceError) and outcome[0].code == UNAVAILABLE, outcome
    finally:
        proc.kill()
        watcher.close()
