"""Two checks behind the design notes' "The rope's shape alone".

``view``: of a dataset's test images (its test tasks' positives and its test pool), the share whose
silhouette loses more than 2 % of its mass out of the view at each zoom of ``centre_silhouette``.
``fooled``: per round of a ``flo mine`` directory, how far from the goal the mining jobs' outcomes lie where
they fooled the goal (median and quartiles of the final distance, in metres).

    python scripts/rope_centre_figures.py view [--data data/rope] [--zooms 1.5 2.0]
    python scripts/rope_centre_figures.py fooled runs/mine/rope-c15 [runs/mine/rope-c20 ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

LOST = 0.02  # share of the silhouette's mass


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


def fooled_distances(dirs: list[Path]) -> None:
    for d in dirs:
        for mined in sorted(d.glob("round-*/mined.json"), key=lambda p: int(p.parent.name.split("-")[1])):
            jobs = [j for j in json.loads(mined.read_text())["jobs"].values() if j.get("exploited")]
            if not jobs:
                print(f"{mined.parent}: no job fooled its goal")
                continue
            q25, q50, q75 = np.percentile([j["final_distance"] for j in jobs], [25, 50, 75])
            print(f"{mined.parent}: {len(jobs)} fooled, final distance {q50:.3f} ({q25:.3f}, {q75:.3f}) m")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="check", required=True)
    view = sub.add_parser("view", help="silhouette lost out of the view, per zoom")
    view.add_argument("--data", type=Path, default=Path("data/rope"))
    view.add_argument("--zooms", type=float, nargs="+", default=[1.5, 2.0])
    fooled = sub.add_parser("fooled", help="how far the outcomes that fooled a goal lie, per mining round")
    fooled.add_argument("dirs", type=Path, nargs="+")
    args = parser.parse_args()
    if args.check == "view":
        view_loss(args.data, args.zooms)
    else:
        fooled_distances(args.dirs)


if __name__ == "__main__":
    main()
