"""Do the arrangement net's features say where each *shape* is, on held-out objects? A linear probe.

    python scripts/arrange_shape_probe.py [--checkpoint PATH] [--data data/arrange-big]
    python scripts/arrange_shape_probe.py --pretrain 2000 --pretrain-target shape   # a fresh net instead

The goal of a pair of one colour fires on the pair swapped (``scripts/arrange_swap_check.py``). Either the
conv features the head reads (the soft-argmax points, at the checkpoint's meta-learned initial parameters)
do not tell the two shapes' places apart, or they do and the goal does not use them. This fits a ridge
regression from those features to the table position of the object of each shape, on the training images
without distractors (``services.classifier.pretrain.position_labels``), and reports its error on the test
images without distractors, pair by pair, beside the error it would have if it put each shape at the other
object's place (the distance between the two). A probe that knows the shapes has an error well below that
distance; one that mixes them up has about half of it or more. With ``--pretrain N``, the features are a
fresh arrangement net's (the shipped width, 64 filters) after N steps of ``flo meta-train
--feature-pretrain-target``'s pretraining, which is how the shipped net's meta-training started.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset
from services.classifier.episodes import gather
from services.classifier.flo import FloClassifier
from services.classifier.model import NetConfig, build, to_input
from services.classifier.pretrain import POSITION_SCALE, position_labels, pretrain_features
from services.classifier.service import load_flo


def features(net: torch.nn.Module, ds: Dataset, index: np.ndarray, batch: int = 256) -> np.ndarray:
    out = []
    with torch.no_grad():
        for i in range(0, len(index), batch):
            out.append(net(to_input(gather(ds.images, index[i : i + batch])), features_only=True).numpy())
    return np.concatenate(out).astype(np.float64)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument("--train-images", type=int, default=8000, help="training images the probe is fit on")
    parser.add_argument(
        "--ridge", type=float, default=1e-2, help="ridge penalty on the standardised features"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--pretrain", type=int, default=0, help="probe a fresh net pretrained this many steps"
    )
    parser.add_argument(
        "--pretrain-target", default="position", choices=["position", "shape", "shape+colour"]
    )
    args = parser.parse_args(argv)
    ds = Dataset.open(args.data)
    if args.pretrain:
        net = build(NetConfig(arch="arrange", filters=64, fc=(50,), standardize="channel"), seed=args.seed)
        pretrain_features(
            net, ds, args.pretrain, args.seed + 1, (0.5, 1.5), 0, progress=True, target=args.pretrain_target
        )
        source = f"a fresh net after {args.pretrain} steps of {args.pretrain_target} pretraining"
    else:
        path, clf = load_flo("arrange", args.checkpoint)
        if not isinstance(clf, FloClassifier):
            raise SystemExit(f"{path}: an ensemble; give one net's checkpoint")
        net, source = clf.net, str(path)
    net.eval()
    rng = np.random.default_rng(args.seed)
    train_idx, train_y, train_mask, train_attrs = position_labels(ds, "train")
    keep = np.sort(rng.choice(len(train_idx), min(args.train_images, len(train_idx)), replace=False))
    x = features(net, ds, train_idx[keep])
    mean, std = x.mean(0), x.std(0) + 1e-6
    design = np.hstack([(x - mean) / std, np.ones((len(x), 1))])
    test_idx, test_y, test_mask, test_attrs = position_labels(ds, "test")
    xt = features(net, ds, test_idx)
    design_t = np.hstack([(xt - mean) / std, np.ones((len(xt), 1))])
    print(f"checkpoint {source}; probe fit on {len(x)} training images, tested on {len(xt)} test images")
    pair_of: dict[int, tuple[str, str]] = {}  # test image -> its pair
    for task in ds.tasks("test"):
        for i in (*task.positives, *task.negatives):
            pair_of.setdefault(int(i), (task.meta["a"], task.meta["b"]))
    states = np.asarray(ds.states)
    held = np.setdiff1d(np.arange(len(train_idx)), keep)[: len(keep) // 4]  # training images not fit on
    design_h = np.hstack([(features(net, ds, train_idx[held]) - mean) / std, np.ones((len(held), 1))])
    rows: dict[tuple[str, str], list[tuple[float, float]]] = {}
    errors: dict[str, dict[str, list[float]]] = {
        "shape": {"train": [], "test": []},
        "colour": {"train": [], "test": []},
    }
    for attr in train_attrs:
        fit = train_mask[keep, train_attrs.index(attr)]
        w = np.linalg.solve(
            design[fit].T @ design[fit] + args.ridge * len(design[fit]) * np.eye(design.shape[1]),
            design[fit].T @ train_y[keep][fit, train_attrs.index(attr)],
        )
        kind = attr.split(":")[0]
        on = train_mask[held, train_attrs.index(attr)]
        miss = (design_h[on] @ w - train_y[held][on, train_attrs.index(attr)]) * POSITION_SCALE
        errors[kind]["train"] += np.linalg.norm(miss, axis=1).tolist()
        if attr not in test_attrs:
            continue
        column = test_attrs.index(attr)
        miss = (design_t[test_mask[:, column]] @ w - test_y[test_mask[:, column], column]) * POSITION_SCALE
        errors[kind]["test"] += np.linalg.norm(miss, axis=1).tolist()
        if kind != "shape":
            continue
        for row in np.flatnonzero(test_mask[:, column]):
            i = int(test_idx[row])
            a, b = pair_of[i]
            guess = (design_t[row] @ w) * POSITION_SCALE
            truth = test_y[row, column] * POSITION_SCALE
            gap = float(np.linalg.norm(states[i, 0:2] - states[i, 2:4]))
            rows.setdefault((a, b), []).append((float(np.linalg.norm(guess - truth)), gap))
    for kind, by_split in errors.items():
        print(
            f"{kind} probe, mean error: {np.mean(by_split['train']):.3f} m on {len(held)} other training images, "
            f"{np.mean(by_split['test']):.3f} m on the test images"
        )
    print("pair (held out) | shape probe error | distance between the two | error / distance")
    for (a, b), values in sorted(rows.items()):
        err, gap = np.mean(values, axis=0)
        one = " (one colour)" if a.split("_")[0] == b.split("_")[0] else ""
        print(f"{a} / {b}{one} | {err:.3f} m | {gap:.3f} m | {err / gap:.2f}")


if __name__ == "__main__":
    main()
