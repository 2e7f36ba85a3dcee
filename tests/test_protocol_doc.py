"""The snippets in docs/protocol.md run against a live mesh, using nothing but zenoh and msgpack."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import re
from pathlib import Path

import zenoh

from common.bus import free_tcp_endpoint
from common.client import AliveWatcher, request
from common.keys import SERVICES
from flo.launcher import Mesh, specs_for
from services.classifier.service import ClassifierConfig
from services.learner.service import LearnerConfig

DOC = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"


def _run(code: str, endpoint: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code.replace("tcp/127.0.0.1:7447", endpoint), str(DOC), "exec"), {})
    return out.getvalue()


def test_protocol_snippets_run_against_a_mesh(tmp_path: Path) -> None:
    snippets = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(snippets) == 3
    mesh_snippet, classifier_snippet, learner_snippet = snippets
    endpoint = free_tcp_endpoint()
    goals_dir = tmp_path / "goals"
    config = ClassifierConfig(checkpoint_dir=str(tmp_path / "ckpt"), goals_dir=str(goals_dir))
    configs = {"classifier": config, "learner": LearnerConfig(runs_dir=str(tmp_path / "jobs"))}
    with (
        Mesh(specs_for(list(SERVICES), configs=configs), listen=(endpoint,)) as mesh,
        zenoh.open(mesh.client_bus.to_zenoh()) as s,
    ):
        watcher = AliveWatcher(s, mesh.client_bus.keys)
        assert watcher.wait_for(list(SERVICES), timeout=30)
        watcher.close()
        text = _run(mesh_snippet, endpoint)
        for name in SERVICES:
            assert f"flo/alive/{name}/" in text
            assert re.search(rf"^{name} \w+ \S+ up", text, re.M)
        assert text.count("bad_request") == len(SERVICES)

        text = _run(classifier_snippet, endpoint)
        goal = re.search(r"^goal: ([0-9a-f]{16}) k 5 method pixel$", text, re.M)
        assert goal, text
        goal_id = goal.group(1)
        distances = re.search(r"^distances: \[(.*)\]$", text, re.M)
        rewards = re.search(r"^rewards: \[(.*)\]$", text, re.M)
        assert distances and rewards, text
        d = [float(x) for x in distances.group(1).split(",")]
        r = [float(x) for x in rewards.group(1).split(",")]
        assert len(d) == 3 and all(x > 0 for x in d)  # random images are far from random goal images
        assert r == [-x for x in d]  # a learner maximises -distance
        assert re.search(rf"^goals: \['{goal_id}'\]$", text, re.M)
        assert re.search(rf"^forgot: {goal_id}$", text, re.M)
        assert request(s, mesh.client_bus.keys.endpoint("classifier", "goals"))["goals"] == []

        text = _run(learner_snippet, endpoint)
        assert re.search(r"^job: done iterations 2$", text, re.M), text
        distance = re.search(r"^distance: start ([0-9.]+) m, final ([0-9.]+) m$", text, re.M)
        assert distance and float(distance.group(2)) <= float(distance.group(1)), text
    assert not list(goals_dir.glob("*.npz"))


def _fields(signature: str) -> set[str]:
    """Field names of a ``{a, b?: int, c | d, e [N, 64]}`` map in the doc."""
    inner = signature.strip()[1:-1]
    names: set[str] = set()
    for part in re.split(r",(?![^\[]*\])", inner):
        for alternative in part.split(" | ") if ":" not in part else [part]:
            name = alternative.strip().split(":")[0].split(" ")[0].rstrip("?")
            if name and name != "ok":
                names.add(name)
    return names


def test_every_documented_field_is_a_record_field_and_back() -> None:
    from common.messages import REPLIES, REQUESTS

    text = DOC.read_text()
    sections = dict(re.findall(r"^### `(flo/[a-z]+/[a-z]+)`\n\n```\n(.*?)```", text, re.M | re.S))
    assert set(sections) == set(REQUESTS) | set(REPLIES), sorted(sections)
    for key, block in sections.items():
        request_sig, reply_sig = (s.strip() for s in " ".join(block.split()).split("→"))
        if key in REQUESTS:
            assert _fields(request_sig) == {f.name for f in dataclasses.fields(REQUESTS[key])}, key
        else:
            assert _fields(request_sig) == set(), key
        expected = {f.name for f in dataclasses.fields(REPLIES[key])} if key in REPLIES else set()
        assert _fields(reply_sig) == expected, key


def test_the_documented_goal_fields_are_the_goal_record_fields() -> None:
    from common.messages import GoalInfo

    section = DOC.read_text().split("### `flo/classifier/goals`")[1].split("###")[0]
    listed = re.search(r"each `(\{.*?\})`", " ".join(section.split()))
    assert listed, section
    assert _fields(listed.group(1)) == {f.name for f in dataclasses.fields(GoalInfo)}
