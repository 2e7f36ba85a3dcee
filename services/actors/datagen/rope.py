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

Three more kinds of a task's own negatives, none by default (``--count twist_negatives=N`` and the like),
are the shapes an optimiser reaches that are not the goal (issue 10): ``twist_negatives`` are the goal
shape turned by at least ``TWIST_MIN_ANGLE`` or mirrored, and ``near_negatives`` the goal shape bent
``NEAR_BEND_SIGMA`` per bend (several times a positive's bend), each kept only when it lies at least
``NEGATIVE_MARGIN`` from the goal (and a near miss at most ``NEAR_MAX_DISTANCE``), and drawn as a positive
would be. The rope distance is not rotation-invariant, so a turned goal is a failure; CEM against a FLO
reward ends on such shapes. A third kind, ``edge_negatives``, is the goal shape drawn as a positive would be
but pushed past an edge of the view, so that ``EDGE_OUT`` of its pearls lie out of it: CEM against a
classifier that sees the rope's silhouette alone drags ropes to the edge, where the part still in view can
pass for the goal while the whole is another shape. By the true shape such an image can be the goal, yet
it does not show that it is, and no positive is cut by the view's edge; so it is a negative. They are drawn
after every other image of the task, so a dataset without them holds the same tasks, images and states as
before they existed.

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
TWIST_MIN_ANGLE = np.deg2rad(20.0)  # a turn of the goal shape smaller than this may lie within the margin
NEAR_BEND_SIGMA = 0.2  # radians per bend: a near miss is bent about three times as much as a positive
NEAR_MAX_DISTANCE = 3 * NEGATIVE_MARGIN  # metres: farther than this a bent goal is no longer a near miss
EDGE_OUT = (2, 6)  # pearls of 12 out of view in an edge negative: fewer barely shows; more leaves a stub
MAX_DRAWS_PER_NEGATIVE = 50  # draws that may fall within the margin before a kind of negative gives up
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


def turned(shape: np.ndarray, angle: float, mirrored: bool = False) -> np.ndarray:
    """``shape`` [n, 2] about its centre of mass: mirrored in its x axis first if asked, then turned."""
    xy = np.asarray(shape, dtype=np.float64)[:, :2]
    centre = xy.mean(axis=0)
    xy = xy - centre
    if mirrored:
        xy = xy * np.array([1.0, -1.0])
    c, s = np.cos(angle), np.sin(angle)
    return xy @ np.array([[c, s], [-s, c]]) + centre


def _kept_renderings(
    env: RopeEnv, goal: np.ndarray, count: int, rng: np.random.Generator, draw: Any, max_distance: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Up to ``count`` renderings of shapes ``draw(i, rng)`` makes (``i``: the draw's number), each bent
    slightly and placed anywhere in any colour as a positive is, kept where it lies between
    ``NEGATIVE_MARGIN`` and ``max_distance`` from ``goal``. Fewer when the draws keep falling outside (a goal
    that is its own mirror image)."""
    out: list[tuple[np.ndarray, np.ndarray]] = []
    for i in range(MAX_DRAWS_PER_NEGATIVE * count):
        if len(out) == count:
            break
        pearls = random_translation(perturb_shape(draw(i, rng), rng, BEND_SIGMA), rng)
        if NEGATIVE_MARGIN <= rope_distance(pearls, goal) <= max_distance:
            out.append(render_pearls(env, pearls, rng))
    return out


def twist_renderings(
    env: RopeEnv, goal: np.ndarray, count: int, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The goal shape turned or mirrored (alternately), as negatives (see the module)."""

    def draw(i: int, rng: np.random.Generator) -> np.ndarray:
        if i % 2 == 0:
            return turned(goal, rng.uniform(TWIST_MIN_ANGLE, 2 * np.pi - TWIST_MIN_ANGLE))
        return turned(goal, rng.uniform(0.0, 2 * np.pi), mirrored=True)

    return _kept_renderings(env, goal, count, rng, draw, np.inf)


def near_renderings(
    env: RopeEnv, goal: np.ndarray, count: int, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The goal shape bent more than a positive, as negatives (see the module)."""
    return _kept_renderings(
        env, goal, count, rng, lambda _i, rng: perturb_shape(goal, rng, NEAR_BEND_SIGMA), NEAR_MAX_DISTANCE
    )


def cut_by_edge(pearls: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``pearls`` (inside the view) pushed across a random edge of it until 2 to 5 (``EDGE_OUT``) pearl
    centres lie beyond it, the next one still inside."""
    xy = np.asarray(pearls, dtype=np.float64)[:, :2].copy()
    axis, sign = int(rng.integers(2)), float(rng.choice([-1.0, 1.0]))
    out = int(rng.integers(*EDGE_OUT))
    along = np.sort(sign * xy[:, axis])[::-1]  # distance toward the chosen edge, farthest first
    # shifted by d, the out-th farthest pearl lies beyond the edge and the (out+1)-th within it
    d = rng.uniform(TABLE_HALF - along[out - 1], TABLE_HALF - along[out])
    xy[:, axis] += sign * d
    return xy


def edge_renderings(
    env: RopeEnv, goal: np.ndarray, count: int, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The goal shape cut by the view's edge, as negatives (see the module)."""
    out = []
    for _ in range(count):
        pearls = cut_by_edge(random_translation(perturb_shape(goal, rng, BEND_SIGMA), rng), rng)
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
        "twist_negatives": 0,
        "near_negatives": 0,
        "edge_negatives": 0,
    }
    # added later; left out of the id when 0
    unversioned = frozenset({"twist_negatives", "near_negatives", "edge_negatives"})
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
                        {
                            "positives": counts["positives"],
                            "path_negatives": counts["path_negatives"],
                            "twist_negatives": counts.get("twist_negatives", 0),
                            "near_negatives": counts.get("near_negatives", 0),
                            "edge_negatives": counts.get("edge_negatives", 0),
                        },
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
        renderings += twist_renderings(env, goal, int(unit.params.get("twist_negatives", 0)), rng)
        renderings += near_renderings(env, goal, int(unit.params.get("near_negatives", 0)), rng)
        renderings += edge_renderings(env, goal, int(unit.params.get("edge_negatives", 0)), rng)
        images, states = zip(*positives, start_image, *renderings, strict=True)
        task: dict[str, Any] = {
            "name": f"rope shape {unit.unit_id}",
            "positives": list(range(n_pos)),
            "negatives": list(range(n_pos, len(images))),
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
