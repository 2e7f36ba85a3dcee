"""Rope CEM jobs over a real bus: classifier, actors and learner as services, the rope in MuJoCo."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from common.bus import BusConfig
from common.client import AliveWatcher, ServiceError, request
from common.domains.rope import rope_distance, straight_rope
from common.runtime import BAD_REQUEST, NOT_FOUND
from flo.launcher import Mesh, ServiceSpec
from services.actors.envs.rope import RopeEnv
from services.learner.cem import CemSettings, RopeCem
from services.learner.service import LearnerConfig

TINY = {"iterations": 3, "population": 24, "elites": 4, "horizon": 2}


def _task() -> tuple[dict[str, Any], np.ndarray]:
    """A start scene and a goal two drags away from it, made in the rope env itself; and the goal's frame."""
    env = RopeEnv()
    try:
        init = {"pearls": straight_rope(np.array([0.0, 0.05]), 0.3).tolist(), "colour": 1}
        env.reset(seed=0, options={"init": init})
        for grasp, drag in (((-0.27, -0.03), (0.0, 0.6)), ((0.25, 0.12), (0.0, -0.6))):
            image, *_ = env.step(np.array([grasp[0] / 0.5, grasp[1] / 0.5, *drag], np.float32))
        goal = {"pearls": env.pearl_positions()[:, :2].tolist()}
        return {"init": init, "goal": goal}, image
    finally:
        env.close()


@pytest.fixture(scope="module")
def task() -> tuple[dict[str, Any], np.ndarray]:
    return _task()


def _run(s: zenoh.Session, bus: BusConfig, job: dict[str, Any], timeout: float = 120) -> dict[str, Any]:
    job_id = request(s, bus.keys.endpoint("learner", "jobs"), job)["job_id"]
    deadline = time.monotonic() + timeout
    while True:
        status = request(s, bus.keys.endpoint("learner", "status"), {"job_id": job_id})
        if status["state"] != "running":
            return status
        assert time.monotonic() < deadline, f"job still running: {status['progress']}"
        time.sleep(0.2)


def test_cem_sampler_grasps_near_the_rope_and_refits_to_its_elites() -> None:
    pearls = straight_rope(np.zeros(2), 0.0)
    cem = RopeCem(
        CemSettings(iterations=2, population=50, elites=5, horizon=2), pearls, np.random.default_rng(0)
    )
    first = cem.sample()
    assert first.shape == (50, 2, 4) and first.dtype == np.float32
    grasps = first[..., :2].reshape(-1, 2) * 0.5
    nearest = np.min(np.linalg.norm(grasps[:, None] - pearls[None], axis=2), axis=1)
    assert np.all(nearest < 0.1)  # within the grasp noise of some pearl
    scores = -np.abs(first[:, 0, 2] - 0.8)  # prefer a first drag of +0.8 in x
    cem.refit(first, scores)
    assert cem.best_actions is not None and cem.best_score == scores.max()
    second = cem.sample()
    assert abs(np.median(second[:, 0, 2]) - 0.8) < abs(np.median(first[:, 0, 2]) - 0.8)


def test_oracle_cem_job_ends_closer_to_its_goal_than_it_started(mesh, task, tmp_path: Path) -> None:
    _m, bus, s = mesh
    scene, _image = task
    status = _run(s, bus, {"domain": "rope", "reward": {"method": "oracle"}, "task": scene, "budget": TINY})
    assert status["state"] == "done", status
    result = status["result"]
    assert result["final_distance"] < result["start_distance"]
    assert result["evaluations"] == TINY["iterations"] * TINY["population"]
    assert status["progress"]["iteration"] == TINY["iterations"]
    assert result["final_image"].shape == (64, 64, 3)
    assert (tmp_path / "jobs" / f"{status['job_id']}.json").is_file()
    start = rope_distance(np.asarray(scene["init"]["pearls"]), np.asarray(scene["goal"]["pearls"]))
    assert result["start_distance"] == pytest.approx(start)


def test_a_pixel_job_adapts_its_goal_from_images_and_finishes(mesh, task) -> None:
    _m, bus, s = mesh
    scene, image = task
    goal_images = np.repeat(image[None], 5, axis=0)
    job = {
        "domain": "rope",
        "reward": {"method": "pixel", "images": goal_images},
        "task": scene,
        "budget": TINY,
    }
    status = _run(s, bus, job)
    assert status["state"] == "done" and status["method"] == "pixel", status
    assert np.isfinite(status["result"]["final_distance"])
    listed = request(s, bus.keys.endpoint("learner", "list"))["jobs"]
    assert [j["job_id"] for j in listed] == [status["job_id"]] and "result" not in listed[0]


def test_bad_job_requests_are_refused_and_the_learner_keeps_serving(mesh, task) -> None:
    _m, bus, s = mesh
    scene, _ = task
    key = bus.keys.endpoint("learner", "jobs")
    for bad in (
        {"domain": "rope", "reward": {"method": "magic"}, "task": scene},
        {"domain": "rope", "reward": {"method": "flo"}, "task": scene},  # neither goal_id nor images
        {"domain": "rope", "reward": {"method": "oracle"}, "task": {"init": scene["init"]}},
        {"domain": "rope", "reward": {"method": "oracle"}, "task": scene, "budget": {"elites": 500}},
        {"domain": "rope", "reward": {"method": "oracle"}, "task": scene, "budget": {"speed": 1}},
        {"domain": "rope", "reward": {"method": "oracle"}, "task": scene, "keep": 1000},
        {"domain": "rope", "reward": {"method": "oracle"}, "task": scene, "keep": "all"},
        # a goal the actors could not set up (the fuzzer's find: it failed every evaluation, forever)
        {"domain": "rope", "reward": {"method": "oracle"}, "task": scene | {"goal": {"pearls": []}}},
        {
            "domain": "rope",
            "reward": {"method": "oracle"},
            "task": {"init": {"pearls": "x"}, "goal": scene["goal"]},
        },
    ):
        with pytest.raises(ServiceError) as err:
            request(s, key, bad)
        assert err.value.code == BAD_REQUEST, bad
    with pytest.raises(ServiceError) as err:
        request(s, bus.keys.endpoint("learner", "status"), {"job_id": "nope"})
    assert err.value.code == NOT_FOUND
    assert request(s, bus.keys.endpoint("learner", "list"))["jobs"] == []


def test_an_actor_killed_mid_job_does_not_lose_the_job(router, task, tmp_path: Path) -> None:
    scene, _ = task
    env = {**os.environ, "FLO_ZENOH_CONNECT": router.listen[0]}
    cmd = [sys.executable, "-m", "services.actors", "--domain", "rope", "--no-stream"]
    actors = {name: subprocess.Popen(cmd, env={**env, "FLO_INSTANCE": name}) for name in ("p1", "p2")}
    learner = ServiceSpec("learner", LearnerConfig(runs_dir=str(tmp_path / "jobs")))
    try:
        with Mesh([learner], connect=router.listen) as m, zenoh.open(m.client_bus.to_zenoh()) as s:
            bus = m.client_bus
            watcher = AliveWatcher(s, bus.keys)
            assert watcher.wait_for(["actors", "actors", "learner"], timeout=60)
            watcher.close()
            budget = {"iterations": 4, "population": 64, "elites": 6, "horizon": 2}
            job = {"domain": "rope", "reward": {"method": "oracle"}, "task": scene, "budget": budget}
            job_id = request(s, bus.keys.endpoint("learner", "jobs"), job)["job_id"]
            deadline = time.monotonic() + 60
            while (
                request(s, bus.keys.endpoint("learner", "status"), {"job_id": job_id})["progress"][
                    "iteration"
                ]
                < 1
            ):
                assert time.monotonic() < deadline
                time.sleep(0.05)
            actors["p1"].kill()  # mid-job: its share of the running iteration is out on it
            deadline = time.monotonic() + 90
            while (status := request(s, bus.keys.endpoint("learner", "status"), {"job_id": job_id}))[
                "state"
            ] == "running":
                assert time.monotonic() < deadline, status["progress"]
                time.sleep(0.2)
            assert status["state"] == "done", status
            assert status["result"]["evaluations"] == 4 * 64
    finally:
        for proc in actors.values():
            proc.kill()
            proc.wait()
