"""``flo up`` and the in-process launcher."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from common.bus import BusConfig, free_tcp_endpoint
from common.cli import AliveWatcher
from common.keys import SERVICES
from common.launcher import Mesh, specs_for
from common.service import request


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


def start_up(endpoint: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "common.cli", "up", "--procs", "--actors", "2", "--listen", endpoint],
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
        deadline = time.monotonic() + 10
        while [k for k in kids if running(k)] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [k for k in kids if running(k)]
    finally:
        proc.kill()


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


def test_demo_exits_zero() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "common.cli", "demo"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ},
    )
    assert result.returncode == 0, result.stderr
    for name in SERVICES:
        assert f"alive  {name}/" in result.stdout and f"info   {name}/" in result.stdout
