"""``flo up`` and the in-process launcher."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from common.bus import BusConfig, free_tcp_endpoint
from common.client import AliveWatcher, request
from common.keys import SERVICES
from flo.launcher import Mesh, specs_for

PR_SET_CHILD_SUBREAPER = 36


def children_of(pid: int) -> set[int]:
    kids = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.add(int(stat.parent.name))
    return kids


def running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def survivors(pids: set[int] | list[int], timeout: float) -> list[int]:
    """The pids still running once all have exited or ``timeout`` seconds have passed."""
    deadline = time.monotonic() + timeout
    while (alive := [p for p in pids if running(p)]) and time.monotonic() < deadline:
        time.sleep(0.1)
    return alive


def start_up(endpoint: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "flo.cli", "up", "--procs", "--actors", "2", "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def wait_all_alive(endpoint: str, expected: list[str]) -> None:
    bus = BusConfig(connect=(endpoint,))
    deadline = time.monotonic() + 60
    while True:  # the router is inside the launcher: retry until it listens
        try:
            with zenoh.open(bus.to_zenoh()) as s:
                watcher = AliveWatcher(s, bus.keys)
                ok = watcher.wait_for(expected, timeout=max(1.0, deadline - time.monotonic()))
                watcher.close()
                assert ok, f"not all alive: {watcher.alive}"
                return
        except zenoh.ZError:
            assert time.monotonic() < deadline, "router never came up"
            time.sleep(0.5)


def test_up_procs_exits_on_sigterm_without_orphans() -> None:
    endpoint = free_tcp_endpoint()
    proc = start_up(endpoint)
    try:
        wait_all_alive(endpoint, [*SERVICES, "actors"])
        kids = children_of(proc.pid)
        assert len(kids) >= 5, kids  # 4 services + a second actor (+ multiprocessing's helper)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0, proc.stderr.read().decode()
        time.sleep(0.2)
        assert not [k for k in kids if running(k)]
    finally:
        proc.kill()


def test_up_procs_children_die_when_launcher_is_sigkilled() -> None:
    endpoint = free_tcp_endpoint()
    proc = start_up(endpoint)
    try:
        wait_all_alive(endpoint, list(SERVICES))
        kids = children_of(proc.pid)
        proc.kill()
        proc.wait()
        assert not survivors(kids, timeout=10)
    finally:
        proc.kill()


def test_up_procs_children_die_when_launcher_is_killed_while_they_boot() -> None:
    # Whatever a child is doing when the launcher dies (importing, connecting, serving), it must not outlive
    # it. Orphans go to the nearest subreaper, as under CI, so make this test process one. (Children killed
    # this early also die of the dead router; the watchdog itself is checked by the test at the end.)
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    assert libc.prctl(PR_SET_CHILD_SUBREAPER, 1) == 0
    proc = start_up(free_tcp_endpoint())
    kids: set[int] = set()
    try:
        deadline = time.monotonic() + 30
        while len(kids) < 5 and time.monotonic() < deadline:  # spawned, still importing
            kids = children_of(proc.pid)
            time.sleep(0.01)
        proc.kill()
        proc.wait()
        assert not survivors(kids, timeout=20)
    finally:
        proc.kill()
        libc.prctl(PR_SET_CHILD_SUBREAPER, 0)
        for kid in kids:  # they were re-parented to us: reap them
            with contextlib.suppress(ChildProcessError):
                os.waitpid(kid, os.WNOHANG)


def test_in_process_mesh_serves_every_service() -> None:
    endpoint = free_tcp_endpoint()
    with (
        Mesh(specs_for(list(SERVICES)), listen=(endpoint,)) as mesh,
        zenoh.open(mesh.client_bus.to_zenoh()) as s,
    ):
        watcher = AliveWatcher(s, mesh.client_bus.keys)
        assert watcher.wait_for(list(SERVICES), timeout=30)
        for service, instance in watcher.alive:
            assert request(s, mesh.client_bus.keys.info(service, instance))["name"] == service
        watcher.close()
    assert not mesh.alive()


def test_check_exits_zero() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "flo.cli", "check"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ},
    )
    assert result.returncode == 0, result.stderr
    for name in SERVICES:
        assert f"alive  {name}/" in result.stdout and f"info   {name}/" in result.stdout


def test_orphaned_child_exits_even_if_its_service_never_stops() -> None:
    # The grandchild's "service" ignores the stop event; its parent exits at once, orphaning it.
    grandchild = (
        "import os, threading, time\n"
        "from flo.launcher import _exit_when_orphaned\n"
        "threading.Thread(target=_exit_when_orphaned, args=(os.getppid(), threading.Event()), daemon=True).start()\n"
        "print('ready', flush=True)\n"
        "time.sleep(120)\n"
    )
    parent = (
        "import subprocess, sys\n"
        f"p = subprocess.Popen([sys.executable, '-c', {grandchild!r}], stdout=subprocess.PIPE, text=True)\n"
        "assert p.stdout.readline() == 'ready\\n'\n"
        "print(p.pid)\n"
    )
    out = subprocess.run([sys.executable, "-c", parent], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert not survivors([int(out.stdout)], timeout=20)


def test_orphaned_child_dies_even_while_native_code_holds_the_gil() -> None:
    # The grandchild ignores SIGTERM and blocks in a C call that keeps the GIL (PyDLL does not release it),
    # so its own watchdog thread never runs: only the reaper, a separate process, can end it.
    grandchild = (
        "import ctypes, os, signal, threading\n"
        "from flo.launcher import _exit_when_orphaned, _start_reaper\n"
        "reaper = _start_reaper(os.getppid())\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "threading.Thread(target=_exit_when_orphaned, args=(os.getppid(), threading.Event()), daemon=True).start()\n"
        "print(reaper.pid, flush=True)\n"
        "ctypes.PyDLL('libc.so.6').pause()\n"
    )
    parent = (
        "import subprocess, sys\n"
        f"p = subprocess.Popen([sys.executable, '-c', {grandchild!r}], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)\n"
        "reaper = p.stdout.readline().strip()\n"
        "print(p.pid, reaper)\n"
    )
    out = subprocess.run([sys.executable, "-c", parent], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    service, reaper = (int(pid) for pid in out.stdout.split())
    assert not survivors([service, reaper], timeout=20)


def test_a_reaper_dies_with_its_service() -> None:
    service = (
        "import os\n"
        "from flo.launcher import _start_reaper\n"
        "print(_start_reaper(os.getppid()).pid, flush=True)\n"
    )
    out = subprocess.run([sys.executable, "-c", service], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert not survivors([int(out.stdout)], timeout=10)


def test_a_supervised_mesh_restarts_a_killed_service_under_its_name() -> None:
    endpoint = free_tcp_endpoint()
    with Mesh(specs_for(["planner"]), listen=(endpoint,), procs=True, restart=True) as mesh:
        with zenoh.open(mesh.client_bus.to_zenoh()) as session:
            keys = mesh.client_bus.keys
            watcher = AliveWatcher(session, keys)
            assert watcher.wait_for(["planner"], timeout=60)
            [before] = mesh.status()
            os.kill(before["pid"], signal.SIGKILL)
            events: list[str] = []
            deadline = time.monotonic() + 30
            while not any("restarted" in e for e in events):
                assert time.monotonic() < deadline, events
                events += mesh.supervise()
                time.sleep(0.1)
            assert "killed by SIGKILL" in events[0], events
            deadline = time.monotonic() + 60
            while True:  # the old token may still be gone or already back: ask the new process itself
                try:
                    info = request(session, keys.info("planner", before["instance"]), timeout=2)
                    if info["pid"] != before["pid"]:
                        break
                except Exception:  # noqa: BLE001 - not up yet
                    pass
                assert time.monotonic() < deadline
                time.sleep(0.2)
            watcher.close()
        assert info["restarts"] == 1 and info["last_exit"] == "killed by SIGKILL", info
        [after] = mesh.status()
        assert after["alive"] and after["restarts"] == 1 and after["instance"] == before["instance"]
