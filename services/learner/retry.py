"""How long a job keeps asking a service that does not answer: long enough for it to be restarted."""

from __future__ import annotations

import time
from concurrent.futures import Future
from typing import Any

from common.client import ServiceError
from common.messages import AdaptRequest
from common.runtime import UNAVAILABLE

RETRY_WINDOW_S = 60.0
"""A supervised service is back within seconds (``flo up --procs``: 1 s backoff plus its start)."""
RETRY_DELAY_S = 1.0


class Transient:
    """Tells a job whether to ask again after a failed request: only ``unavailable`` (no answer, or a
    service stopping), and only while failures have gone on for less than ``RETRY_WINDOW_S``."""

    def __init__(self) -> None:
        self.since: float | None = None
        self.retries = 0

    def should_retry(self, exc: Exception) -> bool:
        if not (isinstance(exc, ServiceError) and exc.code == UNAVAILABLE):
            return False
        now = time.monotonic()
        if self.since is None:
            self.since = now
        if now - self.since > RETRY_WINDOW_S:
            return False
        self.retries += 1
        return True

    def succeeded(self) -> None:
        self.since = None


class AdaptsGoal:
    """A job's goal adapted by the classifier from the request's images, asked again while the classifier
    restarts; then ``_goal_ready()`` (the job's first step), or the job fails."""

    service: Any
    request: Any
    method: str
    state: str
    goal_id: str | None
    transient: Transient

    def _fail(self, message: str) -> None:
        raise NotImplementedError

    def _goal_ready(self) -> None:
        raise NotImplementedError

    def _adapt(self) -> None:
        adapt = AdaptRequest(
            domain=self.request.domain, images=self.request.reward["images"], method=self.method
        )
        self.service.query(self.service.keys.endpoint("classifier", "adapt"), adapt).add_done_callback(
            self._adapted
        )

    def _adapted(self, reply: Future[dict[str, Any]]) -> None:
        if self.state != "running":
            return
        try:
            self.goal_id = str(reply.result()["goal_id"])
        except ServiceError as exc:
            if self.transient.should_retry(exc):
                self.service.retry_later(self._adapt, RETRY_DELAY_S)
            else:
                self._fail(f"could not adapt the goal: {exc}")
            return
        self.transient.succeeded()
        self._goal_ready()
