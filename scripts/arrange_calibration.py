"""Where ``--flo-threshold calibrated`` puts each arrangement test goal's threshold, and its pair partner's.

    python scripts/arrange_calibration.py [--data data/arrange-big] [--checkpoint PATH] [--fires 0.5]

For each test task: the FLO goal adapted from its 5 goal images (seed 0), the p of its 10 held-out success
images, the threshold they give (the p that ``--fires`` of them reach; 0.5 is their median, the rule
until ``flo eval``'s default became 0.3), and the threshold of the other task of its pair. A compound goal
of the sequence setting fires at the mean of its two subgoals' thresholds, so where the two differ, one
subgoal fires at a threshold that is not its own.
"""

from __future__ import annotations

import argparse

import numpy as np

from common.dataset import Dataset
from services.classifier.service import load_flo
from services.planner.evaluate import _goal_images, _partner, calibrated_threshold


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big", help="dataset whose test tasks are used")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument("--fires", type=float, default=0.5, help="share of the held-out images that fire")
    parser.add_argument("--gap", type=float, default=0.02, help="partners this close count as alike")
    args = parser.parse_args(argv)
    ds = Dataset.open(args.data)
    _path, clf = load_flo("arrange", args.checkpoint)
    tests = ds.tasks("test")
    thresholds = {}
    for task in tests:
        shots, others = _goal_images(ds, task, 0)
        p = np.sort(clf.score(clf.adapt(shots), others))
        thresholds[task.task_id] = calibrated_threshold(p, args.fires)
        print(f"{task.task_id} {task.goal}: held-out p {[round(float(x), 2) for x in p]}")
    alike = 0
    for task in tests:
        own, partner = thresholds[task.task_id], thresholds[_partner(tests, task).task_id]
        alike += abs(own - partner) <= args.gap + 1e-9
        compound = (own + partner) / 2
        print(
            f"{task.task_id}: threshold {own:.3f}, its partner's {partner:.3f}, the compound's {compound:.3f}"
        )
    values = np.array(list(thresholds.values()))
    print(
        f"thresholds {values.min():.2f}-{values.max():.2f} (median {np.median(values):.2f}); "
        f"{int((values >= 0.85).sum())} of {len(values)} at 0.85 or more; "
        f"{alike} of {len(values)} within {args.gap} of their partner's"
    )


if __name__ == "__main__":
    main()
