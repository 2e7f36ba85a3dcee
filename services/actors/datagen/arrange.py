"""Object-arrangement meta-training data (paper App. B.1): a unit is one object pair, its images shared.

A unit draws a pair (a, b) and a few relations. It places the pair kinematically (set qpos, mj_forward, no
simulation) in many relative positions and renders each: ``positives`` configurations inside each of its
relations, plus configurations in none of them (the pair in another relation, or too far apart). Every image
has a random arm pose and, with probability 1/3, 1-3 distractors. Each relation is one task, labelled by
:func:`relation_holds` on the placed poses; its negatives are drawn from the unit's other images, so they
include the same pair in the unit's other relations. Other tasks' positives are not negatives in general
(a different pair is a different concept; the manifest's negatives rule leaves them out), so every task lists
its own negatives.

With the defaults, 122 train tasks (4 relations per pair, 31 pairs) of 25 positives and 45 negatives, and
45 images per task: 5,490 train images, as in the paper. Val: 16 tasks over new train-object pairs. Test: 20
tasks over 10 pairs of held-out objects, each with an ``init`` scene in which its relation does not hold; that
scene's image follows the unit's other images (``meta["start_image"]``, in neither positives nor negatives),
for checking that a classifier does not fire at the start.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common.domains.arrange import (
    MAX_DIST,
    MAX_DISTRACTORS,
    MIN_DIST,
    RELATION_ANGLE,
    RELATIONS,
    STATE_DIM,
    relation_holds,
    state_pair,
)
from services.actors.datagen.runner import DomainGenerator, Unit, UnitResult
from services.actors.envs.arrange import (
    OBJECT_REACH,
    TEST_OBJECTS,
    TRAIN_OBJECTS,
    ArrangeEnv,
    object_shape,
    sample_free_xy,
    sample_pusher,
)

SPLIT_INDEX = {"train": 0, "val": 1, "test": 2}  # each split draws seeds from its own stream
DISTRACTOR_PROB = 1 / 3
# Sampled pairs keep clear of every label boundary, as navigation's positives (70-90 units) keep clear of its
# negatives (100-200): a direction within +-15 deg of a relation's (its sector is +-22.5 deg), a distance
# inside the band by a margin, "too far apart" well beyond it. Near a boundary an image of 64 px (about 1 cm
# per px here) has no visible right label: with sectors tiling the circle and no margin, FLO stalled near
# 0.8 val AUC (generator version 1).
SAMPLE_HALF_ANGLE = math.radians(15.0)
SAMPLE_DIST = (MIN_DIST + 0.01, MAX_DIST - 0.03)
FAR_DIST = (MAX_DIST + 0.05, 0.34)  # "too far apart" negatives

_ENV: ArrangeEnv | None = None  # one per worker process, built on first use


def _env() -> ArrangeEnv:
    global _ENV
    if _ENV is None:
        _ENV = ArrangeEnv(distractor_prob=0.0)
    return _ENV


def _unit_seed(seed: int, split: str, i: int) -> int:
    return int(np.random.SeedSequence([seed, SPLIT_INDEX[split], i]).generate_state(1)[0])


def _sample_pairs(rng: np.random.Generator, objects: tuple[str, ...], n: int, exclude: set) -> list:
    """n distinct ordered pairs (a, b), skipping the unordered pairs in ``exclude`` while others remain."""
    pairs = [(a, b) for i, a in enumerate(objects) for b in objects[i + 1 :]]
    fresh = [p for p in pairs if frozenset(p) not in exclude]
    pool = fresh if len(fresh) >= n else pairs
    if n > len(pool):
        raise ValueError(f"asked for {n} object pairs, only {len(pool)} exist among {len(objects)} objects")
    picked = [pool[int(k)] for k in rng.choice(len(pool), size=n, replace=False)]
    return [(a, b) if rng.random() < 0.5 else (b, a) for a, b in picked]


class ArrangeGenerator(DomainGenerator):
    domain = "arrange"
    version = "3"  # 2: sampled pairs keep clear of label boundaries; 3: start images (meta["start_image"])
    defaults = {
        "train_tasks": 122,
        "val_tasks": 16,
        "test_tasks": 20,
        "test_pairs": 10,
        "relations_per_pair": 4,
        "positives": 25,
        "negatives": 45,
    }
    state_dim = STATE_DIM

    def plan(self, counts: dict[str, int], seed: int) -> list[Unit]:
        rng = np.random.default_rng(np.random.SeedSequence([seed, 99]))
        per_pair = max(1, counts["relations_per_pair"])
        test_pairs = max(1, min(counts["test_pairs"], counts["test_tasks"])) if counts["test_tasks"] else 0
        sizes = {
            "train": _chunk(counts["train_tasks"], per_pair),
            "val": _chunk(counts["val_tasks"], per_pair),
            "test": _spread(counts["test_tasks"], test_pairs),
        }
        units: list[Unit] = []
        used: set = set()
        for split, tasks_per_unit in sizes.items():
            objects = TEST_OBJECTS if split == "test" else TRAIN_OBJECTS
            pairs = _sample_pairs(rng, objects, len(tasks_per_unit), used)
            used |= {frozenset(p) for p in pairs}
            for i, (n_tasks, (a, b)) in enumerate(zip(tasks_per_unit, pairs, strict=True)):
                relations = [
                    RELATIONS[int(k)] for k in rng.choice(len(RELATIONS), size=n_tasks, replace=False)
                ]
                params = {
                    "a": a,
                    "b": b,
                    "relations": relations,
                    "positives": counts["positives"],
                    "negatives": counts["negatives"],
                    "distractors": [o for o in objects if o not in (a, b)],
                    "init": split != "train",  # learners start val/test tasks from a scene
                }
                units.append(Unit(f"{split}-pair-{i:04d}", split, "task", _unit_seed(seed, split, i), params))
        return units

    def run(self, unit: Unit) -> UnitResult:
        p = unit.params
        rng = np.random.default_rng(unit.seed)
        env = _env()
        relations: list[str] = p["relations"]
        n_pos, n_neg = int(p["positives"]), int(p["negatives"])
        n_extra = negative_only_images(len(relations), n_pos, n_neg)
        others = [r for r in RELATIONS if r not in relations]
        offsets = [_offset_in(rng, r) for r in relations for _ in range(n_pos)]
        for j in range(n_extra):
            if others and j % 2 == 0:
                offsets.append(_offset_in(rng, others[int(rng.integers(len(others)))]))
            else:
                t, dist = rng.uniform(0, 2 * math.pi), rng.uniform(*FAR_DIST)
                offsets.append(np.array([dist * math.cos(t), dist * math.sin(t)]))
        images, states = [], []
        for offset in offsets:
            scene = _scene(rng, p["a"], p["b"], offset, p["distractors"], DISTRACTOR_PROB)
            env.set_scene(scene)
            images.append(env.render())
            states.append(env.state())
        state_arr = np.stack(states)
        shares = np.array_split(len(relations) * n_pos + rng.permutation(n_extra), len(relations))
        tasks: list[dict[str, Any]] = []
        for r in relations:
            holds = np.array([relation_holds(r, *state_pair(s)) for s in state_arr])
            positives = np.flatnonzero(holds)
            # This task's share of the negative-only images (so that every image serves some task), then
            # random others from the unit: the same pair in the other relations, other tasks' shares.
            own = shares[len(tasks)][~holds[shares[len(tasks)]]][:n_neg]
            rest = np.setdiff1d(np.flatnonzero(~holds), own)
            fill = rng.choice(rest, size=min(n_neg - len(own), len(rest)), replace=False)
            negatives = np.sort(np.concatenate([own, fill]).astype(np.int64))
            goal = {"relation": r, "a": p["a"], "b": p["b"]}
            meta: dict[str, Any] = {"relation": r, "a": p["a"], "b": p["b"]}
            init = _init_scene(rng, goal, p["distractors"]) if p["init"] else None
            if init is not None:  # its image goes after the labelled ones
                env.set_scene(init)
                meta["start_image"] = len(images)
                images.append(env.render())
                states.append(env.state())
            tasks.append(
                {
                    "name": f"{p['a']}-{r}-{p['b']}",
                    "positives": positives.tolist(),
                    "negatives": negatives.tolist(),
                    "goal": goal,
                    "init": init,
                    "meta": meta,
                }
            )
        return UnitResult(images=np.stack(images), states=np.stack(states), tasks=tasks)


def negative_only_images(n_relations: int, positives: int, negatives: int) -> int:
    """Images a unit adds beyond its positives: enough that each task can draw all its negatives, and about
    ``negatives`` unique images per task in all (k*positives + k*(negatives-positives) = k*negatives)."""
    k = n_relations
    return max(k * (negatives - positives), negatives - (k - 1) * positives, 0)


def unit_images(params: dict[str, Any]) -> int:
    """Number of images a unit renders (positives of each relation plus negative-only images, then one start
    image per task when its tasks have an ``init``)."""
    k = len(params["relations"])
    starts = k if params.get("init") else 0
    return (
        k * int(params["positives"])
        + negative_only_images(k, int(params["positives"]), int(params["negatives"]))
        + starts
    )


def _chunk(n: int, size: int) -> list[int]:
    """n tasks in units of ``size`` (the last one smaller)."""
    return [min(size, n - i) for i in range(0, n, size)]


def _spread(n: int, parts: int) -> list[int]:
    """n tasks over ``parts`` units as evenly as possible (20 test tasks over 10 pairs: 2 each)."""
    return [n // parts + (i < n % parts) for i in range(parts)] if parts else []


def _offset_in(rng: np.random.Generator, relation: str) -> np.ndarray:
    """A relative position a - b well inside ``relation``'s sector and distance band (see SAMPLE_*)."""
    t = RELATION_ANGLE[relation] + rng.uniform(-SAMPLE_HALF_ANGLE, SAMPLE_HALF_ANGLE)
    d = rng.uniform(*SAMPLE_DIST)
    return np.array([d * math.cos(t), d * math.sin(t)])


def _scene(
    rng: np.random.Generator,
    a: str,
    b: str,
    offset: np.ndarray,
    distractor_pool: list[str],
    distractor_prob: float,
) -> dict[str, Any]:
    """A json-able scene with b uniform on the table and a at b + offset; distractors; a random arm pose."""
    ra, rb = object_shape(a).radius, object_shape(b).radius
    if np.linalg.norm(offset) < ra + rb + 0.005:  # the two would overlap: push a out along the same direction
        offset = offset * (ra + rb + 0.005) / np.linalg.norm(offset)
    # b's range so that both centres stay within +-OBJECT_REACH.
    lo = np.maximum(-OBJECT_REACH, -OBJECT_REACH - offset)
    hi = np.minimum(OBJECT_REACH, OBJECT_REACH - offset)
    pb = rng.uniform(lo, hi)
    pa = pb + offset
    placed = [(pa, ra), (pb, rb)]
    objects = [
        {"id": o, "pos": [float(x), float(y)], "yaw": float(rng.uniform(0, np.pi))}
        for o, (x, y) in ((a, pa), (b, pb))
    ]
    if distractor_pool and rng.random() < distractor_prob:
        n = min(int(rng.integers(1, MAX_DISTRACTORS + 1)), len(distractor_pool))
        for k in rng.choice(len(distractor_pool), size=n, replace=False):
            o = distractor_pool[int(k)]
            xy = sample_free_xy(rng, object_shape(o).radius, placed)
            if xy is not None:
                placed.append((xy, object_shape(o).radius))
                objects.append(
                    {"id": o, "pos": [float(xy[0]), float(xy[1])], "yaw": float(rng.uniform(0, np.pi))}
                )
    return {"objects": objects, "pusher": sample_pusher(rng, placed)}


def _init_scene(
    rng: np.random.Generator,
    goal: dict[str, Any],
    distractor_pool: list[str],
    distractor_prob: float = DISTRACTOR_PROB,
) -> dict[str, Any]:
    """A starting scene for a planner: the relation does not hold; the pair a few pushes from holding it.

    a starts at least 90 degrees round from the goal direction, 0.10-0.18 m from b, with both objects at
    least 5 cm inside the reach so that the finger can get behind either of them.
    """
    while True:
        turn = rng.uniform(math.pi / 2, 3 * math.pi / 2)
        t, d = RELATION_ANGLE[goal["relation"]] + turn, rng.uniform(0.10, 0.18)
        offset = np.array([d * math.cos(t), d * math.sin(t)])
        scene = _scene(rng, goal["a"], goal["b"], offset, distractor_pool, distractor_prob)
        pa, pb = (np.array(o["pos"]) for o in scene["objects"][:2])
        inside = max(np.abs(pa).max(), np.abs(pb).max()) <= OBJECT_REACH - 0.05
        if inside and not relation_holds(goal["relation"], pa, pb):
            return scene


GENERATOR = ArrangeGenerator()
