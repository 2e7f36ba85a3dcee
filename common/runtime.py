"""The runtime every service is built on.

A :class:`Service` declares queryables and subscribers whose Zenoh callbacks only enqueue; the service's own
loop does the work, so no Zenoh thread ever runs service code. Requests and streamed samples wait in
separate inboxes, and requests go first; samples also arrive on a session of their own, so back-pressure
on a stream (which stalls the link it arrives on) never holds a request up: a query never waits behind
bulk data. The loop::

    declare queryable flo/<service>/<instance>/info
    setup()                              # the subclass declares its endpoints and streams
    declare liveliness token flo/alive/<service>/<instance>
    while not stop.is_set():
        busy = poll()                    # periodic work (an actor's episode step, a learner's update)
        run completions                  # replies to this service's own queries (self.query)
        answer every waiting request     # batch endpoints get all their waiting requests in one call
        handle samples                   # one at a time, answering requests that arrive in between
    undeclare token and inputs; answer what is still waiting with `unavailable`
    finish(); undeclare publishers; teardown (self.resources, closed in reverse)

Every reply is ``{ok: true, ...}`` or ``{ok: false, error: {code, message}}`` (except a
:class:`LatestPublisher`'s, which is the published payload itself). A malformed request gets the
error reply and the service keeps serving. One failure policy for every handler: an unexpected exception is
logged with its traceback and counted (``errors`` in ``info``); a query handler's also becomes an
``internal`` reply. The sample inbox is bounded: a full one blocks the Zenoh callback, which is back-pressure
on BLOCK publishers, so nothing sent that way is lost.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import logging
import os
import queue
import socket
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, TypeVar

import zenoh

from common import __version__, codec
from common.bus import BusConfig
from common.client import ServiceError, reply_fields
from common.keys import QUERY_PRIORITY, Delivery, Keys
from common.records import Record

log = logging.getLogger(__name__)

ConfigT = TypeVar("ConfigT")
Request = dict[str, Any]
Reply = dict[str, Any]
# A handler takes the decoded map (or its request record) and returns reply fields, a reply record, or a
# Future of either; a batch handler returns reply fields, a record, an exception or a Future per request.
QueryHandler = Callable[..., Any]
BatchQueryHandler = Callable[[list[Any]], list[Any]]
SampleHandler = Callable[[dict[str, Any], str], None]

# Error codes on the wire.
BAD_REQUEST = "bad_request"
NOT_FOUND = "not_found"
INTERNAL = "internal"
UNAVAILABLE = "unavailable"
LIMIT = "limit"
"""A documented cap is reached (the classifier's stored goals): nothing changed; free room or raise the cap."""

SAMPLE_INBOX = 256
"""Samples that may wait; beyond this the Zenoh callback blocks (back-pressure)."""
REQUEST_INBOX = 4096
IDLE_WAIT_S = 0.05
SAMPLE_SLICE_S = 0.05
"""Longest the loop handles samples before it runs ``poll`` again."""


class RequestError(Exception):
    """Ends one request with ``{ok: false, error: {code, message}}``; the service keeps serving."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def ok(**fields: Any) -> Reply:
    return {"ok": True, **fields}


def error(code: str, message: str) -> Reply:
    return {"ok": False, "error": {"code": code, "message": message}}


@dataclass(frozen=True)
class _Endpoint:
    key: str
    handler: Callable[..., Any]
    batch: bool = False
    parse: type[Record] | None = None
    """The request record the handler takes; None: the decoded map."""
    raw: bool = False
    """The handler returns the reply's bytes (or None: no reply), not reply fields."""
    with_key: bool = False
    """The key is a wildcard: the handler also gets the query's key, and the reply goes out under it."""


class _Pending:
    """One query, replied to exactly once (by the loop, a worker's Future, or the shutdown)."""

    __slots__ = ("_lock", "endpoint", "query", "replied")

    def __init__(self, endpoint: _Endpoint, query: zenoh.Query) -> None:
        self.endpoint, self.query = endpoint, query
        self.replied = False
        self._lock = threading.Lock()

    def send(self, reply: Reply | bytes | None) -> None:
        """Reply once (None: drop the query without a reply); later calls do nothing."""
        with self._lock:
            if self.replied:
                return
            self.replied = True
        _send(self.query, str(self.query.key_expr) if self.endpoint.with_key else self.endpoint.key, reply)


class _LoopFuture(Future[Any]):
    """A Future from ``Service.query``: resolved in the service loop, so its done callbacks run there, under the
    service's failure policy (an exception in one is logged and counted, not only logged by ``concurrent``)."""

    def __init__(self, service: Service[Any], key: str) -> None:
        super().__init__()
        self._service, self._key = service, key

    def add_done_callback(self, fn: Callable[[Future[Any]], object]) -> None:
        def guarded(done: Future[Any]) -> None:
            try:
                fn(done)
            except Exception as exc:  # noqa: BLE001 - the failure policy: counted, logged, go on
                self._service._count_error(self._key, "a callback on the reply failed", exc)

        super().add_done_callback(guarded)


class LatestPublisher:
    """A publisher that also answers queries on its key with the last payload it put, so a subscriber that
    joins late asks for the current value (``Service.subscribe(..., latest=True)``) instead of waiting for
    the next publication (an actor that starts after the learner published still acts with its policy)."""

    def __init__(self, publisher: zenoh.Publisher) -> None:
        self._publisher = publisher
        self.last: bytes | None = None

    def put(self, payload: bytes) -> None:
        self.last = payload
        self._publisher.put(payload)


class Service(Generic[ConfigT]):
    """Base of every service. Subclasses set ``name`` and ``Config`` and override the hooks."""

    name: ClassVar[str] = "service"
    Config: ClassVar[type[Any]] = object

    def __init__(
        self,
        session: zenoh.Session,
        config: ConfigT,
        stop: threading.Event,
        bus: BusConfig | None = None,
        instance: str | None = None,
        stream_session: zenoh.Session | None = None,
    ) -> None:
        self.session = session
        """Queryables, queries, publishers and liveliness."""
        self.stream_session = stream_session or session
        """Subscriptions. A session of their own (``run_service`` opens one) keeps a full sample inbox, which
        stalls the link its samples arrive on, from stalling the link requests arrive on."""
        self.config = config
        self.stop = stop
        self.bus = bus or BusConfig()
        self.keys: Keys = self.bus.keys
        self.instance = instance or os.environ.get("FLO_INSTANCE") or uuid.uuid4().hex[:8]
        self.log = logging.getLogger(f"flo.{self.name}.{self.instance}")
        self.resources = contextlib.ExitStack()
        """What ``setup`` acquires beyond Zenoh entities (``self.resources.callback(env.close)``): released in
        reverse after the loop, also when ``setup`` failed halfway."""
        self.errors: collections.Counter[str] = collections.Counter()
        """Unexpected handler exceptions per key, reported in ``info`` (count with ``_count_error``)."""
        self._errors_lock = threading.Lock()
        self._requests: queue.Queue[_Pending] = queue.Queue(REQUEST_INBOX)
        self._samples: queue.Queue[tuple[_Endpoint, zenoh.Sample]] = queue.Queue(SAMPLE_INBOX)
        self._completions: queue.Queue[Callable[[], None]] = queue.Queue()
        self._wake = threading.Event()
        self._inputs: list[Any] = []  # queryables and subscribers: undeclared first at stop
        self._outputs: list[Any] = []  # publishers: still there for finish()
        self._in_flight: set[_Pending] = set()  # replies a worker's Future still owes
        self._in_flight_lock = threading.Lock()
        self._started = time.monotonic()

    # ---- hooks -------------------------------------------------------------------------------------
    def setup(self) -> None:
        """Declare endpoints and streams (``self.queryable``, ``self.subscribe``, ``self.publisher``)."""

    def poll(self) -> bool:
        """Periodic work between messages; return True when there is more to do right away."""
        return False

    def finish(self) -> None:
        """Publish what is still buffered: runs on stop, while publishers are still declared."""

    def teardown(self) -> None:
        """Release what ``setup`` acquired that ``self.resources`` does not hold."""

    def summary(self) -> dict[str, Any]:
        """The config summary in the info reply."""
        if dataclasses.is_dataclass(self.config) and not isinstance(self.config, type):
            return {k: v for k, v in dataclasses.asdict(self.config).items() if _is_plain(v)}
        return {}

    # ---- declarations ------------------------------------------------------------------------------
    def queryable(
        self, key: str, handler: QueryHandler, request: type[Record] | None = None, with_key: bool = False
    ) -> None:
        """Answer queries on ``key`` with ``handler(request) -> reply`` (fields, a record, or a Future of
        either). With ``request`` (a record type) the handler gets that record, parsed and validated here; a
        request that does not parse is ``bad_request`` before the handler runs. ``with_key`` (a wildcard
        ``key``): ``handler(request, query_key)``, replying under the query's key."""
        self._declare_queryable(_Endpoint(key, handler, parse=request, with_key=with_key))

    def batch_queryable(
        self, key: str, handler: BatchQueryHandler, request: type[Record] | None = None
    ) -> None:
        """Answer queries on ``key`` in batches: all requests waiting for it go to one call, which returns one
        reply (or exception) per request, in order."""
        self._declare_queryable(_Endpoint(key, handler, batch=True, parse=request))

    def subscribe(self, key: str, handler: SampleHandler, latest: bool = False) -> Callable[[], None]:
        """Call ``handler(message, key)`` in the service loop for each sample on ``key``. ``latest``: also ask
        the key's :class:`LatestPublisher` s for their current value now; it arrives like a sample, possibly
        after newer ones, so the handler keeps the newest by its version. Returns a function that ends the
        subscription (samples already in the inbox are still handled)."""
        endpoint = _Endpoint(key, handler)
        # indirect=False: the enqueue runs on the network thread of the stream session's link, so a full inbox
        # holds up that link only. zenoh-python's default hands callbacks to a dispatching Python thread, where
        # a blocked sample delays the queries' callbacks queued behind it (query p99 under a saturating stream
        # 10.9 ms against 6.5 ms this way, idle 2-3 ms; `make bench BENCH=bus`).
        subscriber = self.stream_session.declare_subscriber(
            key, zenoh.handlers.Callback(self._sample_enqueuer(endpoint), indirect=False)
        )
        self._inputs.append(subscriber)
        if latest:

            def on_reply(reply: zenoh.Reply) -> None:
                if reply.ok is not None:
                    self._put_sample(endpoint, reply.ok)

            self.stream_session.get(key, zenoh.handlers.Callback(on_reply), priority=QUERY_PRIORITY)

        def unsubscribe() -> None:
            if subscriber in self._inputs:
                self._inputs.remove(subscriber)
                subscriber.undeclare()

        return unsubscribe

    def publisher(
        self, key: str, delivery: Delivery, on_matching: Callable[[bool], None] | None = None
    ) -> zenoh.Publisher:
        """Declare a publisher. ``on_matching(bool)`` is told whether anyone subscribes, now and on every change
        (from a Zenoh thread: keep it to setting a flag); cheaper than asking ``matching_status`` each time."""
        pub = self.session.declare_publisher(
            key, congestion_control=delivery.congestion, priority=delivery.priority
        )
        self._outputs.append(pub)
        if on_matching is not None:
            lock = threading.Lock()

            def report(_status: object = None) -> None:
                # Read the current status under the lock, so a stale read can never land after a newer one.
                with lock:
                    try:
                        matching = bool(pub.matching_status.matching)  # type: ignore[attr-defined]
                    except zenoh.ZError:  # undeclared at stop while this callback was on its way
                        matching = False
                    on_matching(matching)

            self._outputs.append(pub.declare_matching_listener(report))
            report()
        return pub

    def latest_publisher(self, key: str, delivery: Delivery) -> LatestPublisher:
        """A publisher whose last payload late subscribers can ask for (see :class:`LatestPublisher`)."""
        latest = LatestPublisher(self.publisher(key, delivery))
        # Answered from the loop like any query, with the raw payload (no reply before the first put).
        self._declare_queryable(_Endpoint(key, lambda _request: latest.last, raw=True))
        return latest

    def query(
        self, key: str, message: Request | Record | None = None, timeout: float = 10.0
    ) -> Future[Reply]:
        """Ask another service without waiting: the Future is resolved in this service's loop (so its done
        callbacks run there too) with the first reply's fields, or fails with :class:`ServiceError`."""
        future: Future[Reply] = _LoopFuture(self, key)
        future.set_running_or_notify_cancel()
        replies: list[zenoh.Reply] = []

        def on_reply(reply: zenoh.Reply) -> None:  # a Zenoh thread: collect only
            replies.append(reply)

        def resolve() -> None:  # the service loop
            try:
                if not replies:
                    raise ServiceError(UNAVAILABLE, f"no service answered {key}")
                fields = reply_fields(key, replies[0])
            except ServiceError as exc:
                future.set_exception(exc)
            except Exception as exc:  # noqa: BLE001 - a reply this side cannot read
                future.set_exception(ServiceError(INTERNAL, f"{key}: unreadable reply: {exc}"))
            else:
                future.set_result(fields)

        def on_done() -> None:  # a Zenoh thread, once every reply has come (or the timeout)
            self._completions.put(resolve)
            self._wake.set()

        payload = message.encode() if isinstance(message, Record) else codec.encode(message or {})
        self.session.get(
            key,
            # Direct: both callbacks only hand over. Indirect, zenoh starts a Python thread for every query,
            # which cost the learner a few percent of its loop on a navigation job (~1,700 score queries).
            zenoh.handlers.Callback(on_reply, on_done, indirect=False),
            payload=payload,
            timeout=timeout,
            priority=QUERY_PRIORITY,
        )
        return future

    def query_all(
        self, key: str, message: Request | Record | None = None, timeout: float = 5.0
    ) -> Future[list[Reply | ServiceError]]:
        """Ask every queryable of ``key`` without waiting: the Future (resolved in this service's loop)
        holds each reply's fields, or a :class:`ServiceError` for an error reply, once all have come or
        ``timeout`` has passed."""
        future: Future[list[Reply | ServiceError]] = _LoopFuture(self, key)
        future.set_running_or_notify_cancel()
        replies: list[zenoh.Reply] = []

        def resolve() -> None:  # the service loop
            out: list[Reply | ServiceError] = []
            for reply in replies:
                try:
                    out.append(reply_fields(key, reply))
                except ServiceError as exc:
                    out.append(exc)
            future.set_result(out)

        def on_done() -> None:
            self._completions.put(resolve)
            self._wake.set()

        payload = message.encode() if isinstance(message, Record) else codec.encode(message or {})
        try:
            self.session.get(
                key,
                zenoh.handlers.Callback(replies.append, on_done, indirect=False),
                payload=payload,
                timeout=timeout,
                priority=QUERY_PRIORITY,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
        except zenoh.ZError as exc:  # a key that is not a key expression, a closing session: no replies
            self.log.warning("query %s could not be sent: %s", key, exc)
            on_done()
        return future

    def check_stop(self) -> None:
        """Call between the parts of a long handler (an evaluation's rollouts): ends the request with
        ``unavailable`` once stopping."""
        if self.stop.is_set():
            raise RequestError(UNAVAILABLE, f"{self.name}/{self.instance} is stopping")

    def _declare_queryable(self, endpoint: _Endpoint) -> None:
        def enqueue(query: zenoh.Query) -> None:  # the network thread (indirect=False): enqueue only
            pending = _Pending(endpoint, query)
            while (
                True
            ):  # blocks only with REQUEST_INBOX requests waiting; after a stop the shutdown drains them
                try:
                    self._requests.put(pending, timeout=0.1)
                    break
                except queue.Full:
                    if self.stop.is_set():
                        pending.send(error(UNAVAILABLE, f"{self.name}/{self.instance} is stopping"))
                        return
            self._wake.set()

        self._inputs.append(
            self.session.declare_queryable(endpoint.key, zenoh.handlers.Callback(enqueue, indirect=False))
        )

    def _sample_enqueuer(self, endpoint: _Endpoint) -> Callable[[zenoh.Sample], None]:
        return lambda sample: self._put_sample(endpoint, sample)

    def _put_sample(self, endpoint: _Endpoint, sample: zenoh.Sample) -> None:
        # A Zenoh thread. Block while the inbox is full (back-pressure), but not past a stop.
        while not self.stop.is_set():
            try:
                self._samples.put((endpoint, sample), timeout=0.1)
                self._wake.set()
                return
            except queue.Full:
                continue

    # ---- loop --------------------------------------------------------------------------------------
    def run(self) -> None:
        """Serve until the stop event is set."""
        token = None
        try:
            with self.resources:
                try:
                    self.queryable(self.keys.info(self.name, self.instance), self._info)
                    self.setup()
                    # Declared last: a service is alive on the bus only once it can answer.
                    token = self.session.liveliness().declare_token(self.keys.alive(self.name, self.instance))
                    self.log.info("serving as %s", self.keys.alive(self.name, self.instance))
                    while not self.stop.is_set():
                        busy = self.poll()
                        self._serve(wait=0.0 if busy else IDLE_WAIT_S)
                finally:
                    self._shut_down(token, setup_done=token is not None)
                    token = None
        finally:
            self.log.info("stopped")

    def _shut_down(self, token: Any, setup_done: bool) -> None:
        if token is not None:
            _quietly(token.undeclare)
        for entity in reversed(self._inputs):
            _quietly(entity.undeclare)
        self._inputs.clear()
        self._refuse_waiting()
        if setup_done:
            try:
                self.finish()
            except Exception:
                self.log.exception("could not publish what was buffered at stop")
        for entity in reversed(self._outputs):
            _quietly(entity.undeclare)
        self._outputs.clear()
        self.teardown()

    def _refuse_waiting(self) -> None:
        """Nothing is dropped at shutdown: waiting requests and replies a worker still owes get ``unavailable``."""
        stopping = error(UNAVAILABLE, f"{self.name}/{self.instance} stopped before answering")
        while True:
            try:
                pending = self._requests.get_nowait()
            except queue.Empty:
                break
            pending.send(None if pending.endpoint.raw else stopping)
        with self._in_flight_lock:
            owed, self._in_flight = list(self._in_flight), set()
        for pending in owed:
            pending.send(stopping)

    def _serve(self, wait: float) -> None:
        if wait > 0 and self._idle():
            self._wake.clear()
            if self._idle():  # nothing arrived between the check and the clear
                self._wake.wait(wait)
        self._run_completions()
        self._answer_requests()
        deadline = time.monotonic() + SAMPLE_SLICE_S
        while not self._samples.empty() and not self.stop.is_set():
            endpoint, sample = self._samples.get_nowait()
            self._handle_sample(endpoint, sample)
            # Requests that came meanwhile go before the next sample.
            self._run_completions()
            self._answer_requests()
            if time.monotonic() > deadline:
                break

    def _idle(self) -> bool:
        return self._requests.empty() and self._samples.empty() and self._completions.empty()

    def _run_completions(self) -> None:
        # Only those queued now, with requests answered between them: completions that start more queries
        # could otherwise keep this loop busy (and requests waiting) indefinitely.
        for _ in range(self._completions.qsize()):
            completion = self._completions.get_nowait()
            try:
                completion()
            except Exception as exc:  # noqa: BLE001 - the failure policy: counted, logged, go on
                self._count_error("query", "resolving a query's reply failed", exc)
            self._answer_requests()

    def _answer_requests(self) -> None:
        if self._requests.empty():
            return  # a busy loop's usual case, without raising queue.Empty every step
        batches: dict[str, list[_Pending]] = {}
        while not self.stop.is_set():  # once stopping, what waits is answered `unavailable`
            try:
                pending = self._requests.get_nowait()
            except queue.Empty:
                break
            if pending.endpoint.batch:
                batches.setdefault(pending.endpoint.key, []).append(pending)
            else:
                self._handle_query(pending)
        for group in batches.values():
            self._handle_batch(group)

    def _parse(self, pending: _Pending) -> Any:
        message = _request_of(pending.query)
        parse = pending.endpoint.parse
        if parse is None:
            return message
        try:
            return parse.from_wire(message)
        except codec.CodecError as exc:
            raise RequestError(BAD_REQUEST, str(exc)) from exc

    def _handle_query(self, pending: _Pending) -> None:
        if pending.endpoint.raw:
            pending.send(pending.endpoint.handler(None))
            return
        try:
            if pending.endpoint.with_key:
                result = pending.endpoint.handler(self._parse(pending), str(pending.query.key_expr))
            else:
                result = pending.endpoint.handler(self._parse(pending))
        except Exception as exc:  # noqa: BLE001 - turned into an error reply, see _error_reply
            pending.send(self._error_reply(pending.endpoint.key, exc))
            return
        if isinstance(result, Future):
            # Long work on another thread (e.g. a classifier's adaptation): reply when it is done, and keep
            # serving other requests meanwhile. Owed until then, so a stop answers it.
            with self._in_flight_lock:
                self._in_flight.add(pending)
            result.add_done_callback(lambda done: self._finish_in_flight(pending, done))
            return
        pending.send(self._ok_reply(pending.endpoint.key, result))

    def _finish_in_flight(self, pending: _Pending, done: Future[Any]) -> None:
        with self._in_flight_lock:
            self._in_flight.discard(pending)
        exc = done.exception() if not done.cancelled() else RequestError(UNAVAILABLE, "cancelled at stop")
        key = pending.endpoint.key
        pending.send(self._error_reply(key, exc) if exc is not None else self._ok_reply(key, done.result()))

    def _handle_batch(self, group: list[_Pending]) -> None:
        endpoint = group[0].endpoint
        parsed: list[tuple[_Pending, Any]] = []
        for pending in group:
            try:
                parsed.append((pending, self._parse(pending)))
            except Exception as exc:  # noqa: BLE001 - RequestError, or a bug in a record's checks
                pending.send(self._error_reply(endpoint.key, exc))
        if not parsed:
            return
        try:
            results: list[Any] = list(endpoint.handler([request for _, request in parsed]))
            if len(results) != len(parsed):
                raise RuntimeError(f"{len(results)} replies for {len(parsed)} requests")
        except Exception as exc:  # noqa: BLE001
            results = [exc] * len(parsed)
        for (pending, _), result in zip(parsed, results, strict=True):
            if isinstance(result, Future):  # that request's work goes on elsewhere (see _handle_query)
                with self._in_flight_lock:
                    self._in_flight.add(pending)
                result.add_done_callback(functools.partial(self._finish_in_flight, pending))
                continue
            pending.send(
                self._error_reply(endpoint.key, result)
                if isinstance(result, Exception)
                else self._ok_reply(endpoint.key, result)
            )

    def _ok_reply(self, key: str, result: Any) -> Reply:
        try:
            return ok(**(result.to_wire() if isinstance(result, Record) else result))
        except Exception as exc:  # noqa: BLE001 - a handler that returned something unusable
            return self._error_reply(key, exc)

    def _error_reply(self, key: str, exc: BaseException) -> Reply:
        if isinstance(exc, RequestError):
            return error(exc.code, exc.message)
        self._count_error(key, "request failed", exc)
        return error(INTERNAL, f"{type(exc).__name__}: {exc}")

    def _count_error(self, key: str, what: str, exc: BaseException) -> None:
        """The one failure policy: log with the traceback, count per key (``info``), go on."""
        with self._errors_lock:
            self.errors[key] += 1
        self.log.error("%s on %s", what, key, exc_info=exc)

    def _handle_sample(self, endpoint: _Endpoint, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        try:
            message = codec.decode(data)
        except codec.CodecError as exc:
            self.log.warning(
                "dropping malformed sample on %s: %s; first bytes %s", sample.key_expr, exc, data[:24].hex()
            )
            return
        try:
            endpoint.handler(message, str(sample.key_expr))
        except Exception as exc:  # noqa: BLE001 - the failure policy: counted, logged, go on
            self._count_error(endpoint.key, f"handler failed on a sample from {sample.key_expr}", exc)

    def _errors_now(self) -> dict[str, int]:
        with self._errors_lock:
            return dict(self.errors)

    def _info(self, _request: Request) -> Reply:
        return {
            "name": self.name,
            "instance": self.instance,
            "version": __version__,
            "uptime_s": round(time.monotonic() - self._started, 3),
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "config": self.summary(),
            "errors": self._errors_now(),
            # set by a supervising launcher (`flo up --procs`): how often this service was started again
            "restarts": int(os.environ.get("FLO_RESTARTS", "0")),
            "last_exit": os.environ.get("FLO_LAST_EXIT"),
        }


def _request_of(query: zenoh.Query) -> Request:
    payload = query.payload
    if payload is None:
        return {}
    data = payload.to_bytes()
    try:
        return codec.decode(data)
    except codec.CodecError as exc:
        # Logged with the bytes' head: an undecodable request from one of our own services is a bus fault.
        log.warning("undecodable request on %s: %s; first bytes %s", query.key_expr, exc, data[:24].hex())
        raise RequestError(BAD_REQUEST, str(exc)) from exc


def _send(query: zenoh.Query, key: str, reply: Reply | bytes | None) -> None:
    """Reply under the endpoint's own key, so replies to a wildcard query stay distinct."""
    if reply is None or isinstance(reply, bytes):
        payload = reply
    else:
        try:
            payload = codec.encode(reply)
        except codec.CodecError as exc:
            payload = codec.encode(error(INTERNAL, f"reply could not be encoded: {exc}"))
    try:
        if payload is not None:
            query.reply(key, payload)
    except zenoh.ZError:
        log.debug("could not reply on %s (the querier left?)", key, exc_info=True)
    finally:
        query.drop()


def _quietly(fn: Callable[[], Any]) -> None:
    try:
        fn()
    except Exception:
        log.debug("cleanup step failed", exc_info=True)


def _is_plain(value: Any) -> bool:
    if isinstance(value, (str, int, float, bool)) or value is None:
        return True
    if isinstance(value, (list, tuple)):
        return all(_is_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _is_plain(v) for k, v in value.items())
    return False
