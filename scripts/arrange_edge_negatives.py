"""Edge negatives for the arrangement classifier: the task's pair just outside its relation.

The datagen places a pair within +-15 deg of a relation's direction, inside its distance band by a margin,
and "too far apart" beyond MAX_DIST + 0.05 m (``services.actors.datagen.arrange``, ``SAMPLE_*``), so that no
image sits on a boundary that 64 px cannot show. The predicate's sector is +-22.5 deg, though. No training
image lies between 15 and 30 deg off a relation or just beyond its band, so nothing tells a goal where to stop
firing there. The planner's near misses end there (docs/design-notes.md, "Keeping the shapes through
meta-training").

For each training task of ``--data`` this renders ``--per-task`` images of its pair just outside the relation:
two in three at ``--angle`` degrees off its direction (either side; beyond the sector's 22.5), at a distance
the datagen uses; the rest within +-15 deg but ``--far`` metres beyond MAX_DIST. Distractors, yaws and the
arm pose are drawn as the datagen draws them. They become the task's own negatives in a new dataset version
(``common.dataset.extend_negatives``; val and test tasks untouched).

    python scripts/arrange_edge_negatives.py --data data/arrange-big --out data/arrange-edge
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset, Task
from common.domains.arrange import HALF_SECTOR, MAX_DIST, RELATION_ANGLE
from services.actors.datagen.arrange import (
    DISTRACTOR_PROB,
    SAMPLE_DIST,
    SAMPLE_HALF_ANGLE,
    _scene,
)
from services.actors.envs.arrange import TRAIN_OBJECTS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from arrange_lookalike_negatives import render_negatives, write_negatives

EDGE_ANGLE = (24.0, 32.0)
"""Degrees off a relation's direction that an edge placement lies at, beyond the sector's 22.5."""
EDGE_FAR = (0.01, 0.05)
"""Metres beyond MAX_DIST that an edge placement lies at."""


def edge_offset(
    rng: np.random.Generator,
    relation: str,
    angle: tuple[float, float],
    far: tuple[float, float],
    sideways: bool,
) -> np.ndarray:
    """a - b just outside ``relation``: ``angle`` (degrees) off its direction, either side, when ``sideways``;
    else within the datagen's +-15 deg and ``far`` (metres) beyond MAX_DIST."""
    if sideways:
        off = math.radians(rng.uniform(*angle)) * (1.0 if rng.random() < 0.5 else -1.0)
        dist = rng.uniform(*SAMPLE_DIST)
    else:
        off = rng.uniform(-SAMPLE_HALF_ANGLE, SAMPLE_HALF_ANGLE)
        dist = MAX_DIST + rng.uniform(*far)
    t = RELATION_ANGLE[relation] + off
    return np.array([dist * math.cos(t), dist * math.sin(t)])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big")
    parser.add_argument("--out", type=Path, required=True, help="the new dataset version's directory")
    parser.add_argument("--per-task", type=int, default=15, help="edge negatives per training task")
    parser.add_argument(
        "--angle", type=float, nargs=2, default=EDGE_ANGLE, metavar=("LO", "HI"), help="degrees off"
    )
    parser.add_argument(
        "--far",
        type=float,
        nargs=2,
        default=EDGE_FAR,
        metavar=("LO", "HI"),
        help="metres beyond the band",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tag", default="edge", help="appended to the dataset id")
    args = parser.parse_args(argv)
    if not math.degrees(HALF_SECTOR) < args.angle[0] <= args.angle[1] or not 0 < args.far[0] <= args.far[1]:
        raise SystemExit(
            f"--angle must lie beyond {math.degrees(HALF_SECTOR)} deg and --far beyond 0, in order"
        )
    ds = Dataset.open(args.data)
    if ds.domain != "arrange":
        raise SystemExit(f"{args.data} is a {ds.domain} dataset, not arrange")
    rng = np.random.default_rng(args.seed)

    def edge_scene(task: Task, i: int) -> dict[str, Any]:
        a, b, relation = task.goal["a"], task.goal["b"], task.goal["relation"]
        offset = edge_offset(rng, relation, args.angle, args.far, sideways=i % 3 != 2)
        return _scene(rng, a, b, offset, [o for o in TRAIN_OBJECTS if o not in (a, b)], DISTRACTOR_PROB)

    added = render_negatives(ds, args.per_task, edge_scene, "edge")
    record = {
        "per_task": args.per_task,
        "angle_deg": list(args.angle),
        "far_m": list(args.far),
        "seed": args.seed,
        "script": "scripts/arrange_edge_negatives.py",
    }
    write_negatives(ds, args.out, added, args.tag, record)


if __name__ == "__main__":
    main()
