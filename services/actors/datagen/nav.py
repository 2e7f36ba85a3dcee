"""Meta-training data for visual navigation (paper, Appendix B "Visual Navigation").

A task: a random target kind at a random position and 4 random distractors elsewhere in the room;
``positives`` frames with the agent 70-90 units from the target facing it within +-30 deg (no distractor in
the line of sight), ``negatives`` frames 100-200 units away within +-30 deg (poses whose target falls in the
lower third are skipped, so no negative passes the evaluation's success test). Every task also carries an
``init`` (its layout + an agent start 150-300 units from the target) and a ``goal`` (the target), so learners
and planners can start from it; the agent's view there is the task's last image (``meta["start_image"]``,
in neither its positives nor its negatives), for checking that a classifier does not fire at the start. Pool
units hold shared negatives: random actions from random poses, facing a wall and facing a corner, each in a
fresh random room with no object in the lower third of the view. The manifest's negatives rule adds the
other targets' positives (``common.dataset``).

Splits: train and val tasks never pair a target with its two *held-out* distractor kinds (same shape in the
next colour, next shape in the same colour: :func:`held_out`); every test task has at least one, so test
tasks are new combinations of target and distractors, as in the paper. Seeds come from per-split streams.
Defaults: 100 train tasks x (50 + 50 + 1 start) + 200 pool = 10,300 train images; val and test 9 tasks + 20
pool each.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common.domains.nav import NUM_DISTRACTORS, STATE_DIM, in_lower_third
from services.actors.datagen.runner import DomainGenerator, Unit, UnitResult
from services.actors.envs.navigate import (
    AGENT_RADIUS,
    COLOURS,
    HALF_ROOM,
    KINDS,
    NUM_KINDS,
    OBJECT_RADIUS,
    SHAPES,
    Layout,
    NavigateEnv,
    pose_free,
    random_layout,
)

SPLITS = ("train", "val", "test")
POSITIVE_RANGE = (70.0, 90.0)
NEGATIVE_RANGE = (100.0, 200.0)
FACING_DEG = 30.0
POOL_CHUNK = 50  # pool images per unit
POOL_MODES = ("random_actions", "wall", "corner")
Pose = tuple[float, float, float]

_ENV: NavigateEnv | None = None


def _env() -> NavigateEnv:
    """One env per worker process, built on first use (its GL context belongs to this process)."""
    global _ENV
    if _ENV is None:
        _ENV = NavigateEnv()
    return _ENV


def held_out(target: int) -> set[int]:
    """Distractor kinds never seen with ``target`` in train/val: same shape next colour, next shape same
    colour."""
    shape, colour = divmod(target, len(COLOURS))
    return {
        shape * len(COLOURS) + (colour + 1) % len(COLOURS),
        ((shape + 1) % len(SHAPES)) * len(COLOURS) + colour,
    }


def choose_kinds(rng: np.random.Generator, split: str) -> list[int]:
    """[target, 4 distractors], distinct; test tasks include a held-out pair, train/val never do."""
    target = int(rng.integers(NUM_KINDS))
    banned = held_out(target)
    if split == "test":
        first = int(rng.choice(sorted(banned)))
        rest = [k for k in range(NUM_KINDS) if k not in (target, first)]
        distractors = [first, *(int(k) for k in rng.choice(rest, NUM_DISTRACTORS - 1, replace=False))]
        rng.shuffle(distractors)
    else:
        allowed = [k for k in range(NUM_KINDS) if k != target and k not in banned]
        distractors = [int(k) for k in rng.choice(allowed, NUM_DISTRACTORS, replace=False)]
    return [target, *distractors]


def occluded(layout: Layout, x: float, y: float) -> bool:
    """A distractor stands in the line of sight from (x, y) to the target."""
    a, t = np.array([x, y]), layout.xy[0]
    seg = t - a
    for p in layout.xy[1:]:
        s = float(np.clip(np.dot(p - a, seg) / np.dot(seg, seg), 0.0, 1.0))
        if np.linalg.norm(p - (a + s * seg)) < 2 * OBJECT_RADIUS:
            return True
    return False


def facing_pose(rng: np.random.Generator, layout: Layout, span: tuple[float, float], positive: bool) -> Pose:
    """A free pose ``span`` (min, max) units from the target, facing it within +-30 deg."""
    tx, ty = layout.xy[0]
    while True:
        d, bearing = rng.uniform(*span), rng.uniform(-math.pi, math.pi)
        x, y = tx + d * math.cos(bearing), ty + d * math.sin(bearing)
        yaw = math.atan2(ty - y, tx - x) + math.radians(rng.uniform(-FACING_DEG, FACING_DEG))
        if not pose_free(layout, x, y):
            continue
        if positive and not occluded(layout, x, y):
            return x, y, yaw
        if not positive and not in_lower_third(x, y, yaw, tx, ty):
            return x, y, yaw


def any_in_lower_third(layout: Layout, pose: Pose) -> bool:
    return any(in_lower_third(*pose, float(p[0]), float(p[1])) for p in layout.xy)


def pool_pose(rng: np.random.Generator, env: NavigateEnv, mode: str) -> Pose:
    """A pose for a shared negative in ``env``'s layout (random actions are taken in ``env`` itself)."""
    layout, lim = env.layout, HALF_ROOM - AGENT_RADIUS
    while True:
        if mode == "random_actions":
            x, y = rng.uniform(-lim, lim, size=2)
            if not pose_free(layout, x, y):
                continue
            env.set_pose(x, y, rng.uniform(-math.pi, math.pi))
            for action in rng.integers(0, 4, size=int(rng.integers(1, 16))):
                env.step(action)
            pose = env.pose
        elif mode == "wall":  # 20-150 units in front of one wall, facing it within +-30 deg
            normal = rng.uniform(0, 2 * math.pi) // (math.pi / 2) * (math.pi / 2)  # outward: 0, 90, 180, 270
            gap, along = rng.uniform(20.0, 150.0), rng.uniform(-HALF_ROOM + 50, HALF_ROOM - 50)
            depth = HALF_ROOM - max(gap, AGENT_RADIUS)
            c, s = round(math.cos(normal)), round(math.sin(normal))
            x, y = c * depth - s * along, s * depth + c * along
            pose = (x, y, normal + math.radians(rng.uniform(-FACING_DEG, FACING_DEG)))
        else:  # corner: 40-150 units out along its diagonal (+-20 deg), facing it within +-20 deg
            corner = np.array([rng.choice([-1.0, 1.0]), rng.choice([-1.0, 1.0])]) * HALF_ROOM
            out = math.atan2(-corner[1], -corner[0]) + math.radians(rng.uniform(-20.0, 20.0))
            d = rng.uniform(40.0, 150.0)
            x, y = corner[0] + d * math.cos(out), corner[1] + d * math.sin(out)
            pose = (x, y, out + math.pi + math.radians(rng.uniform(-20.0, 20.0)))
        if pose_free(layout, pose[0], pose[1]) and not any_in_lower_third(layout, pose):
            return pose


class NavGenerator(DomainGenerator):
    domain = "nav"
    version = "2"  # 2: the start view is stored (meta["start_image"])
    defaults = {
        "train_tasks": 100,
        "val_tasks": 9,
        "test_tasks": 9,
        "positives": 50,
        "negatives": 50,
        "pool_negatives": 200,  # train pool
        "eval_pool_negatives": 20,  # val and test pools, each
    }
    state_dim = STATE_DIM

    def plan(self, counts: dict[str, int], seed: int) -> list[Unit]:
        units = []
        for s, split in enumerate(SPLITS):
            images = {"positives": counts["positives"], "negatives": counts["negatives"]}
            for i in range(counts[f"{split}_tasks"]):
                units.append(Unit(f"{split}-task-{i:05d}", split, "task", _seed(seed, s, 0, i), images))
            pool = counts["pool_negatives" if split == "train" else "eval_pool_negatives"]
            for j, first in enumerate(range(0, pool, POOL_CHUNK)):
                params = {"first": first, "count": min(POOL_CHUNK, pool - first)}
                units.append(Unit(f"{split}-pool-{j:03d}", split, "pool", _seed(seed, s, 1, j), params))
        return units

    def run(self, unit: Unit) -> UnitResult:
        env, rng = _env(), np.random.default_rng(unit.seed)
        images, states = [], []

        def shoot(pose: Pose) -> None:
            images.append(env.set_pose(*pose))
            states.append(env.state())

        if unit.kind == "pool":
            for i in range(unit.params["first"], unit.params["first"] + unit.params["count"]):
                env.set_layout(random_layout(rng))
                shoot(pool_pose(rng, env, POOL_MODES[i % len(POOL_MODES)]))
            return UnitResult(np.stack(images), np.stack(states), [])
        kinds = choose_kinds(rng, unit.split)
        layout = random_layout(rng, kinds)
        env.set_layout(layout)
        n_pos, n_neg = unit.params["positives"], unit.params["negatives"]
        for i in range(n_pos + n_neg):
            shoot(facing_pose(rng, layout, POSITIVE_RANGE if i < n_pos else NEGATIVE_RANGE, i < n_pos))
        x, y, yaw = env.random_start(rng)
        shoot((x, y, yaw))  # the start view, images[n_pos + n_neg]
        scene = layout.to_json()
        colour, shape = KINDS[kinds[0]].split("-")
        task: dict[str, Any] = {
            "name": f"go to the {colour} {shape}",
            "positives": list(range(n_pos)),
            "negatives": list(range(n_pos, n_pos + n_neg)),
            "goal": scene["target"],
            "init": {**scene, "agent": {"pos": [x, y], "yaw": yaw}},
            "meta": {
                # Tasks with the same target kind are one concept: their positives are not this task's failures.
                "concept": KINDS[kinds[0]],
                "target_kind": KINDS[kinds[0]],
                "distractor_kinds": [KINDS[k] for k in kinds[1:]],
                "held_out_pair": bool(held_out(kinds[0]) & set(kinds[1:])),
                "start_image": n_pos + n_neg,
            },
        }
        return UnitResult(np.stack(images), np.stack(states), [task])


def _seed(seed: int, split: int, stream: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, split, stream, index]).generate_state(1)[0])


GENERATOR = NavGenerator()
