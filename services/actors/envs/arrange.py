"""Object arrangement: push two objects on a tabletop into a relative position (paper Sec. 5.1, App. B.1).

The scene is a table with a low rim, a pusher finger at the end of a two-link arm, two task objects and up
to three distractors, seen by a fixed camera in front of the table looking down at 45 degrees.

Table frame, as the camera sees it: +x is to the right, +y is away from the camera ("behind"). A relation
says where object ``a`` is relative to object ``b``; the relations, their geometry and the state layout are
:mod:`common.domains.arrange`'s.

Objects come from a catalogue of 5 shapes x 6 colours. ``TEST_OBJECTS`` (8 of the 30) are held out for test
tasks only; every shape and every colour still occurs among ``TRAIN_OBJECTS``, so a test object is a new
combination of seen attributes, as the paper's held-out real objects were new instances of seen kinds.

The model has a fixed set of object slots; each slot body carries one geom per shape and a scene switches on
the one it needs (visible group, collisions, colour, inertia) by editing model arrays, so changing the
objects never recompiles the model or rebuilds the renderer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from common.domains import IMAGE_SIZE
from common.domains.arrange import (
    MAX_DISTRACTORS,
    N_SLOTS,
    RELATION_ANGLE,
    STATE_DIM,
    relation_distance,
    relation_holds,
)
from services.actors.envs.base import ImageRenderer, fast_visual_xml


@dataclass(frozen=True)
class Shape:
    geom: str  # MuJoCo geom type
    size: tuple[float, float, float]
    rest_z: float  # height of the centre when resting on the table
    radius: float  # footprint radius (any yaw), for placing objects without overlap

    @property
    def bound(self) -> float:
        """Bounding-sphere radius: the object's reach in any orientation, tipped over included."""
        return float(np.linalg.norm([self.radius, self.rest_z]))


SHAPES: dict[str, Shape] = {
    "cube": Shape("box", (0.027, 0.027, 0.027), 0.027, 0.039),
    "cylinder": Shape("cylinder", (0.026, 0.032, 0.0), 0.032, 0.027),
    "disc": Shape("cylinder", (0.038, 0.013, 0.0), 0.013, 0.039),
    "bar": Shape("box", (0.044, 0.017, 0.022), 0.022, 0.048),
    # A triangular prism (convex mesh); an ellipsoid "pebble" was tried and rocks and rolls when pushed.
    "prism": Shape("mesh", (0.038, 0.038, 0.022), 0.022, 0.038),
}
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.12, 0.1),
    "green": (0.15, 0.7, 0.2),
    "blue": (0.12, 0.25, 0.9),
    "yellow": (0.95, 0.85, 0.1),
    "purple": (0.6, 0.2, 0.75),
    "orange": (1.0, 0.5, 0.05),
}
CATALOGUE: tuple[str, ...] = tuple(f"{c}_{s}" for s in SHAPES for c in COLOURS)
# Held out: each shape at least once, each colour at least once, and no two held-out objects look alike.
TEST_OBJECTS: tuple[str, ...] = (
    "red_disc",
    "green_bar",
    "blue_prism",
    "yellow_cube",
    "purple_cylinder",
    "orange_bar",
    "blue_cylinder",
    "green_cube",
)
TRAIN_OBJECTS: tuple[str, ...] = tuple(o for o in CATALOGUE if o not in TEST_OBJECTS)
OBJECT_SETS = {"train": TRAIN_OBJECTS, "test": TEST_OBJECTS, "all": CATALOGUE}

TABLE = 0.28  # half-size of the table top
RIM = 0.26  # inner face of the rim
OBJECT_REACH = 0.2  # object centres are placed within +-OBJECT_REACH
PUSH_REACH = 0.24  # pusher xy range
PUSHER_RADIUS = 0.012
PUSHER_LENGTH = 0.07
Z_LOW = 0.004  # finger tip just above the table: pushes objects, never rubs the table
Z_HIGH = 0.09  # finger tip above the tallest object (0.064): travels without touching anything
SHOULDER = np.array([0.32, 0.44, 0.2])
UPPER_ARM, FOREARM = 0.5, 0.42
PARKED_Z = -0.5  # unused slots wait under the table, invisible and without collisions
OBJECT_MASS = 0.1

# Measured over 200 pushes aimed at objects: with 0.2 s pushes objects are flung and still slide ~7 mm on
# average after the step; with 0.4 s pushes and friction 0.8, ~1 mm, so a step's image shows where things
# stay. 10 ms steps were as stable as 5 ms ones (as few objects tip, none leave the table).
TIMESTEP = 0.01
PUSH_STEPS = 40  # 0.4 s for a push of up to ~0.14 m
DESCEND_STEPS = 8  # only when the push starts above an object
SETTLE_STEPS = 5
AT_REST = 1e-3  # m/s, rad/s: slower objects count as still


def object_shape(object_id: str) -> Shape:
    return SHAPES[object_id.split("_", 1)[1]]


def _model_xml(size: int) -> str:
    slots = []
    for i in range(N_SLOTS):
        geoms = "\n".join(
            f'      <geom name="s{i}_{name}" type="{s.geom}" '
            + (f'mesh="{name}"' if s.geom == "mesh" else f'size="{" ".join(map(str, s.size))}"')
            + ' contype="1" conaffinity="3"/>'
            for name, s in SHAPES.items()
        )
        slots.append(
            f'    <body name="slot{i}" pos="{0.1 * i} 0 {PARKED_Z}">\n      <freejoint name="slot{i}"/>\n'
            f'      <inertial pos="0 0 0" mass="{OBJECT_MASS}" diaginertia="2e-5 2e-5 2e-5"/>\n'
            f"{geoms}\n    </body>"
        )
    arm = "\n".join(
        f'    <body name="{name}" mocap="true" pos="0 0 0.3"><geom type="capsule" size="{r} {length / 2}"'
        f' contype="0" conaffinity="0" rgba="0.3 0.3 0.33 1"/></body>'
        for name, r, length in (("upper_arm", 0.02, UPPER_ARM), ("forearm", 0.015, FOREARM))
    )
    rims = "\n".join(
        f'    <geom type="box" pos="{x} {y} 0.012" size="{sx} {sy} 0.012" rgba="0.45 0.33 0.22 1"/>'
        for x, y, sx, sy in (
            (0, RIM + 0.01, RIM + 0.02, 0.01),
            (0, -RIM - 0.01, RIM + 0.02, 0.01),
            (RIM + 0.01, 0, 0.01, RIM),
            (-RIM - 0.01, 0, 0.01, RIM),
        )
    )
    kp, kv = 3000, 66  # critically damped for the finger's 0.36 kg; lags ~2 mm mid-push
    return f"""
<mujoco model="arrange">
  <compiler angle="radian" autolimits="true"/>
  <asset><mesh name="prism" vertex="{_prism_vertices(SHAPES["prism"])}"/></asset>
  <option timestep="{TIMESTEP}" integrator="implicitfast" iterations="20" ls_iterations="8"/>
  {fast_visual_xml(size)}
  <default><geom friction="0.8 0.005 0.0001" rgba="0.5 0.5 0.5 1"/></default>
  <worldbody>
    <light pos="0.2 -0.4 1.5" dir="-0.1 0.3 -1" castshadow="false" diffuse="0.55 0.55 0.55"/>
    <light directional="true" dir="0 0 -1" castshadow="false" diffuse="0.2 0.2 0.2"/>
    <camera name="front" pos="0 -0.42 0.6" xyaxes="1 0 0 0 0.6 0.42" fovy="46"/>
    <geom type="plane" size="2 2 0.1" pos="0 0 -0.6" rgba="0.22 0.22 0.25 1" contype="0" conaffinity="0"/>
    <!-- The top is a plane: plane contacts are analytic, box-box ones cost several times more. -->
    <geom name="table" type="plane" size="{TABLE} {TABLE} 0.01" rgba="0.6 0.58 0.54 1"/>
    <geom type="box" pos="0 0 -0.021" size="{TABLE} {TABLE} 0.02" rgba="0.6 0.58 0.54 1" contype="0"
      conaffinity="0"/>
{rims}
    <geom type="box" pos="{SHOULDER[0]} {SHOULDER[1]} {SHOULDER[2] / 2 - 0.3}" size="0.04 0.04
      {SHOULDER[2] / 2 + 0.3}" rgba="0.3 0.3 0.33 1" contype="0" conaffinity="0"/>
{arm}
    <body name="pusher" gravcomp="1">
      <joint name="px" type="slide" axis="1 0 0" range="{-PUSH_REACH} {PUSH_REACH}" armature="0.05"/>
      <joint name="py" type="slide" axis="0 1 0" range="{-PUSH_REACH} {PUSH_REACH}" armature="0.05"/>
      <joint name="pz" type="slide" axis="0 0 1" range="0 0.15" armature="0.05"/>
      <geom name="finger" type="cylinder" size="{PUSHER_RADIUS} {PUSHER_LENGTH / 2}" pos="0 0
        {PUSHER_LENGTH / 2}" mass="0.3" contype="2" conaffinity="0" rgba="0.2 0.2 0.22 1"/>
      <geom type="sphere" size="0.02" pos="0 0 {PUSHER_LENGTH}" mass="0.01" contype="0" conaffinity="0"
        rgba="0.3 0.3 0.33 1"/>
    </body>
{chr(10).join(slots)}
  </worldbody>
  <actuator>
    <position name="ax" joint="px" kp="{kp}" kv="{kv}" forcerange="-20 20"/>
    <position name="ay" joint="py" kp="{kp}" kv="{kv}" forcerange="-20 20"/>
    <position name="az" joint="pz" kp="{kp}" kv="{kv}" forcerange="-4 4"/>
  </actuator>
</mujoco>
"""


def _box_inertia(mass: float, hx: float, hy: float, hz: float) -> np.ndarray:
    return mass / 3 * np.array([hy**2 + hz**2, hx**2 + hz**2, hx**2 + hy**2])


def _shape_inertia(shape: Shape) -> np.ndarray:
    m, (a, b, c) = OBJECT_MASS, shape.size
    if shape.geom == "box":
        return _box_inertia(m, a, b, c)
    if shape.geom == "cylinder":
        return m * np.array([(3 * a**2 + 4 * b**2) / 12, (3 * a**2 + 4 * b**2) / 12, a**2 / 2])
    # The prism, approximated by the cylinder of equal area (the body's inertia barely matters here).
    r = a * 0.64
    return m * np.array([(3 * r**2 + 4 * c**2) / 12, (3 * r**2 + 4 * c**2) / 12, r**2 / 2])


def _prism_vertices(shape: Shape) -> str:
    radius, _, half_height = shape.size
    corners = [(radius * math.cos(t), radius * math.sin(t)) for t in np.pi / 2 + np.arange(3) * 2 * np.pi / 3]
    return " ".join(f"{x:.5f} {y:.5f} {z}" for z in (-half_height, half_height) for x, y in corners)


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def sample_free_xy(
    rng: np.random.Generator, radius: float, placed: list[tuple[np.ndarray, float]]
) -> np.ndarray | None:
    """A uniform object position on the table that keeps 5 mm clear of everything in ``placed`` (None after
    200 tries)."""
    for _ in range(200):
        xy = rng.uniform(-OBJECT_REACH, OBJECT_REACH, size=2)
        if all(np.linalg.norm(xy - p) >= radius + r + 0.005 for p, r in placed):
            return xy
    return None


def sample_pusher(rng: np.random.Generator, placed: list[tuple[np.ndarray, float]]) -> list[float]:
    """A random arm pose: anywhere over the table, down on it where that is free, otherwise raised."""
    xy = rng.uniform(-PUSH_REACH, PUSH_REACH, size=2)
    free = all(np.linalg.norm(xy - p) >= r + PUSHER_RADIUS + 0.003 for p, r in placed)
    z = Z_LOW if free and rng.random() < 0.5 else float(rng.uniform(Z_HIGH - 0.02, Z_HIGH + 0.04))
    return [float(xy[0]), float(xy[1]), z]


def random_scene(rng: np.random.Generator, pool: tuple[str, ...], distractor_prob: float) -> dict[str, Any]:
    """A json-able scene: two task objects from ``pool``, maybe distractors, an arm pose."""
    i, j = rng.choice(len(pool), size=2, replace=False)
    pair = (pool[int(i)], pool[int(j)])
    ids = list(pair)
    if rng.random() < distractor_prob:
        others = [o for o in pool if o not in pair]
        n = int(rng.integers(1, MAX_DISTRACTORS + 1))
        ids += [others[int(k)] for k in rng.choice(len(others), size=min(n, len(others)), replace=False)]
    placed: list[tuple[np.ndarray, float]] = []
    objects = []
    for object_id in ids:
        radius = object_shape(object_id).radius
        xy = sample_free_xy(rng, radius, placed)
        if xy is None:
            continue  # a crowded table: fewer distractors (task objects come first and always fit)
        placed.append((xy, radius))
        objects.append(
            {"id": object_id, "pos": [float(xy[0]), float(xy[1])], "yaw": float(rng.uniform(0, np.pi))}
        )
    return {"objects": objects, "pusher": sample_pusher(rng, placed)}


class ArrangeEnv(gymnasium.Env):
    """Push two objects into a relative arrangement; observation is the 64x64 camera image.

    Action: Box(-1, 1, (4,)) = one short push. The finger lifts above the objects, travels to the start
    point ``a[:2] * PUSH_REACH`` (m, table frame), lowers (resting on an object if one is under it), and
    sweeps by ``a[2:] * push_length`` (default up to 0.1 m per axis), then the scene settles: 53 physics steps
    of 10 ms at most, plus one rendered frame. While every object is still, the part of a push before the
    finger nears an object is not simulated (the finger just follows its path), nor is a push that misses
    everything. Reward: 1.0 while the goal holds; episodes never terminate, they truncate at ``max_steps``.

    ``info["state"]`` (float32, STATE_DIM = 14): xy of object a, xy of object b, xy of 3 distractor slots
    (zeros where absent), pusher xyz, number of distractors. ``info["success"]`` and
    ``info["goal_distance"]`` (m from a to the goal region) appear when a goal is set.

    ``reset(options={"init": scene, "goal": goal})``: ``scene`` = ``{"objects": [{"id", "pos": [x, y],
    "yaw"}...], "pusher": [x, y, z]}`` with objects a, b first; ``goal`` = ``{"relation", "a", "b"}``
    naming catalogue ids of two objects in the scene. Without an init, a random scene from ``objects``
    ("train", "test" or "all").
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        image_size: int = IMAGE_SIZE,
        render_mode: str | None = "rgb_array",
        objects: str = "train",
        distractor_prob: float = 1 / 3,
        push_length: float = 0.1,
        max_steps: int = 50,
    ) -> None:
        self.image_size = image_size
        self.render_mode = render_mode
        self.pool = OBJECT_SETS[objects]
        self.distractor_prob = distractor_prob
        self.push_length = push_length
        self.max_steps = max_steps
        self.model = mujoco.MjModel.from_xml_string(_model_xml(image_size))
        self.data = mujoco.MjData(self.model)
        self._renderer: ImageRenderer | None = None
        self.observation_space = spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        m = self.model
        self._slot_body = [m.body(f"slot{i}").id for i in range(N_SLOTS)]
        self._slot_qpos = [int(m.jnt_qposadr[m.joint(f"slot{i}").id]) for i in range(N_SLOTS)]
        self._slot_dof = [int(m.jnt_dofadr[m.joint(f"slot{i}").id]) for i in range(N_SLOTS)]
        self._slot_geoms = [{s: m.geom(f"s{i}_{s}").id for s in SHAPES} for i in range(N_SLOTS)]
        self._pusher_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in ("px", "py", "pz")])
        self._pusher_dof = np.array([m.jnt_dofadr[m.joint(j).id] for j in ("px", "py", "pz")])
        self._arm_mocap = [int(m.body_mocapid[m.body(b).id]) for b in ("upper_arm", "forearm")]
        self.scene: dict[str, Any] = {"objects": [], "pusher": [0.0, 0.0, Z_HIGH]}
        self.goal: dict[str, Any] | None = None
        self._slot_of: dict[str, int] = {}
        self._steps = 0
        self.render_frames = True
        """False: ``reset`` and ``step`` return a blank image instead of rendering one (replaying pushes
        whose frames nobody looks at; rendering is about 60% of a step)."""
        self._blank = np.zeros((image_size, image_size, 3), np.uint8)

    # ----- scene ---------------------------------------------------------------------------------------

    def set_scene(self, scene: dict[str, Any]) -> None:
        """Place a scene kinematically (no simulation): objects at rest on the table, the arm posed."""
        objects = scene["objects"]
        if not 2 <= len(objects) <= N_SLOTS:
            raise ValueError(f"a scene needs 2 to {N_SLOTS} objects, got {len(objects)}")
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._slot_of = {}
        for i in range(N_SLOTS):
            active = objects[i]["id"] if i < len(objects) else None
            for name, g in self._slot_geoms[i].items():
                on = active is not None and name == active.split("_", 1)[1]
                m.geom_group[g] = 0 if on else 3  # the renderer shows groups 0-2 only
                m.geom_contype[g] = 1 if on else 0
                m.geom_conaffinity[g] = 3 if on else 0
            body, adr = self._slot_body[i], self._slot_qpos[i]
            if active is None:
                m.body_gravcomp[body] = 1.0  # parked: floats, touches nothing
                d.qpos[adr : adr + 7] = [0.1 * i, 0.0, PARKED_Z, 1, 0, 0, 0]
                continue
            if active in self._slot_of:
                raise ValueError(f"object {active} appears twice in the scene")
            self._slot_of[active] = i
            shape, colour = object_shape(active), COLOURS[active.split("_", 1)[0]]
            m.geom_rgba[self._slot_geoms[i][active.split("_", 1)[1]]] = (*colour, 1.0)
            m.body_gravcomp[body] = 0.0
            m.body_inertia[body] = _shape_inertia(shape)
            x, y = objects[i]["pos"]
            d.qpos[adr : adr + 3] = [x, y, shape.rest_z]
            d.qpos[adr + 3 : adr + 7] = _yaw_quat(float(objects[i].get("yaw", 0.0)))
        px, py, pz = [*scene["pusher"], Z_HIGH][:3]  # an xy-only arm pose is a raised arm
        d.qpos[self._pusher_qpos] = [px, py, pz]
        d.ctrl[:] = [px, py, pz]
        mujoco.mj_forward(m, d)
        self._pose_arm()
        self.scene = {"objects": [dict(o) for o in objects], "pusher": [float(px), float(py), float(pz)]}

    def _pose_arm(self) -> None:
        """Two-link arm from the shoulder behind the table to the finger top, elbow up (visual only)."""
        wrist = self.data.qpos[self._pusher_qpos] + np.array([0.0, 0.0, PUSHER_LENGTH])
        delta = wrist - SHOULDER
        horiz = float(np.hypot(delta[0], delta[1]))
        h = delta[:2] / horiz if horiz > 1e-6 else np.array([0.0, -1.0])
        lo, hi = abs(UPPER_ARM - FOREARM) + 1e-4, UPPER_ARM + FOREARM - 1e-4
        reach = float(np.clip(np.linalg.norm(delta), lo, hi))
        cos_alpha = (UPPER_ARM**2 + reach**2 - FOREARM**2) / (2 * UPPER_ARM * reach)
        phi = math.atan2(delta[2], horiz) + math.acos(float(np.clip(cos_alpha, -1.0, 1.0)))
        elbow = SHOULDER + UPPER_ARM * np.array([math.cos(phi) * h[0], math.cos(phi) * h[1], math.sin(phi)])
        fore_dir = wrist - elbow
        wrist = elbow + FOREARM * fore_dir / max(float(np.linalg.norm(fore_dir)), 1e-9)
        for mocap, (p, q) in zip(self._arm_mocap, ((SHOULDER, elbow), (elbow, wrist)), strict=True):
            self.data.mocap_pos[mocap] = (p + q) / 2
            mujoco.mju_quatZ2Vec(self.data.mocap_quat[mocap], q - p)
        mujoco.mj_kinematics(self.model, self.data)

    def object_xy(self, object_id: str) -> np.ndarray:
        adr = self._slot_qpos[self._slot_of[object_id]]
        return self.data.qpos[adr : adr + 2].copy()

    def state(self) -> np.ndarray:
        """The ground-truth vector of the class docstring."""
        out = np.zeros(STATE_DIM, np.float32)
        n = len(self.scene["objects"])
        for i in range(n):
            adr = self._slot_qpos[i]
            out[2 * i : 2 * i + 2] = self.data.qpos[adr : adr + 2]
        out[2 * N_SLOTS : 2 * N_SLOTS + 3] = self.data.qpos[self._pusher_qpos]
        out[-1] = n - 2
        return out

    # ----- gymnasium -----------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        init = options.get("init")
        if init is None:
            init = random_scene(self.np_random, self.pool, self.distractor_prob)
        self.set_scene(init)
        goal = options.get("goal")
        if goal is not None:
            missing = [goal[k] for k in ("a", "b") if goal[k] not in self._slot_of]
            if missing or goal["relation"] not in RELATION_ANGLE:
                raise ValueError(f"goal {goal} does not fit the scene (missing objects {missing})")
        self.goal = dict(goal) if goal is not None else None
        self._steps = 0
        image = self.render()
        return image, self._info(image)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        start = a[:2] * PUSH_REACH
        end = np.clip(start + a[2:] * self.push_length, -PUSH_REACH, PUSH_REACH)
        self._push(start, end)
        self._pose_arm()
        self._steps += 1
        image = self.render()
        info = self._info(image)
        reward = float(info.get("success", False))
        return image, reward, False, self._steps >= self.max_steps, info

    def _push(self, start: np.ndarray, end: np.ndarray) -> None:
        m, d = self.model, self.data
        d.qvel[self._pusher_dof] = 0.0
        s = np.arange(1, PUSH_STEPS + 1) / PUSH_STEPS
        path = start + (s * s * (3 - 2 * s))[:, None] * (end - start)  # smoothstep: slows before stopping
        first = self._first_contact(path)
        if first == PUSH_STEPS:
            # Nothing moves and the finger touches nothing: the outcome is known without simulating it.
            d.qpos[self._pusher_qpos] = d.ctrl[:] = [end[0], end[1], Z_LOW]
            mujoco.mj_forward(m, d)
            return
        # Lift and travel above every object: nothing can be touched, so move the finger kinematically.
        d.qpos[self._pusher_qpos] = [start[0], start[1], Z_HIGH]
        d.ctrl[:] = [start[0], start[1], Z_LOW]
        top = self._top_under(start)
        d.qpos[self._pusher_qpos[2]] = Z_LOW if top is None else min(top + 0.003, Z_HIGH)
        if top is not None:  # something is under the finger: let it come to rest on top, physically
            for _ in range(DESCEND_STEPS):
                mujoco.mj_step(m, d)
        elif first > 0:
            # Until the finger nears an object, it only tracks its path: start the simulation there, with the
            # path's velocity (about 40% of a push aimed at an object from 6 cm is skipped this way).
            d.qpos[self._pusher_qpos[:2]] = path[first - 1]
            d.qvel[self._pusher_dof[:2]] = (
                path[first - 1] - (path[first - 2] if first > 1 else start)
            ) / TIMESTEP
        for k in range(first, PUSH_STEPS):  # first is 0 when the finger starts on an object
            d.ctrl[:2] = path[k]
            mujoco.mj_step(m, d)
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(m, d)

    def _first_contact(self, path: np.ndarray) -> int:
        """Index of the first path point near an object (len(path) if none); 0 unless all objects are still."""
        near = np.zeros(len(path), bool)
        for object_id, i in self._slot_of.items():
            if np.abs(self.data.qvel[self._slot_dof[i] : self._slot_dof[i] + 6]).max() > AT_REST:
                return 0
            xy = self.data.qpos[self._slot_qpos[i] : self._slot_qpos[i] + 2]
            near |= np.linalg.norm(path - xy, axis=1) < object_shape(object_id).bound + PUSHER_RADIUS + 0.01
        return int(np.argmax(near)) if near.any() else len(path)

    def _top_under(self, xy: np.ndarray) -> float | None:
        """Height of the highest object top under a finger at ``xy`` (None when the table is free)."""
        top = None
        for object_id, i in self._slot_of.items():
            adr = self._slot_qpos[i]
            shape = object_shape(object_id)
            if np.linalg.norm(self.data.qpos[adr : adr + 2] - xy) < shape.radius + PUSHER_RADIUS + 0.003:
                upright = self.data.xmat[self._slot_body[i], 8] > 0.9
                height = self.data.qpos[adr + 2] + (shape.rest_z if upright else shape.radius)
                top = height if top is None else max(top, height)
        return None if top is None else float(top)

    def _info(self, image: np.ndarray) -> dict[str, Any]:
        info: dict[str, Any] = {"state": self.state(), "image": image}
        if self.goal is not None:
            pa, pb = self.object_xy(self.goal["a"]), self.object_xy(self.goal["b"])
            info["success"] = relation_holds(self.goal["relation"], pa, pb)
            info["goal_distance"] = relation_distance(self.goal["relation"], pa, pb)
        return info

    def counterfactual_frame(
        self, hidden: Sequence[str] = (), pusher: Sequence[float] | None = None
    ) -> np.ndarray:
        """The frame with the objects ``hidden`` moved under the table (where unused slots wait) and, if
        given, the finger at ``pusher`` (x, y, z); the scene is left as it was. For taking a frame apart."""
        saved = self.data.qpos.copy()
        for object_id in hidden:
            self.data.qpos[self._slot_qpos[self._slot_of[object_id]] + 2] = PARKED_Z
        if pusher is not None:
            self.data.qpos[self._pusher_qpos] = pusher
        mujoco.mj_forward(self.model, self.data)
        self._pose_arm()
        try:
            return self.render()
        finally:
            self.data.qpos[:] = saved
            mujoco.mj_forward(self.model, self.data)
            self._pose_arm()

    def render(self) -> np.ndarray:
        if not self.render_frames:
            return self._blank
        if self._renderer is None:
            self._renderer = ImageRenderer(self.model, "front", self.image_size)
        return self._renderer.render(self.data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
