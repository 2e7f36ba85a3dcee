"""Object arrangement's goals, in pure numpy: eight relations of object ``a`` to object ``b`` on the table.

Table frame, as the camera sees it: +x is to the right, +y is away from the camera ("behind"); lengths in
metres. A goal is ``{"relation", "a", "b"}`` (catalogue ids of two objects of the scene); it holds when a
lies in the relation's sector around b, at a distance in the band [MIN_DIST, MAX_DIST]
(:func:`relation_holds`); :func:`relation_distance` is how far a is from that region.

A state (``info["state"]``, a dataset's ``states`` row) is float32 [STATE_DIM = 14]: xy of object a, xy of
object b, xy of the MAX_DISTRACTORS distractor slots (zeros where absent), pusher xyz, number of distractors.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

# Where a lies relative to b, counter-clockwise from +x (right) seen from above.
RELATIONS: tuple[str, ...] = (
    "right",
    "behind_right",
    "behind",
    "behind_left",
    "left",
    "front_left",
    "front",
    "front_right",
)
RELATION_ANGLE = {r: i * math.pi / 4 for i, r in enumerate(RELATIONS)}
HALF_SECTOR = math.pi / 8  # +-22.5 degrees: the 8 sectors tile the circle
MIN_DIST = 0.09  # objects nearly touching are not "left of" each other in any useful sense
MAX_DIST = 0.22  # further apart than this the pair is not arranged at all

MAX_DISTRACTORS = 3
N_SLOTS = 2 + MAX_DISTRACTORS  # object slots in the state: a, b, then the distractors
STATE_DIM = 2 * N_SLOTS + 4


def state_pair(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Table xy of objects a and b (float64 [..., 2] each) from states [..., STATE_DIM]."""
    s = np.asarray(states, dtype=np.float64)
    return s[..., 0:2], s[..., 2:4]


def relation_holds(relation: str, pos_a: Any, pos_b: Any) -> bool:
    """Whether object a stands in ``relation`` to object b, from their table-plane positions.

    With d = a - b (x right, y behind): it holds iff MIN_DIST <= |d| <= MAX_DIST and the direction of d is
    within +-22.5 degrees (HALF_SECTOR) of the relation's direction (right = 0 deg, behind_right = 45 deg,
    ... counter-clockwise). The 8 sectors tile the plane, so at most one relation holds for a pair.
    """
    d = np.asarray(pos_a, dtype=np.float64)[:2] - np.asarray(pos_b, dtype=np.float64)[:2]
    dist = float(np.hypot(d[0], d[1]))
    if not MIN_DIST <= dist <= MAX_DIST:
        return False
    off = (math.atan2(d[1], d[0]) - RELATION_ANGLE[relation] + math.pi) % (2 * math.pi) - math.pi
    return abs(off) <= HALF_SECTOR


def relation_distance(relation: str, pos_a: Any, pos_b: Any) -> float:
    """Euclidean distance (m) from a to the region where the relation holds (0 inside); for oracles."""
    if relation_holds(relation, pos_a, pos_b):
        return 0.0
    d = np.asarray(pos_a, dtype=np.float64)[:2] - np.asarray(pos_b, dtype=np.float64)[:2]
    centre = RELATION_ANGLE[relation]
    best = math.inf
    for edge in (centre - HALF_SECTOR, centre + HALF_SECTOR):  # the two straight sides of the sector
        u = np.array([math.cos(edge), math.sin(edge)])
        t = float(np.clip(d @ u, MIN_DIST, MAX_DIST))
        best = min(best, float(np.linalg.norm(d - t * u)))
    off = (math.atan2(d[1], d[0]) - centre + math.pi) % (2 * math.pi) - math.pi
    if abs(off) <= HALF_SECTOR:  # the arcs are nearest only when d points into the sector
        dist = float(np.hypot(d[0], d[1]))
        best = min(best, abs(dist - MIN_DIST), abs(dist - MAX_DIST))
    return best


def colour_of(object_id: str) -> str:
    """The colour part of a catalogue id ``<colour>_<shape>``."""
    colour, _, shape = object_id.partition("_")
    if not shape:
        raise ValueError(f"object id {object_id!r} is not <colour>_<shape>")
    return colour


def one_colour(goal: dict[str, Any]) -> bool:
    """Whether a goal's two objects share a colour, so that only their shapes tell them apart."""
    return colour_of(goal["a"]) == colour_of(goal["b"])


def looks_alike(x: str, y: str) -> bool:
    """Whether two catalogue objects share a colour or a shape."""
    return colour_of(x) == colour_of(y) or x.partition("_")[2] == y.partition("_")[2]
