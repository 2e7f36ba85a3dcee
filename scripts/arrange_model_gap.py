"""Does the goal fire on what the video model predicts where the true push reaches the goal?

    python scripts/arrange_model_gap.py [--tasks 20] [--video-model PATH ...] [--checkpoint PATH]

For each test task of the single setting (its two objects, the arm where the start has it), pushes aimed by
the true state carry object ``a`` toward a place inside the relation to ``b`` (sampled as the dataset samples
positives), closed loop in the simulator, up to ``--pushes``. Each frame is scored by the task's FLO goal at
the threshold ``flo eval arrange --flo-threshold calibrated`` gives it (the median p of the task's 10
held-out success images). Beside each true frame, each video model's prediction of it: one step from the true
frame before, and open loop from the start through every push so far, as CEM sees a plan of that many
pushes. Prints, over the tasks whose pushes reached the relation, how many of their final frames fire and
the median p, on the true frame and on each prediction: if the goal fires on the true frames and not on the predicted ones, the model
hides the goal from the planner; if neither fires, the classifier does.
"""

from __future__ import annotations

import argparse
import copy

import numpy as np
import torch

from common.dataset import Dataset
from services.actors.datagen.arrange import _offset_in
from services.actors.envs.arrange import ArrangeEnv
from services.classifier.service import load_flo
from services.planner.episode import goal_distance, goal_holds
from services.planner.evaluate import single_setting_goal
from services.planner.service import PRETRAINED
from services.planner.video_data import CONTACT, PUSH_LENGTH, PUSH_REACH
from services.planner.video_model import load_video_model, predict_images

BEHIND = 0.06  # m: a push starts this far behind the object's centre


def aimed_push(a: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The push from behind ``a`` toward ``target`` (table xy, m) that would leave it there."""
    gap = target - a
    direction = gap / max(float(np.linalg.norm(gap)), 1e-9)
    start = np.clip(a - BEHIND * direction, -PUSH_REACH, PUSH_REACH)
    length = min(float(np.linalg.norm(gap)) + BEHIND - CONTACT, PUSH_LENGTH)
    return np.clip(np.r_[start / PUSH_REACH, direction * length / PUSH_LENGTH], -1.0, 1.0).astype(np.float32)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big", help="dataset whose test tasks are used")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument(
        "--video-model",
        nargs="+",
        default=[str(PRETRAINED / "arrange" / "video.safetensors")],
        help="video.safetensors files to compare (default: the shipped one)",
    )
    parser.add_argument("--tasks", type=int, default=20, help="the first N test tasks")
    parser.add_argument("--pushes", type=int, default=4, help="aimed pushes per task, at most")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    ds = Dataset.open(args.data)
    _path, clf = load_flo("arrange", args.checkpoint)
    models = [load_video_model(p)[0] for p in args.video_model]
    env = ArrangeEnv(objects="test")
    rng = np.random.default_rng(0)
    # per task whose pushes reached the relation: its threshold, p of the true final frame, then p of each
    # model's prediction of it (one step, open loop)
    holding: list[list[float]] = []
    try:
        for task in ds.tasks("test")[: args.tasks]:
            adapted, threshold, init, _shots = single_setting_goal(ds, clf, task)
            assert task.goal is not None
            ia = [o["id"] for o in init["objects"]].index(task.goal["a"])
            target = np.asarray(init["objects"][1 - ia]["pos"]) + _offset_in(rng, task.goal["relation"])
            frame, _info = env.reset(options={"init": copy.deepcopy(init), "goal": task.goal})
            frames, actions = [frame], []
            for _ in range(args.pushes):
                state = env.state()
                if goal_holds(init, state, task.goal):
                    break
                actions.append(aimed_push(np.asarray(state[2 * ia : 2 * ia + 2]), target))
                frames.append(env.step(actions[-1])[0])
            if not actions:
                print(f"{task.task_id}: the relation holds at the start")
                continue
            acts = np.stack(actions)
            t = len(acts)
            predicted = []  # per model: (one step [t], open loop [t]) frames
            for model in models:
                one = predict_images(model, np.stack(frames[:-1])[:, None], acts[:, None])[:, 0]
                open_loop = predict_images(model, np.stack(frames[:1])[None], acts[None])[0]
                predicted.append((one, open_loop))
            p_true = clf.score(adapted, np.stack(frames[1:]))
            p_pred = [(clf.score(adapted, one), clf.score(adapted, ol)) for one, ol in predicted]
            state = env.state()
            distance = goal_distance(init, state, task.goal)
            holds = goal_holds(init, state, task.goal)
            cells = " ".join(
                f"{p_true[k]:.2f}/" + "/".join(f"{a[k]:.2f},{b[k]:.2f}" for a, b in p_pred) for k in range(t)
            )
            print(
                f"{task.task_id} {task.goal['relation']:>12} thr {threshold:.2f}  {t} pushes, final distance "
                f"{distance:.3f} m{' (holds)' if holds else ''}  p true/(1-step,open)...: {cells}",
                flush=True,
            )
            if holds:
                holding.append(
                    [threshold, float(p_true[-1]), *(float(x[-1]) for pair in p_pred for x in pair)]
                )
    finally:
        env.close()
    if not holding:
        print("no task reached its relation")
        return 1
    h = np.array(holding)
    thr = h[:, 0]
    print(f"\n{len(h)} tasks whose pushes reached the relation; on their final frame:")
    print(f"  true frame: fires on {(h[:, 1] >= thr).sum()} of {len(h)}, median p {np.median(h[:, 1]):.2f}")
    for i, path in enumerate(args.video_model):
        for j, kind in enumerate(("one step", "open loop")):
            col = h[:, 2 + 2 * i + j]
            print(
                f"  {path}, {kind}: fires on {(col >= thr).sum()} of {len(h)}, median p {np.median(col):.2f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
