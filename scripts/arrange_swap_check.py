"""Does an arrangement goal tell its two objects apart? Firing on the pair swapped, per task.

    python scripts/arrange_swap_check.py [--split test] [--checkpoint PATH] [--poses 40]

For each task of the split: the FLO goal adapted from its 5 goal images (seed 0) at the threshold
``--flo-threshold calibrated --calibration-fires F`` gives it (``--fires F``; 0.5 by default, the median p of
10 other success images, at which the design notes' figures were measured), scored on ``--poses``
fresh placements of its pair in these kinds, drawn as the datagen draws its images (random yaw, arm pose;
with ``--distractor-prob P``, 1-3 distractors from the split's other objects in that share of them):

- *goal*: a in the relation to b (the share that fires is the goal's recall);
- *swapped*: b in the relation to a, that is a in the opposite one. Only the objects' identities tell this
  from the goal, so where a and b share a colour only their shapes do;
- *other*: a in one of the six remaining relations;
- *look-alike*: an object of the split's of a's (or b's) colour and another shape in the relation in its
  place, a and b not in it (``scripts/arrange_lookalike_negatives.py``); only tasks whose objects have one;
- *edge*: a just outside the relation, 24-32 deg off its direction or 1-5 cm beyond its distance band
  (``scripts/arrange_edge_negatives.py``), where the datagen leaves no image; drawn from a stream of its own,
  so the other kinds' placements are what they were before it;
- *midpoint*: a (or b) and a look-alike of it either side of a place in the relation, 6-14 cm from it,
  neither in the relation (``straddling_scene``): where one feature point per colour, averaged over the two,
  stands in it; only tasks whose objects have a look-alike; a stream of its own too;
- *pushed* and *pushed-not*: scenes as a planner's pushes leave them, 1-3 distractors shoved into the pair or
  it into them, the finger down against the last object pushed (``scripts/arrange_pushed_examples.py``),
  where the relation holds (recall) or does not; a stream of their own.

The tasks are then grouped by whether their two objects share a colour. With distractors, the false
firings (swapped and other) of the pairs of two colours are split by whether a distractor has the colour of
a or of b.
"""

from __future__ import annotations

import argparse
import sys
import types
from pathlib import Path

import numpy as np
import torch

from common.dataset import Dataset
from common.domains.arrange import RELATIONS, colour_of, one_colour, relation_holds, state_pair
from services.actors.datagen.arrange import _offset_in, _scene
from services.actors.envs.arrange import TEST_OBJECTS, TRAIN_OBJECTS, ArrangeEnv
from services.classifier.service import load_flo
from services.classifier.views import VIEWS
from services.planner.evaluate import _goal_images, calibrated_threshold

sys.path.insert(0, str(Path(__file__).resolve().parent))
from arrange_edge_negatives import EDGE_ANGLE, EDGE_FAR, edge_offset
from arrange_lookalike_negatives import look_alikes, lookalike_scene, straddling_scene
from arrange_pushed_examples import pushed_scene

KINDS = ("goal", "swapped", "other", "look-alike", "edge", "midpoint", "pushed", "pushed-not")


def opposite(relation: str) -> str:
    return RELATIONS[(RELATIONS.index(relation) + len(RELATIONS) // 2) % len(RELATIONS)]


def _zero_pairs(clf: object) -> None:
    """Make a FLO net's pair features zeros. Their head columns then get no inner-loop gradient either, so
    the goal is the net's points alone (the pair head's weights stay in the graph, at zero gradient, for the
    inner loop's autograd)."""
    pairs = getattr(getattr(clf, "net", None), "pairs", None)
    if pairs is None:
        raise SystemExit("--without-pairs: the checkpoint's net has no pair head")
    width = pairs.mix.out_features

    def zeros(self: torch.nn.Module, h: torch.Tensor) -> torch.Tensor:
        unused = sum(p.square().sum() for p in self.parameters())  # a gradient of zeros, not a broadcast
        return h.new_zeros(h.shape[0], width) + 0 * unused

    pairs.forward = types.MethodType(zeros, pairs)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/arrange-big", help="dataset whose tasks are used")
    parser.add_argument("--split", default="test", choices=["train", "val", "test"])
    parser.add_argument("--tasks", type=int, help="the split's first N tasks only")
    parser.add_argument("--checkpoint", help="FLO checkpoint (default: the one the classifier service uses)")
    parser.add_argument("--poses", type=int, default=40, help="placements of each kind per task")
    parser.add_argument(
        "--distractor-prob", type=float, default=0.0, help="share of images with 1-3 distractors"
    )
    parser.add_argument("--seed", type=int, default=0, help="the placements' draw")
    parser.add_argument(
        "--fires",
        type=float,
        default=0.5,
        help="share of the 10 held-out success images the threshold fires on",
    )
    parser.add_argument(
        "--without-pairs",
        action="store_true",
        help="the net's pair features (--pairs) read as zeros: what the relation head adds, by ablation",
    )
    parser.add_argument(
        "--and-checkpoint",
        help="a second FLO net: a placement fires only where both goals fire, each at its own calibrated "
        "threshold (an AND of two nets, each calibrated per goal)",
    )
    parser.add_argument(
        "--views",
        choices=VIEWS,
        help="score each frame on the goal's own pair alone (services/classifier/views.py)",
    )
    args = parser.parse_args(argv)
    ds = Dataset.open(args.data)
    if ds.domain != "arrange":
        raise SystemExit(f"{args.data} is a {ds.domain} dataset, not arrange")
    path, clf = load_flo("arrange", args.checkpoint)
    if args.without_pairs:
        _zero_pairs(clf)
    second = load_flo("arrange", args.and_checkpoint)[1] if args.and_checkpoint else None
    if args.views:
        clf.views = args.views
        if second is not None:
            second.views = args.views
        print(f"views: {args.views}")
    if second is not None:
        print(f"AND {args.and_checkpoint}, each calibrated on its own")
    print(f"checkpoint {path}, {args.split} tasks of {ds.path}, {args.poses} placements of each kind")
    env = ArrangeEnv(distractor_prob=0.0)
    rng = np.random.default_rng(args.seed)
    edge_rng = np.random.default_rng([args.seed, 1])
    midpoint_rng = np.random.default_rng([args.seed, 2])
    pushed_rng = np.random.default_rng([args.seed, 3])
    objects = TEST_OBJECTS if args.split == "test" else TRAIN_OBJECTS
    groups: dict[bool, list[np.ndarray]] = {True: [], False: []}
    false_firings = {True: [0, 0], False: [0, 0]}  # two-colour pairs: alike distractor -> [images, fired]
    tasks = ds.tasks(args.split)[: args.tasks]
    for task in tasks:
        goal = task.goal
        a, b, relation = goal["a"], goal["b"], goal["relation"]
        shots, others = _goal_images(ds, task, 0)
        adapted = clf.adapt(shots)
        threshold = calibrated_threshold(clf.score(adapted, others), args.fires)
        if second is not None:
            adapted_2 = second.adapt(shots)
            threshold_2 = calibrated_threshold(second.score(adapted_2, others), args.fires)
        pool = [o for o in objects if o not in (a, b)]
        same = one_colour(goal)
        rest = [r for r in RELATIONS if r not in (relation, opposite(relation))]
        rates = []
        for kind in KINDS:
            has_double = look_alikes(a, (b,), objects) or look_alikes(b, (a,), objects)
            if kind in ("look-alike", "midpoint") and not has_double:
                rates.append(float("nan"))
                continue
            frames, alike, wrong = [], [], 0
            for i in range(args.poses):
                if kind == "look-alike":
                    placed = lookalike_scene(rng, goal, "ab"[i % 2], objects)
                    if placed is None:
                        raise RuntimeError(f"{task.task_id}: no place for a look-alike")
                elif kind == "midpoint":
                    placed = straddling_scene(midpoint_rng, goal, "ab"[i % 2], objects)
                    if placed is None:
                        raise RuntimeError(f"{task.task_id}: no place for a midpoint pair")
                elif kind in ("pushed", "pushed-not"):
                    made = pushed_scene(env, pushed_rng, goal, pool, holds=kind == "pushed")
                    if made is None:
                        raise RuntimeError(f"{task.task_id}: no {kind} scene in 20 tries")
                    frames.append(made[0])
                    wrong += relation_holds(relation, *state_pair(made[1])) != (kind == "pushed")
                    alike.append(False)
                    continue
                elif kind == "edge":
                    offset = edge_offset(edge_rng, relation, EDGE_ANGLE, EDGE_FAR, sideways=i % 3 != 2)
                    placed = _scene(edge_rng, a, b, offset, pool, args.distractor_prob)
                else:
                    place = {"goal": relation, "swapped": opposite(relation)}.get(kind)
                    offset = _offset_in(rng, place or rest[int(rng.integers(len(rest)))])
                    placed = _scene(rng, a, b, offset, pool, args.distractor_prob)
                env.set_scene(placed)
                frames.append(env.render())
                wrong += relation_holds(relation, *state_pair(env.state())) != (kind == "goal")
                colours = {colour_of(o["id"]) for o in placed["objects"][2:]}
                alike.append(bool(colours & {colour_of(a), colour_of(b)}))
            if wrong:
                raise RuntimeError(f"{task.task_id}: {wrong} {kind} placements labelled against their kind")
            fired = clf.score(adapted, np.stack(frames)) >= threshold
            if second is not None:
                fired &= second.score(adapted_2, np.stack(frames)) >= threshold_2
            rates.append(float(np.mean(fired)))
            if kind in ("swapped", "other") and not same:
                for flag, hit in zip(alike, fired, strict=True):
                    false_firings[flag][0] += 1
                    false_firings[flag][1] += int(hit)
        groups[same].append(np.array(rates))
        print(
            f"{task.task_id} {a} {relation} {b}{' (one colour)' if same else ''}: threshold {threshold:.2f}, "
            + ", ".join(f"{k} {r:.0%}" for k, r in zip(KINDS, rates, strict=True) if r == r),
            flush=True,
        )
    env.close()
    for same, rows in groups.items():
        if rows:
            table = np.stack(rows)
            print(
                f"{'one colour' if same else 'two colours'} ({len(rows)} tasks): fires on "
                + ", ".join(
                    f"{k} {np.nanmean(col):.0%} ({int(np.isfinite(col).sum())} tasks)"
                    if np.isnan(col).any()
                    else f"{k} {np.mean(col):.0%}"
                    for k, col in zip(KINDS, table.T, strict=True)
                    if np.isfinite(col).any()
                )
            )
    if args.distractor_prob:
        for flag, (n, hits) in false_firings.items():
            print(
                f"two colours, {'a' if flag else 'no'} distractor of a's or b's colour: fired on {hits} of "
                f"{n} placements where the relation does not hold ({hits / max(n, 1):.1%})"
            )


if __name__ == "__main__":
    main()
