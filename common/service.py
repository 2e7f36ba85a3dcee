"""The small runtime every service is built on.

A :class:`Service` declares queryables and subscribers whose Zenoh callbacks only enqueue into the service's
bounded inbox (a full inbox blocks Zenoh's thread, which is back-pressure, as a FIFO channel handler does);
the service's own loop does the work, so no Zenoh thread ever runs service code. The loop::

    declare liveliness token flo/alive/<service>/<instance> and queryable flo/<service>/<instance>/info
    setup()                              # the subclass declares its endpoints and streams
    while not stop.is_set():
        busy = poll()                    # periodic work (an actor's episode step, a learner's update)
        handle what is in the inbox      # wait up to 50 ms for it when not busy
    teardown(); undeclare everything

Every reply is ``{ok: true, ...}`` or ``{ok: false, error: {code, message}}``. A malformed request gets the
error reply and the service keeps serving; an unexpected exception in a handler is logged with its traceback
and answered as ``internal``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import queue
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, ClassVar

import zenoh

from common import __version__, codec
from common.bus import BusConfig, add_bus_args, bus_config_from, open_session
from common.keys import QUERY_PRIORITY, Delivery, Keys

log = logging.getLogger(__name__)

Request = dict[str, Any]
Reply = dict[str, Any]
QueryHandler = Callable[[Request], "Reply | Future[Reply]"]
BatchQueryHandler = Callable[[list[Request]], list[Reply | Exception]]
SampleHandler = Callable[[dict[str, Any], str], None]

# Error codes on the wire.
BAD_REQUEST = "bad_request"
NOT_FOUND = "not_found"
INTERNAL = "internal"
UNAVAILABLE = "unavailable"

INBOX_SIZE = 1024
IDLE_WAIT_S = 0.05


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


@dataclass
class _Endpoint:
    key: str
    handler: Callable[..., Any]
    batch: bool


class Service:
    """Base of every service. Subclasses set ``name`` and ``Config`` and override the hooks."""

    name: ClassVar[str] = "service"
    Config: ClassVar[type] = object

    def __init__(
        self,
        session: zenoh.Session,
        config: Any,
        stop: threading.Event,
        bus: BusConfig | None = None,
        instance: str | None = None,
    ) -> None:
        self.session = session
        self.config = config
        self.stop = stop
        self.bus = bus or BusConfig()
        self.keys: Keys = self.bus.keys
        self.instance = instance or os.environ.get("FLO_INSTANCE") or uuid.uuid4().hex[:8]
        self.log = logging.getLogger(f"flo.{self.name}.{self.instance}")
        self._inbox: queue.Queue[tuple[str, Any]] = queue.Queue(INBOX_SIZE)
        self._endpoints: dict[str, _Endpoint] = {}
        self._declared: list[Any] = []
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
        """Release what ``setup`` acquired beyond Zenoh entities (those are undeclared for you)."""

    def summary(self) -> dict[str, Any]:
        """The config summary in the info reply."""
        if dataclasses.is_dataclass(self.config) and not isinstance(self.config, type):
            return {k: v for k, v in dataclasses.asdict(self.config).items() if _is_plain(v)}
        return {}

    # ---- declarations ------------------------------------------------------------------------------
    def queryable(self, key: str, handler: QueryHandler) -> None:
        """Answer queries on ``key`` with ``handler(request) -> reply fields`` (or a Future of them)."""
        self._declare_queryable(key, _Endpoint(key, handler, batch=False))

    def batch_queryable(self, key: str, handler: BatchQueryHandler) -> None:
        """Answer queries on ``key`` in batches: all requests waiting in the inbox go to one call."""
        self._declare_queryable(key, _Endpoint(key, handler, batch=True))

    def subscribe(self, key: str, handler: SampleHandler) -> None:
        """Call ``handler(message, key)`` in the service loop for each sample on ``key``."""
        tag = f"sub:{key}"
        self._endpoints[tag] = _Endpoint(key, handler, batch=False)
        self._declared.append(self.session.declare_subscriber(key, self._enqueuer(tag)))

    def publisher(
        self, key: str, delivery: Delivery, on_matching: Callable[[bool], None] | None = None
    ) -> zenoh.Publisher:
        """Declare a publisher. ``on_matching(bool)`` is told whether anyone subscribes, now and on every change
        (from a Zenoh thread: keep it to setting a flag); cheaper than asking ``matching_status`` each time."""
        pub = self.session.declare_publisher(
            key, congestion_control=delivery.congestion, priority=delivery.priority
        )
        self._declared.append(pub)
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

            self._declared.append(pub.declare_matching_listener(report))
            report()
        return pub

    def _declare_queryable(self, key: str, endpoint: _Endpoint) -> None:
        tag = f"q:{key}"
        self._endpoints[tag] = endpoint
        self._declared.append(self.session.declare_queryable(key, self._enqueuer(tag)))

    def _enqueuer(self, tag: str) -> Callable[[Any], None]:
        def enqueue(item: Any) -> None:
            # Runs on a Zenoh thread: enqueue only. Block while full (back-pressure), but not past a stop.
            while not self.stop.is_set():
                try:
                    self._inbox.put((tag, item), timeout=0.1)
                    return
                except queue.Full:
                    continue

        return enqueue

    # ---- loop --------------------------------------------------------------------------------------
    def run(self) -> None:
        """Serve until the stop event is set."""
        token = None
        try:
            self.queryable(self.keys.info(self.name, self.instance), self._info)
            self.setup()
            # Declared last: a service is alive on the bus only once it can answer.
            token = self.session.liveliness().declare_token(self.keys.alive(self.name, self.instance))
            self.log.info("serving as %s", self.keys.alive(self.name, self.instance))
            while not self.stop.is_set():
                busy = self.poll()
                self._drain(wait=0.0 if busy else IDLE_WAIT_S)
        finally:
            if token is not None:  # setup completed
                try:
                    self.finish()
                except Exception:
                    self.log.exception("could not publish what was buffered at stop")
            for entity in reversed(self._declared):
                _quietly(entity.undeclare)
            self._declared.clear()
            try:
                self.teardown()
            finally:
                if token is not None:
                    _quietly(token.undeclare)
                self.log.info("stopped")

    def _drain(self, wait: float) -> None:
        if wait <= 0 and self._inbox.empty():
            return  # a busy loop's usual case, without raising queue.Empty every step
        try:
            first = self._inbox.get(timeout=wait) if wait > 0 else self._inbox.get_nowait()
        except queue.Empty:
            return
        items = [first]
        while len(items) < INBOX_SIZE:
            try:
                items.append(self._inbox.get_nowait())
            except queue.Empty:
                break
        batches: dict[str, list[zenoh.Query]] = {}
        for tag, item in items:
            endpoint = self._endpoints[tag]
            if tag.startswith("sub:"):
                self._handle_sample(endpoint, item)
            elif endpoint.batch:
                batches.setdefault(tag, []).append(item)
            else:
                self._handle_query(endpoint, item)
        for tag, queries in batches.items():
            self._handle_batch(self._endpoints[tag], queries)

    def _handle_query(self, endpoint: _Endpoint, query: zenoh.Query) -> None:
        try:
            result = endpoint.handler(_request_of(query))
        except Exception as exc:  # noqa: BLE001 - turned into an error reply, see _error_reply
            _send(query, endpoint.key, self._error_reply(exc))
            return
        if isinstance(result, Future):
            # Long work on another thread (e.g. a classifier's adaptation): reply when it is done, and keep
            # serving other requests meanwhile.
            result.add_done_callback(lambda done: _send(query, endpoint.key, self._reply_of(done)))
            return
        _send(query, endpoint.key, ok(**result))

    def _reply_of(self, done: Future[Reply]) -> Reply:
        exc = done.exception()
        return self._error_reply(exc) if exc is not None else ok(**done.result())

    def _handle_batch(self, endpoint: _Endpoint, queries: list[zenoh.Query]) -> None:
        requests: list[Request | None] = []
        replies: list[Reply | None] = []
        for query in queries:
            try:
                requests.append(_request_of(query))
                replies.append(None)
            except RequestError as exc:
                requests.append(None)
                replies.append(error(exc.code, exc.message))
        good = [r for r in requests if r is not None]
        try:
            results: list[Any] = list(endpoint.handler(good)) if good else []
        except Exception as exc:  # noqa: BLE001
            results = [exc] * len(good)
        it = iter(results)
        for i, request in enumerate(requests):
            if request is not None:
                result = next(it)
                replies[i] = self._error_reply(result) if isinstance(result, Exception) else ok(**result)
        for query, reply in zip(queries, replies, strict=True):
            _send(query, endpoint.key, reply or error(INTERNAL, "no reply produced"))

    def _error_reply(self, exc: BaseException) -> Reply:
        if isinstance(exc, RequestError):
            return error(exc.code, exc.message)
        self.log.error("request failed", exc_info=exc)
        return error(INTERNAL, f"{type(exc).__name__}: {exc}")

    def _handle_sample(self, endpoint: _Endpoint, sample: zenoh.Sample) -> None:
        try:
            message = codec.decode(sample.payload.to_bytes())
        except codec.CodecError as exc:
            self.log.warning("dropping malformed sample on %s: %s", sample.key_expr, exc)
            return
        endpoint.handler(message, str(sample.key_expr))

    def _info(self, _request: Request) -> Reply:
        return {
            "name": self.name,
            "instance": self.instance,
            "version": __version__,
            "uptime_s": round(time.monotonic() - self._started, 3),
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "config": self.summary(),
        }


def _request_of(query: zenoh.Query) -> Request:
    payload = query.payload
    if payload is None:
        return {}
    try:
        return codec.decode(payload.to_bytes())
    except codec.CodecError as exc:
        raise RequestError(BAD_REQUEST, str(exc)) from exc


def _send(query: zenoh.Query, key: str, reply: Reply) -> None:
    """Reply under the endpoint's own key, so replies to a wildcard query stay distinct."""
    try:
        payload = codec.encode(reply)
    except codec.CodecError as exc:
        payload = codec.encode(error(INTERNAL, f"reply could not be encoded: {exc}"))
    try:
        query.reply(key, payload)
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


# ---- clients -----------------------------------------------------------------------------------------
class ServiceError(RuntimeError):
    """An error reply (or no reply) from a service."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def request(session: zenoh.Session, key: str, message: Request | None = None, timeout: float = 10.0) -> Reply:
    """Send one query and return the first reply's fields; raise :class:`ServiceError` on an error reply."""
    payload = codec.encode(message or {})
    for reply in session.get(key, payload=payload, timeout=timeout, priority=QUERY_PRIORITY):
        if reply.ok is None:
            detail = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else "no reply"
            raise ServiceError(UNAVAILABLE, f"{key}: {detail}")
        answer = codec.decode(reply.ok.payload.to_bytes())
        if not answer.get("ok"):
            err = answer.get("error") or {}
            raise ServiceError(str(err.get("code", INTERNAL)), str(err.get("message", "")))
        return answer
    raise ServiceError(UNAVAILABLE, f"no service answered {key}")


def request_all(
    session: zenoh.Session, key: str, message: Request | None = None, timeout: float = 5.0
) -> list[Reply]:
    """Send one query and return every reply decoded (error replies included, as they came)."""
    payload = codec.encode(message or {})
    return [
        codec.decode(r.ok.payload.to_bytes())
        for r in session.get(
            key,
            payload=payload,
            timeout=timeout,
            priority=QUERY_PRIORITY,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        if r.ok is not None
    ]


# ---- entry points ------------------------------------------------------------------------------------
def add_config_args(parser: argparse.ArgumentParser, config_cls: type) -> None:
    """One ``--flag`` per field of a service's config dataclass (help from the field's metadata)."""
    if not dataclasses.is_dataclass(config_cls):
        return
    group = parser.add_argument_group(f"{config_cls.__name__} options")
    for f in dataclasses.fields(config_cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else None
        help_text = f.metadata.get("help", "")
        if isinstance(default, bool):
            group.add_argument(
                flag,
                dest=f"cfg_{f.name}",
                action=argparse.BooleanOptionalAction,
                default=None,
                help=help_text,
            )
        else:
            kind = type(default) if default is not None else str
            group.add_argument(
                flag, dest=f"cfg_{f.name}", type=kind, default=None, help=f"{help_text} (default {default})"
            )


def config_from_args(config_cls: type, args: argparse.Namespace) -> Any:
    if not dataclasses.is_dataclass(config_cls):
        return None
    values = {f.name: getattr(args, f"cfg_{f.name}") for f in dataclasses.fields(config_cls)}
    return config_cls(**{k: v for k, v in values.items() if v is not None})


def install_signal_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM (what ``docker stop`` sends) only set the stop event."""

    def handle(signum: int, _frame: object) -> None:
        logging.getLogger("flo").info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handle)
    signal.signal(signal.SIGTERM, handle)


def run_service(
    service_cls: type[Service],
    bus: BusConfig,
    config: Any,
    stop: threading.Event,
    instance: str | None = None,
) -> None:
    """Open a session, run one service in it until ``stop``, close the session."""
    with open_session(bus) as session:
        service_cls(session, config, stop, bus=bus, instance=instance).run()


def service_main(service_cls: type[Service], argv: list[str] | None = None) -> int:
    """``python -m services.<name>``: parse the shared bus flags and the service's config, serve until signalled."""
    parser = argparse.ArgumentParser(
        prog=f"python -m services.{service_cls.name}",
        description=(service_cls.__doc__ or "").strip().split("\n")[0],
    )
    add_bus_args(parser)
    parser.add_argument("--instance", help="instance id (default: random; env FLO_INSTANCE)")
    parser.add_argument("--log-level", default=os.environ.get("FLO_LOG_LEVEL", "INFO"))
    add_config_args(parser, service_cls.Config)
    args = parser.parse_args(argv)
    configure_logging(args.log_level)
    try:
        bus = bus_config_from(args)
        config = config_from_args(service_cls.Config, args)
    except (ValueError, TypeError) as exc:
        parser.error(str(exc))
    stop = threading.Event()
    install_signal_handlers(stop)
    run_service(service_cls, bus, config, stop, instance=args.instance)
    return 0


def configure_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
