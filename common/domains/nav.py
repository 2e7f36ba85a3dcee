"""Visual navigation's goal, in pure numpy: the target seen in the lower third of the agent's view.

Lengths are in the paper's (VizDoom) "units": 1 unit = 1 cm. The agent's first-person camera is EYE_HEIGHT
above the floor, tilted down PITCH_DEG, with a square FOVY_DEG field of view; every object's centre (the
point success projects) is OBJECT_CENTRE above the floor. :func:`target_view_uv` is the camera's pinhole
projection and :func:`in_lower_third` the paper's success: the camera height (50 units) and tilt (7.5 deg,
fov 75 deg) put a target 38-94 units straight ahead in the lower third.

A state (``info["state"]``, a dataset's ``states`` row) is float32 [STATE_DIM = 18]: agent x, y (units), yaw
(rad, in [-pi, pi)); target x, y; distractors 1..4 x, y (indices 5..12); target kind (13); distractor kinds
(14..17), kinds indexing the env's ``KINDS``.
"""

from __future__ import annotations

import math

EYE_HEIGHT = 50.0
PITCH_DEG = 7.5  # camera tilted down
FOVY_DEG = 75.0  # square images: horizontal fov is the same
OBJECT_CENTRE = 12.0  # every object kind is 24 units tall
NUM_DISTRACTORS = 4
STATE_DIM = 3 + 2 * (1 + NUM_DISTRACTORS) + 1 + NUM_DISTRACTORS


def target_view_uv(
    agent_x: float, agent_y: float, agent_yaw: float, x: float, y: float, z: float
) -> tuple[float, float] | None:
    """Where the point (x, y, z) (units) projects in the agent's image, as (u, v) in [0, 1] from the left and
    from the top; None if it is behind the camera. Pure pinhole geometry of the ``eye`` camera."""
    dx, dy, dz = x - agent_x, y - agent_y, z - EYE_HEIGHT
    c, s = math.cos(agent_yaw), math.sin(agent_yaw)
    ahead, left = c * dx + s * dy, -s * dx + c * dy
    tilt = math.radians(PITCH_DEG)
    depth = ahead * math.cos(tilt) - dz * math.sin(tilt)
    if depth <= 1e-6:
        return None
    up = ahead * math.sin(tilt) + dz * math.cos(tilt)
    scale = depth * math.tan(math.radians(FOVY_DEG) / 2)
    return 0.5 - 0.5 * left / scale, 0.5 - 0.5 * up / scale


def in_lower_third(agent_x: float, agent_y: float, agent_yaw: float, x: float, y: float) -> bool:
    """The paper's success: the centre of the object at (x, y) is in view and in the lower third of the image
    (geometry only: an object in between does not hide it)."""
    uv = target_view_uv(agent_x, agent_y, agent_yaw, x, y, OBJECT_CENTRE)
    return uv is not None and 0.0 <= uv[0] <= 1.0 and 2.0 / 3.0 <= uv[1] <= 1.0


def similar_concepts(a: str, b: str) -> bool:
    """Two target kinds (``"colour-shape"``, a task's ``meta["concept"]``) that differ but share their colour
    or their shape: the look-alikes a goal must tell from its target (a green drum for a green ball)."""
    if a == b:
        return False
    (colour_a, shape_a), (colour_b, shape_b) = a.split("-", 1), b.split("-", 1)
    return colour_a == colour_b or shape_a == shape_b


def target_distance(agent_x: float, agent_y: float, x: float, y: float) -> float:
    """Straight-line distance (units) from the agent to the target on the floor."""
    return float(math.hypot(x - agent_x, y - agent_y))


OBS_DIM = 4
"""The policy's observation, as in the paper the agent's pose: ``[x / 300, y / 300, cos yaw, sin yaw]``."""
NUM_ACTIONS = 4
"""Forward, turn left, turn right, no-op."""
