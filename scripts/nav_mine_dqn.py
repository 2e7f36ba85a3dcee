"""Hard negatives for the navigation classifier from what DQN with its reward finds in the training rooms.

For ``--tasks`` training tasks of ``--data`` (a seeded draw): a FLO goal adapted from 5 of the task's positives
rewards a DQN job from the task's start, over the bus, as in ``flo eval nav``. Each job reports how many of the
transitions its reward fired on the ground truth rejects (the *exploitation rate*) and returns a sample of
those frames with the agent's pose in each (budget ``keep_false_positives``). Up to ``--keep`` of them per task,
re-rendered from their pose in the task's room (which must give the frame back), become that task's own
negatives in a new dataset version (``common.dataset.extend_negatives``; val and test tasks are never
touched). Continue meta-training on it with ``flo meta-train nav --data OUT --init-from CHECKPOINT ...``.

    python scripts/nav_mine_dqn.py --data data/nav-p2 --checkpoints runs/nav-p2 --out data/nav-d1 --tag d1
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.bus import add_bus_args
from common.client import request
from common.dataset import Dataset, Task, extend_negatives
from flo.jobs import domain_mesh
from services.actors.envs.navigate import HALF_ROOM, NavigateEnv
from services.classifier.service import ClassifierConfig
from services.learner.evaluate import goal_images

CONCURRENT = 2  # jobs at once: one per navigation actor


def _pose(obs: np.ndarray) -> tuple[float, float, float]:
    """The agent's pose from the policy's observation ``[x, y] / HALF_ROOM, cos yaw, sin yaw``."""
    return float(obs[0]) * HALF_ROOM, float(obs[1]) * HALF_ROOM, math.atan2(float(obs[3]), float(obs[2]))


def _start(session: Any, keys: Any, ds: Dataset, task: Task, args: argparse.Namespace) -> str:
    """A FLO goal from 5 of the task's positives and a DQN job rewarded by it; the job's id."""
    goal = request(
        session,
        keys.endpoint("classifier", "adapt"),
        {"domain": "nav", "method": "flo", "images": goal_images(ds, task, args.seed), "name": task.task_id},
        timeout=60,
    )
    job = {
        "domain": "nav",
        "algorithm": "dqn",
        "reward": {"method": "flo", "goal_id": goal["goal_id"]},
        "task": {"init": task.init, "goal": task.goal},
        "budget": {"steps": args.steps, "keep_false_positives": args.sample},
        "seed": args.seed,
        "name": f"mine/{task.task_id}",
    }
    return str(request(session, keys.endpoint("learner", "jobs"), job)["job_id"])


def _negatives(
    env: NavigateEnv, task: Task, result: dict[str, Any], keep: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``keep`` of a job's false positives as (frames, states), each re-rendered from its pose."""
    frames, obs = np.asarray(result["false_positives"]), np.asarray(result["false_positive_obs"])
    picks = rng.choice(len(frames), min(keep, len(frames)), replace=False)
    env.reset(options={"init": task.init, "goal": task.goal})
    images, states = [], []
    for i in picks:
        image = env.set_pose(*_pose(obs[i])).copy()
        # the pose travels as float32, so a pixel may differ; a different view would be a bug
        if np.abs(image.astype(np.int16) - frames[i]).mean() > 2.0 or env.success():
            raise RuntimeError(f"{task.task_id}: a false positive does not re-render from its pose")
        images.append(image)
        states.append(env.state())
    if not images:
        return np.zeros((0, *frames.shape[1:]), np.uint8), np.zeros((0, env.state().shape[0]), np.float32)
    return np.stack(images), np.stack(states)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/nav")
    parser.add_argument("--out", type=Path, required=True, help="the new dataset version's directory")
    parser.add_argument(
        "--checkpoints",
        default="runs/classifier",
        help="the classifier's checkpoint directory (<dir>/nav/flo...)",
    )
    parser.add_argument("--tasks", type=int, default=30, help="training tasks, drawn with --seed")
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per DQN job")
    parser.add_argument("--sample", type=int, default=64, help="false positives each job returns, at most")
    parser.add_argument("--keep", type=int, default=8, help="false positives added per task, at most")
    parser.add_argument("--tag", required=True, help="appended to the dataset id (one per round)")
    parser.add_argument("--seed", type=int, default=0)
    add_bus_args(parser)
    args = parser.parse_args()
    ds = Dataset.open(args.data)
    rng = np.random.default_rng(args.seed)
    train = ds.tasks("train")
    tasks = [train[i] for i in sorted(rng.choice(len(train), min(args.tasks, len(train)), replace=False))]
    env = NavigateEnv()
    added: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    per_task: dict[str, dict[str, Any]] = {}
    classifier = ClassifierConfig(checkpoint_dir=args.checkpoints, pretrained=False)
    started = time.monotonic()
    with domain_mesh(args, "nav", classifier=classifier) as (session, keys):
        todo = list(tasks)
        running: dict[str, Task] = {}
        while todo or running:
            while todo and len(running) < CONCURRENT:
                task = todo.pop(0)
                running[_start(session, keys, ds, task, args)] = task
            time.sleep(2.0)
            for job_id, task in list(running.items()):
                status = request(session, keys.endpoint("learner", "status"), {"job_id": job_id})
                if status["state"] == "running":
                    continue
                del running[job_id]
                if status["state"] != "done":
                    raise RuntimeError(f"{task.task_id}: job {status['state']}: {status.get('error')}")
                progress, result = status["progress"], status["result"]
                images, states = _negatives(env, task, result, args.keep, rng)
                if len(images):
                    added[task.task_id] = (images, states)
                row = {
                    "rewarded": progress["rewarded"],
                    "rewarded_false": progress["rewarded_false"],
                    "greedy_success": result["success"],
                    "added": len(images),
                }
                per_task[task.task_id] = row
                share = row["rewarded_false"] / max(row["rewarded"], 1)
                print(
                    f"[{len(per_task)}/{len(tasks)}] {task.task_id}: reward fired on {row['rewarded']} transitions, "
                    f"{share:.0%} of them wrong; greedy success {row['greedy_success']}; {len(images)} added  "
                    f"({time.monotonic() - started:.0f} s)",
                    flush=True,
                )
    env.close()
    fired = sum(r["rewarded"] for r in per_task.values())
    wrong = sum(r["rewarded_false"] for r in per_task.values())
    record = {
        "checkpoints": args.checkpoints,
        "steps": args.steps,
        "keep": args.keep,
        "seed": args.seed,
        "exploitation_rate": wrong / max(fired, 1),
        "jobs": per_task,
    }
    out = extend_negatives(ds, args.out, added, tag=args.tag, record=record)
    (Path(args.out) / "mining.json").write_text(json.dumps(record, indent=1))
    solved = sum(r["greedy_success"] for r in per_task.values())
    print(
        f"{len(tasks)} training tasks, {args.steps} DQN steps each: the reward fired on {fired} transitions, "
        f"{wrong} ({wrong / max(fired, 1):.1%}) of them where the target is not in the lower third (the "
        f"exploitation rate); greedy success on {solved}; {sum(len(a[0]) for a in added.values())} negatives "
        f"added to {len(added)} tasks in {out.path} ({out.version})"
    )


if __name__ == "__main__":
    main()
