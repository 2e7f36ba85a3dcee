"""Checks behind the design notes' "The rope's shape alone" and "Ropes cut by the view".

``view``: of a dataset's test images (its test tasks' positives and its test pool), the share whose
silhouette loses more than 2 % of its mass out of the view at each zoom of ``centre_silhouette``.
``fooled``: per round of a ``flo mine`` directory, how far from the goal the mining jobs' outcomes lie where
they fooled the goal (median and quartiles of the final distance, in metres).
``same``: for a ``flo mine --same-tasks`` directory, from each round to the next (the same goals, mined
with the checkpoint before and after its correction), how many tasks' outcomes fooled the goal in both, only
before, only after or in neither, the share fooled by far (``FAR``: at least twice the margin), and the
shares of outcomes the goal accepted and that are true successes (exploitation that falls only because a goal
accepts less shows there).
``edges``: for each checkpoint, on the test tasks of a dataset made with ``--count edge_negatives=N``, the
share of the goal's held-out positives and of its edge negatives (its own shape cut by the view's edge, the
last N of its own negatives) that fire, their median probabilities, and the share of edge negatives scored
at least the median positive's probability (what CEM, which ranks, would take over a match), each goal
adapted from 5 of its positives.
``rethreshold``: for each pass of a ``flo mine`` directory, its goals' exploitation, outcomes accepted and
true successes accepted at the threshold the checkpoint it mined with holds, and at the threshold chosen for
that checkpoint as ``flo mine`` chooses it since 2026-12-25 (validation episodes whose negatives are
``--own`` of each task's own; CEM ranks by probability, so its outcomes do not depend on the threshold and
both columns describe the same outcomes; ``--at`` adds fixed thresholds). For the checkpoints trained that way
the two agree.
``cut``: for each ``flo eval rope`` output directory, of all its tasks, of those whose final frame the view
cuts and of the others, how many there are, their median and worst final/start, and how many ended at
``FAILED`` of the start's distance or farther.

    python scripts/rope_centre_figures.py view [--data data/rope] [--zooms 1.5 2.0]
    python scripts/rope_centre_figures.py fooled runs/mine/rope-c15 [runs/mine/rope-c20 ...]
    python scripts/rope_centre_figures.py same runs/mine/rope-c20-same
    python scripts/rope_centre_figures.py edges CHECKPOINT [...] [--data data/rope-twist-edge]
    python scripts/rope_centre_figures.py rethreshold runs/mine/rope-em-same-96 [--own 0.5] [--at 0.2 0.5]
    python scripts/rope_centre_figures.py cut runs/eval/rope-c20em-s0 [...]
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

LOST = 0.02  # share of the silhouette's mass
FAR = 0.04  # metres: twice NEGATIVE_MARGIN, well beyond where a goal's positives lie
FAILED = 0.9  # final/start: CEM ended about as far from the goal as it started, or farther


def view_loss(data: Path, zooms: list[float]) -> None:
    from common.dataset import Dataset
    from services.classifier.model import centre_silhouette, to_input

    ds = Dataset.open(data)
    ids = np.unique(np.concatenate([t.positives for t in ds.tasks("test")] + [ds.pool("test")]))
    x = to_input(np.asarray(ds.images[ids]))
    whole = centre_silhouette(x, 1.0)[:, 0].sum(dim=(-2, -1))
    for zoom in zooms:
        # magnifying by z multiplies the area, and so the mass in view, by z^2
        kept = (centre_silhouette(x, zoom)[:, 0].sum(dim=(-2, -1)) / zoom**2 / whole).numpy()
        print(
            f"zoom {zoom}: {np.mean(kept < 1 - LOST):.1%} of {len(kept)} test images lose more than "
            f"{LOST:.0%} of the silhouette (median kept {np.median(kept):.3f})"
        )


def _rounds(d: Path) -> list[tuple[str, dict]]:
    """A ``flo mine`` directory's rounds in order: (round directory name, its jobs)."""
    paths = sorted(d.glob("round-*/mined.json"), key=lambda p: int(p.parent.name.split("-")[1]))
    return [(p.parent.name, json.loads(p.read_text())["jobs"]) for p in paths]


def fooled_distances(dirs: list[Path]) -> None:
    for d in dirs:
        for name, all_jobs in _rounds(d):
            jobs = [j for j in all_jobs.values() if j.get("exploited")]
            if not jobs:
                print(f"{d / name}: no job fooled its goal")
                continue
            q25, q50, q75 = np.percentile([j["final_distance"] for j in jobs], [25, 50, 75])
            print(f"{d / name}: {len(jobs)} fooled, final distance {q50:.3f} ({q25:.3f}, {q75:.3f}) m")


def same_tasks(d: Path) -> None:
    from common.domains.rope import NEGATIVE_MARGIN

    rounds = _rounds(d)
    for name, jobs in rounds:
        done = [j for j in jobs.values() if j["state"] == "done"]
        far = np.mean([j["exploited"] and j["final_distance"] >= FAR for j in done])
        accepted = np.array([j["best_score"] >= j["threshold"] for j in done])
        success = np.array([j["final_distance"] < NEGATIVE_MARGIN for j in done])
        print(
            f"{name}: fooled {np.mean([j['exploited'] for j in done]):.0%}, by {FAR} m or more {far:.0%}; "
            f"outcome accepted {accepted.mean():.0%}, a true success {success.mean():.0%} "
            f"(accepted and true {np.mean(accepted & success):.0%}, neither {np.mean(~accepted & ~success):.0%}); "
            f"true successes accepted {accepted[success].mean():.0%}, other outcomes rejected "
            f"{(~accepted[~success]).mean():.0%}"
        )
    for (a, before), (b, after) in itertools.pairwise(rounds):
        both = [t for t in before if t in after and after[t]["state"] == before[t]["state"] == "done"]
        if len(both) < len(before):
            print(f"{a} and {b} share {len(both)} of {len(before)} tasks: not a --same-tasks run?")
            continue
        pairs = [(before[t]["exploited"], after[t]["exploited"]) for t in both]
        print(
            f"{a} -> {b}: fooled in both {pairs.count((True, True))}, only before "
            f"{pairs.count((True, False))}, only after {pairs.count((False, True))}, "
            f"neither {pairs.count((False, False))}"
        )


def own_negatives_threshold(checkpoint: Path, data: Path, own: float) -> float:
    """The threshold ``meta_train`` chooses with ``threshold_own_negatives=own`` for ``checkpoint``."""
    from dataclasses import replace

    import torch

    from common.dataset import Dataset
    from services.classifier.flo import FloClassifier
    from services.classifier.train import MetaTrainConfig, reward_threshold

    clf = FloClassifier.from_checkpoint(checkpoint)
    config = replace(MetaTrainConfig.from_json(clf.meta["train"]), threshold_own_negatives=own)
    torch.set_num_threads(config.num_threads)  # the thread count changes the scores' last digits
    return reward_threshold(clf, Dataset.open(data), config).threshold


def rethreshold(d: Path, own: float, at: list[float]) -> None:
    from common.domains.rope import NEGATIVE_MARGIN

    table = json.loads((d / "rounds.json").read_text())
    data = Path(table["spec"]["data"])  # every version holds the same validation tasks
    for name, jobs in _rounds(d):
        checkpoint = Path(table["rounds"][name.split("-")[1]]["mined_with"])
        done = [j for j in jobs.values() if j["state"] == "done"]
        score = np.array([j["best_score"] for j in done])
        success = np.array([j["final_distance"] < NEGATIVE_MARGIN for j in done])
        parts = []
        chosen = [
            ("held", done[0]["threshold"]),
            (f"own {own}", own_negatives_threshold(checkpoint, data, own)),
        ]
        for label, t in chosen + [("fixed", t) for t in at]:
            accepted = score >= t
            parts.append(
                f"{label} {t:.3f}: fooled {np.mean(accepted & ~success):.0%}, outcome accepted "
                f"{accepted.mean():.0%}, successes accepted {accepted[success].mean():.0%}"
            )
        print(f"{d / name} ({success.mean():.0%} true successes): " + "; ".join(parts))


def edge_firing(data: Path, checkpoints: list[Path]) -> None:
    from common.dataset import Dataset
    from services.classifier.flo import load_classifier
    from services.learner.evaluate import goal_positives

    ds = Dataset.open(data)
    n_edge = int(ds.manifest["counts"].get("edge_negatives", 0))
    if not n_edge:
        raise SystemExit(f"{data} has no edge negatives: make it with --count edge_negatives=N")
    for checkpoint in checkpoints:
        clf = load_classifier(checkpoint)
        positives, edges = [], []
        for task in ds.tasks("test"):
            shown = goal_positives(task, 0)
            goal = clf.adapt(np.asarray(ds.images[shown]))
            held_out = [i for i in task.positives if i not in shown]
            positives.append(clf.score(goal, np.asarray(ds.images[held_out])))
            edges.append(clf.score(goal, np.asarray(ds.images[task.negatives[-n_edge:]])))
        pos, edge = np.concatenate(positives), np.concatenate(edges)
        print(
            f"{checkpoint}: fire (P >= threshold {clf.threshold:.2f}) on held-out positives "
            f"{np.mean(pos >= clf.threshold):.1%}, on edge negatives {np.mean(edge >= clf.threshold):.1%}; "
            f"median P {np.median(pos):.3f} and {np.median(edge):.3f}; edge negatives above the median "
            f"positive {np.mean(edge >= np.median(pos)):.1%}"
        )


def cut_finals(dirs: list[Path]) -> None:
    for d in dirs:
        for path in sorted(d.glob("rope-seed*.json")):
            runs = [r for r in json.loads(path.read_text())["runs"].values() if r["state"] == "done"]
            groups = [("all", runs)]
            if all("final_cut_by_view" in r for r in runs):
                groups += [
                    (name, [r for r in runs if r["final_cut_by_view"] == cut])
                    for name, cut in (("cut by the view", True), ("in view", False))
                ]
            parts = []
            for name, group in groups:
                ratios = [r["final_over_start"] for r in group]
                parts.append(
                    f"{name} {len(ratios)}"
                    + (
                        f": final/start median {np.median(ratios):.3f}, worst {max(ratios):.2f}, "
                        f"{sum(x >= FAILED for x in ratios)} at {FAILED} or more"
                        if ratios
                        else ""
                    )
                )
            if len(groups) == 1:
                parts.append("whether the view cuts its finals is not recorded (an older run)")
            print(f"{path}: " + "; ".join(parts))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="check", required=True)
    view = sub.add_parser("view", help="silhouette lost out of the view, per zoom")
    view.add_argument("--data", type=Path, default=Path("data/rope"))
    view.add_argument("--zooms", type=float, nargs="+", default=[1.5, 2.0])
    fooled = sub.add_parser("fooled", help="how far the outcomes that fooled a goal lie, per mining round")
    fooled.add_argument("dirs", type=Path, nargs="+")
    same = sub.add_parser("same", help="round-to-round outcomes of a flo mine --same-tasks directory")
    same.add_argument("dir", type=Path)
    edges = sub.add_parser("edges", help="how often goals fire on their own shape cut by the view's edge")
    edges.add_argument("checkpoints", type=Path, nargs="+")
    edges.add_argument("--data", type=Path, default=Path("data/rope-twist-edge"))
    rethr = sub.add_parser(
        "rethreshold", help="a flo mine directory's passes at a threshold chosen on own negatives"
    )
    rethr.add_argument("dir", type=Path)
    rethr.add_argument(
        "--own", type=float, default=0.5, help="share of the threshold episodes' own negatives"
    )
    rethr.add_argument("--at", type=float, nargs="*", default=[], help="fixed thresholds to show too")
    cut = sub.add_parser("cut", help="how the tasks whose final frame the view cuts ended, per flo eval rope")
    cut.add_argument("dirs", type=Path, nargs="+")
    args = parser.parse_args()
    if args.check == "view":
        view_loss(args.data, args.zooms)
    elif args.check == "fooled":
        fooled_distances(args.dirs)
    elif args.check == "same":
        same_tasks(args.dir)
    elif args.check == "rethreshold":
        rethreshold(args.dir, args.own, args.at)
    elif args.check == "edges":
        edge_firing(args.data, args.checkpoints)
    else:
        cut_finals(args.dirs)


if __name__ == "__main__":
    main()
