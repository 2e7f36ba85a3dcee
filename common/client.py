"""Talking to services from outside their loop: one request, a request to every instance, and a watcher of
who is alive. (Inside a service, ``Service.query`` asks without blocking the loop.)"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from typing import Any

import zenoh

from common import codec
from common.keys import QUERY_PRIORITY, Keys
from common.records import Record

Request = dict[str, Any]
Reply = dict[str, Any]

INTERNAL = "internal"
UNAVAILABLE = "unavailable"


class ServiceError(RuntimeError):
    """An error reply (or no reply) from a service."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def reply_fields(key: str, reply: zenoh.Reply) -> Reply:
    """A reply's decoded fields; :class:`ServiceError` for an error reply, a timeout or bytes that do not decode."""
    if reply.ok is None:
        detail = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else "no reply"
        raise ServiceError(UNAVAILABLE, f"{key}: {detail}")
    try:
        answer = codec.decode(reply.ok.payload.to_bytes())
    except codec.CodecError as exc:
        raise ServiceError(INTERNAL, f"{key}: unreadable reply: {exc}") from exc
    if not answer.get("ok"):
        err = answer.get("error")
        if not isinstance(err, dict):
            raise ServiceError(INTERNAL, f"{key}: error reply without an error map: {err!r}")
        raise ServiceError(str(err.get("code", INTERNAL)), str(err.get("message", "")))
    return answer


def _payload(message: Request | Record | None) -> bytes:
    return message.encode() if isinstance(message, Record) else codec.encode(message or {})


def request(
    session: zenoh.Session, key: str, message: Request | Record | None = None, timeout: float = 10.0
) -> Reply:
    """Send one query and return the first reply's fields; raise :class:`ServiceError` on an error reply."""
    for reply in session.get(key, payload=_payload(message), timeout=timeout, priority=QUERY_PRIORITY):
        return reply_fields(key, reply)
    raise ServiceError(UNAVAILABLE, f"no service answered {key}")


def forget_goal(session: zenoh.Session, keys: Keys, goal_id: str | None) -> None:
    """Ask the classifiers to drop a goal a client is done with; a goal left behind costs the classifier's
    disk and a place under its ``max_goals``, not the client's results, so a failure is not raised."""
    if goal_id is None:
        return
    try:
        request(session, keys.endpoint("classifier", "forget"), {"goal_id": goal_id})
    except ServiceError:
        pass


def request_all(
    session: zenoh.Session, key: str, message: Request | Record | None = None, timeout: float = 5.0
) -> list[Reply]:
    """Send one query and return every reply decoded (error replies included, as they came)."""
    return [
        codec.decode(r.ok.payload.to_bytes())
        for r in session.get(
            key,
            payload=_payload(message),
            timeout=timeout,
            priority=QUERY_PRIORITY,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        if r.ok is not None
    ]


class AliveWatcher:
    """Tracks ``flo/alive/**`` tokens; events arrive through a queue (the Zenoh callback only enqueues)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.keys = keys
        self.events: queue.Queue[tuple[str, str, bool]] = queue.Queue()
        self.alive: set[tuple[str, str]] = set()
        self._sub = session.liveliness().declare_subscriber(keys.alive_all(), self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        service, instance = self.keys.parse_alive(str(sample.key_expr))
        self.events.put((service, instance, sample.kind == zenoh.SampleKind.PUT))

    def next_event(self, timeout: float) -> tuple[str, str, bool] | None:
        try:
            service, instance, up = self.events.get(timeout=timeout)
        except queue.Empty:
            return None
        (self.alive.add if up else self.alive.discard)((service, instance))
        return service, instance, up

    def wait_for(
        self, services: list[str], timeout: float, on_event: Callable[[str, str, bool], None] | None = None
    ) -> bool:
        """Wait until every named service (with multiplicity) has an instance alive."""
        deadline = time.monotonic() + timeout
        while True:
            names = [s for s, _ in self.alive]
            if all(names.count(n) >= services.count(n) for n in set(services)):
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            event = self.next_event(min(remaining, 0.2))
            if event and on_event:
                on_event(*event)

    def close(self) -> None:
        self._sub.undeclare()
