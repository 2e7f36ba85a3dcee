"""Does the video model rank CEM's candidates as the simulator does? The first replanning step, in-process.

    python scripts/arrange_model_ranking.py [--video-model FILE] [--tasks 6] [--checkpoint PATH]

For each of the first test tasks of the single setting (its two objects, the arm where the start has it),
CEM plans the first step with the simulator as its model (every candidate rolled out in an env of this
process, scored by the task's FLO goal), as ``flo eval arrange --model sim`` does. Every candidate it
tried is then predicted by the video model and scored the same way. Prints per task the largest true p,
the model's p of the candidate the simulator liked best, the true p of the candidate the model likes best,
and the rank correlation of the two scores (of each candidate's last frame) over all candidates: if the
simulator's best candidates fire and the model's predictions of them do not, the model hides the goal from
CEM; if the model's favourite is not the simulator's, it leads CEM elsewhere.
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
from services.planner.episode import Scored, plan_pushes
from services.planner.evaluate import single_setting_goal
from services.planner.mpc import MpcSettings
from services.planner.service import PRETRAINED, VideoPredictor, resolve_precision


def _ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x)).astype(np.float64)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big", help="dataset whose test tasks are used")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument("--video-model", default=str(PRETRAINED / "arrange" / "video.safetensors"))
    parser.add_argument("--tasks", type=int, default=6, help="the first N test tasks")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--png",
        help="write a picture: per task, the start, then the simulator's best candidate, true over predicted",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    ds = Dataset.open(args.data)
    _path, clf = load_flo("arrange", args.checkpoint)
    predictor = VideoPredictor(args.video_model, resolve_precision("auto"))
    settings = MpcSettings()
    env = ArrangeEnv(objects="test")
    rng = np.random.default_rng(args.seed)
    correlations = []
    rows: list[np.ndarray] = []
    try:
        for task in ds.tasks("test")[: args.tasks]:
            adapted, threshold, init, _shots = single_setting_goal(ds, clf, task)
            assert task.goal is not None
            start, _info = env.reset(options={"init": copy.deepcopy(init), "goal": task.goal})
            tried: list[np.ndarray] = []
            true_frames: list[np.ndarray] = []
            every_frame: list[np.ndarray] = []

            def simulate(actions: np.ndarray) -> tuple[np.ndarray, None]:
                out = np.empty((*actions.shape[:2], *start.shape), np.uint8)  # noqa: B023
                for i, candidate in enumerate(actions):
                    env.reset(options={"init": copy.deepcopy(init), "goal": task.goal})  # noqa: B023
                    for t, push in enumerate(candidate):
                        out[i, t] = env.step(push)[0]
                tried.append(actions)  # noqa: B023
                true_frames.append(out[:, -1])  # noqa: B023
                every_frame.append(out)  # noqa: B023
                return out, None

            def score(images: np.ndarray, _distances: object) -> Scored:
                return Scored(clf.score(adapted, images), is_probability=True)  # noqa: B023

            plan_pushes(settings, rng, simulate, score, None, parts=1)
            actions = np.concatenate(tried)
            p_true = clf.score(adapted, np.concatenate(true_frames))
            predicted_all = predictor.predict(start[None], np.zeros((0, 4), np.float32), actions)
            p_model = clf.score(adapted, predicted_all[:, -1])
            best_true, best_model = int(np.argmax(p_true)), int(np.argmax(p_model))
            rho = float(np.corrcoef(_ranks(p_true), _ranks(p_model))[0, 1])
            correlations.append(rho)
            true_best = np.concatenate(every_frame)[best_true]
            rows.append(
                np.concatenate(
                    [np.concatenate([start, np.zeros_like(start)], 0)]
                    + [
                        np.concatenate([true_best[t], predicted_all[best_true, t]], 0)
                        for t in range(len(true_best))
                    ],
                    1,
                )
            )
            print(
                f"{task.task_id} {task.goal['relation']:>12} thr {threshold:.2f}  {len(actions)} candidates: "
                f"true fires {int((p_true >= threshold).sum())}, predicted fires {int((p_model >= threshold).sum())}; "
                f"sim's best true p {p_true[best_true]:.2f} / predicted {p_model[best_true]:.2f}; "
                f"model's best predicted {p_model[best_model]:.2f} / true {p_true[best_model]:.2f}; rank r {rho:.2f}",
                flush=True,
            )
    finally:
        env.close()
    if args.png:
        print(f"wrote {write_png(args.png, np.concatenate(rows, 0))}")
    print(f"\nmedian rank correlation over {len(correlations)} tasks: {np.median(correlations):.2f}")


if __name__ == "__main__":
    main()
