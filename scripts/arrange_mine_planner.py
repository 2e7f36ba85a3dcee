"""Mine the arrangement goal's false positives from the planner's own episodes on *training* tasks.

    python scripts/arrange_mine_planner.py --data data/arrange-big --out data/arrange-mined \
        [--tasks 60] [--checkpoints DIR] [--steps 12] [--distractor-prob 1]

What the random placements of ``scripts/arrange_mine_poses.py`` and the made-up hard negatives (look-alikes,
midpoints, edges) miss is what the planner itself reaches: pushed objects, the arm beside them, frames it
chose because the goal liked them. This runs one MPC episode (the learned video model, FLO at the calibrated
threshold, as ``flo eval arrange`` plans) on each of ``--tasks`` training tasks, spread over the training
pairs, from a start scene drawn as the datagen draws a val or test task's (``--distractor-prob`` of them
with 1-3 distractors among the training objects). Each episode plans on after its goal fires
(``stop_on_goal: 0``), so that it meets more of what fools it. Every observation where the goal fired and
the relation did not hold becomes a negative of that task: a new dataset version (``extend_negatives``; val
and test untouched), to continue meta-training on. It prints the exploitation rate: of the observations
the goal fired on, the share the relation rejected.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.bus import add_bus_args
from common.client import forget_goal, request
from common.dataset import Dataset, Task, extend_negatives
from common.messages import FEEDBACK_WHOLE_NET
from services.actors.datagen.arrange import _init_scene
from services.actors.envs.arrange import TRAIN_OBJECTS
from services.learner.results import DEFAULT_CHECKPOINTS
from services.planner.evaluate import ArrangeEval, _adapt


def spread(tasks: list[Task], n: int) -> list[Task]:
    """``n`` tasks spread evenly over the list (the datagen lists a pair's relations together)."""
    if n >= len(tasks):
        return tasks
    return [tasks[int(i)] for i in np.linspace(0, len(tasks) - 1, n).round()]


def main(argv: list[str] | None = None) -> None:
    from flo.jobs import _eval_classifier, domain_mesh

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big")
    parser.add_argument("--out", type=Path, required=True, help="the new dataset version's directory")
    parser.add_argument("--tasks", type=int, default=60, help="training tasks, one episode each")
    parser.add_argument("--steps", type=int, default=12, help="pushes an episode")
    parser.add_argument("--distractor-prob", type=float, default=1.0, help="share of starts with distractors")
    parser.add_argument("--checkpoints", default=DEFAULT_CHECKPOINTS, help="the classifier's checkpoint dir")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tag", default="planner-mined", help="appended to the dataset id")
    add_bus_args(parser)
    args = parser.parse_args(argv)
    # the classifier flo eval starts: --checkpoints, feedback as the service's default
    args.feedback_margin, args.feedback_whole_net = 0.0, FEEDBACK_WHOLE_NET
    ds = Dataset.open(args.data)
    if ds.domain != "arrange":
        raise SystemExit(f"{args.data} is a {ds.domain} dataset, not arrange")
    rng = np.random.default_rng(args.seed)
    tasks = spread(ds.tasks("train"), args.tasks)
    spec = ArrangeEval(
        data=Path(args.data), out=args.out, methods=("flo",), flo_threshold="calibrated", seed=args.seed
    )
    budget = {"steps": args.steps, "stop_on_goal": 0}
    added: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    fired_total = wrong_total = episodes_fooled = 0
    started = time.monotonic()
    with domain_mesh(args, "arrange", classifier=_eval_classifier(args)) as (session, keys):
        todo = list(tasks)
        running: dict[str, tuple[Task, str]] = {}
        done = 0
        while todo or running:
            while todo and len(running) < spec.concurrent:
                task = todo.pop(0)
                goal = task.goal
                pool = [o for o in TRAIN_OBJECTS if o not in (goal["a"], goal["b"])]
                init = _init_scene(rng, goal, pool, args.distractor_prob)
                goal_id = _adapt(session, keys, ds, [task], "flo", spec, task.task_id)
                assert goal_id is not None
                job = {
                    "domain": "arrange",
                    "algorithm": "mpc",
                    "model": "learned",
                    "task": {"init": init, "goal": [goal]},
                    "reward": {"method": "flo", "goal_id": goal_id},
                    "seed": args.seed,
                    "name": f"mine/{task.task_id}",
                    "budget": budget,
                }
                job_id = request(session, keys.endpoint("planner", "jobs"), job)["job_id"]
                running[job_id] = (task, goal_id)
            time.sleep(0.5)
            for job_id, (task, goal_id) in list(running.items()):
                status = request(session, keys.endpoint("planner", "status"), {"job_id": job_id}, timeout=30)
                if status["state"] == "running":
                    continue
                del running[job_id]
                forget_goal(session, keys, goal_id)
                done += 1
                if status["state"] != "done":
                    print(f"[{done}/{len(tasks)}] {task.task_id}: {status['state']}: {status.get('error')}")
                    continue
                result = status["result"]
                fired = np.asarray(result["fired"], bool)
                holds = np.asarray([h[0] for h in result["holds"]], bool)
                wrong = fired & ~holds
                fired_total += int(fired.sum())
                wrong_total += int(wrong.sum())
                episodes_fooled += int(wrong.any())
                if wrong.any():
                    states = np.asarray(result["states"], np.float32)[wrong]
                    added[task.task_id] = (np.asarray(result["frames"])[wrong], states)
                print(
                    f"[{done}/{len(tasks)}] {task.task_id}: fired on {int(fired.sum())} of {len(fired)} "
                    f"observations, {int(wrong.sum())} where the relation did not hold; "
                    f"success {result['success']}  ({time.monotonic() - started:.0f} s)",
                    flush=True,
                )
    share = wrong_total / max(fired_total, 1)
    print(
        f"{len(tasks)} episodes: the goal fired on {fired_total} observations, {wrong_total} of them where the "
        f"relation did not hold (exploitation {share:.0%}); {episodes_fooled} episodes fooled"
    )
    record = {
        "script": "scripts/arrange_mine_planner.py",
        "tasks": len(tasks),
        "steps": args.steps,
        "distractor_prob": args.distractor_prob,
        "checkpoints": args.checkpoints,
        "seed": args.seed,
        "fired": fired_total,
        "false_positives": wrong_total,
    }
    if not added:
        raise SystemExit("no false positives: nothing to add")
    extended = extend_negatives(ds, args.out, added, tag=args.tag, record=record)  # the manifest keeps record
    print(
        f"{wrong_total} negatives added to {len(added)} training tasks in {extended.path} ({extended.version})"
    )


if __name__ == "__main__":
    main()
