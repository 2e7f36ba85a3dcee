"""Goals any classifier instance serves: two instances with goal stores of their own (as on two hosts)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.client import AliveWatcher, ServiceError, request
from common.runtime import NOT_FOUND
from flo.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig
from services.classifier.service import ClassifierConfig
from services.learner.service import LearnerConfig
from tests.learner.test_cem import _task

RNG = np.random.default_rng(3)


def _config(tmp_path: Path, name: str) -> ClassifierConfig:
    return ClassifierConfig(checkpoint_dir=str(tmp_path / "none"), goals_dir=str(tmp_path / f"goals-{name}"))


def test_a_goal_adapted_by_one_instance_is_scored_corrected_and_forgotten_by_both(
    router, tmp_path: Path
) -> None:
    specs = [ServiceSpec("classifier", _config(tmp_path, n), instance=n) for n in ("c1", "c2")]
    with Mesh(specs, connect=router.listen) as mesh, zenoh.open(mesh.client_bus.to_zenoh()) as s:
        keys = mesh.client_bus.keys
        watcher = AliveWatcher(s, keys)
        assert watcher.wait_for(["classifier", "classifier"], timeout=30)
        watcher.close()
        examples = RNG.integers(0, 256, (5, 64, 64, 3), dtype=np.uint8)
        probe = RNG.integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
        goal = request(s, keys.endpoint("classifier", "adapt"), {"domain": "rope", "images": examples})[
            "goal_id"
        ]
        again = request(s, keys.endpoint("classifier", "adapt"), {"domain": "rope", "images": examples})[
            "goal_id"
        ]
        assert again == goal  # content-addressed: the same images are the same goal, on any instance

        def score(instance: str) -> dict:
            key = keys.instance_endpoint("classifier", instance, "score")
            return request(s, key, {"goal_id": goal, "images": probe}, timeout=30)

        first, second = score("c1"), score("c2")  # one of them adapted it, the other fetches it
        np.testing.assert_allclose(first["probs"], second["probs"], rtol=1e-5)  # adaptation is deterministic
        assert first["version"] == second["version"] == 1

        reply = request(
            s, keys.endpoint("classifier", "feedback"), {"goal_id": goal, "images": probe[:1], "labels": [0]}
        )
        assert reply["version"] == 2
        time.sleep(0.5)  # the other instance hears of the new version and drops its old one
        after = [score(i) for i in ("c1", "c2")]
        assert [a["version"] for a in after] == [2, 2]
        np.testing.assert_allclose(after[0]["probs"], after[1]["probs"], rtol=1e-5)

        request(s, keys.endpoint("classifier", "forget"), {"goal_id": goal})
        time.sleep(0.5)
        for instance in ("c1", "c2"):
            with pytest.raises(ServiceError) as err:
                score(instance)
            assert err.value.code == NOT_FOUND
        assert not list(tmp_path.glob("goals-*/*.npz"))
        # a forget query reaches every instance, and one that no longer held the goal when it looked must not
        # answer not_found for it: forgetting a goal forgotten is no error, an unknown one still is
        request(s, keys.endpoint("classifier", "forget"), {"goal_id": goal})  # raises on not_found
        with pytest.raises(ServiceError) as err:
            request(s, keys.endpoint("classifier", "forget"), {"goal_id": "0123abcd"})
        assert err.value.code == NOT_FOUND


def test_score_requests_spread_over_instances_and_survive_one_killed(router, tmp_path: Path) -> None:
    scene, image = _task()
    env = {**os.environ, "FLO_ZENOH_CONNECT": router.listen[0]}
    procs = {
        name: subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.classifier",
                "--goals-dir",
                str(tmp_path / name),
                "--checkpoint-dir",
                str(tmp_path / "none"),
            ],
            env={**env, "FLO_INSTANCE": name},
        )
        for name in ("k1", "k2")
    }
    specs = [
        ServiceSpec("actors", ActorConfig(domain="rope", stream=False), instance="a1"),
        ServiceSpec("actors", ActorConfig(domain="rope", stream=False), instance="a2"),
        ServiceSpec("learner", LearnerConfig(runs_dir=str(tmp_path / "jobs"))),
    ]
    try:
        with Mesh(specs, connect=router.listen) as mesh, zenoh.open(mesh.client_bus.to_zenoh()) as s:
            keys = mesh.client_bus.keys
            watcher = AliveWatcher(s, keys)
            assert watcher.wait_for(["classifier", "classifier", "actors", "actors", "learner"], timeout=60)
            watcher.close()
            time.sleep(1.0)  # the learner has seen both classifiers

            def run(budget: dict, kill: str | None = None) -> dict:
                job = {
                    "domain": "rope",
                    "reward": {"method": "pixel", "images": np.repeat(image[None], 5, 0)},
                    "task": scene,
                    "budget": budget,
                }
                job_id = request(s, keys.endpoint("learner", "jobs"), job)["job_id"]
                deadline = time.monotonic() + 120
                while (st := request(s, keys.endpoint("learner", "status"), {"job_id": job_id}))[
                    "state"
                ] == "running":
                    if kill and st["progress"]["iteration"] >= 1:
                        procs[kill].kill()
                        kill = None
                    assert time.monotonic() < deadline, st["progress"]
                    time.sleep(0.05)
                return st

            done = run({"iterations": 6, "population": 32, "elites": 4, "horizon": 2})
            assert done["state"] == "done", done
            served = {n: request(s, keys.info("classifier", n))["config"] for n in ("k1", "k2")}
            counts = {n: info.get("scored", 0) for n, info in served.items()}
            share = counts["k1"] / max(1, sum(counts.values()))
            assert 0.35 <= share <= 0.65, counts  # both served the job's score requests
            killed = run({"iterations": 8, "population": 32, "elites": 4, "horizon": 2}, kill="k1")
            assert killed["state"] == "done", killed  # the other instance took over (requests asked again)
    finally:
        for proc in procs.values():
            proc.kill()
            proc.wait()
