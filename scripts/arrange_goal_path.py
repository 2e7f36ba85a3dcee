"""How an arrangement goal's FLO probability changes on the way to the goal: a planner's cost can only be
climbed if it rises before the relation holds.

    python scripts/arrange_goal_path.py [--tasks 10] [--points 9] [--checkpoint PATH]

For each test task (two objects of its start scene, the arm where the start has it), object ``a`` is placed
at ``--points`` positions on the straight line from its start to a position inside the relation (sampled as
the dataset samples positives), without simulation; each scene is rendered and scored by the goal adapted from
the task's 5 goal images (the ones ``flo eval arrange`` uses at seed 0). Prints p and the relation's distance
(0: it holds) at each point. Then, as a check that the goal does not react to the arm alone, p over
``--pushes`` random pushes from the start that moved no object (so the relation is what it was).
"""

from __future__ import annotations

import argparse
import copy

import numpy as np
import torch

from common.dataset import Dataset
from services.actors.datagen.arrange import _offset_in
from services.actors.envs.arrange import ArrangeEnv
from services.classifier.flo import FloClassifier, goal_probs
from services.classifier.service import FLO_FILE, PRETRAINED
from services.planner.episode import goal_distance
from services.planner.evaluate import _goal_images


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big", help="dataset whose test tasks are used")
    parser.add_argument("--checkpoint", default=str(PRETRAINED / "arrange" / FLO_FILE), help="FLO checkpoint")
    parser.add_argument("--tasks", type=int, default=10, help="the first N test tasks")
    parser.add_argument(
        "--points", type=int, default=9, help="positions on each path, start and end included"
    )
    parser.add_argument("--pushes", type=int, default=40, help="random pushes from each start (arm check)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    ds = Dataset.open(args.data)
    clf = FloClassifier.from_checkpoint(args.checkpoint)
    env = ArrangeEnv(objects="test")
    rng = np.random.default_rng(0)
    print(f"threshold {clf.threshold:.2f}")
    try:
        for task in ds.tasks("test")[: args.tasks]:
            assert task.init is not None and task.goal is not None
            adapted = clf.adapt(_goal_images(ds, task, 0)[0])
            init = {"objects": [dict(o) for o in task.init["objects"][:2]], "pusher": task.init["pusher"]}
            ia = [o["id"] for o in init["objects"]].index(task.goal["a"])
            start = np.asarray(init["objects"][ia]["pos"])
            end = np.asarray(init["objects"][1 - ia]["pos"]) + _offset_in(rng, task.goal["relation"])
            frames, distances = [], []
            for t in np.linspace(0.0, 1.0, args.points):
                scene = copy.deepcopy(init)
                scene["objects"][ia]["pos"] = list(start + t * (end - start))
                env.reset(options={"init": scene, "goal": task.goal})
                frames.append(env.render())
                distances.append(goal_distance(scene, env.state(), task.goal))
            p = goal_probs(clf.net, adapted, np.stack(frames))
            print(
                f"{task.task_id} {task.goal['relation']:>12}  p: "
                + " ".join(f"{x:.2f}" for x in p)
                + "  | distance: "
                + " ".join(f"{x:.2f}" for x in distances)
            )
            still = []
            for _ in range(args.pushes):
                env.reset(options={"init": init, "goal": task.goal})
                before = env.state()[:4].copy()  # the two objects' xy
                frame = env.step(rng.uniform(-1.0, 1.0, 4).astype(np.float32))[0]
                if np.abs(env.state()[:4] - before).max() < 0.002:
                    still.append(frame)
            if still:
                q = goal_probs(clf.net, adapted, np.stack(still))
                print(f"    arm only: {len(still)} pushes moved nothing, p {q.min():.3f}-{q.max():.3f}")
    finally:
        env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
