"""The service runtime against a real Zenoh router on loopback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import msgpack
import pytest
import zenoh

from common import codec
from common.bus import BusConfig
from common.cli import AliveWatcher
from common.service import BAD_REQUEST, INTERNAL, RequestError, Service, ServiceError, request, run_service


@dataclass
class EchoConfig:
    factor: int = field(default=2, metadata={"help": "multiplier"})


class EchoService(Service):
    """A tiny service owned by these tests: the runtime is what is under test."""

    name = "echo"
    Config = EchoConfig

    def setup(self) -> None:
        self.queryable(self.keys.endpoint("echo", "double"), self.double)
        self.queryable(self.keys.endpoint("echo", "crash"), self.crash)
        self.batch_queryable(self.keys.endpoint("echo", "batch"), self.batch)
        self.batch_sizes: list[int] = []

    def double(self, req: dict[str, Any]) -> dict[str, Any]:
        x = req.get("x")
        if not isinstance(x, int) or isinstance(x, bool):
            raise RequestError(BAD_REQUEST, f"x must be an int, got {type(x).__name__}")
        return {"y": x * self.config.factor}

    def crash(self, req: dict[str, Any]) -> dict[str, Any]:
        raise ZeroDivisionError("boom")

    def batch(self, reqs: list[dict[str, Any]]) -> list[Any]:
        self.batch_sizes.append(len(reqs))
        return [{"y": r["x"] + 1} if "x" in r else RequestError(BAD_REQUEST, "no x") for r in reqs]


@pytest.fixture
def echo(bus: BusConfig) -> Iterator[EchoService]:
    stop = threading.Event()
    holder: dict[str, EchoService] = {}

    class Recording(EchoService):
        def setup(self) -> None:
            super().setup()
            holder["svc"] = self

    thread = threading.Thread(target=run_service, args=(Recording, bus, EchoConfig(), stop, "t1"))
    thread.start()
    with zenoh.open(bus.to_zenoh()) as s:
        watcher = AliveWatcher(s, bus.keys)
        assert watcher.wait_for(["echo"], timeout=10)
        watcher.close()
    yield holder["svc"]
    stop.set()
    thread.join(6)
    assert not thread.is_alive(), "service did not stop within 6 s"


def raw_get(session: zenoh.Session, key: str, payload: bytes) -> dict[str, Any]:
    replies = list(session.get(key, payload=payload, timeout=5))
    assert len(replies) == 1 and replies[0].ok is not None
    return msgpack.unpackb(replies[0].ok.payload.to_bytes())


def test_good_bad_good(echo: EchoService, session: zenoh.Session) -> None:
    key = echo.keys.endpoint("echo", "double")
    assert request(session, key, {"x": 21})["y"] == 42
    for garbage in (b"\x00\xff garbage", msgpack.packb([1, 2, 3]), msgpack.packb({"v": 7, "x": 1})):
        reply = raw_get(session, key, garbage)
        assert reply["ok"] is False and reply["error"]["code"] == BAD_REQUEST and reply["error"]["message"]
    with pytest.raises(ServiceError) as err:
        request(session, key, {"x": "seven"})
    assert err.value.code == BAD_REQUEST and "int" in err.value.message
    assert request(session, key, {"x": 5})["y"] == 10


def test_unexpected_exception_is_an_internal_error_and_service_keeps_serving(
    echo: EchoService, session: zenoh.Session
) -> None:
    with pytest.raises(ServiceError) as err:
        request(session, echo.keys.endpoint("echo", "crash"))
    assert err.value.code == INTERNAL and "boom" in err.value.message
    assert request(session, echo.keys.endpoint("echo", "double"), {"x": 1})["y"] == 2


def test_info(echo: EchoService, session: zenoh.Session) -> None:
    info = request(session, echo.keys.info("echo", "t1"))
    assert info["name"] == "echo" and info["instance"] == "t1" and info["config"] == {"factor": 2}
    assert info["uptime_s"] >= 0 and info["version"]


def test_batch_queryable_serves_concurrent_requests_in_batches(echo: EchoService, bus: BusConfig) -> None:
    key = echo.keys.endpoint("echo", "batch")
    results: list[Any] = []

    def client(i: int) -> None:
        with zenoh.open(bus.to_zenoh()) as s:
            try:
                results.append(request(s, key, {"x": i} if i % 5 else {})["y"])
            except ServiceError as exc:
                results.append(exc.code)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(r for r in results if isinstance(r, int)) == sorted(i + 1 for i in range(20) if i % 5)
    assert results.count(BAD_REQUEST) == 4
    assert sum(echo.batch_sizes) == 20


def test_liveliness_disappears_when_service_stops(bus: BusConfig, session: zenoh.Session) -> None:
    watcher = AliveWatcher(session, bus.keys)
    stop = threading.Event()
    thread = threading.Thread(target=run_service, args=(EchoService, bus, EchoConfig(), stop, "gone"))
    thread.start()
    assert watcher.wait_for(["echo"], timeout=10)
    stop.set()
    thread.join(6)
    deadline = time.monotonic() + 5
    while ("echo", "gone") in watcher.alive and time.monotonic() < deadline:
        watcher.next_event(0.1)
    assert ("echo", "gone") not in watcher.alive
    watcher.close()


def _start_entry_point(name: str, bus: BusConfig) -> subprocess.Popen[bytes]:
    env = {**os.environ, "FLO_ZENOH_CONNECT": bus.connect[0], "FLO_INSTANCE": f"{name}-sub"}
    return subprocess.Popen([sys.executable, "-m", f"services.{name}"], env=env, stderr=subprocess.PIPE)


@pytest.mark.parametrize("name", ["classifier", "actors", "learner", "planner"])
def test_entry_point_comes_alive_and_exits_on_sigterm(
    name: str, bus: BusConfig, session: zenoh.Session
) -> None:
    watcher = AliveWatcher(session, bus.keys)
    proc = _start_entry_point(name, bus)
    try:
        assert watcher.wait_for([name], timeout=60), (
            proc.stderr.read().decode() if proc.poll() is not None else ""
        )
        assert request(session, bus.keys.info(name, f"{name}-sub"))["name"] == name
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert time.monotonic() - started < 5
    finally:
        proc.kill()
        watcher.close()


def test_sigkilled_service_is_noticed(bus: BusConfig, session: zenoh.Session) -> None:
    watcher = AliveWatcher(session, bus.keys)
    proc = _start_entry_point("planner", bus)
    try:
        assert watcher.wait_for(["planner"], timeout=60)
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 5
        while ("planner", "planner-sub") in watcher.alive and time.monotonic() < deadline:
            watcher.next_event(0.1)
        assert ("planner", "planner-sub") not in watcher.alive
    finally:
        proc.kill()
        watcher.close()


def test_codec_error_type_for_bad_request_payload_is_codec_error() -> None:
    with pytest.raises(codec.CodecError):
        codec.decode(b"\x93\x01\x02")
