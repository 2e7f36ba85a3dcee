"""Every domain renders in a fresh process that was given no ``MUJOCO_GL`` (``flo up`` run by hand)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from common.domains import DOMAINS


@pytest.mark.parametrize("env_id", sorted(d.env_id for d in DOMAINS.values()))
def test_env_renders_without_mujoco_gl_set(env_id: str) -> None:
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    code = (
        "import gymnasium, services.actors.envs\n"
        f"env = gymnasium.make({env_id!r})\n"
        "env.reset(seed=0)\n"
        "frame = env.render()\n"
        "print(frame.shape, frame.dtype)"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "(64, 64, 3) uint8" in out.stdout
