"""Rope meta-training data (paper Appendix B.2): goal shapes from random drags, shown anywhere on the table.

A task: from a straight rope, take random grasp-drag primitives until some pearl is more than 10 cm from
where it started, then freeze the shape; that shape (centred) is the task's goal. Its positives are the
frozen shape bent slightly, moved to a random place on the table, in a random one of the 5 colours: only
the shape matters. They are placed kinematically and rendered, with no physics, so a positive costs one
frame (~1 ms). Frozen shapes within ``MIN_BEND`` of a straight rope are discarded (a straight rope is
reachable from every start, so such a task would be every task's negative and none's goal).

A task's negatives are the positives of the other tasks of its split and its split's pool (images after
random primitives from random straight ropes), both added by the manifest's negatives rule
(``common.dataset``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common.domains.rope import (
    NUM_PEARLS,
    STATE_DIM,
    TABLE_HALF,
    bend,
    perturb_shape,
    random_translation,
    rope_distance,
)
from services.actors.datagen.runner import DomainGenerator, Unit, UnitResult
from services.actors.envs.rope import COLOURS, RopeEnv

FREEZE_DISPLACEMENT = 0.10  # metres: the paper's "any single pearl displaced by more than 10 cm"
TASK_MOVE = 0.4  # task drags move at most 0.4 * max_move = 10 cm per axis, so shapes build up over a few
MAX_TASK_PRIMITIVES = 30  # give up on a start rope after this many and draw another
MIN_BEND = 0.03  # metres: rope_distance to a straight rope below which a shape is too plain to be a task
BEND_SIGMA = 0.07  # radians of noise per bend for a positive's "small perturbation"
POOL_EPISODE = 10  # pool images per start rope (its first image is the straight rope itself)
POOL_UNIT = 50  # pool images per unit
SPLITS = ("train", "val", "test")
KINDS = ("task", "pool")

_ENV: RopeEnv | None = None


def _env() -> RopeEnv:
    """One env per worker process, built on first use (the renderer's GL context belongs to this process)."""
    global _ENV
    if _ENV is None:
        _ENV = RopeEnv()
    return _ENV


def unit_seed(seed: int, split: str, kind: str, index: int) -> int:
    """Seed of one unit, from the run seed and the unit's identity: each split and kind has its own stream."""
    sequence = np.random.SeedSequence([seed, SPLITS.index(split), KINDS.index(kind), index])
    return int(sequence.generate_state(1, dtype=np.uint32)[0])


def random_primitive(env: RopeEnv, rng: np.random.Generator, move_scale: float = 1.0) -> np.ndarray:
    """A random action that grasps the rope: a random pearl's position (plus noise well within the grasp
    radius), dragged by a uniform random offset of at most ``move_scale`` of the action range per axis.
    Uniform grasp points would mostly miss the rope, wasting simulation on no-ops."""
    pearl = env.pearl_positions()[int(rng.integers(NUM_PEARLS)), :2]
    grasp = (pearl + rng.normal(0.0, 0.2 * env.grasp_radius, size=2)) / TABLE_HALF
    move = rng.uniform(-move_scale, move_scale, size=2)
    return np.clip(np.concatenate([grasp, move]), -1.0, 1.0).astype(np.float32)


def find_task_shape(env: RopeEnv, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int]:
    """Random drags from a random straight rope until a pearl has moved more than FREEZE_DISPLACEMENT.

    Returns (start pearls [12, 2], frozen pearls [12, 2], primitives taken)."""
    while True:
        env.reset(seed=int(rng.integers(2**31)))
        start = env.pearl_positions()[:, :2]
        for count in range(1, MAX_TASK_PRIMITIVES + 1):
            env.step(random_primitive(env, rng, TASK_MOVE))
            now = env.pearl_positions()[:, :2]
            if np.linalg.norm(now - start, axis=1).max() > FREEZE_DISPLACEMENT:
                if bend(now) >= MIN_BEND:
                    return start, now, count
                break  # moved far but still straight: start over from another rope


def render_shape(env: RopeEnv, shape: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One positive of ``shape``: slightly bent, at a random place, in a random colour. (image, state)."""
    pearls = random_translation(perturb_shape(shape, rng, BEND_SIGMA), rng)
    env.set_colour(int(rng.integers(len(COLOURS))))
    env.set_pearls(pearls)
    return env.render_image(), pearls.astype(np.float32).reshape(-1)


class RopeGenerator(DomainGenerator):
    domain = "rope"
    version = "1"
    # Train counts are the paper's (360 x 30 + 1000 = 11,800 images); val/test pools are ours, for evaluation.
    defaults = {
        "train_tasks": 360,
        "positives": 30,
        "pool_negatives": 1000,
        "val_tasks": 20,
        "val_pool_negatives": 100,
        "test_tasks": 30,
        "test_pool_negatives": 100,
    }
    state_dim = STATE_DIM  # pearl (x, y), pearl 0 first, metres

    def plan(self, counts: dict[str, int], seed: int) -> list[Unit]:
        units: list[Unit] = []
        pool_keys = {"train": "pool_negatives", "val": "val_pool_negatives", "test": "test_pool_negatives"}
        for split in SPLITS:
            for i in range(counts[f"{split}_tasks"]):
                units.append(
                    Unit(
                        f"{split}-task-{i:05d}",
                        split,
                        "task",
                        unit_seed(seed, split, "task", i),
                        {"positives": counts["positives"]},
                    )
                )
            remaining, j = counts[pool_keys[split]], 0
            while remaining > 0:
                size = min(POOL_UNIT, remaining)
                units.append(
                    Unit(
                        f"{split}-pool-{j:04d}",
                        split,
                        "pool",
                        unit_seed(seed, split, "pool", j),
                        {"count": size},
                    )
                )
                remaining -= size
                j += 1
        return units

    def run(self, unit: Unit) -> UnitResult:
        rng = np.random.default_rng(unit.seed)
        env = _env()
        if unit.kind == "pool":
            return self._pool(env, rng, int(unit.params["count"]))
        start, frozen, count = find_task_shape(env, rng)
        goal = frozen - frozen.mean(axis=0)
        positives = [render_shape(env, goal, rng) for _ in range(int(unit.params["positives"]))]
        images, states = zip(*positives, strict=True)
        init_pearls = random_translation(start, rng)
        task: dict[str, Any] = {
            "name": f"rope shape {unit.unit_id}",
            "positives": list(range(len(images))),
            "negatives": [],
            "goal": {"pearls": goal.round(6).tolist()},
            "init": {"pearls": init_pearls.round(6).tolist(), "colour": int(rng.integers(len(COLOURS)))},
            "meta": {
                "primitives": count,
                "max_displacement": float(np.linalg.norm(frozen - start, axis=1).max()),
                "start_distance": rope_distance(init_pearls, goal),
            },
        }
        return UnitResult(np.stack(images), np.stack(states), [task])

    @staticmethod
    def _pool(env: RopeEnv, rng: np.random.Generator, count: int) -> UnitResult:
        images: list[np.ndarray] = []
        states: list[np.ndarray] = []
        while len(images) < count:
            image, info = env.reset(seed=int(rng.integers(2**31)))
            for step in range(min(POOL_EPISODE, count - len(images))):
                if step > 0:
                    image, _, _, _, info = env.step(random_primitive(env, rng))
                images.append(image)
                states.append(info["state"])
        return UnitResult(np.stack(images), np.stack(states).astype(np.float32), [])


GENERATOR = RopeGenerator()
