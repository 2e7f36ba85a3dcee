"""A secure bus (``flo certs`` + ``--secure``): TLS with the lab's CA and user/password log-in. A mesh runs on
it; a client without credentials, with a wrong password, or trusting another CA cannot connect."""

from __future__ import annotations

import dataclasses
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common.bus import BusConfig, EmbeddedRouter, open_session
from common.client import AliveWatcher, request
from common.security import SecurityError, make_certs
from flo.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig
from services.learner.service import LearnerConfig
from tests.learner.test_dqn import TASK as NAV_TASK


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


def test_cem_and_dqn_jobs_run_on_a_secure_bus(lab: Path, secure_router: EmbeddedRouter) -> None:
    """The access rules let every service do its work: actors stream, the learner publishes weights."""
    specs = [
        ServiceSpec("actors", ActorConfig(domain="rope", stream=False)),
        ServiceSpec("actors", ActorConfig(domain="nav")),
        ServiceSpec("learner", LearnerConfig(runs_dir=str(lab.parent / "jobs"))),
    ]
    rope = {"pearls": [[0.05 * i - 0.275, 0.0] for i in range(12)], "colour": 0}
    jobs = [
        {
            "domain": "rope",
            "reward": {"method": "oracle"},
            "task": {"init": rope, "goal": rope},
            "budget": {"iterations": 1, "population": 4, "elites": 2, "horizon": 1},
        },
        {
            "domain": "nav",
            "algorithm": "dqn",
            "reward": {"method": "oracle"},
            "task": NAV_TASK,
            "budget": {"steps": 400, "learning_starts": 100, "publish_every": 100},
        },
    ]
    with Mesh(specs, connect=secure_router.listen, secure=str(lab)) as mesh:
        with open_session(mesh.client_bus) as session:  # as the operator
            keys = mesh.client_bus.keys
            watcher = AliveWatcher(session, keys)
            assert watcher.wait_for(["actors", "actors", "learner"], timeout=60)
            watcher.close()
            time.sleep(1.0)  # the learner has the actors' info
            ids = [request(session, keys.endpoint("learner", "jobs"), job)["job_id"] for job in jobs]
            deadline = time.monotonic() + 120
            for job_id in ids:
                while (status := request(session, keys.endpoint("learner", "status"), {"job_id": job_id}))[
                    "state"
                ] == "running":
                    assert time.monotonic() < deadline, status["progress"]
                    time.sleep(0.2)
                assert status["state"] == "done", status.get("error")


def _as(router: EmbeddedRouter, user: str) -> zenoh.Session:
    return open_session(router.client_config(user=user))


def test_only_the_learner_publishes_weights_and_only_the_operator_forgets(
    lab: Path, secure_router: EmbeddedRouter
) -> None:
    keys = secure_router.client_config().keys
    with _as(secure_router, "operator") as operator, _as(secure_router, "actors") as actor:
        with _as(secure_router, "learner") as learner, _as(secure_router, "classifier") as classifier:
            heard = operator.declare_subscriber(keys.policy(), zenoh.handlers.FifoChannel(16))
            forget = classifier.declare_queryable(
                keys.endpoint("classifier", "forget"), lambda query: query.reply(query.key_expr, b"forgotten")
            )
            time.sleep(0.5)
            actor.put(keys.policy(), b"from an actor")
            learner.put(keys.policy(), b"from the learner")
            time.sleep(0.5)
            received = []
            while (sample := heard.try_recv()) is not None:
                received.append(sample.payload.to_bytes())
            assert received == [b"from the learner"]
            key = keys.endpoint("classifier", "forget")
            assert not [r for r in actor.get(key, timeout=2) if r.ok is not None]  # not the actors' to ask
            assert [r.ok.payload.to_bytes() for r in operator.get(key, timeout=5) if r.ok] == [b"forgotten"]
            forget.undeclare()
            heard.undeclare()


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
