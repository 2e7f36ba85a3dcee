"""Which pixels of an arrangement frame show an object, of which catalogue colour, and where on the table.

The task objects and distractors are the only strongly coloured things on the table (HSV saturation above
``SATURATION``; the table, the arm and the floor are grey, the rim a dull brown), each of one catalogue hue
(services/actors/envs/arrange.py ``COLOURS``). The planner's object layer finds objects with these tests,
and an arrangement goal's views (services/classifier/views.py) paint objects out with them. OpenCV's HSV
(hue in 2-degree steps, saturation and value in 0-255) converts a whole batch of frames in one call: the
views test every frame a planner's candidates predict.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from common.domains import IMAGE_SIZE

# The arrangement catalogue's colours, as hues in degrees.
OBJECT_HUES = {"red": 1.6, "green": 125.6, "blue": 230.1, "yellow": 52.8, "purple": 283.7, "orange": 28.4}
HUE_NAMES = tuple(OBJECT_HUES)
# HSV saturation of an object's pixels, shaded sides too; the rim's is 0.51, the table's 0.1
SATURATION = 0.55
MIN_VALUE = 0.15  # and not nearly black, where hue and saturation are noise
HUE_TOLERANCE = 25.0  # degrees from a catalogue hue
MIN_AREA = 4  # pixels of one hue: a smaller region is an edge of something else, not an object


def _hue_table() -> np.ndarray:
    """int8 [180]: the catalogue colour of each of OpenCV's hue steps, -1 for none within the tolerance."""
    degrees = np.arange(180) * 2.0
    centres = np.array([OBJECT_HUES[n] for n in HUE_NAMES])
    off = np.abs((degrees[:, None] - centres + 180.0) % 360.0 - 180.0)
    return np.where(off.min(1) < HUE_TOLERANCE, off.argmin(1), -1).astype(np.int8)


HUE_TABLE = _hue_table()
_HUE_LUT = np.concatenate([HUE_TABLE, np.full(256 - len(HUE_TABLE), -1, np.int8)])  # cv2.LUT: 256 entries


def hsv(images: np.ndarray) -> np.ndarray:
    """uint8 [..., H, W, 3] RGB -> uint8 HSV of the same shape (OpenCV's: hue / 2, saturation, value)."""
    shape = images.shape
    tall = np.ascontiguousarray(images, np.uint8).reshape(-1, shape[-2], 3)  # frames stacked: one call
    return cv2.cvtColor(tall, cv2.COLOR_RGB2HSV).reshape(shape)


def colour_index(hsv_images: np.ndarray) -> np.ndarray:
    """int8 [...]: the index in ``HUE_NAMES`` of the object colour each pixel of ``hsv`` frames shows, -1
    where none."""
    hue, sat, value = hsv_images[..., 0], hsv_images[..., 1], hsv_images[..., 2]
    shown = (sat > round(SATURATION * 255)) & (value > round(MIN_VALUE * 255))
    index = cv2.LUT(np.ascontiguousarray(hue).reshape(-1, hue.shape[-1]), _HUE_LUT).reshape(hue.shape)
    index[~shown] = -1
    return index


# The arrangement camera (services/actors/envs/arrange.py; a test checks these against it).
BLOB_Z = 0.02  # m: the height at which an object's visible centroid is put back on the table
CAMERA_POS = (0.0, -0.42, 0.6)
CAMERA_UP = (0.0, 0.6, 0.42)  # the camera's y axis; its x axis is the table's
CAMERA_FOVY = 46.0
_UP = np.asarray(CAMERA_UP) / np.linalg.norm(CAMERA_UP)
_RIGHT = np.array([1.0, 0.0, 0.0])
_BACK = np.cross(_RIGHT, _UP)  # the camera looks along -_BACK


def _focal(size: int) -> float:
    return (size / 2) / math.tan(math.radians(CAMERA_FOVY) / 2)


def unproject(px: np.ndarray, z: float = BLOB_Z, size: int = IMAGE_SIZE) -> np.ndarray:
    """Image points [..., 2] (column, row) -> the table points [..., 2] they show at height ``z``."""
    px = np.asarray(px, np.float64)
    f = _focal(size)
    ray = (
        -_BACK[None]
        + ((px[..., :1] - size / 2) / f) * _RIGHT[None]
        - ((px[..., 1:] - size / 2) / f) * _UP[None]
    )
    t = (z - CAMERA_POS[2]) / ray[..., 2]
    return (np.asarray(CAMERA_POS[:2])[None] + t[..., None] * ray[..., :2]).reshape(*px.shape[:-1], 2)


def metres_per_px(rows: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """The metres a pixel spans across the image at image ``rows`` (float, from the top), on the table: what
    turns an object's area in pixels into its size wherever it stands."""
    rows = np.asarray(rows, np.float64)[..., None]
    left = unproject(np.concatenate([np.full_like(rows, size / 2), rows], -1), size=size)
    right = unproject(np.concatenate([np.full_like(rows, size / 2 + 1), rows], -1), size=size)
    return np.linalg.norm(right - left, axis=-1)
