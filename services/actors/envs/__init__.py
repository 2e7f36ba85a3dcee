"""The paper's three domains as gymnasium environments, registered under ``common.domains``' env ids
(``flo/<Name>-v0``)."""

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

from common import domains

_ENTRY_POINTS = {
    "rope": "services.actors.envs.rope:RopeEnv",
    "arrange": "services.actors.envs.arrange:ArrangeEnv",
    "nav": "services.actors.envs.navigate:NavigateEnv",
}


def register_all() -> None:
    """Register every domain with gymnasium (idempotent)."""
    for name, entry_point in _ENTRY_POINTS.items():
        env_id = domains.domain(name).env_id
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point)


register_all()
