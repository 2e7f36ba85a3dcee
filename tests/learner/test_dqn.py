"""Navigation DQN jobs over a real bus: actors in MuJoCo streaming to SB3's DQN in the learner service."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from common.bus import BusConfig
from common.client import AliveWatcher, ServiceError, request
from common.runtime import BAD_REQUEST, UNAVAILABLE
from flo.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig
from services.classifier.service import ClassifierConfig
from services.learner.dqn_job import FrameSample
from services.learner.service import LearnerConfig

# The target 140 units straight ahead of the start: two steps forward put it in the lower third of the view.
TASK: dict[str, Any] = {
    "init": {
        "target": {"kind": "red-ball", "pos": [0.0, 0.0]},
        "distractors": [
            {"kind": k, "pos": p}
            for k, p in (
                ("blue-cube", [200.0, 200.0]),
                ("green-drum", [-200.0, 200.0]),
                ("yellow-pill", [200.0, -200.0]),
                ("blue-pillar", [-200.0, -220.0]),
            )
        ],
        "agent": {"pos": [-140.0, 0.0], "yaw": 0.0},
    },
    "goal": {"kind": "red-ball", "pos": [0.0, 0.0]},
}
TINY = {"steps": 1500, "learning_starts": 200, "exploration_fraction": 0.3, "publish_every": 100}


def _job(budget: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return {
        "domain": "nav",
        "algorithm": "dqn",
        "reward": {"method": "oracle"},
        "task": TASK,
        "budget": budget,
    }


def _status(s: zenoh.Session, bus: BusConfig, job_id: str) -> dict[str, Any]:
    return request(s, bus.keys.endpoint("learner", "status"), {"job_id": job_id})


def _wait(s: zenoh.Session, bus: BusConfig, job_id: str, timeout: float = 120) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while (status := _status(s, bus, job_id))["state"] == "running":
        assert time.monotonic() < deadline, f"job still running: {status['progress']}"
        time.sleep(0.2)
    return status


@pytest.fixture
def mesh(router, tmp_path: Path) -> Iterator[tuple[BusConfig, zenoh.Session]]:
    specs = [
        ServiceSpec("actors", ActorConfig(domain="nav"), instance="n1"),
        ServiceSpec("learner", LearnerConfig(runs_dir=str(tmp_path / "jobs"))),
    ]
    with Mesh(specs, connect=router.listen) as m, zenoh.open(m.client_bus.to_zenoh()) as s:
        watcher = AliveWatcher(s, m.client_bus.keys)
        assert watcher.wait_for(["actors", "learner"], timeout=60)
        watcher.close()
        yield m.client_bus, s


@contextlib.contextmanager
def _rewarded_mesh(router: Any, tmp_path: Path) -> Iterator[tuple[BusConfig, zenoh.Session]]:
    """A classifier beside the navigation actor and the learner: jobs with learned rewards."""
    specs = [
        ServiceSpec("classifier", ClassifierConfig(goals_dir=str(tmp_path / "goals"))),
        ServiceSpec("actors", ActorConfig(domain="nav"), instance="n1"),
        ServiceSpec("learner", LearnerConfig(runs_dir=str(tmp_path / "jobs"))),
    ]
    with Mesh(specs, connect=router.listen) as m, zenoh.open(m.client_bus.to_zenoh()) as s:
        watcher = AliveWatcher(s, m.client_bus.keys)
        assert watcher.wait_for(["classifier", "actors", "learner"], timeout=60)
        watcher.close()
        yield m.client_bus, s


def test_dqn_learns_a_trivially_rewarded_goal_from_the_bus(mesh, tmp_path: Path) -> None:
    bus, s = mesh
    budget = TINY | {"snapshots": 4, "snapshot_every": 300}
    job_id = request(s, bus.keys.endpoint("learner", "jobs"), _job(budget))["job_id"]
    status = _wait(s, bus, job_id)
    assert status["state"] == "done", status.get("error")
    result, progress = status["result"], status["progress"]
    assert result["success"], result  # the greedy policy reaches the target from the start
    # Four snapshots' greedy episodes, the last of the final weights; the oracle's return is the count of
    # true-success steps, and the chosen one is the latest of those that earned the most.
    snapshots = result["snapshots"]
    assert [round(s["env_steps"], -2) for s in snapshots] == [600, 900, 1200, 1500], snapshots
    returns = [s["learned_return"] for s in snapshots]
    chosen = max(i for i, r in enumerate(returns) if r == max(returns))
    assert result["policy_env_steps"] == snapshots[chosen]["env_steps"]
    assert result["success"] == snapshots[chosen]["success"] == (returns[chosen] > 0)
    assert result["final_weights_success"] == snapshots[-1]["success"]
    assert result["env_steps"] == TINY["steps"] and result["updates"] == (1500 - 200) // 4
    assert progress["gaps"] == 0 and progress["malformed"] == 0
    assert progress["rewarded"] > 0 and progress["rewarded_false"] == 0  # the oracle's reward is the truth
    assert "false_positives" not in result  # not asked for
    assert progress["version"] > 10  # weights went out while it learned
    assert (tmp_path / "jobs" / f"{job_id}.json").exists()
    assert list((tmp_path / "jobs" / "tensorboard" / job_id).glob("events.out.tfevents.*"))
    assert not (tmp_path / "jobs" / "active" / f"{job_id}.job").exists()


def test_a_dqn_job_counts_and_samples_what_its_reward_fires_on_wrongly(router, tmp_path: Path) -> None:
    # A pixel goal made of the start view: it fires whenever the agent stands at the start, where the target
    # is not yet in the lower third of the view, so every rewarded transition is a false positive.
    with _rewarded_mesh(router, tmp_path) as (bus, s):
        start = request(
            s,
            bus.keys.endpoint("actors", "evaluate"),
            {"domain": "nav", "actions": np.full((1, 1), 3, np.int64), **TASK},
            timeout=60,
        )["images"][0, 0]
        goal = request(
            s,
            bus.keys.endpoint("classifier", "adapt"),
            {"domain": "nav", "method": "pixel", "images": np.stack([start] * 5), "threshold": 1e-3},
            timeout=60,
        )
        job = _job(TINY | {"keep_false_positives": 16}) | {
            "reward": {"method": "pixel", "goal_id": goal["goal_id"]}
        }
        status = _wait(s, bus, request(s, bus.keys.endpoint("learner", "jobs"), job)["job_id"])
    assert status["state"] == "done", status.get("error")
    progress, result = status["progress"], status["result"]
    kept, obs = result["false_positives"], result["false_positive_obs"]
    assert progress["rewarded_false"] == progress["rewarded"] > 0
    assert kept.shape == (min(16, progress["rewarded"]), 64, 64, 3) and kept.dtype == np.uint8
    assert all(np.array_equal(frame, start) for frame in kept)
    start_obs = [TASK["init"]["agent"]["pos"][0] / 300, 0.0, 1.0, 0.0]  # [x/300, y/300, cos yaw, sin yaw]
    assert obs.shape == (len(kept), 4) and np.allclose(obs, start_obs, atol=1e-4)


def test_a_frame_sample_is_uniform_over_all_it_was_given() -> None:
    counts = np.zeros(100)
    for seed in range(200):
        sample = FrameSample(10, seed)
        for start in range(0, 100, 7):  # in batches, as chunks come
            ids = np.arange(start, min(start + 7, 100))
            sample.add(ids.astype(np.uint8).reshape(-1, 1), np.stack([ids, -ids], axis=1))
        kept, obs = sample.arrays(np.zeros((0, 1)), np.zeros((0, 2)))
        assert kept.shape == (10, 1) and len(set(kept[:, 0].tolist())) == 10 and sample.seen == 100
        assert np.array_equal(obs[:, 0], kept[:, 0]) and np.array_equal(
            obs[:, 1], -obs[:, 0]
        )  # kept in pairs
        counts[kept[:, 0]] += 1
    assert counts.min() > 0 and counts[:50].sum() / counts.sum() == pytest.approx(0.5, abs=0.05)
    empty = np.zeros((0, 64, 64, 3), np.uint8), np.zeros((0, 4), np.float32)
    frames, obs = FrameSample(10, 0).arrays(*empty)
    assert frames.shape == (0, 64, 64, 3) and obs.shape == (0, 4)


def test_taking_from_a_frame_sample_draws_without_replacement_and_starts_a_new_sample() -> None:
    sample = FrameSample(10, 0)
    sample.add(np.arange(30).reshape(-1, 1), np.arange(30) % 2 == 0)
    (ids, even) = sample.take(4, np.zeros((0, 1), int), np.zeros(0, bool))
    assert len(set(ids[:, 0].tolist())) == 4 and np.array_equal(even, ids[:, 0] % 2 == 0)
    assert sample.seen == 0 and sample.take(4, np.zeros((0, 1), int), np.zeros(0, bool))[0].shape == (0, 1)


def test_bad_dqn_requests_are_refused_and_the_learner_keeps_serving(mesh) -> None:
    bus, s = mesh
    key = bus.keys.endpoint("learner", "jobs")
    for budget in (
        {"steps": 0},
        {"steps": 2.5},
        {"epochs": 3},
        {"final_epsilon": 3.0},
        {"keep_false_positives": 10_000},
    ):
        with pytest.raises(ServiceError) as err:
            request(s, key, _job(budget))
        assert err.value.code == BAD_REQUEST, budget
    for task in (
        {"init": {"target": {"kind": "red-ball"}}, "goal": TASK["goal"]},  # no position, no distractors
        {"init": TASK["init"] | {"agent": {"pos": [0.0]}}, "goal": TASK["goal"]},
        {"init": TASK["init"], "goal": "the red ball"},
    ):
        with pytest.raises(ServiceError) as err:
            request(s, key, _job(TINY) | {"task": task})
        assert err.value.code == BAD_REQUEST, task
    with pytest.raises(ServiceError) as err:
        request(s, key, _job(TINY) | {"domain": "rope"})
    assert err.value.code == UNAVAILABLE
    assert request(s, bus.keys.endpoint("learner", "list"), {})["jobs"] == []


def test_a_sigkilled_learner_resumes_its_dqn_job_with_counters_intact(router, tmp_path: Path) -> None:
    runs = tmp_path / "jobs"
    env = {**os.environ, "FLO_ZENOH_CONNECT": router.listen[0]}
    cmd = [sys.executable, "-m", "services.learner", "--runs-dir", str(runs)]
    specs = [ServiceSpec("actors", ActorConfig(domain="nav"), instance="n1")]
    budget = TINY | {"steps": 2000, "checkpoint_every": 400}
    learner = subprocess.Popen(cmd, env=env)
    try:
        with Mesh(specs, connect=router.listen) as m, zenoh.open(m.client_bus.to_zenoh()) as s:
            bus = m.client_bus
            watcher = AliveWatcher(s, bus.keys)
            assert watcher.wait_for(["actors", "learner"], timeout=60)
            # A learner process just started, on a loaded machine, may take longer than the default to answer.
            job_id = request(s, bus.keys.endpoint("learner", "jobs"), _job(budget), timeout=60)["job_id"]
            deadline = time.monotonic() + 60
            while (before := _status(s, bus, job_id)["progress"])["env_steps"] < 900:
                assert time.monotonic() < deadline, before
                time.sleep(0.1)
            learner.kill()
            learner.wait()
            assert (runs / "checkpoints" / job_id / "latest.json").exists()
            learner = subprocess.Popen(cmd, env=env)
            deadline = time.monotonic() + 60
            while True:  # until the new learner answers
                try:
                    after = _status(s, bus, job_id)["progress"]
                    break
                except ServiceError:
                    assert time.monotonic() < deadline
                    time.sleep(0.2)
            assert after["resumed"] == 1 and after["env_steps"] >= 800, after
            status = _wait(s, bus, job_id)
            # a learner started after the job ended answers for it from its record
            learner.kill()
            learner.wait()
            learner = subprocess.Popen(cmd, env=env)
            deadline = time.monotonic() + 60
            while True:
                try:
                    again = _status(s, bus, job_id)
                    break
                except ServiceError:
                    assert time.monotonic() < deadline
                    time.sleep(0.2)
            assert again["state"] == "done" and again["result"]["env_steps"] == 2000, again
            watcher.close()
        assert status["state"] == "done", status.get("error")
        result = status["result"]
        assert result["resumed"] == 1
        assert result["env_steps"] == 2000 and result["updates"] == (2000 - 200) // 4
        # Episodes counted before the kill are still counted: at least those of the 800 checkpointed steps.
        assert result["episodes"] >= 800 // 31
    finally:
        learner.kill()
        learner.wait()


def test_a_person_labels_a_running_jobs_candidates_and_the_job_relabels_its_replay(
    router, tmp_path: Path
) -> None:
    # A FLO goal of the view two steps ahead of the start (the target in the lower third: a success). The job
    # hands out what its reward fired on; labelled by the simulator's judgement and sent back as feedback,
    # they make a new goal version, and the job scores again every frame its goal fired on so far.
    with _rewarded_mesh(router, tmp_path) as (bus, s):
        ahead = request(
            s,
            bus.keys.endpoint("actors", "evaluate"),
            {"domain": "nav", "actions": np.zeros((1, 2), np.int64), **TASK},
            timeout=60,
        )["images"][0, -1]
        goal = request(
            s,
            bus.keys.endpoint("classifier", "adapt"),
            {"domain": "nav", "method": "flo", "images": np.stack([ahead] * 5)},
            timeout=60,
        )
        job = _job(TINY | {"steps": 2500}) | {"reward": {"method": "flo", "goal_id": goal["goal_id"]}}
        job_id = request(s, bus.keys.endpoint("learner", "jobs"), job)["job_id"]
        key = bus.keys.endpoint("learner", "candidates")
        deadline = time.monotonic() + 120
        while (progress := _status(s, bus, job_id)["progress"])["rewarded"] < 20:
            assert time.monotonic() < deadline and progress["env_steps"] < 2500, progress
            time.sleep(0.2)
        reply = request(s, key, {"job_id": job_id, "n": 8})
        images, obs, truth = reply["images"], reply["obs"], reply["true_success"]
        assert 0 < len(images) <= 8 and images.shape[1:] == (64, 64, 3) and images.dtype == np.uint8
        assert obs.shape == (len(images), 4) and truth.dtype == bool and reply["fired"] >= len(images)
        fired_before = _status(s, bus, job_id)["progress"]["rewarded"]
        feedback = request(
            s,
            bus.keys.endpoint("classifier", "feedback"),
            {"goal_id": goal["goal_id"], "images": images, "labels": truth.astype(np.int64)},
            timeout=60,
        )
        assert feedback["version"] == 2
        with pytest.raises(ServiceError) as bad:
            request(s, key, {"job_id": job_id, "n": 0})
        assert bad.value.code == BAD_REQUEST
        status = _wait(s, bus, job_id)
        with pytest.raises(ServiceError) as ended:
            request(s, key, {"job_id": job_id})
        assert ended.value.code == BAD_REQUEST and "done" in str(ended.value)
        with pytest.raises(ServiceError) as unknown:
            request(s, key, {"job_id": "nope"})
        assert unknown.value.code == "not_found"
    assert status["state"] == "done", status.get("error")
    progress = status["progress"]
    assert progress["goal_version"] == 2
    # every frame fired on before the correction was scored again (with those after it, before the pass)
    assert progress["relabels"] >= 1 and progress["relabelled"] >= fired_before
    assert progress["fired_unkept"] == 0 and 0 <= progress["withdrawn"] <= progress["relabelled"]
