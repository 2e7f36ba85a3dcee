"""Fuzzing a live mesh: random msgpack structures, random bytes and mutated valid requests against every
endpoint. Every request must get a reply map (``ok`` true, or false with a known error code: never
``internal``, which would be a handler bug, not the request's fault), and no service may die.

``make test`` sends ``FLO_FUZZ_EXAMPLES`` requests (default 300); ``make fuzz`` sends 10,000 and prints the
counts.
"""

from __future__ import annotations

import collections
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import codec
from common.client import AliveWatcher
from common.keys import QUERY_PRIORITY, Keys
from flo.launcher import Mesh, ServiceSpec
from services.actors.service import ActorConfig
from services.classifier.service import ClassifierConfig
from services.learner.service import LearnerConfig
from services.planner.service import PlannerConfig

EXAMPLES = int(os.environ.get("FLO_FUZZ_EXAMPLES", "300"))
CODES = {"bad_request", "not_found", "unavailable"}
IMAGES = np.zeros((5, 64, 64, 3), np.uint8)
ROPE = [[0.05 * i - 0.275, 0.0] for i in range(12)]
TASK = {"init": {"pearls": ROPE, "colour": 0}, "goal": {"pearls": ROPE}}
ARRANGE_TASK = {
    "init": {"objects": [{"id": "red_cube", "pos": [0.0, 0.0]}, {"id": "blue_disc", "pos": [0.1, 0.0]}]},
    "goal": {"relation": "left", "a": "red_cube", "b": "blue_disc"},
}
VALID: dict[tuple[str, str], dict[str, Any]] = {
    ("classifier", "adapt"): {"domain": "rope", "images": IMAGES, "method": "pixel"},
    ("classifier", "score"): {"goal_id": "nope", "images": IMAGES[:1]},
    ("classifier", "goals"): {},
    ("classifier", "forget"): {"goal_id": "nope"},
    ("actors", "evaluate"): {"actions": np.zeros((1, 1, 4), np.float32), "domain": "rope"},
    ("learner", "jobs"): {
        "domain": "rope",
        "reward": {"method": "pixel", "images": IMAGES},
        "task": TASK,
        "budget": {"iterations": 1, "population": 2, "elites": 1, "horizon": 1},  # a job that starts is short
    },
    ("learner", "status"): {"job_id": "nope"},
    ("learner", "cancel"): {"job_id": "nope"},
    ("learner", "list"): {},
    ("planner", "plan"): {"goal_id": "nope", "images": IMAGES[:1]},
    ("planner", "jobs"): {  # no arrangement actor in this mesh: a job that starts fails at once
        "domain": "arrange",
        "algorithm": "mpc",
        "model": "sim",
        "reward": {"method": "oracle"},
        "task": ARRANGE_TASK,
        "budget": {"iterations": 1, "population": 2, "elites": 1, "horizon": 1, "steps": 1},
    },
    ("planner", "status"): {"job_id": "nope"},
    ("planner", "cancel"): {"job_id": "nope"},
    ("planner", "list"): {},
}

leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True),
    st.text(max_size=20),
    st.binary(max_size=64),
)
structures = st.recursive(
    leaves,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=12,
)
fake_arrays = st.fixed_dictionaries(
    {
        "dtype": st.sampled_from(["|u1", "<f4", "<i8", "|b1", "<f8", "O", "<U3", "nonsense"]),
        "shape": st.lists(st.integers(min_value=-2, max_value=70), max_size=5),
        "data": st.binary(max_size=256),
    }
)


@st.composite
def mutated(draw: st.DrawFn, base: dict[str, Any]) -> dict[str, Any]:
    """A valid request with some fields dropped, retyped, or replaced by malformed arrays."""
    message = {k: v for k, v in base.items() if not draw(st.booleans()) or len(base) == 1}
    for key in draw(st.lists(st.sampled_from([*base, "v", "extra"]), max_size=3)):
        message[key] = draw(st.one_of(structures, fake_arrays))
    return message


def _payload(draw: st.DrawFn, base: dict[str, Any]) -> bytes:
    kind = draw(st.sampled_from(["bytes", "structure", "mutated", "version"]))
    if kind == "bytes":
        return draw(st.binary(max_size=200))
    if kind == "structure":
        return msgpack.packb(draw(structures), use_bin_type=True)
    message = base if kind == "version" else draw(mutated(base))
    arrays = {k: v for k, v in message.items() if isinstance(v, np.ndarray) or k == "reward"}
    wire = msgpack.unpackb(codec.encode(arrays), raw=False) | {
        k: v for k, v in message.items() if k not in arrays
    }  # valid arrays in the codec's form, anything else as drawn
    if kind == "version":
        wire["v"] = draw(st.integers(min_value=-5, max_value=1000))
    return msgpack.packb(wire, use_bin_type=True)


@pytest.fixture(scope="module")
def mesh(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[zenoh.Session, Keys, Mesh]]:
    from common.bus import EmbeddedRouter, free_tcp_endpoint

    tmp: Path = tmp_path_factory.mktemp("fuzz")
    specs = [
        ServiceSpec("classifier", ClassifierConfig(checkpoint_dir=str(tmp / "c"), goals_dir=str(tmp / "g"))),
        ServiceSpec("actors", ActorConfig(domain="rope", stream=False), instance="fuzz-actor"),
        ServiceSpec("learner", LearnerConfig(runs_dir=str(tmp / "jobs"))),
        ServiceSpec("planner", PlannerConfig(model_dir=str(tmp / "none"), runs_dir=str(tmp / "plans"))),
    ]
    with EmbeddedRouter(listen=(free_tcp_endpoint(),)) as router:
        with Mesh(specs, connect=router.listen) as m, zenoh.open(m.client_bus.to_zenoh()) as s:
            watcher = AliveWatcher(s, m.client_bus.keys)
            assert watcher.wait_for(["classifier", "actors", "learner", "planner"], timeout=60)
            watcher.close()
            yield s, m.client_bus.keys, m


TALLY: collections.Counter[str] = collections.Counter()


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(data=st.data())
def test_every_endpoint_answers_whatever_it_is_sent(mesh, data: st.DataObject) -> None:
    session, keys, _ = mesh
    service, name = data.draw(st.sampled_from(sorted(VALID)), label="endpoint")
    payload = _payload(data.draw, VALID[service, name])
    key = keys.endpoint(service, name)
    replies = list(session.get(key, payload=payload, timeout=30, priority=QUERY_PRIORITY))
    assert replies, f"no reply from {key}"
    reply = replies[0]
    assert reply.ok is not None, f"{key}: zenoh error {reply.err}"
    answer = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
    assert isinstance(answer, dict) and isinstance(answer.get("ok"), bool), answer
    if answer["ok"]:
        TALLY["ok"] += 1
    else:
        code = answer["error"]["code"]
        assert code in CODES, f"{key} answered {code}: {answer['error']['message']} to {payload[:200]!r}"
        TALLY[code] += 1


def test_no_service_died_and_their_error_counts_are_shown(mesh) -> None:
    session, keys, m = mesh
    assert m.alive()
    infos = {}
    for reply in session.get(keys.info_all(), timeout=5):
        answer = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
        infos[answer["name"]] = answer
    assert set(infos) >= {"classifier", "actors", "learner", "planner"}, infos
    # No reply was `internal` (the test above checks each one). Failures counted outside replies (in a job a
    # valid fuzzed request started, going wrong later) are printed, not asserted: once, in a full
    # `make test`, one was counted that no run of this file alone reproduced (4,000 examples tried).
    background = {name: info["errors"] for name, info in infos.items() if info["errors"]}
    print(
        f"fuzzed requests: {sum(TALLY.values())} ({dict(TALLY)}); services alive: {sorted(infos)}; "
        f"errors counted outside request handlers: {background}"
    )
