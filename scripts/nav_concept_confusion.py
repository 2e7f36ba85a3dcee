"""Does a navigation goal know its target's shape, or only its colour?

Per test task (``--split val``: per validation task, to choose between checkpoints): FLO adapted from the 5 goal images that ``flo eval nav`` gives it, scored on positives of the
*training* tasks (other rooms, the target framed 70-90 units away), grouped by how their target kind relates
to the goal's: the same kind, the same colour and another shape, the same shape and another colour, or
neither. It prints the share of each group the goal fires on: a goal that knows shape fires on the first
and on little else.

    python scripts/nav_concept_confusion.py --data data/nav --checkpoint runs/nav-x/nav/flo.safetensors

``--probe STEPS`` also trains a linear layer for that many Adam steps on the checkpoint's frozen conv features
to name the shape of each training positive's target, and reports its accuracy on the test tasks' positives;
then the same network trained from scratch (all layers) for as many steps, which says what the architecture
can learn at all.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset, Task
from services.classifier.baselines import FloMetric
from services.classifier.cascade import goal_rewards
from services.classifier.episodes import gather
from services.classifier.flo import FloClassifier
from services.classifier.maml import augment
from services.classifier.model import GoalNet, build, to_input
from services.classifier.pretrain import feature_width
from services.classifier.service import load_flo
from services.learner.evaluate import goal_images

GROUPS = ("same kind", "same colour", "same shape", "neither")
PER_GROUP = 300  # training positives scored per group and goal


def relation(a: str, b: str) -> str:
    (colour_a, shape_a), (colour_b, shape_b) = a.split("-", 1), b.split("-", 1)
    if a == b:
        return GROUPS[0]
    return GROUPS[1] if colour_a == colour_b else GROUPS[2] if shape_a == shape_b else GROUPS[3]


def _positives_by_shape(tasks: list[Task]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    shapes = sorted({t.meta["concept"].split("-", 1)[1] for t in tasks})
    index = np.concatenate([t.positives for t in tasks])
    labels = np.concatenate(
        [[shapes.index(t.meta["concept"].split("-", 1)[1])] * len(t.positives) for t in tasks]
    )
    return index, labels, shapes


def _probe(net: GoalNet, ds: Dataset, steps: int, train_all: bool) -> float:
    """Shape accuracy on the test positives after ``steps`` Adam steps on the training positives."""
    torch.manual_seed(0)
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
    x_train, y_train, shapes = _positives_by_shape(ds.tasks("train"))
    x_test, y_test, test_shapes = _positives_by_shape(ds.tasks("test"))
    y_test = np.array([shapes.index(test_shapes[y]) for y in y_test])
    head = torch.nn.Linear(feature_width(net), len(shapes))
    params = [*head.parameters(), *(net.convs.parameters() if train_all else [])]
    net.requires_grad_(train_all)
    opt = torch.optim.Adam(params, lr=1e-3)
    for _ in range(steps):
        pick = rng.choice(len(x_train), 64)
        x = augment(to_input(gather(ds.images, x_train[pick])), gen)
        loss = F.cross_entropy(head(net(x, features_only=True)), torch.as_tensor(y_train[pick]))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        order = np.argsort(x_test)
        features = net(to_input(gather(ds.images, x_test[order])), features_only=True)
        accuracy = float((head(features).argmax(1).numpy() == y_test[order]).mean())
    return accuracy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/nav")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument("--seed", type=int, default=0, help="the goal images' seed, as flo eval nav's")
    parser.add_argument("--probe", type=int, default=0, metavar="STEPS", help="also the shape probes")
    parser.add_argument(
        "--split", default="test", choices=("val", "test"), help="whose goals (val: to choose)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    ds = Dataset.open(args.data)
    path, classifier = load_flo("nav", args.checkpoint)
    metric = FloMetric(classifier)
    train = ds.tasks("train")
    rng = np.random.default_rng(args.seed)
    print(f"{path}: share of training positives the {args.split} goal fires on, by their kind")
    print(f"task  {'target':14s}" + "".join(f"{g:>13s}" for g in GROUPS))
    shares: dict[str, list[float]] = {g: [] for g in GROUPS}
    for index, task in enumerate(ds.tasks(args.split)):
        concept = task.meta["concept"]
        goal = metric.adapt(goal_images(ds, task, args.seed))
        row = []
        for group in GROUPS:
            pool = np.concatenate(
                [t.positives for t in train if relation(concept, t.meta["concept"]) == group]
            )
            pick = np.sort(rng.choice(pool, min(PER_GROUP, len(pool)), replace=False))
            fired = goal_rewards(metric.score(goal, gather(ds.images, pick)), classifier.threshold) > 0
            shares[group].append(float(fired.mean()))
            row.append(f"{fired.mean():13.2f}")
        print(f"{index:4d}  {concept:14s}" + "".join(row), flush=True)
    print(f"mean  {'':14s}" + "".join(f"{np.mean(shares[g]):13.2f}" for g in GROUPS))
    if args.probe:
        if not isinstance(classifier, FloClassifier):
            raise SystemExit(f"{path} is an ensemble; --probe needs one net's checkpoint")
        accuracy = _probe(copy.deepcopy(classifier.net), ds, args.probe, train_all=False)
        print(f"linear shape probe on the checkpoint's conv features, {args.probe} steps: {accuracy:.3f}")
        accuracy = _probe(build(classifier.net.config, seed=0), ds, args.probe, train_all=True)
        print(f"the same net trained from scratch to name the shape, {args.probe} steps: {accuracy:.3f}")


if __name__ == "__main__":
    main()
