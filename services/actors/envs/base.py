"""Shared MuJoCo plumbing for the image-rendering environments.

Every domain is a plain ``gymnasium.Env`` that owns one ``ImageRenderer``. The rendering settings are
those of ``docs/design-notes.md`` ("Rendering"): the offscreen buffer sized to the image, no shadows, no MSAA,
coarse spheres, no tendons drawn; with MuJoCo's defaults a 64x64 frame costs 30-50 ms in software, with these
about 1 ms.
"""

from __future__ import annotations

import threading
from typing import Any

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


_current = threading.local()
"""``_current.renderer``: the ImageRenderer whose GL context this thread made current last."""


class ImageRenderer:
    """Renders RGB uint8 frames of one model from one camera.

    Build it inside the process (and thread) that will use it: a GL context is current on one thread.

    What ``mujoco.Renderer`` does for a frame, less its per-frame costs that buy nothing here: it makes its
    GL context current on every call (an EGL call through ctypes, ~6 % of a navigation actor's time) where
    this renderer does so only when another one was current last, and it copies the flipped frame twice.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, size: int = IMAGE_SIZE) -> None:
        if size > model.vis.global_.offwidth or size > model.vis.global_.offheight:
            raise ValueError(f"a {size}x{size} frame needs <global offwidth/offheight> of at least {size}")
        camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if camera_id < 0:
            raise ValueError(f"the model has no camera {camera!r}")
        self.camera = camera
        self.size = size
        self._model = model
        self._gl: Any = mujoco.GLContext(size, size)
        self._make_current()
        self._context: mujoco.MjrContext | None = mujoco.MjrContext(
            model, mujoco.mjtFontScale.mjFONTSCALE_150
        )
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=1000)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = camera_id
        self._options = mujoco.MjvOption()
        self._options.flags[mujoco.mjtVisFlag.mjVIS_TENDON] = 0
        self._rect = mujoco.MjrRect(0, 0, size, size)
        self._pixels = np.empty((size, size, 3), np.uint8)

    def _make_current(self) -> None:
        self._gl.make_current()
        _current.renderer = self

    def render(self, data: mujoco.MjData) -> np.ndarray:
        if self._context is None:
            raise RuntimeError("render after close")
        if getattr(_current, "renderer", None) is not self:
            self._make_current()
        mujoco.mjv_updateScene(
            self._model, data, self._options, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._pixels, None, self._rect, self._context)
        return self._pixels[::-1].copy()  # GL's rows run bottom to top

    def close(self) -> None:
        if self._context is None:
            return
        self._make_current()
        self._context.free()
        self._context = None
        self._gl.free()
        _current.renderer = None
