"""Which pixels of an arrangement frame show an object, and of which catalogue colour.

The task objects and distractors are the only strongly coloured things on the table (HSV saturation above
``SATURATION``; the table, the arm and the floor are grey, the rim a dull brown), each of one catalogue hue
(services/actors/envs/arrange.py ``COLOURS``). The planner's object layer finds objects with these tests,
and an arrangement goal's views (services/classifier/views.py) paint objects out with them. OpenCV's HSV
(hue in 2-degree steps, saturation and value in 0-255) converts a whole batch of frames in one call: the
views test every frame a planner's candidates predict.
"""

from __future__ import annotations

import cv2
import numpy as np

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
