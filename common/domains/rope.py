"""Rope geometry and its goal distance, in pure numpy: a rope of 12 pearls lying on a 1 m x 1 m table.

Units are metres. The table, which is also exactly the top-down camera's view, is centred on the origin
(x, y in [-0.5, 0.5]); pearls are 5 cm apart, so the rope is 0.55 m long. :func:`rope_distance` is in metres
too: in the default dataset two tasks' goals are a median 0.11 m apart and a test task starts a median
0.04 m from its goal. The paper gives neither its units nor its table size, so its 0.16-0.59 figures compare
with ours only in ratio (e.g. to the distance at the start).

A state (``info["state"]``, a dataset's ``states`` row) is float32 [24]: pearl (x, y), pearl 0 first
(x0, y0, x1, y1, ...); :func:`state_pearls` turns states back into pearls.
"""

from __future__ import annotations

import numpy as np

from common.domains import IMAGE_SIZE

NUM_PEARLS = 12
PEARL_SPACING = 0.05  # rest distance between neighbouring pearls
TABLE_HALF = 0.5  # the table and the camera's view span [-TABLE_HALF, TABLE_HALF]^2
PLACE_HALF = 0.45  # pearls are placed, and the gripper drags, within this square (stays in view)
NEGATIVE_MARGIN = 0.02
"""Metres: a shape at least this far from the goal (``rope_distance``) is a failure; a goal's positives lie
up to about this far from it."""
STATE_DIM = 2 * NUM_PEARLS


def state_pearls(states: np.ndarray) -> np.ndarray:
    """Pearl xy [..., NUM_PEARLS, 2] (float64) of states [..., STATE_DIM]."""
    s = np.asarray(states, dtype=np.float64)
    return s.reshape(*s.shape[:-1], s.shape[-1] // 2, 2)  # not -1: no states at all is a valid [0, 24]


ROPE_CONTRAST = 60  # a ring pixel this far from the table's colour, in summed RGB levels, is rope


def view_ring(image: np.ndarray) -> np.ndarray:
    """The outermost ring of pixels of an [H, W, C] frame, [2 * (H + W) - 4, C]: the view's edge."""
    return np.concatenate([image[0], image[-1], image[1:-1, 0], image[1:-1, -1]])


def cut_by_view(image: np.ndarray) -> bool:
    """Whether a uint8 [H, W, 3] rope frame's outermost ring of pixels shows rope: part of the rope lies
    beyond the view (the table is the view), which is where CEM against a silhouette classifier ends when it
    is fooled (design notes, "Ropes cut by the view")."""
    ring = view_ring(image).astype(np.int32)
    table = np.median(ring, axis=0)
    return bool((np.abs(ring - table).sum(axis=1) > ROPE_CONTRAST).any())


def rope_distance(pearls_a: np.ndarray, pearls_b: np.ndarray) -> float:
    """The paper's rope metric, in metres: translate both ropes to a common centre of mass, then the mean
    distance between corresponding pearls, taking the better of the two end orderings (a rope has no head).

    Accepts [n, 2] or [n, 3] arrays (or mixed); only x and y count, since every pearl lies on the table."""
    a = np.asarray(pearls_a, dtype=np.float64)[:, :2]
    b = np.asarray(pearls_b, dtype=np.float64)[:, :2]
    if a.shape != b.shape:
        raise ValueError(f"ropes must have the same number of pearls, got {a.shape} and {b.shape}")
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    forward = np.linalg.norm(a - b, axis=1).mean()
    backward = np.linalg.norm(a - b[::-1], axis=1).mean()
    return float(min(forward, backward))


def world_to_pixel(xy: np.ndarray, image_size: int = IMAGE_SIZE) -> np.ndarray:
    """(row, col) pixel of table points ``xy`` [..., 2] in the top-down image (+y is up, +x is right)."""
    xy = np.asarray(xy, dtype=np.float64)
    row = (TABLE_HALF - xy[..., 1]) / (2 * TABLE_HALF) * image_size
    col = (xy[..., 0] + TABLE_HALF) / (2 * TABLE_HALF) * image_size
    return np.stack([row, col], axis=-1).astype(np.int64)


def straight_rope(centre: np.ndarray, angle: float) -> np.ndarray:
    """Pearl xy [NUM_PEARLS, 2] of a straight rope at rest length, centred on ``centre``."""
    offsets = (np.arange(NUM_PEARLS) - (NUM_PEARLS - 1) / 2) * PEARL_SPACING
    direction = np.array([np.cos(angle), np.sin(angle)])
    return np.asarray(centre, dtype=np.float64)[None, :] + offsets[:, None] * direction[None, :]


def bend(pearls: np.ndarray) -> float:
    """How far a shape is from straight: rope distance to the straight rope along its principal axis."""
    xy = np.asarray(pearls, dtype=np.float64)[:, :2]
    centred = xy - xy.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]
    return rope_distance(xy, straight_rope(np.zeros(2), float(np.arctan2(axis[1], axis[0]))))


def perturb_shape(pearls: np.ndarray, rng: np.random.Generator, bend_sigma: float = 0.04) -> np.ndarray:
    """A slightly different shape: Gaussian noise (radians) on each bend angle, segment lengths kept, so
    the result is a rope the physics accepts as is. The result is rotated back onto the input (least
    squares), so the change is in shape only; the centre of mass is kept."""
    xy = np.asarray(pearls, dtype=np.float64)[:, :2]
    segments = np.diff(xy, axis=0)
    lengths = np.linalg.norm(segments, axis=1)
    angles = np.arctan2(segments[:, 1], segments[:, 0])
    angles = angles + np.cumsum(rng.normal(0.0, bend_sigma, size=len(angles)))
    steps = lengths[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    bent = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    bent -= bent.mean(axis=0)
    centre = xy.mean(axis=0)
    target = xy - centre
    # 2-D Procrustes: the rotation that best maps the bent shape onto the original.
    cross = bent[:, 0] * target[:, 1] - bent[:, 1] * target[:, 0]
    angle = np.arctan2(np.sum(cross), np.sum(bent * target))
    c, s = np.cos(angle), np.sin(angle)
    return bent @ np.array([[c, s], [-s, c]]) + centre


def random_translation(pearls: np.ndarray, rng: np.random.Generator, half: float = PLACE_HALF) -> np.ndarray:
    """``pearls`` moved to a uniformly random place where every pearl lies within ``[-half, half]^2``."""
    xy = np.asarray(pearls, dtype=np.float64)[:, :2]
    low = -half - xy.min(axis=0)
    high = half - xy.max(axis=0)
    shift = rng.uniform(np.minimum(low, high), np.maximum(low, high))
    return xy + shift


def random_straight_rope(rng: np.random.Generator) -> np.ndarray:
    """A straight rope at a random orientation and place on the table (the start of every episode)."""
    return random_translation(straight_rope(np.zeros(2), float(rng.uniform(0.0, np.pi))), rng)
