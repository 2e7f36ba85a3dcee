"""Hard negatives for the navigation classifier from its own false positives in the training rooms.

For each training task of ``--data``: the FLO goal adapted from 5 of the task's positives scores ``--poses``
poses drawn over the task's room (any place, any heading: walls and corners close up included, the views a
DQN policy finds when it looks for what fires); up to ``--keep`` of those it rewards while the target is not
in the lower third of the view become the task's own negatives in a new dataset version
(``common.dataset.extend_negatives``; val and test tasks are never touched). Continue meta-training on it
with ``flo meta-train nav --data OUT --init-from CHECKPOINT --meta-lr 3e-4 ...``.

    python scripts/nav_mine_poses.py --data data/nav --out data/nav-p1
    python scripts/nav_mine_poses.py --data data/nav-p1 --out data/nav-p2 --tag p2 --seed 1 \
        --checkpoint runs/nav-p1/nav/flo.safetensors

``--walks`` draws the poses from random walks out of each task's start instead
(``services.actors.envs.navigate.random_walk_poses``): a false positive there is what a DQN run meets before it
has looked further, and can hold it for the whole run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset, extend_negatives
from services.actors.envs.navigate import NavigateEnv, random_free_pose, random_walk_poses
from services.classifier.baselines import FloMetric
from services.classifier.cascade import goal_rewards
from services.classifier.service import load_flo
from services.learner.evaluate import goal_images


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/nav")
    parser.add_argument("--out", type=Path, required=True, help="the new dataset version's directory")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument("--poses", type=int, default=1000, help="room poses scored per training task")
    parser.add_argument("--keep", type=int, default=8, help="false positives kept per task, at most")
    parser.add_argument(
        "--walks",
        action="store_true",
        help="draw the poses from random walks out of each task's start (what a policy meets first)",
    )
    parser.add_argument("--seed", type=int, default=0, help="the poses' draw (another per round)")
    parser.add_argument("--tag", default="p1", help="appended to the dataset id (one per round)")
    args = parser.parse_args()
    ds = Dataset.open(args.data)
    path, classifier = load_flo("nav", args.checkpoint)
    metric = FloMetric(classifier)
    env = NavigateEnv()
    rng = np.random.default_rng(args.seed)
    added: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    tasks = ds.tasks("train")
    fired_total = false_total = 0
    for index, task in enumerate(tasks):
        env.reset(options={"init": task.init, "goal": task.goal})
        if args.walks:
            poses = random_walk_poses(env, task.init, task.goal, args.poses, rng)
        else:
            poses = [random_free_pose(env.layout, rng) for _ in range(args.poses)]
        frames, states, success = [], [], []
        for pose in poses:
            frames.append(env.set_pose(*pose).copy())
            states.append(env.state())
            success.append(env.success())
        goal = metric.adapt(goal_images(ds, task, args.seed))
        fired = goal_rewards(metric.score(goal, np.stack(frames)), classifier.threshold) > 0
        false = np.flatnonzero(fired & ~np.array(success))
        fired_total += int(fired.sum())
        false_total += len(false)
        if len(false):
            picks = rng.choice(false, min(args.keep, len(false)), replace=False)
            added[task.task_id] = (np.stack([frames[i] for i in picks]), np.stack([states[i] for i in picks]))
        if (index + 1) % 10 == 0:
            print(
                f"[{index + 1}/{len(tasks)}] false positives so far {false_total} of {fired_total} fired",
                flush=True,
            )
    env.close()
    record = {
        "checkpoint": str(path),
        "poses_per_task": args.poses,
        "walks": args.walks,
        "keep": args.keep,
        "seed": args.seed,
    }
    out = extend_negatives(ds, args.out, added, tag=args.tag, record=record)
    rate = false_total / max(fired_total, 1)
    print(
        f"{len(tasks)} training tasks, {args.poses} poses each: the goal fired on {fired_total}, of them "
        f"{false_total} ({rate:.0%}) with the target out of place; {sum(len(a[0]) for a in added.values())} "
        f"negatives added to {len(added)} tasks in {out.path} ({out.version})"
    )


if __name__ == "__main__":
    main()
