"""Rope meta-training data (paper Appendix B.2): goal shapes from random drags, shown anywhere on the table.

A task: from a straight rope, take random grasp-drag primitives until some pearl is more than 10 cm from
where it started, then freeze the shape; that shape (centred) is the task's goal. Its positives are the
frozen shape bent slightly, moved to a random place on the table, in a random one of the 5 colours: only
the shape matters. They are placed kinematically and rendered, with no physics, so a positive costs one
frame (~1 ms). Frozen shapes within ``MIN_BEND`` of a straight rope are discarded (a straight rope is
reachable from every start, so such a task would be every task's negative and none's goal).

A task's own ``negatives`` (``path_negatives`` images, 10 by default) are the shapes on its way to the goal:
first the start image itself (the straight rope it was dragged from, rendered exactly as the task's ``init``
places and colours it; ``meta["start_image"]`` points at it), then renderings of the start and of the shape
after each drag but the last, taken in turn, each drawn as a positive of that shape would be (bent slightly,
anywhere on the table, any colour), so that only the shape tells them from the task's positives. Path shapes
within ``NEGATIVE_MARGIN`` of the goal are left out (positives lie up to about 0.02 m from it), and a start
that close is redrawn. Without them the start, the same rope in the same orientation, was the one failure
meta-training never showed: a classifier at test AUC 0.95 fired on the start of 77 % of the test tasks.

Beside its own, a task's negatives are the positives of the other tasks of its split and its split's pool
(images after random primitives from random straight ropes), both added by the manifest's negatives rule
(``common.dataset``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common.domains.rope import (
    NEGATIVE_MARGIN,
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


def find_task_shape(env: RopeEnv, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random drags from a random straight rope until a pearl has moved more than FREEZE_DISPLACEMENT.

    Returns (path [n, 12, 2]: the start pearls, then the pearls after each drag before the last, frozen
    pearls [12, 2]); ``n`` is the number of primitives taken. A shape that ends too straight, or too close
    to its start (``NEGATIVE_MARGIN``), is dropped and another rope drawn."""
    while True:
        env.reset(seed=int(rng.integers(2**31)))
        start = env.pearl_positions()[:, :2]
        path = [start]
        for _ in range(MAX_TASK_PRIMITIVES):
            env.step(random_primitive(env, rng, TASK_MOVE))
            now = env.pearl_positions()[:, :2]
            if np.linalg.norm(now - start, axis=1).max() > FREEZE_DISPLACEMENT:
                if bend(now) >= MIN_BEND and rope_distance(start, now) >= NEGATIVE_MARGIN:
                    return np.stack(path), now
                break  # moved far but still straight (or still the start's shape): start over
            path.append(now)


def render_shape(env: RopeEnv, shape: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One positive of ``shape``: slightly bent, at a random place, in a random colour. (image, state)."""
    return render_pearls(env, random_translation(perturb_shape(shape, rng, BEND_SIGMA), rng), rng)


def render_pearls(
    env: RopeEnv, pearls: np.ndarray, rng: np.random.Generator, colour: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``pearls`` as they are, in ``colour`` (default: a random one). (image, state)."""
    env.set_colour(int(rng.integers(len(COLOURS))) if colour is None else colour)
    env.set_pearls(pearls)
    return env.render_image(), np.asarray(pearls, dtype=np.float32).reshape(-1)


def path_renderings(
    env: RopeEnv, path: np.ndarray, goal: np.ndarray, count: int, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` renderings of the ``path`` shapes at least ``NEGATIVE_MARGIN`` from ``goal``, each as a
    positive of that shape would be drawn, the shapes taken in turn from the first after the start (which
    the start image already shows); a bent rendering that comes within the margin is shown unbent."""
    shapes = [p for p in path if rope_distance(p, goal) >= NEGATIVE_MARGIN]  # path[0], the start, always is
    out = []
    for i in range(count):
        shape = shapes[(i + 1) % len(shapes)]
        pearls = random_translation(perturb_shape(shape, rng, BEND_SIGMA), rng)
        if rope_distance(pearls, goal) < NEGATIVE_MARGIN:
            pearls = random_translation(shape, rng)
        out.append(render_pearls(env, pearls, rng))
    return out


class RopeGenerator(DomainGenerator):
    domain = "rope"
    version = "2"  # 2: each task's own negatives are its start and path shapes; meta["start_image"]
    # Train counts are the paper's (360 x 30 + 1000 = 11,800 images); val/test pools and the path negatives
    # (360 x 10 more train images) are ours.
    defaults = {
        "train_tasks": 360,
        "positives": 30,
        "path_negatives": 10,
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
                        {"positives": counts["positives"], "path_negatives": counts["path_negatives"]},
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
        path, frozen = find_task_shape(env, rng)
        start = path[0]
        goal = frozen - frozen.mean(axis=0)
        n_pos = int(unit.params["positives"])
        positives = [render_shape(env, goal, rng) for _ in range(n_pos)]
        init_pearls = random_translation(start, rng)
        init = {"pearls": init_pearls.round(6).tolist(), "colour": int(rng.integers(len(COLOURS)))}
        start_image = render_pearls(env, np.asarray(init["pearls"]), rng, init["colour"])
        n_neg = int(unit.params.get("path_negatives", 0))
        renderings = path_renderings(env, path, goal, max(n_neg - 1, 0), rng)
        images, states = zip(*positives, start_image, *renderings, strict=True)
        task: dict[str, Any] = {
            "name": f"rope shape {unit.unit_id}",
            "positives": list(range(n_pos)),
            "negatives": list(range(n_pos, n_pos + min(n_neg, 1) + len(renderings))),
            "goal": {"pearls": goal.round(6).tolist()},
            "init": init,
            "meta": {
                "primitives": len(path),
                "max_displacement": float(np.linalg.norm(frozen - start, axis=1).max()),
                "start_distance": rope_distance(init_pearls, goal),
                "start_image": n_pos,  # the init as the env shows it; the first own negative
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
