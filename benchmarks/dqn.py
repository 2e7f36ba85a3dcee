"""Navigation DQN with a FLO reward: over the bus against the same DQN in one process.

- In-process baseline: SB3's ``DQN.learn()`` on the navigation env wrapped in ``FloReward`` with an
  in-process ``FloMetric`` (the shipped nav checkpoint), so every step renders, scores its frame and trains
  in one Python process.
- Over the bus: one DQN job on a mesh of processes (classifier, 2 nav actors, learner), the same settings.

Both run ``BENCH_DQN_STEPS`` env steps (default 50,000, the paper's run) from the first nav test task of a
small dataset made here. Printed: env steps/s of each (the job's from its training start), their ratio (goal:
the bus >= 0.8x the baseline), and the bus run's wall time from the request to the result (goal: <= 40 s), with
the CPU seconds each process used meanwhile. The bus run is made twice, first with the classifier's score
cache off (every frame scored), then on (its default), and the second's share of frames looked up rather
than scored is printed. ``BENCH_DQN_BUS_ONLY=1`` stops there.

Then what such a run costs in CPU, part by part, each timed alone in this process on one thread: an env
step (physics and its 64x64 frame), scoring a frame with FLO (batches of 32, as chunks come), and one SB3
gradient step; their sum over the run, divided by the machine's cores, is the least wall time any
arrangement of processes could reach, before the bus and Python's own costs.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
import zenoh

from common.bus import free_tcp_endpoint
from common.client import AliveWatcher, request, request_all
from common.dataset import Dataset
from flo.launcher import Mesh, ServiceSpec
from services.actors.datagen.runner import generate
from services.actors.service import ActorConfig
from services.classifier.service import ClassifierConfig
from services.learner.dqn import DqnSettings, sb3_kwargs
from services.learner.service import LearnerConfig

STEPS = int(os.environ.get("BENCH_DQN_STEPS", "50000"))
BUS_ONLY = os.environ.get("BENCH_DQN_BUS_ONLY") == "1"
"""Only the run over the bus: what two commits are compared by, run back to back (this machine's speed drifts
by 20-30 % over an hour, more than most changes make)."""
COUNTS = {"train_tasks": 1, "val_tasks": 1, "test_tasks": 1, "positives": 10, "negatives": 5}
COUNTS |= {"pool_negatives": 5, "eval_pool_negatives": 5}


def _in_process(task: Any, images: np.ndarray, settings: DqnSettings) -> float:
    """Env steps/s of SB3's own loop, reward from an in-process FLO classifier."""
    from stable_baselines3 import DQN

    import services.actors.envs  # noqa: F401  (registers the envs)
    from services.classifier.baselines import FloMetric
    from services.classifier.flo import load_classifier
    from services.classifier.service import checkpoint_path
    from services.learner.reward import FixedScene, FloReward

    torch.set_num_threads(1)
    path = checkpoint_path("runs/classifier", "nav", "flo")
    assert path is not None, "no nav FLO checkpoint"
    metric = FloMetric(load_classifier(path))
    # every episode from the task's start, as the bus job's actors do
    env = FixedScene(
        FloReward(gymnasium.make("flo/Navigate-v0"), images, metric=metric, domain="nav"),
        {"init": task.init, "goal": task.goal},
    )
    model = DQN("MlpPolicy", env, **sb3_kwargs(settings, seed=0))
    started = time.perf_counter()
    model.learn(settings.steps)
    return settings.steps / (time.perf_counter() - started)


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _own_cpu_s() -> float:
    """This process's CPU seconds: the embedded router's threads and the status polling."""
    times = os.times()
    return times.user + times.system


def _over_bus(
    task: Any, images: np.ndarray, settings: DqnSettings, score_cache: int | None = None
) -> tuple[float, float, dict[str, Any], dict[str, float], dict[str, int]]:
    """(env steps/s from the job's training start, wall seconds request to result, final progress, CPU seconds
    each process used from the request to the result, the classifier's score-cache counts); ``score_cache``:
    the classifier's cache size (None: its default)."""
    endpoint = free_tcp_endpoint()
    classifier = None if score_cache is None else ClassifierConfig(score_cache=score_cache)
    with tempfile.TemporaryDirectory(prefix="flo-bench-dqn-") as runs:
        specs = [
            ServiceSpec("classifier", classifier),
            ServiceSpec("actors", ActorConfig(domain="nav"), instance="bench-n1"),
            ServiceSpec("actors", ActorConfig(domain="nav"), instance="bench-n2"),
            ServiceSpec("learner", LearnerConfig(runs_dir=runs)),
        ]
        with Mesh(specs, listen=(endpoint,), procs=True) as mesh, zenoh.open(mesh.client_bus.to_zenoh()) as s:
            keys = mesh.client_bus.keys
            watcher = AliveWatcher(s, keys)
            assert watcher.wait_for(["classifier", "actors", "actors", "learner"], timeout=120)
            watcher.close()
            time.sleep(1.0)  # the learner has both actors' info
            job = {
                "domain": "nav",
                "algorithm": "dqn",
                "reward": {"method": "flo", "images": images},
                "task": {"init": task.init, "goal": task.goal},
                "budget": {"steps": settings.steps},
            }
            pids = {f"{e['name']}/{e['instance']}": e["pid"] for e in mesh.status()}
            cpu_before = {name: _cpu_s(pid) for name, pid in pids.items()} | {"router+client": _own_cpu_s()}
            started = time.perf_counter()
            job_id = request(s, keys.endpoint("learner", "jobs"), job)["job_id"]
            rate = 0.0
            while (status := request(s, keys.endpoint("learner", "status"), {"job_id": job_id}))[
                "state"
            ] == "running":
                if status["progress"]["phase"] == "training":
                    rate = status["progress"]["steps_per_s"]
                time.sleep(0.5)
            wall = time.perf_counter() - started
            cpu_after = {name: _cpu_s(pid) for name, pid in pids.items()} | {"router+client": _own_cpu_s()}
            assert status["state"] == "done", status
            cpu = {name: cpu_after[name] - cpu_before[name] for name in cpu_before}
            (info,) = [r for r in request_all(s, keys.info_all("classifier")) if r.get("ok")]
            return rate, wall, status["progress"], cpu, info["config"]["cached_scores"]


def _costs(task: Any, images: np.ndarray, settings: DqnSettings) -> dict[str, float]:
    """Seconds per env step, per scored frame and per gradient step, each measured alone on one thread."""
    from stable_baselines3 import DQN

    import services.actors.envs  # noqa: F401  (registers the envs)
    from services.classifier.flo import load_classifier
    from services.classifier.service import checkpoint_path
    from services.learner.reward import FixedScene

    torch.set_num_threads(1)
    env = FixedScene(gymnasium.make("flo/Navigate-v0"), {"init": task.init, "goal": task.goal})
    env.reset(seed=0)
    frames: list[np.ndarray] = []
    started = time.perf_counter()
    for _ in range(1000):
        _obs, _r, terminated, truncated, _info = env.step(env.action_space.sample())
        frames.append(np.asarray(env.render()))
        if terminated or truncated:
            env.reset()
    step_s = (time.perf_counter() - started) / 1000
    path = checkpoint_path("runs/classifier", "nav", "flo")
    assert path is not None, "no nav FLO checkpoint"
    classifier = load_classifier(path)
    goal = classifier.adapt(images)
    batch = np.stack(frames[:32])
    classifier.score(goal, batch)
    started = time.perf_counter()
    for _ in range(20):
        classifier.score(goal, batch)
    score_s = (time.perf_counter() - started) / (20 * len(batch))
    model = DQN("MlpPolicy", env, **sb3_kwargs(settings, seed=0))
    model.learn(settings.learning_starts + 200)
    started = time.perf_counter()
    model.train(gradient_steps=500, batch_size=model.batch_size)
    sgd_s = (time.perf_counter() - started) / 500
    return {"env step": step_s, "score a frame": score_s, "gradient step": sgd_s}


def run() -> None:
    settings = DqnSettings(steps=STEPS)
    with tempfile.TemporaryDirectory(prefix="flo-bench-nav-") as scratch:
        data = generate("nav", Path(scratch) / "nav", counts=COUNTS, seed=77, workers=1, progress=False)
        ds = Dataset.open(data)
        task = ds.tasks("test")[0]
        images = np.ascontiguousarray(ds.images[task.positives[:5]])
    runs = {}
    for label, cache in (("score cache off", 0), ("score cache on", None)):
        bus_rate, wall, progress, by_process, cached = _over_bus(task, images, settings, cache)
        runs[label] = wall, sum(by_process.values())
        print(
            f"over the bus, {label}: {bus_rate:.0f} env steps/s while training; {STEPS} steps in {wall:.1f} s "
            f"request to result (dropped for lag {progress['dropped_stale']}, gaps {progress['gaps']}, "
            f"stalls {progress['stalls']}); frames scored {cached['misses']}, looked up {cached['hits']}"
        )
        print(
            f"  CPU-s by process over that run ({sum(by_process.values()):.1f} in all): "
            + ", ".join(f"{name} {seconds:.1f}" for name, seconds in by_process.items())
        )
    (off_wall, off_cpu), (on_wall, on_cpu) = runs.values()
    print(f"score cache on / off: wall {on_wall / off_wall:.2f}x, CPU {on_cpu / off_cpu:.2f}x")
    if BUS_ONLY:
        return
    local_rate = _in_process(task, images, settings)
    print(
        f"in one process (SB3 learn(), FloReward with an in-process FloMetric): {local_rate:.0f} env steps/s"
    )
    print(f"bus / in-process: {bus_rate / local_rate:.2f}x   goal >= 0.8x")
    print(f"{STEPS}-step navigation run over the bus: {wall:.1f} s   goal <= 40 s")
    costs = _costs(task, images, settings)
    counts = {"env step": STEPS, "score a frame": STEPS, "gradient step": STEPS // settings.train_freq}
    total = 0.0
    for part, seconds in costs.items():
        cpu = seconds * counts[part]
        total += cpu
        print(f"  {part}: {seconds * 1e3:.2f} ms x {counts[part]} = {cpu:.1f} CPU-s")
    cores = len(os.sched_getaffinity(0))
    print(
        f"  sum {total:.1f} CPU-s: on {cores} cores at least {total / cores:.1f} s a run (bus run: {wall:.1f} s)"
    )
