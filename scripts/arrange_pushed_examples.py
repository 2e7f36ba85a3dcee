"""Pushed examples for the arrangement classifier: scenes as the planner's pushes leave them.

The datagen places every object kinematically: the goal's pair 10-19 cm apart, distractors 5 mm clear of
everything, the finger at a random pose clear of the objects (``services.actors.datagen.arrange``). A
planner's frame is the end of a push: the finger down against the object it pushed, and objects shoved into
contact with others. Most of the distractor setting's false firings are such scenes (docs/design-notes.md, "A
relation head", "What the false firings look like"), which no training image shows.

For each training task of ``--data`` this starts from a datagen scene of its pair with 1-3 distractors, runs
1-3 pushes on the simulator that shove one object into another (a distractor into a or b, or one of the pair
into a distractor), and labels the frame the last push leaves by the true relation. ``--positives`` per task
start inside the relation and are kept where it still holds; ``--negatives`` start outside it (another
relation, or just outside its sector or band) and are kept where it still does not. Both join the task's own
examples in a new dataset version (``common.dataset.extend_examples``; val and test tasks untouched): with
positives too, so that a goal does not learn that contact or a finger means failure, since a planner's success
frame has them as well.

    python scripts/arrange_pushed_examples.py --data data/arrange-big --out data/arrange-pushed
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset, extend_examples
from common.domains.arrange import RELATIONS, relation_holds, state_pair
from services.actors.datagen.arrange import _offset_in, _scene
from services.actors.envs.arrange import (
    PUSH_REACH,
    PUSHER_RADIUS,
    TRAIN_OBJECTS,
    ArrangeEnv,
    object_shape,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from arrange_edge_negatives import EDGE_ANGLE, EDGE_FAR, edge_offset

OVERSHOOT = (0.0, 0.02)  # how far (m) a push carries its object past first touching the other one


def shove(env: ArrangeEnv, rng: np.random.Generator, mover: str, target: str) -> None:
    """One push of ``mover`` along the line to ``target`` until they touch (and a little beyond), the finger
    starting just behind ``mover``; the push is clipped to what one action can do."""
    p_mover, p_target = env.object_xy(mover), env.object_xy(target)
    line = p_target - p_mover
    gap = float(np.linalg.norm(line))
    if gap < 1e-6:
        return
    u = line / gap
    u = u @ _turn(rng.normal(0.0, math.radians(5.0)))  # not quite straight: contacts off the centre line
    r_mover, r_target = object_shape(mover).radius, object_shape(target).radius
    back = r_mover + PUSHER_RADIUS + 0.01
    travel = max(gap - r_mover - r_target, 0.0) + rng.uniform(*OVERSHOOT) + 0.01  # +0.01: the finger's gap
    start = p_mover - back * u
    delta = np.clip(travel * u, -env.push_length, env.push_length)
    action = np.concatenate([start / PUSH_REACH, delta / env.push_length])
    env.step(np.clip(action, -1.0, 1.0).astype(np.float32))


def _turn(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, s], [-s, c]])


def pushed_scene(
    env: ArrangeEnv,
    rng: np.random.Generator,
    goal: dict[str, Any],
    pool: list[str] | tuple[str, ...],
    holds: bool,
    tries: int = 20,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The image and state after 1-3 shoves from a scene of ``goal``'s pair with 1-3 distractors of ``pool``,
    where the relation ends up holding (``holds``) or not; None if ``tries`` starts did not end so."""
    a, b, relation = goal["a"], goal["b"], goal["relation"]
    rest = [r for r in RELATIONS if r != relation]
    for _ in range(tries):
        if holds:
            offset = _offset_in(rng, relation)
        elif rng.random() < 0.5:
            offset = _offset_in(rng, rest[int(rng.integers(len(rest)))])
        else:
            offset = edge_offset(rng, relation, EDGE_ANGLE, EDGE_FAR, sideways=rng.random() < 2 / 3)
        scene = _scene(rng, a, b, offset, list(pool), 1.0)
        ids = [o["id"] for o in scene["objects"]]
        distractors = ids[2:]
        if not distractors:
            continue
        env.reset(options={"init": scene, "goal": goal})
        for _ in range(int(rng.integers(1, 4))):
            if rng.random() < 2 / 3:  # a distractor into one of the pair
                mover, target = distractors[int(rng.integers(len(distractors)))], (a, b)[int(rng.integers(2))]
            else:  # one of the pair into a distractor
                mover, target = (a, b)[int(rng.integers(2))], distractors[int(rng.integers(len(distractors)))]
            shove(env, rng, mover, target)
        state = env.state()
        if relation_holds(relation, *state_pair(state)) == holds:
            return env.render(), state
    return None


def render_pushed(
    ds: Dataset, positives: int, negatives: int, rng: np.random.Generator
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Per training task of ``ds``: (pushed positives, pushed negatives), as ``extend_examples`` takes them."""
    env = ArrangeEnv(distractor_prob=0.0)
    added: tuple[dict[str, Any], dict[str, Any]] = ({}, {})
    try:
        for task in tqdm(ds.tasks("train"), desc="pushed examples"):
            pool = [o for o in TRAIN_OBJECTS if o not in (task.goal["a"], task.goal["b"])]
            for kept, count, holds in ((added[0], positives, True), (added[1], negatives, False)):
                made = [pushed_scene(env, rng, task.goal, pool, holds) for _ in range(count)]
                found = [m for m in made if m is not None]
                if found:
                    kept[task.task_id] = (
                        np.stack([f[0] for f in found]),
                        np.stack([f[1] for f in found]).astype(np.float32),
                    )
    finally:
        env.close()
    return added


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big")
    parser.add_argument("--out", type=Path, required=True, help="the new dataset version's directory")
    parser.add_argument("--positives", type=int, default=8, help="pushed positives per training task")
    parser.add_argument("--negatives", type=int, default=15, help="pushed negatives per training task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tag", default="pushed", help="appended to the dataset id")
    args = parser.parse_args(argv)
    if args.positives < 0 or args.negatives < 0 or args.positives + args.negatives == 0:
        raise SystemExit("--positives and --negatives must be at least 0, and not both 0")
    ds = Dataset.open(args.data)
    if ds.domain != "arrange":
        raise SystemExit(f"{args.data} is a {ds.domain} dataset, not arrange")
    positives, negatives = render_pushed(ds, args.positives, args.negatives, np.random.default_rng(args.seed))
    record = {
        "per_task": {"positives": args.positives, "negatives": args.negatives},
        "seed": args.seed,
        "script": "scripts/arrange_pushed_examples.py",
    }
    extended = extend_examples(ds, args.out, negatives, positives, tag=args.tag, record=record)
    print(
        f"{sum(len(p[0]) for p in positives.values())} positives and {sum(len(n[0]) for n in negatives.values())}"
        f" negatives added to {len(ds.tasks('train'))} training tasks in {extended.path} ({extended.version})"
    )


if __name__ == "__main__":
    main()
