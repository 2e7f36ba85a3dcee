"""Fixtures of the learner tests: a rope mesh on a real bus."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common.bus import BusConfig
from common.client import AliveWatcher
from flo.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig
from services.classifier.service import ClassifierConfig
from services.learner.service import LearnerConfig


@pytest.fixture
def mesh(router, tmp_path: Path) -> Iterator[tuple[Mesh, BusConfig, zenoh.Session]]:
    specs = [
        ServiceSpec(
            "classifier", ClassifierConfig(checkpoint_dir=str(tmp_path / "c"), goals_dir=str(tmp_path / "g"))
        ),
        ServiceSpec("actors", ActorConfig(domain="rope", stream=False), instance="r1"),
        ServiceSpec("actors", ActorConfig(domain="rope", stream=False), instance="r2"),
        ServiceSpec("learner", LearnerConfig(runs_dir=str(tmp_path / "jobs"))),
    ]
    with Mesh(specs, connect=router.listen) as m, zenoh.open(m.client_bus.to_zenoh()) as s:
        watcher = AliveWatcher(s, m.client_bus.keys)
        assert watcher.wait_for(["classifier", "actors", "actors", "learner"], timeout=60)
        watcher.close()
        yield m, m.client_bus, s
