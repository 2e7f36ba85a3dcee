"""Where a navigation goal's reward fires in its room: FLO adapted from the 5 goal images that
``flo eval nav`` gives the task, scored on poses drawn over the whole room.

Per test task (``--split`` for another split's rooms): the share of success poses (target in the lower third of the view) the goal rewards
(recall), the share of other poses it rewards (false-positive rate), and the precision over all the poses
drawn, which is what a DQN run meets: a reward that fires in many places a policy can reach teaches it to go
there instead of to the target.

    python scripts/nav_reward_map.py --data data/nav --poses 2000

``--feedback N`` measures what a correction does (what ``flo eval nav --methods flo-queried`` sends): the
poses are split in two halves; N of the first half's frames the goal fires on, drawn uniformly, are labelled
by the true success and sent through the classifier's feedback correction; recall and false-positive rate are
then measured on the second half, before and after.

    python scripts/nav_reward_map.py --data data/nav --poses 2000 --feedback 64

``--walks`` draws the room poses from random walks out of the task's start instead (30-step episodes, each
random action held for 4 steps on average, as ez-greedy exploration holds them): the views a DQN run meets first, where
a false positive near the start can keep it from ever looking further (``flo eval nav`` reports trials whose
policy never came nearer the target than its start).

``--sheet PNG`` draws one row per test task: its 5 goal images, then the room poses it rewards most among those
that are no success (its likeliest exploits), each with its probability. The printed table then also gives
the median probability of the rewarded false and true poses: a higher threshold only helps where they differ.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset
from services.actors.envs.navigate import Layout, NavigateEnv, pose_free, random_free_pose, random_walk_poses
from services.classifier.baselines import FloMetric
from services.classifier.cascade import goal_rewards
from services.classifier.service import load_flo
from services.learner.evaluate import goal_images


def _poses(
    env: NavigateEnv, layout: Layout, n: int, rng: np.random.Generator
) -> list[tuple[float, float, float]]:
    """``n`` free poses over the room, then n // 4 success poses (facing the target from 40-90 units)."""
    tx, ty = layout.xy[0]
    room = [random_free_pose(layout, rng) for _ in range(n)]
    near: list[tuple[float, float, float]] = []
    while len(near) < n // 4:
        d, bearing = rng.uniform(40, 90), rng.uniform(-math.pi, math.pi)
        x, y = tx + d * math.cos(bearing), ty + d * math.sin(bearing)
        yaw = math.atan2(ty - y, tx - x) + rng.uniform(-0.4, 0.4)
        if pose_free(layout, x, y):
            near.append((float(x), float(y), float(yaw)))
    return room + near


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/nav")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument("--poses", type=int, default=2000, help="poses drawn over the room per task")
    parser.add_argument("--seed", type=int, default=0, help="the goal images' seed, as flo eval nav's")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"), help="whose rooms")
    parser.add_argument("--tasks", type=int, help="only the split's first N tasks")
    parser.add_argument("--walks", action="store_true", help="room poses from random walks out of the start")
    parser.add_argument("--feedback", type=int, default=0, help="labels per correction (0: no correction)")
    parser.add_argument("--sheet", help="PNG of each task's goal images beside its top false positives")
    parser.add_argument("--sheet-columns", type=int, default=8, help="false positives per task on the sheet")
    args = parser.parse_args()
    rows: list[np.ndarray] = []
    ds = Dataset.open(args.data)
    path, classifier = load_flo("nav", args.checkpoint)
    metric = FloMetric(classifier)
    env = NavigateEnv()
    rng = np.random.default_rng(args.seed)
    where = "poses on random walks from the start" if args.walks else "room poses"
    print(f"{path}; {args.poses} {where} + {args.poses // 4} success poses per task")
    if args.feedback:
        print(f"correction: {args.feedback} labels from half the poses; measured on the other half")
        print("task  recall before -> after  false-pos rate before -> after  labels (false)  steps")
    else:
        print("task  recall  false-pos rate  precision (room poses)  median p: false / true rewarded")
    for index, task in enumerate(ds.tasks(args.split)[: args.tasks]):
        env.reset(options={"init": task.init, "goal": task.goal})
        layout = env.layout
        poses = _poses(env, layout, args.poses, rng)
        if args.walks:
            poses[: args.poses] = random_walk_poses(env, task.init, task.goal, args.poses, rng)
        frames = np.stack([env.set_pose(*p).copy() for p in poses])
        success = np.array([_success(env, p) for p in poses])
        examples = goal_images(ds, task, args.seed)
        goal = metric.adapt(examples)
        scores = metric.score(goal, frames)
        fired = goal_rewards(scores, classifier.threshold) > 0
        if args.feedback:
            _correct(classifier, goal, examples, frames, success, fired, args.feedback, index, rng)
            continue
        room = np.arange(len(poses)) < args.poses
        recall = fired[success].mean() if success.any() else float("nan")
        fpr = fired[~success].mean()
        hits = fired & room
        precision = (hits & success).sum() / max(hits.sum(), 1)
        p = np.asarray(scores.confidence, dtype=np.float64)
        false_p, true_p = p[fired & ~success], p[fired & success]
        medians = " / ".join(f"{np.median(v):.2f}" if len(v) else "-" for v in (false_p, true_p))
        print(
            f"{index:4d}  {recall:6.2f}  {fpr:14.3f}  {precision:9.2f}  ({hits.sum()} fired)  {medians}",
            flush=True,
        )
        if args.sheet:
            worst = np.flatnonzero(fired & ~success)
            worst = worst[np.argsort(-p[worst])][: args.sheet_columns]
            rows.append(_sheet_row(examples, frames[worst], p[worst], args.sheet_columns))
    env.close()
    if args.sheet and rows:
        import matplotlib.image

        matplotlib.image.imsave(args.sheet, np.concatenate(rows, axis=0))
        print(f"sheet: {args.sheet} (rows: test tasks; 5 goal images, then false positives by probability)")


def _sheet_row(goal: np.ndarray, false_pos: np.ndarray, probs: np.ndarray, columns: int) -> np.ndarray:
    """One strip: the goal images, a gap, then the false positives, each with a bar for its probability along
    its bottom edge (the bar's length is p), blank where there are fewer than ``columns``."""
    size = goal.shape[1]
    tiles = [*goal, np.full_like(goal[0], 255)]
    for k in range(columns):
        tile = false_pos[k].copy() if k < len(false_pos) else np.full_like(goal[0], 40)
        if k < len(false_pos):
            tile[-3:, :] = 0
            tile[-3:, : round(float(probs[k]) * size)] = (255, 60, 60)
        tiles.append(tile)
    return np.concatenate([np.pad(t, ((1, 1), (1, 1), (0, 0)), constant_values=255) for t in tiles], axis=1)


def _correct(
    classifier: Any,
    goal: Any,
    examples: np.ndarray,
    frames: np.ndarray,
    success: np.ndarray,
    fired: np.ndarray,
    n: int,
    index: int,
    rng: np.random.Generator,
) -> None:
    """Correct ``goal`` with ``n`` labelled frames it fires on (first half); measure on the second half."""
    half = rng.permutation(len(frames)) < len(frames) // 2
    asked = np.flatnonzero(half & fired)
    asked = rng.permutation(asked)[:n]
    labels = success[asked].astype(np.int64)
    params, steps, _ = classifier.refine(goal, examples, frames[asked], labels, classifier.threshold)
    after = classifier.reward(classifier.score(params, frames[~half])) > 0
    before, truth = fired[~half], success[~half]
    print(
        f"{index:4d}  {before[truth].mean():6.2f} -> {after[truth].mean():4.2f}  "
        f"{before[~truth].mean():17.3f} -> {after[~truth].mean():5.3f}  "
        f"{len(asked):6d} ({int((labels == 0).sum())})  {steps:5d}",
        flush=True,
    )


def _success(env: NavigateEnv, pose: tuple[float, float, float]) -> bool:
    env.pose = pose
    return env.success()


if __name__ == "__main__":
    main()
