"""The paper's three domains as gymnasium environments, registered as ``flo/<Name>-v0``."""

from __future__ import annotations

import os

# MuJoCo picks its GL backend when it is first imported, and any module of this package may be the first
# to import it: set the default here, before every submodule. Mesa's software EGL works headless.
os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's llvmpipe splits each frame over worker threads; for a 64x64 frame the hand-offs cost more than
# they save, and the workers compete with the bus for the other core. 0 = rasterise on the calling thread
# (navigation measured 4,300 against 1,800 steps/s with a frame each).
os.environ.setdefault("LP_NUM_THREADS", "0")

import gymnasium

DOMAINS = {
    "rope": "flo/Rope-v0",
    "arrange": "flo/Arrange-v0",
    "nav": "flo/Navigate-v0",
}

_ENTRY_POINTS = {
    "flo/Rope-v0": "services.actors.envs.rope:RopeEnv",
    "flo/Arrange-v0": "services.actors.envs.arrange:ArrangeEnv",
    "flo/Navigate-v0": "services.actors.envs.navigate:NavigateEnv",
}


def register_all() -> None:
    """Register every domain with gymnasium (idempotent)."""
    for env_id, entry_point in _ENTRY_POINTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point)


register_all()
