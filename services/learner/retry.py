"""How long a job keeps asking a service that does not answer: long enough for it to be restarted."""

from __future__ import annotations

import time

from common.client import ServiceError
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
