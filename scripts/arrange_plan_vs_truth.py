"""Does what the planner's CEM expects of a push come true? Visual MPC with the learned video model, in-process.

    python scripts/arrange_plan_vs_truth.py [--video-model FILE ...] [--tasks 6] [--steps 8] [--checkpoint PATH]

For each of the first test tasks of the single setting, replanning steps as the planner takes them (CEM with
the default budget over the video model's predictions, scored by the task's FLO goal; the latest two frames
as context), each plan's first push executed in the simulator. Per step: the goal's p on the model's
prediction of the frame after that push (what CEM chose it for) beside p on the true frame, and the task's
distance to its relation. Prints, over all steps, the median of both and how often the prediction fires
(p at the task's threshold, as ``flo eval arrange --flo-threshold calibrated`` sets it) where the true frame
does not: if predictions promise the goal and the truth does not follow, CEM has found pushes whose
predicted frames fool the goal; if neither fires, the model does not show the goal coming.

With several video models, each candidate is predicted by all of them and scored by the least of the goal's
p over their frames (a push counts only as far as every model shows it reaching the goal), the first
model's frames standing for the plan.

``--keep-objects`` discounts the goal's p on a predicted frame by how much of the objects it still shows:
p times (object pixels predicted / object pixels in the latest true frame, at most 1) squared, object pixels
being the saturated ones (the table and the arm are grey). A model that blurs an object away under the arm
makes a frame the goal may like better than any it can reach (the picture ``--png`` writes shows it).
"""

from __future__ import annotations

import argparse
import copy

import numpy as np
import torch

from common.dataset import Dataset
from common.files import write_png
from services.actors.envs.arrange import ArrangeEnv
from services.classifier.service import load_flo
from services.planner.episode import Scored, goal_distance, goal_holds, plan_pushes
from services.planner.evaluate import single_setting_goal
from services.planner.mpc import MpcSettings, shifted
from services.planner.service import PRETRAINED, VideoPredictor, resolve_precision

SATURATED = 76  # max - min of a pixel's RGB (uint8) above which it is an object's, not the table's or arm's


def object_pixels(images: np.ndarray) -> np.ndarray:
    """uint8 [N, H, W, 3] -> float [N]: how many pixels of each image are saturated (the objects')."""
    spread = images.max(-1).astype(np.int16) - images.min(-1)
    return (spread > SATURATED).reshape(len(images), -1).sum(1).astype(np.float64)


def _strip(goal: np.ndarray, pictures: list[tuple[np.ndarray, np.ndarray]], steps: int) -> np.ndarray:
    """A goal image beside each step's predicted frame (top) over its true frame (bottom), uint8 RGB."""
    blank = np.zeros_like(goal)
    columns = [np.concatenate([goal, blank], 0)]
    for predicted, true in pictures + [(blank, blank)] * (steps - len(pictures)):
        columns.append(np.concatenate([predicted, true], 0))
    return np.concatenate(columns, 1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big", help="dataset whose test tasks are used")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument(
        "--video-model",
        nargs="+",
        default=[str(PRETRAINED / "arrange" / "video.safetensors")],
        help="video.safetensors files (several: scored by the least p over their predictions)",
    )
    parser.add_argument("--tasks", type=int, default=6, help="the first N test tasks")
    parser.add_argument("--steps", type=int, default=8, help="replanning steps per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--keep-objects", action="store_true", help="discount p on predicted frames that lost object pixels"
    )
    parser.add_argument(
        "--png", help="write a picture: per task, a goal image, then each step's predicted over true frame"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    ds = Dataset.open(args.data)
    _path, clf = load_flo("arrange", args.checkpoint)
    predictors = [VideoPredictor(path, resolve_precision("auto")) for path in args.video_model]
    settings = MpcSettings()
    env = ArrangeEnv(objects="test")
    rng = np.random.default_rng(args.seed)
    rows: list[tuple[float, float, float]] = []  # per step: threshold, p predicted, p true
    strips: list[np.ndarray] = []
    try:
        for task in ds.tasks("test")[: args.tasks]:
            adapted, threshold, init, shots = single_setting_goal(ds, clf, task)
            assert task.goal is not None
            frame, _info = env.reset(options={"init": copy.deepcopy(init), "goal": task.goal})
            frames, history, plan = [frame], np.zeros((0, 4), np.float32), None
            cells = []
            pictures: list[tuple[np.ndarray, np.ndarray]] = []

            def score(images: np.ndarray, others: np.ndarray | None) -> Scored:
                p = clf.score(adapted, images)  # noqa: B023
                for more in [] if others is None else others:  # the other models' frames of the same pushes
                    p = np.minimum(p, clf.score(adapted, more.reshape(images.shape)))  # noqa: B023
                if args.keep_objects:
                    kept = object_pixels(images) / max(1.0, float(object_pixels(frames[-1][None])[0]))  # noqa: B023
                    p = p * np.minimum(kept, 1.0) ** 2
                return Scored(p, is_probability=True)

            for _ in range(args.steps):
                context = np.stack(frames[-2:])
                past = history[len(history) - len(context) + 1 :]

                def rollout(actions: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
                    out = [m.predict(context, past, actions) for m in predictors]  # noqa: B023
                    # the planner's second value is the sim's distances; here it carries the other frames
                    return out[0], (np.stack(out[1:]) if len(out) > 1 else None)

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
                pictures.append((chosen.predicted[0], frames[-1]))
                if goal_holds(init, env.state(), task.goal):
                    break
            strips.append(_strip(shots[0], pictures, args.steps))
            print(
                f"{task.task_id} {task.goal['relation']:>12} thr {threshold:.2f}  predicted/true p, distance: "
                + ", ".join(cells),
                flush=True,
            )
    finally:
        env.close()
    if args.png:
        write_png(args.png, np.concatenate(strips, 0))
    r = np.array(rows)
    thr, predicted, true = r[:, 0], r[:, 1], r[:, 2]
    promised = predicted >= thr
    print(f"\n{len(r)} replanning steps over {args.tasks} tasks, video models {', '.join(args.video_model)}:")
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
