"""How far from its relation each classifier fault of ``flo eval arrange`` ended: per setting, the final
relation distances (m) of the episodes whose goal fired where the relation did not hold, and how many of
them ended within ``--near`` of it (near misses, where the goal's edge lies beyond the relation's).

With ``--lookalikes``, also how near a look-alike pair of the scene (each object the goal's own or one of its
colour or shape, not the goal's pair itself) came to the relation at those ends, against the same at the
episodes' starts: a scene of several objects holds such pairs by chance, so the start is the baseline.

With ``--angles``, also how far the pair's direction (a from b) was from the relation's at those ends, in 30
degree bins, for the goals of one colour and of two apart, summed over every results file given: a goal
that reads its pair errs near the relation's edge; one that reads other objects errs in any direction.

    python scripts/arrange_fault_distances.py runs/eval/arr-learned-NAME/arrange-learned-seed0.json [...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from common.dataset import Dataset
from common.domains.arrange import RELATION_ANGLE, one_colour, relation_distance, state_pair

ANGLE_BINS = (0, 30, 60, 90, 120, 150)


def angle_off(relation: str, state: np.ndarray) -> float:
    """Degrees (0-180) between the direction of a from b in ``state`` and ``relation``'s."""
    pa, pb = state_pair(np.asarray(state))
    d = pa - pb
    off = (np.arctan2(d[1], d[0]) - RELATION_ANGLE[relation] + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(abs(off)))


def _lookalike_distance(init: dict[str, Any], xy: dict[str, np.ndarray], goal: dict[str, str]) -> float:
    """Nearest approach to the goal's relation of a look-alike pair of the scene (inf if it has none)."""
    from services.planner.episode import lookalike_pairs

    pairs = lookalike_pairs(init, goal)
    return min((relation_distance(goal["relation"], xy[x], xy[y]) for x, y in pairs), default=float("inf"))


def _lookalikes(doc: dict[str, Any], ds: Dataset, setting: str, keys: list[str], near: float) -> str:
    from services.planner.episode import object_xy
    from services.planner.evaluate import scene

    if ds.version != doc["dataset"]:
        raise SystemExit(f"the results ran on dataset {doc['dataset']}, {ds.path} is {ds.version}")
    tasks = ds.tasks("test")
    by_id = {t.task_id: t for t in tasks}
    at_end = at_start = 0
    for key in keys:
        task = by_id[key.split("/")[0]]
        init = scene(ds, tasks, task, setting, int(doc["seed"]))["init"]
        ids = [o["id"] for o in init["objects"]]
        start = {o["id"]: np.asarray(o["pos"][:2]) for o in init["objects"]}
        end = {i: object_xy(init, np.asarray(doc["runs"][key]["final_state"]), i) for i in ids}
        at_end += _lookalike_distance(init, end, task.goal) < near
        at_start += _lookalike_distance(init, start, task.goal) < near
    return f"a look-alike pair within {near} m of the relation: {at_end} at their ends, {at_start} at their starts"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", nargs="+", help="results JSON files of flo eval arrange")
    parser.add_argument("--near", type=float, default=0.03, help="a near miss ends within this many m")
    parser.add_argument("--lookalikes", action="store_true", help="also look-alike pairs near the relation")
    parser.add_argument("--angles", action="store_true", help="also the ends' directions off the relation")
    parser.add_argument("--data", default="data/arrange-big", help="the dataset the evaluations ran on")
    parser.add_argument("--method", help="only this method's episodes (flo, pixel, ae; default all)")
    args = parser.parse_args(argv)
    ds = Dataset.open(args.data) if args.lookalikes or args.angles else None
    angles: dict[tuple[str, bool], list[int]] = {}
    goals = {t.task_id: t.goal for t in ds.tasks("test")} if ds is not None else {}
    for path in args.results:
        doc = json.loads(Path(path).read_text())
        runs = doc["runs"]
        settings = sorted({key.split("/")[1] for key in runs})
        for setting in settings:
            keys = [
                key
                for key, run in sorted(runs.items())
                if key.split("/")[1] == setting
                and args.method in (None, key.split("/")[2])
                and run.get("fault") == "classifier"
                and run.get("false_positive")
            ]
            ends = sorted(runs[key]["final_distances"][-1] for key in keys)
            near = sum(d < args.near for d in ends)
            shown = ", ".join(f"{d:.3f}" for d in ends)
            line = (
                f"{path} {setting}: {len(ends)} false firings acted on, {near} within {args.near} m [{shown}]"
            )
            if ds is not None and args.lookalikes:
                line += "; " + _lookalikes(doc, ds, setting, keys, args.near)
            print(line)
            if ds is not None and args.angles:
                for key in (k for k in keys if "final_state" in runs[k]):  # older files lack it
                    goal = goals[key.split("/")[0]]
                    off = angle_off(goal["relation"], np.asarray(runs[key]["final_state"]))
                    counts = angles.setdefault((setting, one_colour(goal)), [0] * len(ANGLE_BINS))
                    counts[min(int(off // 30), len(ANGLE_BINS) - 1)] += 1
    for (setting, same), counts in sorted(angles.items()):
        bins = ", ".join(f"{lo}-{lo + 30}: {n}" for lo, n in zip(ANGLE_BINS, counts, strict=True))
        print(
            f"{setting}, {'one colour' if same else 'two colours'}: false firings by degrees off the relation: {bins}"
        )


if __name__ == "__main__":
    main()
