"""Shared fixtures: a real embedded Zenoh router on a free loopback port, and clients of it."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
import zenoh

os.environ.setdefault("MUJOCO_GL", "egl")

from common.bus import BusConfig, EmbeddedRouter, free_tcp_endpoint, open_session


@pytest.fixture
def router() -> Iterator[EmbeddedRouter]:
    with EmbeddedRouter(listen=(free_tcp_endpoint(),)) as r:
        yield r


@pytest.fixture
def bus(router: EmbeddedRouter) -> BusConfig:
    return router.client_config()


@pytest.fixture
def session(bus: BusConfig) -> Iterator[zenoh.Session]:
    with open_session(bus) as s:
        yield s
