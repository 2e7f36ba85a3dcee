"""A secure bus (``flo certs`` + ``--secure``): TLS with the lab's CA and user/password log-in. A mesh runs on
it; a client without credentials, with a wrong password, or trusting another CA cannot connect."""

from __future__ import annotations

import dataclasses
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common.bus import BusConfig, EmbeddedRouter, open_session
from common.client import AliveWatcher, request
from common.security import SecurityError, make_certs
from flo.launcher import Mesh, specs_for


def _tls_endpoint() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tls/localhost:{sock.getsockname()[1]}"


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_certs(tmp_path_factory.mktemp("lab") / "certs")


@pytest.fixture
def secure_router(lab: Path) -> Iterator[EmbeddedRouter]:
    with EmbeddedRouter(listen=(_tls_endpoint(),), secure=str(lab)) as router:
        yield router


def test_a_mesh_serves_on_a_secure_bus(lab: Path, secure_router: EmbeddedRouter) -> None:
    with Mesh(specs_for(["planner"]), connect=secure_router.listen, secure=str(lab)) as mesh:
        with open_session(mesh.client_bus) as session:  # as the operator
            watcher = AliveWatcher(session, mesh.client_bus.keys)
            assert watcher.wait_for(["planner"], timeout=60)
            [(_, instance)] = list(watcher.alive)
            info = request(session, mesh.client_bus.keys.info("planner", instance))
            watcher.close()
    assert info["name"] == "planner"


def _refused(bus: BusConfig) -> bool:
    try:
        session = open_session(bus)
    except zenoh.ZError:
        return True
    session.close()
    return False


def test_strangers_cannot_connect(lab: Path, secure_router: EmbeddedRouter, tmp_path: Path) -> None:
    good = secure_router.client_config()
    assert not _refused(good)
    # no credentials: TLS with the right CA, but no log-in
    anonymous = tmp_path / "anonymous"
    anonymous.mkdir()
    (anonymous / "ca.crt").write_bytes((lab / "ca.crt").read_bytes())
    (anonymous / "credentials").mkdir()
    (anonymous / "credentials" / "operator").write_text("")
    assert _refused(dataclasses.replace(good, secure=str(anonymous)))
    # a wrong password
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    (wrong / "ca.crt").write_bytes((lab / "ca.crt").read_bytes())
    (wrong / "credentials").mkdir()
    (wrong / "credentials" / "operator").write_text("not-the-password\n")
    assert _refused(dataclasses.replace(good, secure=str(wrong)))
    # another lab's CA: the router's certificate is not trusted
    other = make_certs(tmp_path / "other")
    assert _refused(dataclasses.replace(good, secure=str(other)))
    # plain TCP to a TLS endpoint
    plain = BusConfig(mode="client", connect=(secure_router.listen[0].replace("tls/", "tcp/"),))
    assert _refused(plain)


def test_secure_settings_are_checked(lab: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="tls/HOST:PORT"):
        BusConfig(mode="client", connect=("tcp/127.0.0.1:7447",), secure=str(lab))
    with pytest.raises(SecurityError, match="flo certs"):
        BusConfig(mode="client", connect=("tls/localhost:1",), secure=str(tmp_path)).to_zenoh()
    with pytest.raises(SecurityError, match="already holds a CA"):
        make_certs(lab)
