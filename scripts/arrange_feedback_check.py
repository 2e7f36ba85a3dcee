"""How one "not the goal" label corrects an arrangement goal, in process (no bus), the way ``flo eval arrange
--methods flo-queried --flo-threshold calibrated`` corrects it: for each test task of ``--data``, the goal is
adapted from the evaluation's 5 goal images with the calibrated threshold (the median P(goal) of the task's
10 held-out success images). Its false positive is the task's own negative it scores highest, where that
fires. That image is labelled 0 and the goal corrected (``FloClassifier.refine``) two ways: the head alone, on
conv features computed once (the service's way for rope and navigation), and every layer (``whole_net``,
its way for arrangement: ``ClassifierConfig.feedback_whole_net``).

Printed per way: corrections settled (every image on its side), the false positive rejected, the share of
the 5 examples and of the 10 held-out success images that still fire afterwards (mean; the held-out ones
fire on half before, by the threshold's rule), and the seconds a correction took (median, one thread).

    python scripts/arrange_feedback_check.py --data data/arrange-big
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset
from services.classifier.flo import FloClassifier
from services.classifier.service import load_flo
from services.planner.evaluate import _goal_images

WAYS = {"head only": False, "every layer": True}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/arrange-big")
    parser.add_argument("--checkpoint", help="default: runs/classifier's arrange FLO, else the shipped one")
    parser.add_argument("--seed", type=int, default=0, help="the evaluation's goal-image choice")
    args = parser.parse_args()
    torch.set_num_threads(1)
    path, clf = load_flo("arrange", args.checkpoint)
    assert isinstance(clf, FloClassifier), "an ensemble is corrected per member; this checks one net"
    ds = Dataset.open(args.data)
    rows: dict[str, list[tuple[bool, bool, float, float, float]]] = {way: [] for way in WAYS}
    fooled = 0
    tasks = ds.tasks("test")
    for task in tasks:
        examples, held_out = _goal_images(ds, task, args.seed)
        adapted = clf.adapt(examples)
        threshold = float(np.median(clf.score(adapted, held_out)))
        negatives = ds.images[ds.negatives(task)]
        p_neg = clf.score(adapted, negatives)
        worst = int(np.argmax(p_neg))
        if p_neg[worst] < threshold:
            continue
        fooled += 1
        image = negatives[worst : worst + 1]
        for way, whole_net in WAYS.items():
            started = time.perf_counter()
            refined, _steps, p_all = clf.refine(
                adapted, examples, image, np.array([0]), threshold, whole_net=whole_net
            )
            seconds = time.perf_counter() - started
            settled = bool((p_all[:-1] >= threshold).all() and p_all[-1] < threshold)
            rejected = bool(p_all[-1] < threshold)
            kept = float(np.mean(p_all[:-1] >= threshold))
            recall = float(np.mean(clf.score(refined, held_out) >= threshold))
            rows[way].append((settled, rejected, kept, recall, seconds))
    print(
        f"checkpoint {path}; {len(tasks)} test tasks of {args.data}, {fooled} with an own negative that fires"
    )
    print(
        "| correction | settled | false positive rejected | examples still firing | held-out positives firing "
        "| s |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for way, got in rows.items():
        if not got:
            continue
        columns = [np.array(c) for c in zip(*got, strict=True)]
        n_settled, n_rejected, examples_firing, held_out_firing, took = columns
        print(
            f"| {way} | {n_settled.sum()}/{len(got)} | {n_rejected.sum()}/{len(got)} | "
            f"{examples_firing.mean():.2f} | {held_out_firing.mean():.2f} | {np.median(took):.2f} |"
        )


if __name__ == "__main__":
    main()
