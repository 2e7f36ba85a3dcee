"""Does what the planner's CEM expects of a push come true? Visual MPC with the learned video model, in-process.

    python scripts/arrange_plan_vs_truth.py [--video-model FILE] [--tasks 6] [--steps 8] [--checkpoint PATH]

For each of the first test tasks of the single setting, replanning steps as the planner takes them (CEM with
the default budget over the video model's predictions, scored by the task's FLO goal; the latest two frames
as context), each plan's first push executed in the simulator. Per step: the goal's p on the model's
prediction of the frame after that push (what CEM chose it for) beside p on the true frame, and the task's
distance to its relation. Prints, over all steps, the median of both and how often the prediction fires
(p at the task's threshold, as ``flo eval arrange --flo-threshold calibrated`` sets it) where the true frame
does not: if predictions promise the goal and the truth does not follow, CEM has found pushes whose
predicted frames fool the goal; if neither fires, the model does not show the goal coming.
"""

from __future__ import annotations

import argparse
import copy

import numpy as np
import torch

from common.dataset import Dataset
from services.actors.envs.arrange import ArrangeEnv
from services.classifier.service import load_flo
from services.planner.episode import Scored, goal_distance, goal_holds, plan_pushes
from services.planner.evaluate import _goal_images
from services.planner.mpc import MpcSettings, shifted
from services.planner.service import PRETRAINED, VideoPredictor, resolve_precision


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big", help="dataset whose test tasks are used")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument(
        "--video-model", default=str(PRETRAINED / "arrange" / "video.safetensors"), help="video.safetensors"
    )
    parser.add_argument("--tasks", type=int, default=6, help="the first N test tasks")
    parser.add_argument("--steps", type=int, default=8, help="replanning steps per task")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    ds = Dataset.open(args.data)
    _path, clf = load_flo("arrange", args.checkpoint)
    predictor = VideoPredictor(args.video_model, resolve_precision("auto"))
    settings = MpcSettings()
    env = ArrangeEnv(objects="test")
    rng = np.random.default_rng(args.seed)
    rows: list[tuple[float, float, float]] = []  # per step: threshold, p predicted, p true
    try:
        for task in ds.tasks("test")[: args.tasks]:
            assert task.init is not None and task.goal is not None
            shots, others = _goal_images(ds, task, 0)
            adapted = clf.adapt(shots)
            threshold = float(np.median(clf.score(adapted, others)))
            init = {"objects": [dict(o) for o in task.init["objects"][:2]], "pusher": task.init["pusher"]}
            frame, _info = env.reset(options={"init": copy.deepcopy(init), "goal": task.goal})
            frames, history, plan = [frame], np.zeros((0, 4), np.float32), None
            cells = []

            def score(images: np.ndarray, _distances: object) -> Scored:
                return Scored(clf.score(adapted, images), is_probability=True)  # noqa: B023

            for _ in range(args.steps):
                context = np.stack(frames[-2:])
                past = history[len(history) - len(context) + 1 :]

                def rollout(actions: np.ndarray) -> tuple[np.ndarray, None]:
                    return predictor.predict(context, past, actions), None  # noqa: B023

                chosen = plan_pushes(
                    settings, rng, rollout, score, None if plan is None else shifted(plan), parts=1
                )
                plan = chosen.actions
                frames.append(env.step(plan[0])[0])
                history = np.concatenate([history, plan[:1]])
                p_true = float(clf.score(adapted, frames[-1][None])[0])
                rows.append((threshold, float(chosen.scores[0]), p_true))
                distance = goal_distance(init, env.state(), task.goal)
                cells.append(f"{chosen.scores[0]:.2f}/{p_true:.2f} {distance:.2f}m")
                if goal_holds(init, env.state(), task.goal):
                    break
            print(
                f"{task.task_id} {task.goal['relation']:>12} thr {threshold:.2f}  predicted/true p, distance: "
                + ", ".join(cells),
                flush=True,
            )
    finally:
        env.close()
    r = np.array(rows)
    thr, predicted, true = r[:, 0], r[:, 1], r[:, 2]
    promised = predicted >= thr
    print(f"\n{len(r)} replanning steps over {args.tasks} tasks, video model {args.video_model}:")
    print(
        f"  the chosen push's frame: median p predicted {np.median(predicted):.2f}, true {np.median(true):.2f}"
    )
    print(
        f"  predicted to fire: {promised.sum()} steps; of those the true frame fired on {(true[promised] >= thr[promised]).sum()}"
    )
    print(f"  the true frame fired on {(true >= thr).sum()} steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
