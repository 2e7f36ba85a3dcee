"""Does an arrangement goal tell its two objects apart? Firing on the pair swapped, per task.

    python scripts/arrange_swap_check.py [--split test] [--checkpoint PATH] [--poses 40]

For each task of the split: the FLO goal adapted from its 5 goal images (seed 0) at the threshold
``--flo-threshold calibrated`` gives it (the median p of 10 other success images), scored on ``--poses``
fresh placements of its pair in three kinds, drawn as the datagen draws its images (random yaw, arm pose;
distractors with ``--distractors``):

- *goal*: a in the relation to b (the share that fires is the goal's recall);
- *swapped*: b in the relation to a, that is a in the opposite one. Only the objects' identities tell this
  from the goal, so where a and b share a colour only their shapes do;
- *other*: a in one of the six remaining relations.

The tasks are then grouped by whether their two objects share a colour.
"""

from __future__ import annotations

import argparse

import numpy as np

from common.dataset import Dataset
from common.domains.arrange import RELATIONS, relation_holds, state_pair
from services.actors.datagen.arrange import DISTRACTOR_PROB, _offset_in, _scene
from services.actors.envs.arrange import TEST_OBJECTS, TRAIN_OBJECTS, ArrangeEnv
from services.classifier.service import load_flo
from services.planner.evaluate import _goal_images

KINDS = ("goal", "swapped", "other")


def opposite(relation: str) -> str:
    return RELATIONS[(RELATIONS.index(relation) + len(RELATIONS) // 2) % len(RELATIONS)]


def colour(object_id: str) -> str:
    return object_id.split("_", 1)[0]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big", help="dataset whose tasks are used")
    parser.add_argument("--split", default="test", choices=["train", "val", "test"])
    parser.add_argument("--tasks", type=int, help="the split's first N tasks only")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument("--poses", type=int, default=40, help="placements of each kind per task")
    parser.add_argument("--distractors", action="store_true", help="1-3 distractors one time in three")
    parser.add_argument("--seed", type=int, default=0, help="the placements' draw")
    args = parser.parse_args(argv)
    ds = Dataset.open(args.data)
    if ds.domain != "arrange":
        raise SystemExit(f"{args.data} is a {ds.domain} dataset, not arrange")
    path, clf = load_flo("arrange", args.checkpoint)
    print(f"checkpoint {path}, {args.split} tasks of {ds.path}, {args.poses} placements of each kind")
    env = ArrangeEnv(distractor_prob=0.0)
    rng = np.random.default_rng(args.seed)
    objects = TEST_OBJECTS if args.split == "test" else TRAIN_OBJECTS
    groups: dict[bool, list[np.ndarray]] = {True: [], False: []}
    tasks = ds.tasks(args.split)[: args.tasks]
    for task in tasks:
        goal = task.goal
        a, b, relation = goal["a"], goal["b"], goal["relation"]
        shots, others = _goal_images(ds, task, 0)
        adapted = clf.adapt(shots)
        threshold = float(np.median(clf.score(adapted, others)))
        pool = [o for o in objects if o not in (a, b)] if args.distractors else []
        rest = [r for r in RELATIONS if r not in (relation, opposite(relation))]
        rates = []
        for kind in KINDS:
            frames, wrong = [], 0
            for _ in range(args.poses):
                place = {"goal": relation, "swapped": opposite(relation)}.get(kind)
                offset = _offset_in(rng, place or rest[int(rng.integers(len(rest)))])
                env.set_scene(_scene(rng, a, b, offset, pool, DISTRACTOR_PROB))
                frames.append(env.render())
                wrong += relation_holds(relation, *state_pair(env.state())) != (kind == "goal")
            if wrong:
                raise RuntimeError(f"{task.task_id}: {wrong} {kind} placements labelled against their kind")
            rates.append(float(np.mean(clf.score(adapted, np.stack(frames)) >= threshold)))
        same = colour(a) == colour(b)
        groups[same].append(np.array(rates))
        print(
            f"{task.task_id} {a} {relation} {b}{' (one colour)' if same else ''}: threshold {threshold:.2f}, "
            + ", ".join(f"{k} {r:.0%}" for k, r in zip(KINDS, rates, strict=True)),
            flush=True,
        )
    env.close()
    for same, rows in groups.items():
        if rows:
            mean = np.mean(rows, axis=0)
            print(
                f"{'one colour' if same else 'two colours'} ({len(rows)} tasks): fires on "
                + ", ".join(f"{k} {r:.0%}" for k, r in zip(KINDS, mean, strict=True))
            )


if __name__ == "__main__":
    main()
