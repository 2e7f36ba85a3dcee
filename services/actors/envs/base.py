"""Shared MuJoCo plumbing for the image-rendering environments.

Every domain is a plain ``gymnasium.Env`` that owns one ``mujoco.Renderer``. The rendering settings are
those of ``docs/design-notes.md`` ("Rendering"): the offscreen buffer sized to the image, no shadows, no MSAA,
coarse spheres, no tendons drawn; with MuJoCo's defaults a 64x64 frame costs 30-50 ms in software, with these
about 1 ms.
"""

from __future__ import annotations

import mujoco
import numpy as np

from common.domains import IMAGE_SIZE

# Put inside every domain's <mujoco> element; format with the image size.
FAST_VISUAL_XML = """
  <visual>
    <global offwidth="{size}" offheight="{size}"/>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6"/>
  </visual>
"""


def fast_visual_xml(size: int = IMAGE_SIZE) -> str:
    """The ``<visual>`` block that keeps software rendering at about 1 ms a frame."""
    return FAST_VISUAL_XML.format(size=size)


class ImageRenderer:
    """Renders RGB uint8 frames of one model from one camera.

    Build it inside the process (and thread) that will use it: a GL context is current on one thread.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, size: int = IMAGE_SIZE) -> None:
        self.camera = camera
        self.size = size
        self._renderer = mujoco.Renderer(model, size, size)
        self._options = mujoco.MjvOption()
        self._options.flags[mujoco.mjtVisFlag.mjVIS_TENDON] = 0

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, camera=self.camera, scene_option=self._options)
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()
