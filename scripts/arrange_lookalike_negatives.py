"""Look-alike negatives for the arrangement classifier: another object of a's (or b's) colour in the relation.

An arrangement goal fires when *an* object of a's colour stands in the relation to one of b's: a distractor
of a's colour in a's place fools it, and so does a pair of one colour swapped
(``scripts/arrange_swap_check.py``; docs/design-notes.md, "Pairs of one colour, and look-alikes"). The
datagen's negatives
rarely show that, since its distractors stand anywhere. For each training task of ``--data`` this renders
``--per-task`` images in which a look-alike (a training object of the same colour and another shape) stands
in the task's relation to b, half the time in place of a and half in place of b, while the true a and b stand
where the relation between them does not hold; with random yaws and arm pose, as the datagen draws. They
become the task's own negatives in a new dataset version (``common.dataset.extend_negatives``; val and test
tasks untouched), and meta-training draws them among its negatives as often as they are there.

    python scripts/arrange_lookalike_negatives.py --data data/arrange-big --out data/arrange-lookalike

``--kind midpoint`` renders the other confusion of one point per colour instead (``midpoint_scene``): a (or b)
and a look-alike of it either side of a place in the relation, neither of them in it.

    python scripts/arrange_lookalike_negatives.py --kind midpoint --out data/arrange-midpoint
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset, Task, extend_negatives
from common.domains.arrange import colour_of, relation_holds, state_pair
from services.actors.datagen.arrange import _offset_in
from services.actors.envs.arrange import (
    OBJECT_REACH,
    TRAIN_OBJECTS,
    ArrangeEnv,
    object_shape,
    sample_free_xy,
    sample_pusher,
)


def look_alikes(object_id: str, exclude: tuple[str, ...], pool: tuple[str, ...] = TRAIN_OBJECTS) -> list[str]:
    """Objects of ``pool`` of ``object_id``'s colour and another shape, other than ``exclude``."""
    return [o for o in pool if colour_of(o) == colour_of(object_id) and o not in (object_id, *exclude)]


def lookalike_scene(
    rng: np.random.Generator, goal: dict[str, Any], prefer: str, pool: tuple[str, ...] = TRAIN_OBJECTS
) -> dict[str, Any] | None:
    """A scene where a look-alike from ``pool`` of ``goal[prefer]`` ("a" or "b"), else of the other object,
    is in the relation in its place, and a and b themselves are not; None if neither way works."""
    other = "b" if prefer == "a" else "a"
    return _scene_with_double(rng, goal, prefer, pool) or _scene_with_double(rng, goal, other, pool)


def _scene_with_double(
    rng: np.random.Generator, goal: dict[str, Any], stand_in_for: str, pool: tuple[str, ...]
) -> dict[str, Any] | None:
    """A look-alike of ``goal[stand_in_for]`` in the relation to the other object (or it to the look-alike);
    None if ``pool`` has no look-alike or no place was found in 50 tries."""
    a, b, relation = goal["a"], goal["b"], goal["relation"]
    candidates = look_alikes(goal[stand_in_for], (a, b), pool)
    if not candidates:
        return None
    double = candidates[int(rng.integers(len(candidates)))]
    kept = b if stand_in_for == "a" else a  # the one the look-alike is placed against
    replaced = goal[stand_in_for]
    r_double, r_kept, r_replaced = (object_shape(o).radius for o in (double, kept, replaced))
    sign = 1.0 if stand_in_for == "a" else -1.0  # the look-alike's place relative to the kept object
    for _ in range(50):
        offset = _offset_in(rng, relation)  # a - b, with the look-alike as a or as b
        if np.linalg.norm(offset) < r_double + r_kept + 0.005:
            continue
        lo = np.maximum(-OBJECT_REACH, -OBJECT_REACH - sign * offset)
        hi = np.minimum(OBJECT_REACH, OBJECT_REACH - sign * offset)
        p_kept = rng.uniform(lo, hi)
        p_double = p_kept + sign * offset
        placed = [(p_kept, r_kept), (p_double, r_double)]
        p_replaced = sample_free_xy(rng, r_replaced, placed)
        if p_replaced is None:
            continue
        pa, pb = (p_replaced, p_kept) if stand_in_for == "a" else (p_kept, p_replaced)
        if relation_holds(relation, pa, pb):
            continue
        placed.append((p_replaced, r_replaced))
        objects = [
            {"id": o, "pos": [float(p[0]), float(p[1])], "yaw": float(rng.uniform(0, np.pi))}
            for o, p in ((a, pa), (b, pb), (double, p_double))
        ]
        return {"objects": objects, "pusher": sample_pusher(rng, placed)}
    return None


def midpoint_scene(
    rng: np.random.Generator,
    goal: dict[str, Any],
    stand_in_for: str,
    pool: tuple[str, ...] = TRAIN_OBJECTS,
    half_gap: tuple[float, float] = (0.06, 0.14),
) -> dict[str, Any] | None:
    """``goal[stand_in_for]`` and a look-alike of it from ``pool`` placed either side of a point that stands in
    the relation to the other object, ``half_gap`` from it, neither of them in the relation: where a feature
    point averaging over both objects of a colour stands in it. None if ``pool`` has no look-alike or no place
    was found in 500 tries."""
    a, b, relation = goal["a"], goal["b"], goal["relation"]
    candidates = look_alikes(goal[stand_in_for], (a, b), pool)
    if not candidates:
        return None
    double = candidates[int(rng.integers(len(candidates)))]
    kept = b if stand_in_for == "a" else a
    radii = [object_shape(o).radius for o in (goal[stand_in_for], double, kept)]
    sign = 1.0 if stand_in_for == "a" else -1.0
    for _ in range(500):
        p_kept = rng.uniform(-OBJECT_REACH, OBJECT_REACH, size=2)
        middle = p_kept + sign * _offset_in(rng, relation)
        angle, half = rng.uniform(0, 2 * np.pi), rng.uniform(*half_gap)
        step = half * np.array([np.cos(angle), np.sin(angle)])
        p_moved, p_double = middle + step, middle - step
        points = [p_moved, p_double, p_kept]
        if any(np.abs(p).max() > OBJECT_REACH for p in points):
            continue
        apart = all(
            np.linalg.norm(points[i] - points[j]) >= radii[i] + radii[j] + 0.005
            for i in range(3)
            for j in range(i + 1, 3)
        )
        if not apart:
            continue
        pairs = [(p, p_kept) if stand_in_for == "a" else (p_kept, p) for p in (p_moved, p_double)]
        if any(relation_holds(relation, pa, pb) for pa, pb in pairs):
            continue
        pa, pb = pairs[0]
        objects = [
            {"id": o, "pos": [float(p[0]), float(p[1])], "yaw": float(rng.uniform(0, np.pi))}
            for o, p in ((a, pa), (b, pb), (double, p_double))
        ]
        return {"objects": objects, "pusher": sample_pusher(rng, list(zip(points, radii, strict=True)))}
    return None


def straddling_scene(
    rng: np.random.Generator, goal: dict[str, Any], prefer: str, pool: tuple[str, ...] = TRAIN_OBJECTS
) -> dict[str, Any] | None:
    """A midpoint scene (``midpoint_scene``) about ``goal[prefer]`` ("a" or "b"), else about the other object;
    None if neither way works."""
    other = "b" if prefer == "a" else "a"
    return midpoint_scene(rng, goal, prefer, pool) or midpoint_scene(rng, goal, other, pool)


def render_negatives(
    ds: Dataset,
    per_task: int,
    scene_for: Callable[[Task, int], dict[str, Any] | None],
    what: str,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``per_task`` negatives of each training task of ``ds``: ``scene_for(task, i)`` (None: skip it) rendered,
    each checked not to hold the task's relation, as ``extend_negatives`` takes them."""
    env = ArrangeEnv(distractor_prob=0.0)
    added: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    try:
        for task in tqdm(ds.tasks("train"), desc=f"{what} negatives"):
            frames, states = [], []
            for i in range(per_task):
                scene = scene_for(task, i)
                if scene is None:
                    continue
                env.set_scene(scene)
                state = env.state()
                if relation_holds(task.goal["relation"], *state_pair(state)):
                    raise RuntimeError(f"{task.task_id}: a {what} scene where the relation holds")
                frames.append(env.render())
                states.append(state)
            if frames:
                added[task.task_id] = (np.stack(frames), np.stack(states).astype(np.float32))
    finally:
        env.close()
    return added


def write_negatives(
    ds: Dataset, out: Path, added: dict[str, tuple[np.ndarray, np.ndarray]], tag: str, record: dict[str, Any]
) -> None:
    """``added`` as a new version of ``ds`` at ``out``, and what was added."""
    extended = extend_negatives(ds, out, added, tag=tag, record=record)
    print(
        f"{sum(len(a[0]) for a in added.values())} negatives added to {len(added)} of "
        f"{len(ds.tasks('train'))} training tasks in {extended.path} ({extended.version})"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big")
    parser.add_argument("--out", type=Path, required=True, help="the new dataset version's directory")
    parser.add_argument("--per-task", type=int, default=15, help="look-alike negatives per training task")
    parser.add_argument(
        "--kind",
        choices=("lookalike", "midpoint"),
        default="lookalike",
        help="a look-alike in the relation in place of a or b, or a and a look-alike either side of it",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tag", help="appended to the dataset id (default: the kind)")
    args = parser.parse_args(argv)
    ds = Dataset.open(args.data)
    if ds.domain != "arrange":
        raise SystemExit(f"{args.data} is a {ds.domain} dataset, not arrange")
    rng = np.random.default_rng(args.seed)
    if args.kind == "lookalike":
        added = render_negatives(
            ds, args.per_task, lambda task, i: lookalike_scene(rng, task.goal, "ab"[i % 2]), "look-alike"
        )
    else:
        added = render_negatives(
            ds, args.per_task, lambda task, i: straddling_scene(rng, task.goal, "ab"[i % 2]), "midpoint"
        )
    record = {
        "kind": args.kind,
        "per_task": args.per_task,
        "seed": args.seed,
        "script": "scripts/arrange_lookalike_negatives.py",
    }
    write_negatives(ds, args.out, added, args.tag or args.kind, record)


if __name__ == "__main__":
    main()
