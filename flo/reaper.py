"""Kill one service process that has outlived its launcher by more than a grace period.

A service started by ``flo up --procs`` stops by itself when its launcher dies (``flo.launcher``), but both
ways it does so run Python code and need the GIL: a service stuck in native code that holds it, or in
interpreter shutdown, where daemon threads no longer run, would live on. This process needs nothing from the
service. The service starts it as ``python -I -S reaper.py SERVICE_PID LAUNCHER_PID GRACE_S``; it imports
only the standard library, so it starts in milliseconds and outside the virtual environment.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import time

PR_SET_PDEATHSIG = 1
POLL_S = 0.5


def parent_of(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1])  # the name may hold spaces and parentheses
    except (OSError, IndexError, ValueError):
        return None


def main(argv: list[str]) -> int:
    service, launcher, grace_s = int(argv[1]), int(argv[2]), float(argv[3])
    # A service that exits normally takes its reaper with it.
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != service:  # it exited before prctl took effect
        return 0
    while parent_of(service) == launcher:
        time.sleep(POLL_S)
    time.sleep(grace_s)
    if os.getppid() == service:  # still there: it is ours, not a recycled pid
        os.kill(service, signal.SIGKILL)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
