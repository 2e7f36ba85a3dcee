"""Does a goal's FLO score, measured against what other goals make of the same image, resist CEM better?

CEM against a rope FLO goal ends on shapes the goal accepts and the true shape rejects: curls and hooks that
every goal of the same family scores high. This script runs CEM in one process (the learner's ``RopeCem``,
the evaluation's settings, MuJoCo rollouts from each test task's start) with two rewards built from one
checkpoint and compares where each ends, by the true rope distance:

- ``flo``: the goal's own score (an ensemble's: its least convinced member's logit, each member shifted so
  that its threshold sits at 0), as the classifier service gives CEM;
- ``views``: the goal's score averaged over the final frame and ``--views`` renderings of the same final
  shape at random places in random colours, as positives are shown in meta-training: a shape that fools the
  goal only in one colour at one place earns less;
- ``contrast``: that score minus the mean (``--reference mean``) or the largest (``max``) score the same
  image gets from ``--references`` other goals, each adapted from the 5 positives of a *training* task. A
  shape every goal likes earns nothing; one only this goal likes earns its full score.

Usage: ``python scripts/rope_contrast_check.py --data data/rope --tasks 10 [--checkpoint PATH]``.
The figures go to stdout and, as JSON, to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from common.dataset import Dataset
from common.domains.rope import random_translation, rope_distance
from services.actors.datagen.rope import render_pearls
from services.actors.envs.rope import RopeEnv
from services.classifier.flo import FloEnsemble, _logit, load_classifier
from services.classifier.service import FLO_FILE, PRETRAINED
from services.learner.cem import CemSettings, RopeCem
from services.learner.evaluate import goal_images

K_SHOT = 5


def shifted_logits(clf, adapted, images: np.ndarray) -> np.ndarray:
    """The goal's score of each image in logit space, its threshold at 0 (an ensemble: the AND's)."""
    if isinstance(clf, FloEnsemble):
        members = [m.score(a, images) for m, a in zip(clf.members, adapted, strict=True)]
        return clf._shifted(members, clf._offsets_of(adapted)).min(axis=0)
    return _logit(clf.score(adapted, images)) - _logit(clf.threshold)


def rollout(env: RopeEnv, init: dict, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Final frames [B, 64, 64, 3] and pearls [B, 12, 2] of each action sequence from ``init``."""
    frames, pearls = [], []
    for seq in actions:
        image, info = env.reset(options={"init": init})
        for action in seq:
            image, _, _, _, info = env.step(action)
        frames.append(image)
        pearls.append(info["pearls"][:, :2])
    return np.stack(frames), np.stack(pearls)


def run_cem(env, task, goal, score, settings: CemSettings, seed: int) -> float:
    """CEM from the task's start with ``score(images)``; the true distance of the best-scored sample."""
    cem = RopeCem(settings, np.asarray(task.init["pearls"]), np.random.default_rng(seed))
    best_score, best_distance = -np.inf, np.nan
    for _ in range(settings.iterations):
        actions = cem.sample()
        frames, pearls = rollout(env, task.init, actions)
        scores = score(frames, pearls)
        i = int(np.argmax(scores))
        if scores[i] > best_score:
            best_score, best_distance = float(scores[i]), rope_distance(pearls[i], goal)
        cem.refit(actions, scores)
    return best_distance


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/rope")
    parser.add_argument("--checkpoint", default=str(PRETRAINED / "rope" / FLO_FILE))
    parser.add_argument("--tasks", type=int, default=10, help="the first N test tasks")
    parser.add_argument("--references", type=int, default=32, help="training goals to contrast with")
    parser.add_argument("--reference", choices=("mean", "max"), default="mean")
    parser.add_argument("--rewards", default="flo,contrast", help="of flo, contrast, views")
    parser.add_argument("--views", type=int, default=3, help="views: renderings besides the frame itself")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/rope-contrast/check.json"))
    args = parser.parse_args(argv)

    ds = Dataset.open(args.data)
    clf = load_classifier(args.checkpoint)
    settings = CemSettings()
    rng = np.random.default_rng(args.seed)
    train = ds.tasks("train")
    picked = rng.choice(len(train), size=args.references, replace=False)
    references = [clf.adapt(ds.images[train[i].positives[:K_SHOT]]) for i in picked]
    env, view_env = RopeEnv(), RopeEnv()
    view_rng = np.random.default_rng(args.seed + 1)
    rows = []
    for task in ds.tasks("test")[: args.tasks]:
        goal = np.asarray(task.goal["pearls"])
        start = rope_distance(np.asarray(task.init["pearls"]), goal)
        adapted = clf.adapt(goal_images(ds, task, args.seed))  # the 5 images `flo eval rope` shows

        def own(frames: np.ndarray, pearls=None, adapted=adapted) -> np.ndarray:
            return shifted_logits(clf, adapted, frames)

        def views(frames: np.ndarray, pearls: np.ndarray, own=own) -> np.ndarray:
            shown = [frames]
            for _ in range(args.views):
                shown.append(
                    np.stack(
                        [
                            render_pearls(view_env, random_translation(p, view_rng), view_rng)[0]
                            for p in pearls
                        ]
                    )
                )
            return np.stack([own(f) for f in shown]).mean(axis=0)

        def contrast(frames: np.ndarray, pearls=None, own=own) -> np.ndarray:
            others = np.stack([shifted_logits(clf, r, frames) for r in references])
            return own(frames) - (others.mean(axis=0) if args.reference == "mean" else others.max(axis=0))

        row = {"task": task.task_id, "start": start}
        for name in args.rewards.split(","):
            t0 = time.perf_counter()
            reward = {"flo": own, "contrast": contrast, "views": views}[name]
            final = run_cem(env, task, goal, reward, settings, args.seed)
            row[name] = final / start
            print(
                f"{task.task_id} {name}: final/start {final / start:.2f} ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
        rows.append(row)
    summary = {name: float(np.median([r[name] for r in rows])) for name in args.rewards.split(",")}
    print("median final/start:", ", ".join(f"{k} {v:.2f}" for k, v in summary.items()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows, "median": summary}, indent=1
        )
    )
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
