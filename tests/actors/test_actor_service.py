"""The actor service on a real bus: whole rollouts, policy versions, evaluation, a killed actor replaced."""

from __future__ import annotations

import contextlib
import itertools
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from common.bus import BusConfig
from common.client import AliveWatcher, ServiceError, request
from common.keys import RELIABLE
from common.records import PolicyUpdate, RolloutChunk, RolloutStep
from common.runtime import BAD_REQUEST
from flo.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig, ActorService


@pytest.fixture
def nav_actor(router) -> Iterator[tuple[BusConfig, zenoh.Session]]:
    # chunks of 8 split every 31-step episode, so the stream shows chunking within and across episodes
    config = ActorConfig(domain="nav", seed=1, chunk_steps=8, chunk_ms=1e9)  # sizes, not timing, split chunks
    spec = ServiceSpec("actors", config, instance="a1")
    with Mesh([spec], connect=router.listen) as mesh, zenoh.open(mesh.client_bus.to_zenoh()) as s:
        watcher = AliveWatcher(s, mesh.client_bus.keys)
        assert watcher.wait_for(["actors"], timeout=30)
        watcher.close()
        yield mesh.client_bus, s


def receive_chunks(sub: zenoh.Subscriber, steps: int, timeout: float = 30) -> list[RolloutChunk]:
    chunks: list[RolloutChunk] = []
    deadline = time.monotonic() + timeout
    while sum(map(len, chunks)) < steps and time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.001)
            continue
        chunks.append(RolloutChunk.decode(sample.payload.to_bytes()))
    return chunks


def receive(sub: zenoh.Subscriber, steps: int, timeout: float = 30) -> list[RolloutStep]:
    return [st for chunk in receive_chunks(sub, steps, timeout) for st in chunk.steps()]


def test_rollouts_arrive_whole_with_no_gap(nav_actor) -> None:
    bus, s = nav_actor
    sub = s.declare_subscriber(bus.keys.rollouts("a1"), zenoh.handlers.FifoChannel(8))
    chunks = receive_chunks(sub, 100)
    sub.undeclare()
    seqs = [c.seq for c in chunks]
    assert seqs == list(range(seqs[0], seqs[0] + len(chunks))), "gap in the rollout stream"
    assert all(1 <= len(c) <= 8 for c in chunks) and any(len(c) == 8 for c in chunks)
    steps = [st for c in chunks for st in c.steps()]
    assert len(steps) >= 100
    # consecutive chunks continue one another: steps count up within an episode, episodes follow on
    for prev, cur in itertools.pairwise(steps):
        if cur.step == 0:
            assert cur.episode == prev.episode + 1 and (prev.terminated or prev.truncated)
        else:
            assert (cur.episode, cur.step) == (prev.episode, prev.step + 1)
    first_reset = next(i for i, st in enumerate(steps) if st.step == 0)
    episode = steps[first_reset : first_reset + 31]
    assert [st.step for st in episode] == list(range(31))
    assert episode[-1].truncated and not any(st.truncated for st in episode[:-1])
    assert {st.episode for st in episode} == {episode[0].episode}
    for st in steps:
        assert st.image.shape == (64, 64, 3) and st.image.dtype == np.uint8
        assert st.obs.shape == (4,) and st.state.ndim == 1 and st.policy_version == 0


@contextlib.contextmanager
def actor_in_hand(
    router, session: zenoh.Session, instance: str, config: ActorConfig
) -> Iterator[tuple[ActorService, zenoh.Subscriber]]:
    """An actor service driven step by step by the test (setup, poll, finish) on a real session, and a
    subscriber of its rollouts."""
    bus = router.client_config()
    sub = session.declare_subscriber(bus.keys.rollouts(instance), zenoh.handlers.FifoChannel(8))
    with zenoh.open(bus.to_zenoh()) as actor_session:
        actor = ActorService(actor_session, config, threading.Event(), bus=bus, instance=instance)
        actor.setup()
        try:
            deadline = time.monotonic() + 10
            while not actor.poll():  # streams once it sees the subscriber
                assert time.monotonic() < deadline, "the actor never saw the subscriber"
                time.sleep(0.01)
            yield actor, sub
        finally:
            actor.teardown()
            sub.undeclare()


def test_steps_buffered_at_stop_are_published(router, session: zenoh.Session) -> None:
    config = ActorConfig(domain="nav", chunk_steps=1000, chunk_ms=1e9)  # only an episode end or stop sends
    with actor_in_hand(router, session, "last", config) as (actor, sub):
        for _ in range(4):
            assert actor.poll()
        time.sleep(0.3)
        assert sub.try_recv() is None  # 5 of 31 steps: nothing sent yet
        actor.finish()
        chunks = receive_chunks(sub, 5, timeout=10)
    assert [len(c) for c in chunks] == [5] and chunks[0].step.tolist() == [0, 1, 2, 3, 4]


def test_a_chunk_goes_out_once_its_first_step_is_chunk_ms_old(router, session: zenoh.Session) -> None:
    config = ActorConfig(domain="nav", chunk_steps=1000, chunk_ms=200)
    with actor_in_hand(router, session, "timed", config) as (actor, sub):
        assert actor.poll()  # reset + one step, well within 200 ms
        time.sleep(0.1)
        assert sub.try_recv() is None
        time.sleep(0.2)  # now the first step is over 200 ms old: the next poll sends before it steps
        assert actor.poll()
        chunks = receive_chunks(sub, 2, timeout=10)
    assert [len(c) for c in chunks] == [2] and chunks[0].step.tolist() == [0, 1]


def test_rollouts_are_reproducible_across_episodes_under_a_seed(router, session: zenoh.Session) -> None:
    def states(seed: int) -> tuple[np.ndarray, np.ndarray]:
        config = ActorConfig(domain="nav", seed=seed, chunk_steps=1000, chunk_ms=1e9)
        with actor_in_hand(router, session, "repro", config) as (actor, sub):
            for _ in range(70):  # the first poll stepped already; 71 steps span three episodes
                assert actor.poll()
            actor.finish()
            chunks = receive_chunks(sub, 71, timeout=10)
        steps = [st for c in chunks for st in c.steps()]
        assert len(steps) == 71 and sum(st.step == 0 for st in steps) == 3
        episodes = np.array([st.episode for st in steps])
        first, second = (np.stack([st.state for st in steps if st.episode == e]) for e in episodes[[0, 31]])
        assert not np.array_equal(first, second)  # the generator carried on: a new layout, not a replay
        return np.stack([st.state for st in steps]), np.stack([st.image for st in steps])

    (s1, i1), (s2, i2), (s3, _) = states(4), states(4), states(5)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(i1, i2)
    assert s1.shape == s3.shape and not np.array_equal(s1, s3)


def test_an_instance_draws_the_same_numbers_in_every_process() -> None:
    # str hashes are salted per process (PYTHONHASHSEED): seeding from hash() would differ between runs
    code = "from services.actors.service import instance_rng; print(instance_rng(3, 'a1').integers(1 << 31))"
    draws = {
        subprocess.run(
            [sys.executable, "-c", code],
            env={**os.environ, "PYTHONHASHSEED": str(salt)},
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        for salt in (1, 2)
    }
    assert len(draws) == 1


def test_actor_acts_with_the_published_policy_version(nav_actor) -> None:
    bus, s = nav_actor
    sub = s.declare_subscriber(bus.keys.rollouts("a1"), zenoh.handlers.FifoChannel(8))
    # An MLP whose output always prefers "turn left" (action 1): the policy is observable in the actions.
    weights = [np.zeros((4, 4), np.float32), np.array([0, 5, 0, 0], np.float32)]
    pub = s.declare_publisher(
        bus.keys.policy(), congestion_control=RELIABLE.congestion, priority=RELIABLE.priority
    )
    pub.put(PolicyUpdate(version=3, domain="nav", kind="mlp", weights=weights).encode())
    deadline = time.monotonic() + 20
    acted: list[RolloutStep] = []
    while time.monotonic() < deadline and len(acted) < 10:
        acted += [st for st in receive(sub, 1, timeout=1) if st.policy_version == 3 and st.step > 0]
    sub.undeclare()
    pub.undeclare()
    assert len(acted) >= 10
    assert all(int(st.action) == 1 for st in acted)


def test_evaluate_action_sequences_and_bad_requests(nav_actor) -> None:
    bus, s = nav_actor
    key = bus.keys.endpoint("actors", "evaluate")
    actions = np.array([[0, 0, 0], [1, 1, 1]], dtype=np.int64)
    reply = request(s, key, {"domain": "nav", "actions": actions, "seed": 3})
    assert reply["images"].shape == (2, 4, 64, 64, 3)
    assert reply["states"].shape[:2] == (2, 4)
    # Same start, different actions: the first frames agree, the last ones differ.
    np.testing.assert_array_equal(reply["images"][0, 0], reply["images"][1, 0])
    assert not np.array_equal(reply["images"][0, -1], reply["images"][1, -1])
    for bad in (
        {"domain": "rope", "actions": actions},
        {"domain": "nav", "actions": "forward"},
        {"domain": "nav", "actions": np.zeros((2, 3, 5))},
        {"domain": "nav", "actions": np.full((1, 2), 9, np.int64)},
        {"domain": "nav", "actions": np.zeros((1, 1000), np.int64)},
    ):
        with pytest.raises(ServiceError) as err:
            request(s, key, bad)
        assert err.value.code == BAD_REQUEST
    assert request(s, key, {"actions": actions[:1]})["states"].shape[:2] == (1, 4)


def test_frames_from_replays_a_prefix_unrendered_and_returns_the_same_later_frames(router) -> None:
    spec = ServiceSpec("actors", ActorConfig(domain="arrange", stream=False), instance="a1")
    with Mesh([spec], connect=router.listen) as mesh, zenoh.open(mesh.client_bus.to_zenoh()) as s:
        watcher = AliveWatcher(s, mesh.client_bus.keys)
        assert watcher.wait_for(["actors"], timeout=30)
        watcher.close()
        key = mesh.client_bus.keys.endpoint("actors", "evaluate")
        pushes = np.random.default_rng(0).uniform(-1, 1, (2, 4, 4)).astype(np.float32)
        full = request(s, key, {"actions": pushes, "seed": 2})
        tail = request(s, key, {"actions": pushes, "seed": 2, "frames_from": 3})
        assert tail["images"].shape == (2, 2, 64, 64, 3)  # steps 3 and 4 of 0..4
        np.testing.assert_array_equal(tail["images"], full["images"][:, 3:])
        np.testing.assert_array_equal(tail["states"], full["states"])
        again = request(s, key, {"actions": pushes, "seed": 2})  # rendering is back on for the next request
        np.testing.assert_array_equal(again["images"], full["images"])
        with pytest.raises(ServiceError) as err:
            request(s, key, {"actions": pushes, "frames_from": 5})
        assert err.value.code == BAD_REQUEST


def test_killed_actor_is_noticed_and_a_replacement_joins(router, session: zenoh.Session) -> None:
    bus = router.client_config()
    watcher = AliveWatcher(session, bus.keys)
    env = {**os.environ, "FLO_ZENOH_CONNECT": router.listen[0], "FLO_INSTANCE": "doomed"}
    cmd = [sys.executable, "-m", "services.actors", "--domain", "nav"]
    proc = subprocess.Popen(cmd, env=env)
    replacement = None
    try:
        assert watcher.wait_for(["actors"], timeout=60)
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 5
        while ("actors", "doomed") in watcher.alive and time.monotonic() < deadline:
            watcher.next_event(0.1)
        assert ("actors", "doomed") not in watcher.alive
        replacement = subprocess.Popen(cmd, env={**env, "FLO_INSTANCE": "fresh"})
        assert watcher.wait_for(["actors"], timeout=60)
        sub = session.declare_subscriber(bus.keys.rollouts("fresh"), zenoh.handlers.FifoChannel(8))
        assert len(receive(sub, 5)) >= 5
        sub.undeclare()
    finally:
        proc.kill()
        if replacement:
            replacement.terminate()
            replacement.wait(10)
        watcher.close()


def test_an_update_with_explore_mu_holds_its_exploratory_actions(nav_actor) -> None:
    bus, s = nav_actor
    sub = s.declare_subscriber(bus.keys.rollouts("a1"), zenoh.handlers.FifoChannel(64))
    weights = [np.zeros((4, 4), np.float32), np.zeros(4, np.float32)]
    pub = s.declare_publisher(
        bus.keys.policy(), congestion_control=RELIABLE.congestion, priority=RELIABLE.priority
    )
    pub.put(
        PolicyUpdate(
            version=4, domain="nav", kind="mlp", weights=weights, epsilon=1.0, explore_mu=2.0
        ).encode()
    )
    deadline = time.monotonic() + 30
    acted: list[RolloutStep] = []
    while time.monotonic() < deadline and len(acted) < 600:
        acted += [st for st in receive(sub, 1, timeout=1) if st.policy_version == 4 and st.step > 0]
    sub.undeclare()
    pub.undeclare()
    runs, count = [], 1
    for a, b in itertools.pairwise(acted):
        if a.episode == b.episode and int(a.action) == int(b.action):
            count += 1
        else:
            runs.append(count)
            count = 1
    # Single uniform steps over 4 actions give a mean run of 4/3; held ones run longer.
    assert len(acted) >= 600 and np.mean(runs) > 1.8
    with pytest.raises(Exception, match="explore_mu"):
        PolicyUpdate(version=5, domain="nav", kind="mlp", explore_mu=0.5)
