"""The service runtime against a real Zenoh router on loopback."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import msgpack
import pytest
import zenoh

from common import codec
from common.bus import BusConfig
from common.client import AliveWatcher, ServiceError, request
from common.entry import run_service
from common.keys import RELIABLE_BULK
from common.runtime import BAD_REQUEST, INTERNAL, UNAVAILABLE, RequestError, Service


@dataclass
class EchoConfig:
    factor: int = field(default=2, metadata={"help": "multiplier"})


class EchoService(Service[EchoConfig]):
    """A tiny service owned by these tests: the runtime is what is under test."""

    name = "echo"
    Config = EchoConfig

    def setup(self) -> None:
        self.queryable(self.keys.endpoint("echo", "double"), self.double)
        self.queryable(self.keys.endpoint("echo", "crash"), self.crash)
        self.queryable(self.keys.endpoint("echo", "hold"), self.hold)
        self.queryable(self.keys.endpoint("echo", "relay"), self.relay)
        self.queryable(self.keys.endpoint("echo", "ask"), self.ask)
        self.queryable(self.keys.endpoint("echo", "block"), self.block)
        self.batch_queryable(self.keys.endpoint("echo", "batch"), self.batch)
        self.subscribe(self.keys.prefix + "/test/samples", self.on_sample)
        self.batch_sizes: list[int] = []
        self.log_of_work: list[str] = []
        self.sample_s = 0.0  # time each sample takes
        self.blocked = threading.Event()  # the loop is inside block()
        self.block_until_waiting = 0  # block() returns once this many requests wait
        self.loop_thread = threading.current_thread().name

    def on_sample(self, message: dict[str, Any], _key: str) -> None:
        if message.get("fail"):
            raise KeyError("a handler bug")
        time.sleep(self.sample_s)
        self.log_of_work.append(f"sample {message['i']}")

    def block(self, _req: dict[str, Any]) -> dict[str, Any]:
        """Keeps the loop busy until ``block_until_waiting`` requests are queued (or 10 s, or a stop)."""
        self.blocked.set()
        deadline = time.monotonic() + 10
        while (
            self._requests.qsize() < self.block_until_waiting
            and time.monotonic() < deadline
            and not self.stop.is_set()
        ):
            time.sleep(0.01)
        return {}

    def hold(self, _req: dict[str, Any]) -> Future[dict[str, Any]]:
        """A reply owed by work that never finishes (a worker thread's, say)."""
        return Future()

    def ask(self, req: dict[str, Any]) -> Future[dict[str, Any]]:
        """Queries ``req["key"]``; replies with the error code it got. With ``crash``, its callback fails."""
        out: Future[dict[str, Any]] = Future()

        def done(answer: Future[dict[str, Any]]) -> None:
            if req.get("crash"):
                out.set_result({"code": "callback ran"})
                raise RuntimeError("a bug in a callback")
            exc = answer.exception()
            out.set_result({"code": getattr(exc, "code", None)})

        self.query(req["key"], timeout=5).add_done_callback(done)
        return out

    def relay(self, req: dict[str, Any]) -> Future[dict[str, Any]]:
        """Asks ``double`` through the bus without blocking the loop; says where the answer was handled."""
        out: Future[dict[str, Any]] = Future()

        def done(answer: Future[dict[str, Any]]) -> None:
            out.set_result({"y": answer.result()["y"], "thread": threading.current_thread().name})

        self.query(self.keys.endpoint("echo", "double"), {"x": req["x"]}).add_done_callback(done)
        return out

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


def _in_background(session: zenoh.Session, key: str, message: dict[str, Any] | None = None) -> list[Any]:
    """Send a request from a thread; the list gets its reply fields or its ServiceError."""
    out: list[Any] = []

    def run() -> None:
        try:
            out.append(request(session, key, message, timeout=15))
        except ServiceError as exc:
            out.append(exc)

    threading.Thread(target=run, daemon=True).start()
    return out


def _wait(condition: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_batch_queryable_scores_waiting_requests_together(echo: EchoService, bus: BusConfig) -> None:
    # While the loop is busy, 20 requests (4 of them bad) queue up; they must reach the handler as one batch.
    echo.block_until_waiting = 20
    with zenoh.open(bus.to_zenoh()) as s:
        busy = _in_background(s, echo.keys.endpoint("echo", "block"))
        assert echo.blocked.wait(10)
        key = echo.keys.endpoint("echo", "batch")
        replies = [_in_background(s, key, {"x": i} if i % 5 else {}) for i in range(20)]
        _wait(lambda: all(replies) and busy)
    assert echo.batch_sizes == [20]
    results = [r[0]["y"] if isinstance(r[0], dict) else r[0].code for r in replies]
    assert results == [i + 1 if i % 5 else BAD_REQUEST for i in range(20)]


def test_batch_queryable_serves_concurrent_requests(echo: EchoService, bus: BusConfig) -> None:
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


def _publish(session: zenoh.Session, echo: EchoService, messages: list[dict[str, Any]]) -> None:
    pub = session.declare_publisher(
        echo.keys.prefix + "/test/samples",
        congestion_control=RELIABLE_BULK.congestion,
        priority=RELIABLE_BULK.priority,
    )
    deadline = time.monotonic() + 10
    while not pub.matching_status.matching:  # the subscription has reached the publisher's session
        assert time.monotonic() < deadline, "the service's subscription never matched"
        time.sleep(0.01)
    for message in messages:
        pub.put(codec.encode(message))
    pub.undeclare()


def test_queries_do_not_wait_behind_streamed_samples(echo: EchoService, session: zenoh.Session) -> None:
    echo.sample_s = 0.05
    _publish(session, echo, [{"i": i} for i in range(60)])  # 3 s of work queued in the sample inbox
    _wait(lambda: len(echo.log_of_work) >= 1)
    request(session, echo.keys.endpoint("echo", "double"), {"x": 1})
    echo.log_of_work.append("query answered")
    _wait(lambda: len(echo.log_of_work) == 61)
    # The query was answered while most samples still waited (after a few, at 50 ms each, for its round
    # trip), not behind all of them, as it was with one inbox.
    assert echo.log_of_work.index("query answered") < 30, echo.log_of_work


def test_a_failing_sample_handler_is_counted_and_the_service_goes_on(
    echo: EchoService, session: zenoh.Session
) -> None:
    _publish(session, echo, [{"fail": True}, {"i": 1}, {"fail": True}, {"i": 2}])
    _wait(lambda: echo.log_of_work == ["sample 1", "sample 2"])
    info = request(session, echo.keys.info("echo", "t1"))
    assert info["errors"] == {echo.keys.prefix + "/test/samples": 2}
    assert request(session, echo.keys.endpoint("echo", "double"), {"x": 2})["y"] == 4


def test_a_query_from_inside_the_loop_does_not_block_it(echo: EchoService, session: zenoh.Session) -> None:
    reply = request(session, echo.keys.endpoint("echo", "relay"), {"x": 4})
    # The relay's own request to `double` went out over the bus and its answer was handled in the loop,
    # which meanwhile served that very request: a blocking call there would have deadlocked.
    assert reply["y"] == 8 and reply["thread"] == echo.loop_thread


def test_replies_pending_at_shutdown_are_answered_unavailable(bus: BusConfig, session: zenoh.Session) -> None:
    stop = threading.Event()
    holder: dict[str, EchoService] = {}

    class Recording(EchoService):
        def setup(self) -> None:
            super().setup()
            self.block_until_waiting = 1 << 30  # block() holds the loop until the stop
            holder["svc"] = self

    thread = threading.Thread(
        target=run_service, args=(Recording, bus, EchoConfig(), stop, "t2"), daemon=True
    )
    thread.start()
    try:
        watcher = AliveWatcher(session, bus.keys)
        assert watcher.wait_for(["echo"], timeout=10)
        watcher.close()
        echo = holder["svc"]
        held = _in_background(session, echo.keys.endpoint("echo", "hold"))  # owed by a Future forever
        _wait(lambda: len(echo._in_flight) == 1)
        busy = _in_background(session, echo.keys.endpoint("echo", "block"))
        assert echo.blocked.wait(10)
        queued = [_in_background(session, echo.keys.endpoint("echo", "double"), {"x": i}) for i in range(2)]
        _wait(lambda: echo._requests.qsize() == 2)
        started = time.monotonic()
    finally:
        stop.set()
        thread.join(6)
    assert not thread.is_alive()
    _wait(lambda: held and busy and all(queued), timeout=5)
    assert time.monotonic() - started < 5  # answered at the stop, not at the 15 s client timeout
    for reply in (held[0], queued[0][0], queued[1][0]):
        assert isinstance(reply, ServiceError) and reply.code == UNAVAILABLE, reply
    assert busy[0] == {"ok": True}  # the handler that was running finished normally


class Source(Service[EchoConfig]):
    """Publishes one value with a publication cache, as the learner does its policy."""

    name = "source"
    Config = EchoConfig

    def setup(self) -> None:
        self.latest = self.latest_publisher(self.keys.prefix + "/test/latest", RELIABLE_BULK)
        self.queryable(self.keys.endpoint("source", "put"), self.put)

    def put(self, req: dict[str, Any]) -> dict[str, Any]:
        self.latest.put(codec.encode({"version": req["version"]}))
        return {}


class Sink(Service[EchoConfig]):
    name = "sink"
    Config = EchoConfig

    def setup(self) -> None:
        self.seen: list[int] = []
        self.subscribe(self.keys.prefix + "/test/latest", self.on_value, latest=True)
        self.queryable(self.keys.endpoint("sink", "seen"), lambda _r: {"seen": self.seen})

    def on_value(self, message: dict[str, Any], _key: str) -> None:
        self.seen.append(message["version"])


def test_a_late_subscriber_gets_the_latest_publication(bus: BusConfig, session: zenoh.Session) -> None:
    stop = threading.Event()
    threads = [threading.Thread(target=run_service, args=(Source, bus, EchoConfig(), stop, "s"))]
    threads[0].start()
    watcher = AliveWatcher(session, bus.keys)
    try:
        assert watcher.wait_for(["source"], timeout=10)
        for version in (1, 2, 3):
            request(session, bus.keys.endpoint("source", "put"), {"version": version})
        threads.append(threading.Thread(target=run_service, args=(Sink, bus, EchoConfig(), stop, "k")))
        threads[1].start()
        assert watcher.wait_for(["sink"], timeout=10)
        # Nothing was published since the sink started, yet it has the current value (and only that).
        _wait(lambda: request(session, bus.keys.endpoint("sink", "seen"))["seen"] == [3])
        request(session, bus.keys.endpoint("source", "put"), {"version": 4})
        _wait(lambda: request(session, bus.keys.endpoint("sink", "seen"))["seen"] == [3, 4])
    finally:
        watcher.close()
        stop.set()
        for t in threads:
            t.join(6)


def test_a_malformed_reply_or_a_failing_callback_does_not_end_the_service(
    echo: EchoService, session: zenoh.Session
) -> None:
    bad_key = echo.keys.prefix + "/test/bad-replier"

    def reply_badly(query: zenoh.Query) -> None:
        query.reply(bad_key, codec.encode({"ok": False, "error": "not a map"}))

    replier = session.declare_queryable(bad_key, reply_badly)
    try:
        ask = echo.keys.endpoint("echo", "ask")
        assert request(session, ask, {"key": bad_key})["code"] == INTERNAL
        assert request(session, ask, {"key": bad_key, "crash": True})["code"] == "callback ran"
        info = request(session, echo.keys.info("echo", "t1"))
        assert info["errors"] == {bad_key: 1}  # the failing callback, counted under the key it asked
        assert request(session, echo.keys.endpoint("echo", "double"), {"x": 3})["y"] == 6
    finally:
        replier.undeclare()
