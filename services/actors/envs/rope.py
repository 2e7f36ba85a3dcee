"""Rope manipulation (paper Sec. 5.2): a rope of 12 pearls on a table, moved by grasp-drag-release primitives.

The rope is a 1-D MuJoCo flex whose edges are equality constraints (inextensible, no elasticity), so its
vertices slide on the table with friction and the rope bends when dragged (``docs/design-notes.md``, "The
rope"). Spring tendons from pearl i to pearl i+2 give it a little bending stiffness, which keeps dragged
shapes smooth instead of kinked. The pearls are visual-only spheres on the flex's vertex bodies; a grasp
is a weld switched on at run time.

Geometry, units and the goal distance are :mod:`common.domains.rope`'s (metres; the 1 m table is exactly
the top-down camera's view).

A primitive is 160 physics steps at dt=0.005 plus a frame: ~100-110 primitives per CPU-second.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from common.domains import IMAGE_SIZE
from common.domains.rope import (
    NUM_PEARLS,
    PEARL_SPACING,
    PLACE_HALF,
    TABLE_HALF,
    perturb_shape,
    random_straight_rope,
    rope_distance,
)
from services.actors.envs.base import ImageRenderer, fast_visual_xml

PEARL_RADIUS = 0.025  # drawn size: neighbours touch, ~3 px wide at 64 px
ROPE_RADIUS = 0.02  # collision radius of the flex, hence the height of the vertices above the table
ROPE_MASS = 0.12
BENDING_STIFFNESS = 100.0  # stable at dt=0.005 (1000 is not)
TIMESTEP = 0.005
PARK_XY = (0.9, 0.9)  # the gripper waits out of the camera's view between primitives
CAMERA_HEIGHT = 1.0

# Rope colours (RGB): a task's positives take any of them, so the classifier learns colour is irrelevant.
COLOURS = (
    (0.85, 0.12, 0.10),  # red
    (0.10, 0.65, 0.20),  # green
    (0.15, 0.30, 0.90),  # blue
    (0.95, 0.80, 0.10),  # yellow
    (0.70, 0.20, 0.80),  # purple
)


def build_model(image_size: int = IMAGE_SIZE, bending_stiffness: float = BENDING_STIFFNESS) -> mujoco.MjModel:
    fovy = float(np.degrees(2 * np.arctan(TABLE_HALF / CAMERA_HEIGHT)))
    xml = f"""
<mujoco model="rope">
  <!-- noslip: without it soft friction lets the bending springs creep the resting rope ~1 cm per 2 s -->
  <option timestep="{TIMESTEP}" noslip_iterations="2"/>
  {fast_visual_xml(image_size)}
  <asset><material name="matte" specular="0" shininess="0" reflectance="0"/></asset>
  <worldbody>
    <light directional="true" pos="0 0 2" dir="0 0 -1" diffuse="0.5 0.5 0.5" ambient="0.3 0.3 0.3"
           specular="0 0 0" castshadow="false"/>
    <geom name="table" type="plane" size="2 2 0.1" material="matte" rgba="0.62 0.55 0.47 1"/>
    <camera name="top" pos="0 0 {CAMERA_HEIGHT}" fovy="{fovy}"/>
    <body name="gripper" pos="0 0 {ROPE_RADIUS}">
      <joint name="gripper_x" type="slide" axis="1 0 0"/>
      <joint name="gripper_y" type="slide" axis="0 1 0"/>
      <geom type="sphere" size="0.015" contype="0" conaffinity="0" mass="0.5" rgba="0.2 0.2 0.2 1"/>
    </body>
    <flexcomp name="rope" type="grid" dim="1" count="{NUM_PEARLS} 1 1" spacing="{PEARL_SPACING} 1 1"
              pos="0 0 {ROPE_RADIUS}" radius="{ROPE_RADIUS}" mass="{ROPE_MASS}" rgba="0 0 0 0">
      <edge equality="true" solref="0.005 1"/>
      <contact condim="3" friction="0.5"/>
    </flexcomp>
  </worldbody>
  <actuator>
    <position name="drive_x" joint="gripper_x" kp="1000" kv="45"/>
    <position name="drive_y" joint="gripper_y" kp="1000" kv="45"/>
  </actuator>
</mujoco>"""
    spec = mujoco.MjSpec.from_string(xml)
    for i in range(NUM_PEARLS):
        body = spec.body(f"rope_{i}")
        body.add_geom(
            name=f"pearl_{i}",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[PEARL_RADIUS, 0, 0],
            contype=0,
            conaffinity=0,
            mass=0,
            rgba=[*COLOURS[0], 1.0],
        )
        body.add_site(name=f"knot_{i}")
        # One weld per pearl, off until a grasp picks that pearl.
        spec.add_equality(
            name=f"grasp_{i}",
            type=mujoco.mjtEq.mjEQ_WELD,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            name1="gripper",
            name2=f"rope_{i}",
            active=False,
        )
    if bending_stiffness > 0:
        for i in range(NUM_PEARLS - 2):
            tendon = spec.add_tendon(name=f"bend_{i}", stiffness=bending_stiffness)
            tendon.wrap_site(f"knot_{i}")
            tendon.wrap_site(f"knot_{i + 2}")
    return spec.compile()


class RopeEnv(gymnasium.Env):
    """Shape a rope of pearls with grasp-drag-release primitives, seen from a top-down camera.

    Action: Box(-1, 1, (4,)) = (grasp x, grasp y, move dx, dy). The grasp point is ``(x, y) * TABLE_HALF``;
    the gripper closes on the pearl nearest to it if that pearl is within ``grasp_radius`` (else it grasps
    nothing and the primitive leaves the rope as it was), drags it by ``(dx, dy) * max_move`` (the target is
    clipped to the placement square) over ``drag_steps`` physics steps, releases it and lets the rope settle
    for ``settle_steps``. One step is one primitive.

    Observation: the 64x64x3 uint8 top-down image (only the rope and the table; the gripper is parked out of
    view between primitives).

    ``info``: ``state`` float32 [24] = pearl (x, y) in metres, pearl 0 first (x0, y0, x1, y1, ...);
    ``pearls`` [12, 3] positions; ``colour`` index into :data:`COLOURS`; ``grasped`` the pearl the last
    primitive held (-1 for none, and at reset); with a goal set, ``rope_distance`` to it (metres). The reward
    is ``-rope_distance`` with a goal set, else 0 (the oracle's reward; learned objectives replace it).

    ``reset(options={"init": {"pearls": [[x, y]] * 12, "colour": c}, "goal": {"pearls": [[x, y]] * 12}})``
    starts from a dataset task's scene and goal; without options the rope starts straight at a random
    place, orientation and colour drawn from the seed. Episodes are truncated after ``max_steps``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        image_size: int = IMAGE_SIZE,
        render_mode: str | None = "rgb_array",
        max_steps: int = 10,
        grasp_radius: float = PEARL_SPACING,
        max_move: float = 0.25,
        drag_steps: int = 120,
        settle_steps: int = 40,
        bending_stiffness: float = BENDING_STIFFNESS,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.render_mode = render_mode
        self.image_size = image_size
        self.max_steps = max_steps
        self.grasp_radius = grasp_radius
        self.max_move = max_move
        self.drag_steps = drag_steps
        self.settle_steps = settle_steps
        self.model = build_model(image_size, bending_stiffness)
        self.data = mujoco.MjData(self.model)
        self._renderer = ImageRenderer(self.model, "top", image_size)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.observation_space = spaces.Box(0, 255, shape=(image_size, image_size, 3), dtype=np.uint8)

        m = self.model
        self._pearl_bodies = np.array([m.body(f"rope_{i}").id for i in range(NUM_PEARLS)])
        self._pearl_geoms = np.array([m.geom(f"pearl_{i}").id for i in range(NUM_PEARLS)])
        self._grasp_eqs = np.array([m.eq(f"grasp_{i}").id for i in range(NUM_PEARLS)])
        self._gripper_body = m.body("gripper").id
        self._gripper_qpos = np.array([m.jnt_qposadr[m.joint(n).id] for n in ("gripper_x", "gripper_y")])
        self._gripper_dof = np.array([m.jnt_dofadr[m.joint(n).id] for n in ("gripper_x", "gripper_y")])
        # Each vertex body has three slide joints (x, y, z) whose qpos is the offset from its model position.
        self._pearl_qpos = np.zeros((NUM_PEARLS, 3), dtype=np.int64)
        for i, body in enumerate(self._pearl_bodies):
            joints = np.flatnonzero(m.jnt_bodyid == body)
            axes = m.jnt_axis[joints]
            if len(joints) != 3 or not np.allclose(np.abs(axes), np.eye(3)):
                raise RuntimeError("flex vertex bodies are expected to have x, y, z slide joints")
            self._pearl_qpos[i] = m.jnt_qposadr[joints]
        self._pearl_home = m.body_pos[self._pearl_bodies].copy()

        self.colour = 0
        self.goal: np.ndarray | None = None
        self._steps = 0
        self._grasped = -1
        self._image = np.zeros((image_size, image_size, 3), np.uint8)

    # ----- scene helpers (also used by the data generator) -----

    def pearl_positions(self) -> np.ndarray:
        """Pearl centres [12, 3] in metres."""
        return self.data.xpos[self._pearl_bodies].copy()

    def set_pearls(self, pearls: np.ndarray) -> None:
        """Place the rope kinematically at ``pearls`` ([12, 2] or [12, 3]; z is set to rest on the table),
        at rest, with nothing grasped. Neighbour distances should be near the rest spacing, or the edge
        constraints pull them back on the next physics step."""
        xy = np.asarray(pearls, dtype=np.float64)[:, :2]
        if xy.shape != (NUM_PEARLS, 2):
            raise ValueError(f"expected {NUM_PEARLS} pearl positions, got shape {np.shape(pearls)}")
        target = np.concatenate([xy, np.full((NUM_PEARLS, 1), ROPE_RADIUS)], axis=1)
        self.data.qpos[self._pearl_qpos] = target - self._pearl_home
        self.data.qvel[:] = 0.0
        self.data.eq_active[self._grasp_eqs] = 0
        self._park_gripper()
        mujoco.mj_forward(self.model, self.data)

    def translate(self, dxy: np.ndarray) -> None:
        """Move the whole rope by ``dxy`` metres, keeping its shape."""
        self.set_pearls(self.pearl_positions()[:, :2] + np.asarray(dxy, dtype=np.float64)[None, :2])

    def perturb(self, rng: np.random.Generator, bend_sigma: float = 0.04) -> None:
        """Bend the rope slightly (see :func:`perturb_shape`)."""
        self.set_pearls(perturb_shape(self.pearl_positions(), rng, bend_sigma))

    def set_colour(self, colour: int) -> None:
        self.colour = int(colour) % len(COLOURS)
        self.model.geom_rgba[self._pearl_geoms, :3] = COLOURS[self.colour]

    def settle(self, steps: int) -> None:
        """Let physics run ``steps`` steps with the gripper released."""
        self.data.eq_active[self._grasp_eqs] = 0
        if steps > 0:
            mujoco.mj_step(self.model, self.data, nstep=steps)  # one call: the same steps, less Python

    def render_image(self) -> np.ndarray:
        self._image = self._renderer.render(self.data)
        return self._image

    def primitive(self, grasp_xy: np.ndarray, target_offset: np.ndarray) -> int:
        """Grasp the pearl nearest ``grasp_xy`` (if within ``grasp_radius``), drag it by ``target_offset``,
        release and settle. Returns the grasped pearl's index, or -1 (then the rope is left alone)."""
        xy = self.pearl_positions()[:, :2]
        gaps = np.linalg.norm(xy - np.asarray(grasp_xy, dtype=np.float64)[None, :2], axis=1)
        pearl = int(np.argmin(gaps))
        if gaps[pearl] > self.grasp_radius:
            return -1
        start = xy[pearl]
        goal = np.clip(start + np.asarray(target_offset, dtype=np.float64)[:2], -PLACE_HALF, PLACE_HALF)
        self._move_gripper_to(start)
        self._weld(pearl)
        ramp = max(1, int(0.8 * self.drag_steps))  # drag at constant speed, then hold while it catches up
        for step in range(self.drag_steps):
            self.data.ctrl[:] = start + (goal - start) * min(1.0, (step + 1) / ramp)
            mujoco.mj_step(self.model, self.data)
        self.settle(self.settle_steps)
        self._park_gripper()
        mujoco.mj_forward(self.model, self.data)
        return pearl

    def _move_gripper_to(self, xy: np.ndarray) -> None:
        # The gripper collides with nothing, so placing it directly is safe and saves the approach steps.
        self.data.qpos[self._gripper_qpos] = xy
        self.data.qvel[self._gripper_dof] = 0.0
        self.data.ctrl[:] = xy
        mujoco.mj_forward(self.model, self.data)

    def _park_gripper(self) -> None:
        self.data.qpos[self._gripper_qpos] = PARK_XY
        self.data.qvel[self._gripper_dof] = 0.0
        self.data.ctrl[:] = PARK_XY

    def _weld(self, pearl: int) -> None:
        # Write the current relative pose first, or the weld would snap the pearl to the model's pose.
        eq = self._grasp_eqs[pearl]
        g, p = self._gripper_body, self._pearl_bodies[pearl]
        g_quat_inv = np.zeros(4)
        mujoco.mju_negQuat(g_quat_inv, self.data.xquat[g])
        rel_pos = np.zeros(3)
        mujoco.mju_rotVecQuat(rel_pos, self.data.xpos[p] - self.data.xpos[g], g_quat_inv)
        rel_quat = np.zeros(4)
        mujoco.mju_mulQuat(rel_quat, g_quat_inv, self.data.xquat[p])
        self.model.eq_data[eq, 0:3] = 0.0
        self.model.eq_data[eq, 3:6] = rel_pos
        self.model.eq_data[eq, 6:10] = rel_quat
        self.model.eq_data[eq, 10] = 1.0  # torque scale
        self.data.eq_active[eq] = 1

    # ----- gymnasium API -----

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        mujoco.mj_resetData(self.model, self.data)
        init = options.get("init")
        if init is not None:
            self.set_colour(int(init.get("colour", 0)))
            self.set_pearls(np.asarray(init["pearls"], dtype=np.float64))
        else:
            self.set_colour(int(self.np_random.integers(len(COLOURS))))
            self.set_pearls(random_straight_rope(self.np_random))
        goal = options.get("goal")
        if goal is None:
            self.goal = None
        else:
            pearls = goal["pearls"] if isinstance(goal, dict) else goal
            goal_pearls = np.asarray(pearls, dtype=np.float64)
            if goal_pearls.ndim != 2 or goal_pearls.shape[1] < 2:
                raise ValueError(
                    f"goal must hold {NUM_PEARLS} pearl positions, got shape {goal_pearls.shape}"
                )
            self.goal = goal_pearls[:, :2].copy()
            if self.goal.shape != (NUM_PEARLS, 2):
                raise ValueError(f"goal must hold {NUM_PEARLS} pearl positions, got {self.goal.shape}")
        self._steps = 0
        self._grasped = -1
        return self.render_image(), self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._grasped = self.primitive(a[:2] * TABLE_HALF, a[2:] * self.max_move)
        self._steps += 1
        info = self._info()
        reward = -info["rope_distance"] if self.goal is not None else 0.0
        return self.render_image(), float(reward), False, self._steps >= self.max_steps, info

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        if self.render_mode is None:
            return None
        return self._image.copy()

    def close(self) -> None:
        self._renderer.close()

    def _info(self) -> dict[str, Any]:
        pearls = self.pearl_positions()
        info: dict[str, Any] = {
            "state": pearls[:, :2].astype(np.float32).reshape(-1),
            "pearls": pearls,
            "colour": self.colour,
            "grasped": self._grasped,
        }
        if self.goal is not None:
            info["rope_distance"] = rope_distance(pearls, self.goal)
        return info
