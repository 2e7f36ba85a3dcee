"""How well one feedback label corrects a fooled rope goal, in process (no bus): for each of the first
``--tasks`` test tasks of ``--data``, a goal adapted from 5 positives with its threshold set just under the
negative it likes best among those it scores below its examples (so that negative fools it), corrected with
that image labelled 0 (``FloClassifier.refine``). Printed: the corrective steps (median, max), how many
corrections settled, and how the share of the task's other positives that fire changed (mean).

    python scripts/feedback_quality.py --data data/rope
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset
from services.classifier.service import load_flo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/rope")
    parser.add_argument("--checkpoint", help="default: runs/classifier's rope FLO, else the shipped one")
    parser.add_argument("--tasks", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(1)
    path, clf = load_flo("rope", args.checkpoint)
    ds = Dataset.open(args.data)
    steps, settled, change = [], 0, []
    for task in ds.tasks("test")[: args.tasks]:
        examples, others = ds.images[task.positives[:5]], ds.images[task.positives[5:]]
        negatives = ds.images[ds.negatives(task)]
        adapted = clf.adapt(examples)
        p_neg, p_pos = clf.score(adapted, negatives), clf.score(adapted, examples)
        below = np.where(p_neg < p_pos.min())[0]
        fooling = int(below[np.argmax(p_neg[below])])
        threshold = float(p_neg[fooling]) * 0.999
        before = np.mean(clf.score(adapted, others) >= threshold)
        refined, n, _ = clf.refine(
            adapted, examples, negatives[fooling : fooling + 1], np.array([0]), threshold
        )
        steps.append(n)
        settled += bool(clf.score(refined, negatives[fooling : fooling + 1])[0] < threshold)
        change.append(np.mean(clf.score(refined, others) >= threshold) - before)
    print(f"checkpoint {path}; {len(steps)} test tasks of {args.data}")
    print(
        f"corrective steps: median {np.median(steps):.0f}, max {max(steps)}; false positive rejected {settled}/{len(steps)}"
    )
    print(f"share of the other positives firing: mean change {np.mean(change):+.3f}")


if __name__ == "__main__":
    main()
