"""Hard negatives for the arrangement classifier: the placements its goals take for the relation and are not.

The datagen keeps every labelled pair clear of the label boundaries: positives lie within +-15 degrees of the
relation's direction, negatives are the pair in another relation (as deep inside that one) or over 0.27 m
apart. A pair 20-30 degrees off, nearly touching or 0.22-0.27 m apart is in no image, and that is where a
planner climbing the goal's probability stops (``docs/design-notes.md``, "Mining the arrangement
classifier's false positives").

For each training task of ``--data``: the FLO goal adapted from 5 of the task's positives scores
``--poses`` placements of the task's pair, a uniform over a disc of ``--radius`` around b (drawn like the
datagen's images otherwise: random yaw, arm pose, distractors one time in three). Of those it fires on
that lie at least ``--margin`` from the relation's region (at 64 px a pixel is about 1 cm, so nearer ones
have no visible label), the ``--keep`` it scores highest, the ones an optimiser finds first, become the
task's own negatives in a new dataset version (``common.dataset.extend_negatives``; val and test tasks are
never touched). Continue meta-training on it with ``flo meta-train arrange --data OUT --init-from
CHECKPOINT --meta-lr 3e-4 --own-negatives-fraction 0 ...``.

    python scripts/arrange_mine_poses.py --data data/arrange-big --out data/arrange-m1

``--measure val`` (or ``test``) writes nothing: it scores the placements of that split's tasks (with their
own objects, held-out ones on test) and prints how often the goal fires where the relation does not hold,
the measure to compare checkpoints by, and how often it fires by how far the pair's direction is off the
relation's.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.dataset import Dataset, extend_negatives
from common.domains.arrange import RELATION_ANGLE, relation_distance, relation_holds, state_pair
from services.actors.datagen.arrange import DISTRACTOR_PROB, _scene
from services.actors.envs.arrange import TEST_OBJECTS, TRAIN_OBJECTS, ArrangeEnv
from services.classifier.service import load_flo
from services.learner.evaluate import goal_images


def placements(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """float64 [n, 2]: offsets a - b uniform over the disc (area-uniform, so near and far alike)."""
    t = rng.uniform(0, 2 * math.pi, n)
    d = radius * np.sqrt(rng.uniform(0, 1, n))
    return np.stack([d * np.cos(t), d * np.sin(t)], axis=1)


ANGLE_BANDS = ((0, 22.5), (22.5, 45), (45, 90), (90, 180.01))  # degrees off; the relation's sector: 22.5


def angle_off(relation: str, a: np.ndarray, b: np.ndarray) -> float:
    """Degrees (0-180) between the pair's direction (a - b) and the relation's."""
    d = a - b
    off = (math.atan2(d[1], d[0]) - RELATION_ANGLE[relation] + math.pi) % (2 * math.pi) - math.pi
    return abs(math.degrees(off))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/arrange-big")
    parser.add_argument("--out", type=Path, help="the new dataset version's directory")
    parser.add_argument(
        "--measure",
        choices=["val", "test"],
        help="only measure the goals of this split's tasks; write nothing",
    )
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument("--poses", type=int, default=120, help="placements scored per task")
    parser.add_argument("--radius", type=float, default=0.30, help="m: placements of a within this of b")
    parser.add_argument("--margin", type=float, default=0.02, help="m: a false positive lies this far out")
    parser.add_argument("--keep", type=int, default=8, help="false positives kept per task, at most")
    parser.add_argument("--seed", type=int, default=0, help="the placements' draw (another per round)")
    parser.add_argument(
        "--steps", type=int, help="inner steps to adapt each goal (default: the checkpoint's)"
    )
    parser.add_argument("--tag", default="m1", help="appended to the dataset id (one per round)")
    args = parser.parse_args()
    if (args.out is None) == (args.measure is None):
        parser.error("give --out (mine the training tasks) or --measure SPLIT")
    ds = Dataset.open(args.data)
    if ds.domain != "arrange":
        raise SystemExit(f"{args.data} is a {ds.domain} dataset, not arrange")
    path, classifier = load_flo("arrange", args.checkpoint)
    env = ArrangeEnv(distractor_prob=0.0)
    rng = np.random.default_rng(args.seed)
    added: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    tasks = ds.tasks(args.measure or "train")
    objects = TEST_OBJECTS if args.measure == "test" else TRAIN_OBJECTS
    fired_total = wrong_total = far_total = holds_total = caught_total = 0
    by_angle = np.zeros((len(ANGLE_BANDS), 2), np.int64)  # placements, fired
    for index, task in enumerate(tasks):
        goal = task.goal
        pool = [o for o in objects if o not in (goal["a"], goal["b"])]
        frames, states = [], []
        for offset in placements(rng, args.poses, args.radius):
            env.set_scene(_scene(rng, goal["a"], goal["b"], offset, pool, DISTRACTOR_PROB))
            frames.append(env.render())
            states.append(env.state())
        pairs = [state_pair(s) for s in states]
        holds = np.array([relation_holds(goal["relation"], a, b) for a, b in pairs])
        clear = np.array([relation_distance(goal["relation"], a, b) >= args.margin for a, b in pairs])
        adapted = classifier.adapt(goal_images(ds, task, args.seed), args.steps)
        probs = classifier.score(adapted, np.stack(frames))
        fired = probs >= classifier.threshold
        far = np.flatnonzero(fired & clear)  # the false positives a negative may be made of
        fired_total += int(fired.sum())
        wrong_total += int((fired & ~holds).sum())
        far_total += len(far)
        holds_total += int(holds.sum())
        caught_total += int((fired & holds).sum())
        angles = np.array([angle_off(goal["relation"], a, b) for a, b in pairs])
        for k, (lo, hi) in enumerate(ANGLE_BANDS):
            band = (angles >= lo) & (angles < hi)
            by_angle[k] += (int(band.sum()), int((fired & band).sum()))
        if len(far) and args.out is not None:
            picks = far[np.argsort(-probs[far], kind="stable")[: args.keep]]
            added[task.task_id] = (np.stack([frames[i] for i in picks]), np.stack([states[i] for i in picks]))
        if (index + 1) % 50 == 0:
            print(
                f"[{index + 1}/{len(tasks)}] fired {fired_total}, of them {wrong_total} with the relation "
                f"not holding, {far_total} at least {args.margin} m out",
                flush=True,
            )
    env.close()
    rate = far_total / max(fired_total, 1)
    print(
        f"{len(tasks)} {args.measure or 'train'} tasks, {args.poses} placements each: the goal fired on "
        f"{fired_total}, of them {wrong_total} with the relation not holding and {far_total} ({rate:.0%}) at "
        f"least {args.margin} m from it; it fired on {caught_total} of the {holds_total} where it holds "
        f"(recall {caught_total / max(holds_total, 1):.2f})"
    )
    for (lo, hi), (n, f) in zip(ANGLE_BANDS, by_angle, strict=True):
        print(f"  {lo:g}-{min(hi, 180):g} degrees off: fired on {f} of {n} ({f / max(n, 1):.0%})")
    if args.out is None:
        return
    record = {
        "checkpoint": str(path),
        "poses_per_task": args.poses,
        "radius": args.radius,
        "margin": args.margin,
        "keep": args.keep,
        "seed": args.seed,
        "steps": args.steps,
    }
    out = extend_negatives(ds, args.out, added, tag=args.tag, record=record)
    print(
        f"{sum(len(a[0]) for a in added.values())} negatives added to {len(added)} tasks in {out.path} "
        f"({out.version})"
    )


if __name__ == "__main__":
    main()
