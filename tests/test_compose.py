"""docker-compose.yml, exercised without a Docker engine: each service's command runs locally as a subprocess
with the compose file's environment (the router endpoint pointed at a local router). This is also the one
test per entry point that ``python -m services.<name>`` comes alive, answers and exits cleanly on SIGTERM.
On an engine, ``make compose-test`` (scripts/compose_test.py) runs the file itself."""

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
    router = services["router"]
    assert router["image"] == "flo:latest"  # the project's own image: nothing to pull
    assert (
        router["command"][:4] == ["python", "-m", "flo", "router"] and "tcp/0.0.0.0:7447" in router["command"]
    )
    for name in SERVICES:
        spec = services[name]
        assert spec["command"][:3] == ["python", "-m", f"services.{name}"]
        assert spec["environment"]["FLO_ZENOH_CONNECT"] == "tcp/router:7447"
        assert spec["environment"]["MUJOCO_GL"] == "egl"
        assert "router" in spec["depends_on"]
        assert any(v.endswith(":/data") for v in spec["volumes"]) and any(
            v.endswith(":/runs") for v in spec["volumes"]
        )


def test_a_plain_compose_up_publishes_the_router_port_and_host_networking_does_not() -> None:
    assert "ports" not in compose()["services"]["router"]  # an engine refuses them on host networking
    override = yaml.safe_load((COMPOSE.parent / "docker-compose.override.yml").read_text())["services"]
    assert override == {"router": {"ports": ["7447:7447"]}}


def test_the_host_network_override_covers_every_container() -> None:
    override = yaml.safe_load((COMPOSE.parent / "docker-compose.host.yml").read_text())["services"]
    assert set(override) == set(compose()["services"])
    port = "${FLO_ROUTER_PORT:-7447}"  # compose substitutes it; make compose-test picks a free one
    for name, spec in override.items():
        assert spec["network_mode"] == "host"
        assert spec["build"]["network"] == "host"
        if name == "router":
            assert spec["command"][:4] == ["python", "-m", "flo", "router"]
            assert f"tcp/0.0.0.0:{port}" in spec["command"]
        else:
            assert spec["environment"]["FLO_ZENOH_CONNECT"] == f"tcp/127.0.0.1:{port}"


def test_the_router_command_serves_a_mesh(tmp_path: Path) -> None:
    from common.bus import free_tcp_endpoint

    endpoint = free_tcp_endpoint()
    command = [sys.executable if c == "python" else c for c in compose()["services"]["router"]["command"]]
    command[command.index("tcp/0.0.0.0:7447")] = endpoint
    proc = subprocess.Popen(command, cwd=COMPOSE.parent, stdout=subprocess.PIPE)
    try:
        assert proc.stdout is not None and b"listening on" in proc.stdout.readline()
        config = BusConfig(mode="client", connect=(endpoint,)).to_zenoh
        with zenoh.open(config()) as listener, zenoh.open(config()) as talker:  # two clients: via the router
            got = listener.declare_subscriber("flo/test/ping", zenoh.handlers.FifoChannel(4))
            time.sleep(0.3)
            talker.put("flo/test/ping", b"through the router")
            assert got.recv().payload.to_bytes() == b"through the router"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        proc.kill()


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
