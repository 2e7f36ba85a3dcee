"""Visual navigation to a target object: the paper's VizDoom domain, rebuilt in MuJoCo.

A first-person camera moves in a walled room holding a target object and four distractors. Lengths are in
the paper's (VizDoom) "units": 1 unit = 1 cm, so a MuJoCo length in metres is ``units / 100``. The room is
600 x 600 units centred on the origin (walls at x, y = +-300), 200 units high, and every wall has its own
texture and colour so the view shows which way the agent faces.

Motion is kinematic: the agent is a mocap body moved by setting its pose, clamped to the room and blocked by
objects; ``mj_forward`` + one render per step, no contact physics. Evaluation's success is the paper's
"the target is in the lower third of the agent's view", computed from geometry by
:func:`common.domains.nav.in_lower_third`, which also owns the camera's height and tilt: it puts a target
38-94 units straight ahead in the lower third, so the dataset's positives (70-90 units, facing it within
+-30 deg) satisfy it and its negatives (100-200 units) almost never do.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from common.domains import IMAGE_SIZE
from common.domains.nav import (
    EYE_HEIGHT,
    FOVY_DEG,
    NUM_ACTIONS,
    NUM_DISTRACTORS,
    OBJECT_CENTRE,
    OBS_DIM,
    PITCH_DEG,
    in_lower_third,
    target_distance,
)
from services.actors.envs.base import ImageRenderer, fast_visual_xml

HALF_ROOM = 300.0  # units; walls at +-HALF_ROOM
WALL_HEIGHT = 200.0
AGENT_RADIUS = 15.0  # collision radius: the agent stays this far inside the walls
OBJECT_RADIUS = 15.0  # collision footprint of every object kind
FORWARD_STEP = 25.0  # units per "forward" action
TURN_STEP_DEG = 15.0  # degrees per turn action
OBJECT_MARGIN = 60.0  # objects stay this far from the walls
OBJECT_SEPARATION = 60.0  # min distance between object centres
START_DISTANCE = (150.0, 300.0)  # a random start pose's distance to the target
FORWARD, TURN_LEFT, TURN_RIGHT, NOOP = range(4)
FRAME_CACHE = 2048  # frames kept by pose (12 KB each at 64x64)

# Object catalogue: kind = shape index * len(COLOURS) + colour index. Every shape is 24 units tall, so every
# object's centre (the point success projects) is OBJECT_CENTRE above the floor. Shape: (geom type, size).
SHAPES: dict[str, tuple[int, tuple[float, float, float]]] = {
    "ball": (mujoco.mjtGeom.mjGEOM_SPHERE, (12.0, 0.0, 0.0)),
    "cube": (mujoco.mjtGeom.mjGEOM_BOX, (11.0, 11.0, 12.0)),
    "drum": (mujoco.mjtGeom.mjGEOM_CYLINDER, (16.0, 12.0, 0.0)),
    "pill": (mujoco.mjtGeom.mjGEOM_CAPSULE, (8.0, 4.0, 0.0)),
    "pillar": (mujoco.mjtGeom.mjGEOM_BOX, (5.0, 5.0, 12.0)),
}
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.9, 0.1, 0.1),
    "green": (0.1, 0.75, 0.15),
    "blue": (0.1, 0.25, 0.95),
    "yellow": (0.95, 0.85, 0.1),
}
KINDS: list[str] = [f"{c}-{s}" for s in SHAPES for c in COLOURS]
NUM_KINDS = len(KINDS)

# Walls: name -> (centre, euler turning the plane's normal into the room, plane half sizes, checker colours,
# tiles across); each wall looks different so the view shows which way the agent faces.
_H = WALL_HEIGHT / 2
_WALLS = {
    "north": ((0, HALF_ROOM, _H), (90, 0, 0), (HALF_ROOM, _H), ".75 .62 .45", ".55 .42 .3", "6 2"),
    "south": ((0, -HALF_ROOM, _H), (-90, 0, 0), (HALF_ROOM, _H), ".45 .55 .6", ".3 .35 .4", "12 4"),
    "east": ((HALF_ROOM, 0, _H), (0, -90, 0), (_H, HALF_ROOM), ".7 .55 .65", ".5 .4 .48", "1 10"),
    "west": ((-HALF_ROOM, 0, _H), (0, 90, 0), (_H, HALF_ROOM), ".85 .85 .8", ".35 .35 .35", "3 3"),
}


def _m(units: float) -> float:
    return units / 100.0


def _room_xml(size: int) -> str:
    tilt = math.radians(PITCH_DEG)
    assets, walls = [], []
    for name, (pos, euler, half, rgb1, rgb2, rep) in _WALLS.items():
        assets.append(
            f'<texture name="{name}" type="2d" builtin="checker" rgb1="{rgb1}" rgb2="{rgb2}" width="32" '
            f'height="32"/><material name="{name}" texture="{name}" texrepeat="{rep}" emission=".35"/>'
        )
        p = " ".join(f"{_m(v):.3f}" for v in pos)
        walls.append(
            f'<geom name="{name}" type="plane" pos="{p}" euler="{euler[0]} {euler[1]} {euler[2]}" '
            f'size="{_m(half[0]):.3f} {_m(half[1]):.3f} 1.5" material="{name}"/>'
        )
    slots = "".join(
        f'<body name="obj{i}" mocap="true" pos="0 0 0"><geom name="obj{i}" type="sphere" size="0.1" '
        f'contype="0" conaffinity="0"/></body>'
        for i in range(1 + NUM_DISTRACTORS)
    )
    h, r = _m(HALF_ROOM), _m(WALL_HEIGHT)
    return f"""
<mujoco model="navigate">
  <compiler angle="degree"/>
  {fast_visual_xml(size)}
  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1=".42 .42 .42" rgb2=".32 .32 .32" width="32"
             height="32"/>
    <material name="floor" texture="floor" texrepeat="10 10"/>
    <material name="ceiling" rgba=".55 .55 .5 1" emission=".8"/>
    {"".join(assets)}
  </asset>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <light pos="0 0 {r * 0.95:.3f}" dir="0 0 -1" directional="true" diffuse=".5 .5 .5" castshadow="false"/>
    <geom name="floor" type="plane" size="{h:.3f} {h:.3f} 1.5" material="floor"/>
    <geom name="ceiling" type="box" pos="0 0 {r + 0.05:.3f}" size="{h:.3f} {h:.3f} 0.05" material="ceiling"/>
    {"".join(walls)}
    <body name="agent" mocap="true" pos="0 0 0">
      <camera name="eye" pos="0 0 {_m(EYE_HEIGHT):.3f}" fovy="{FOVY_DEG}"
              xyaxes="0 -1 0 {math.sin(tilt):.6f} 0 {math.cos(tilt):.6f}"/>
    </body>
    {slots}
  </worldbody>
</mujoco>"""


@dataclass
class Layout:
    """The room's objects: ``kinds[0]`` / ``xy[0]`` is the target, the rest distractors (units)."""

    kinds: list[int]
    xy: np.ndarray  # float64 [5, 2]

    def to_json(self) -> dict[str, Any]:
        objs = [{"kind": KINDS[k], "pos": [float(p[0]), float(p[1])]} for k, p in zip(self.kinds, self.xy)]
        return {"target": objs[0], "distractors": objs[1:]}

    @classmethod
    def from_json(cls, init: dict[str, Any]) -> Layout:
        objs = [init["target"], *init["distractors"]]
        if len(objs) != 1 + NUM_DISTRACTORS:
            raise ValueError(f"a layout has 1 target and {NUM_DISTRACTORS} distractors, got {len(objs)}")
        return cls([KINDS.index(o["kind"]) for o in objs], np.array([o["pos"] for o in objs], dtype=float))


def random_layout(rng: np.random.Generator, kinds: list[int] | None = None) -> Layout:
    """Objects at random positions apart from each other and the walls; random distinct kinds if not given."""
    if kinds is None:
        kinds = [int(k) for k in rng.choice(NUM_KINDS, size=1 + NUM_DISTRACTORS, replace=False)]
    lim = HALF_ROOM - OBJECT_MARGIN
    while True:
        xy = rng.uniform(-lim, lim, size=(len(kinds), 2))
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(kinds)) * 1e9
        if gaps.min() >= OBJECT_SEPARATION:
            return Layout(list(kinds), xy)


def pose_free(layout: Layout, x: float, y: float) -> bool:
    """The agent fits at (x, y): inside the walls and not inside an object."""
    lim = HALF_ROOM - AGENT_RADIUS
    if abs(x) > lim or abs(y) > lim:
        return False
    gaps = np.hypot(layout.xy[:, 0] - x, layout.xy[:, 1] - y)
    return bool(gaps.min() >= AGENT_RADIUS + OBJECT_RADIUS)


def random_free_pose(layout: Layout, rng: np.random.Generator) -> tuple[float, float, float]:
    """A pose drawn uniformly over the room's free floor, any heading (walls and objects close up included)."""
    lim = HALF_ROOM - AGENT_RADIUS
    while True:
        x, y = rng.uniform(-lim, lim, 2)
        if pose_free(layout, x, y):
            return float(x), float(y), float(rng.uniform(-math.pi, math.pi))


def random_walk_poses(
    env: NavigateEnv, init: dict[str, Any], goal: dict[str, Any], n: int, rng: np.random.Generator
) -> list[tuple[float, float, float]]:
    """``n`` poses visited by 30-step random walks from the start of the scene ``init``/``goal``, each random
    action held for a geometric number of steps (4 on average, as ez-greedy exploration holds them): the
    views an exploring policy meets first. Leaves ``env`` in that scene."""
    poses: list[tuple[float, float, float]] = []
    while len(poses) < n:
        env.reset(options={"init": init, "goal": goal})
        for step in range(30):
            if step == 0 or rng.random() < 0.25:
                action = int(rng.integers(4))
            env.step(action)
            poses.append(env.pose)
    return poses[:n]


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class NavigateEnv(gymnasium.Env[np.ndarray, np.int64]):
    """Navigate to the target object in 30 steps (truncated there; never terminated).

    Actions (Discrete(4)): 0 forward 25 units, 1 turn left 15 deg, 2 turn right 15 deg, 3 no-op.
    Observation (as in the paper, the agent's pose): float32 ``[x / 300, y / 300, cos yaw, sin yaw]``.
    ``info["image"]``: the first-person uint8 [64, 64, 3] frame, which learned rewards are computed from
    (with ``render_mode=None`` it stays black: no frame is rendered, most of a step's cost, for the oracle).
    ``info["state"]`` (float32 [18]): agent x, y (units), yaw (rad, in [-pi, pi)); target x, y; distractors
    1..4 x, y (indices 5..12); target kind (13); distractor kinds (14..17), kinds indexing :data:`KINDS`.
    ``info["success"]``: :func:`in_lower_third` for the target; the reward is that indicator (the ground
    truth, for oracles; learned-objective training replaces it). ``info["target_distance"]`` in units.

    ``reset(options={"init": init, "goal": goal})``: ``init`` is a dataset task's
    ``{"target": {"kind", "pos"}, "distractors": [...], "agent": {"pos": [x, y], "yaw": rad}}`` ("agent" is
    optional: a random start 150-300 units from the target); ``goal`` ``{"kind", "pos"}`` places that object
    as the target. Without options: a random layout and start from the seed.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        image_size: int = IMAGE_SIZE,
        render_mode: str | None = "rgb_array",
        max_steps: int = 30,
    ) -> None:
        self.image_size = image_size
        self.render_mode = render_mode
        self.max_steps = max_steps
        self.model = mujoco.MjModel.from_xml_string(_room_xml(image_size))
        self.data = mujoco.MjData(self.model)
        self._renderer = ImageRenderer(self.model, "eye", image_size)
        self._slot_geoms = [self.model.geom(f"obj{i}").id for i in range(1 + NUM_DISTRACTORS)]
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(OBS_DIM,), dtype=np.float32)
        self.layout = Layout(list(range(1 + NUM_DISTRACTORS)), np.zeros((1 + NUM_DISTRACTORS, 2)))
        self.pose = (0.0, 0.0, 0.0)
        self._steps = 0
        self._image = np.zeros((image_size, image_size, 3), np.uint8)
        # Frames by exact pose, for the current layout. Episodes that start from one pose and follow a
        # nearly greedy policy repeat the same poses, bit for bit, over and over: in a 50K-step DQN run 88 %
        # of the frames had been rendered before, and rendering is 90 % of a step's cost.
        self._frames: collections.OrderedDict[tuple[float, float, float], np.ndarray] = (
            collections.OrderedDict()
        )
        self._frames_layout: tuple[Any, ...] = ()

    # -- scene control (also used by the datagen, which places the agent directly) --
    def set_layout(self, layout: Layout) -> None:
        self.layout = layout
        placed = (tuple(int(k) for k in layout.kinds), np.asarray(layout.xy, np.float64).tobytes())
        if placed != self._frames_layout:
            self._frames.clear()
            self._frames_layout = placed
        for slot, (kind, (x, y)) in enumerate(zip(layout.kinds, layout.xy)):
            colour, shape = KINDS[kind].split("-")
            gtype, size = SHAPES[shape]
            g = self._slot_geoms[slot]
            self.model.geom_type[g] = gtype
            self.model.geom_size[g] = [_m(v) for v in size]
            self.model.geom_rgba[g] = [*COLOURS[colour], 1.0]
            self.model.geom_rbound[g] = _m(max(size) * 2)
            self.data.mocap_pos[self.model.body(f"obj{slot}").mocapid[0]] = [_m(x), _m(y), _m(OBJECT_CENTRE)]

    def set_pose(self, x: float, y: float, yaw: float) -> np.ndarray:
        """Move the agent and return the rendered frame."""
        self.pose = (float(x), float(y), wrap_angle(float(yaw)))
        mid = self.model.body("agent").mocapid[0]
        self.data.mocap_pos[mid] = [_m(x), _m(y), 0.0]
        self.data.mocap_quat[mid] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        mujoco.mj_forward(self.model, self.data)
        if self.render_mode is None:  # geometry only, for rewards that need no frame
            return self._image
        frame = self._frames.get(self.pose)
        if frame is None:
            frame = self._frames[self.pose] = self._renderer.render(self.data)
            if len(self._frames) > FRAME_CACHE:
                self._frames.popitem(last=False)
        else:
            self._frames.move_to_end(self.pose)
        self._image = frame.copy()  # each step's info owns its frame (gymnasium's contract)
        return self._image

    def state(self) -> np.ndarray:
        x, y, yaw = self.pose
        return np.array([x, y, yaw, *self.layout.xy.ravel(), *self.layout.kinds], dtype=np.float32)

    def success(self) -> bool:
        tx, ty = self.layout.xy[0]
        return in_lower_third(*self.pose, float(tx), float(ty))

    def random_start(self, rng: np.random.Generator) -> tuple[float, float, float]:
        """A free pose 150-300 units from the target, random yaw, target not already in the lower third."""
        tx, ty = self.layout.xy[0]
        while True:
            d, bearing, yaw = rng.uniform(*START_DISTANCE), *rng.uniform(-math.pi, math.pi, size=2)
            x, y = tx + d * math.cos(bearing), ty + d * math.sin(bearing)
            if pose_free(self.layout, x, y) and not in_lower_third(x, y, yaw, tx, ty):
                return float(x), float(y), float(yaw)

    # -- gymnasium API --
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        init, goal = options.get("init"), options.get("goal")
        layout = Layout.from_json(init) if init else random_layout(self.np_random)
        if goal:
            layout.kinds[0] = KINDS.index(goal["kind"])
            layout.xy[0] = goal["pos"]
        self.set_layout(layout)
        if init and "agent" in init:
            (x, y), yaw = init["agent"]["pos"], init["agent"]["yaw"]
        else:
            x, y, yaw = self.random_start(self.np_random)
        self._steps = 0
        self.set_pose(x, y, yaw)
        return self._obs(), self._info()

    def step(self, action: np.int64 | int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = int(action)
        if not 0 <= a < 4:
            raise ValueError(f"action {action!r} not in Discrete(4)")
        x, y, yaw = self.pose
        if a == FORWARD:
            lim = HALF_ROOM - AGENT_RADIUS
            nx = min(max(x + FORWARD_STEP * math.cos(yaw), -lim), lim)
            ny = min(max(y + FORWARD_STEP * math.sin(yaw), -lim), lim)
            if pose_free(self.layout, nx, ny):  # an object blocks the whole step
                x, y = nx, ny
        elif a == TURN_LEFT:
            yaw += math.radians(TURN_STEP_DEG)
        elif a == TURN_RIGHT:
            yaw -= math.radians(TURN_STEP_DEG)
        self.set_pose(x, y, yaw)
        self._steps += 1
        info = self._info()
        return self._obs(), float(info["success"]), False, self._steps >= self.max_steps, info

    def render(self) -> np.ndarray:
        return self._image.copy()

    def close(self) -> None:
        self._renderer.close()

    def _obs(self) -> np.ndarray:
        x, y, yaw = self.pose
        return np.array([x / HALF_ROOM, y / HALF_ROOM, math.cos(yaw), math.sin(yaw)], dtype=np.float32)

    def _info(self) -> dict[str, Any]:
        x, y, _ = self.pose
        tx, ty = self.layout.xy[0]
        return {
            "image": self._image,
            "state": self.state(),
            "success": self.success(),
            "target_distance": target_distance(x, y, float(tx), float(ty)),
        }
