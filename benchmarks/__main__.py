"""Run every benchmark module, or those named: ``python -m benchmarks [bus envs classifier ...]``."""

from __future__ import annotations

import importlib
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

MODULES = [
    "bus",
    "envs",
    "actors",
    "classifier",
    "learner",
    "dqn",
    "feedback",
    "flood",
    "multihost",
    "planner",
    "metatrain",
]  # metatrain takes up to 20 min


def main(argv: list[str]) -> int:
    names = argv or MODULES
    for name in names:
        try:
            module = importlib.import_module(f"benchmarks.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"benchmarks.{name}":
                print(f"== {name}: not present, skipped")
                continue
            raise
        print(f"== {name}", flush=True)
        module.run()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
