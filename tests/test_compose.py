"""docker-compose.yml, exercised without a Docker engine: each service's command runs locally as a subprocess
with the compose file's environment (the router endpoint pointed at a local router). This is also the one
test per entry point that ``python -m services.<name>`` comes alive, answers and exits cleanly on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
import zenoh

from common.bus import BusConfig
from common.client import AliveWatcher, request
from common.keys import SERVICES

COMPOSE = Path(__file__).resolve().parent.parent / "docker-compose.yml"


def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_compose_has_router_and_every_service() -> None:
    services = compose()["services"]
    assert services["zenoh"]["image"].startswith("eclipse/zenoh")
    assert "7447" in " ".join(services["zenoh"]["command"])
    for name in SERVICES:
        spec = services[name]
        assert spec["command"][:3] == ["python", "-m", f"services.{name}"]
        assert spec["environment"]["FLO_ZENOH_CONNECT"] == "tcp/zenoh:7447"
        assert spec["environment"]["MUJOCO_GL"] == "egl"
        assert "zenoh" in spec["depends_on"]
        assert any(v.endswith(":/data") for v in spec["volumes"]) and any(
            v.endswith(":/runs") for v in spec["volumes"]
        )


@pytest.mark.parametrize("name", SERVICES)
def test_compose_command_runs_and_stops_on_sigterm(
    name: str, bus: BusConfig, session: zenoh.Session, tmp_path: Path
) -> None:
    spec = compose()["services"][name]
    env = {**os.environ, **{k: str(v) for k, v in spec["environment"].items()}}
    env["FLO_ZENOH_CONNECT"] = bus.connect[0]
    env["FLO_INSTANCE"] = f"compose-{name}"
    # Container paths (/runs, /data) become folders of the test's own.
    command = [
        sys.executable
        if c == "python"
        else c.replace("/runs", str(tmp_path / "runs")).replace("/data", str(tmp_path / "data"))
        for c in spec["command"]
    ]
    watcher = AliveWatcher(session, bus.keys)
    proc = subprocess.Popen(command, env=env, cwd=COMPOSE.parent, stderr=subprocess.PIPE)
    try:
        alive = watcher.wait_for([name], timeout=60)
        assert alive, (
            f"{name} did not come alive: {proc.stderr.read().decode() if proc.poll() is not None else ''}"
        )
        assert request(session, bus.keys.info(name, f"compose-{name}"))["name"] == name
        proc.send_signal(signal.SIGTERM)
        started = time.monotonic()
        assert proc.wait(timeout=10) == 0
        assert time.monotonic() - started < 5
    finally:
        proc.kill()
        watcher.close()
