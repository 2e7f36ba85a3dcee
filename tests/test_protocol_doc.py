"""The snippet in docs/protocol.md runs against a live mesh, using nothing but zenoh and msgpack."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import zenoh

from common.bus import free_tcp_endpoint
from common.cli import AliveWatcher
from common.keys import SERVICES
from common.launcher import Mesh, specs_for

DOC = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"


def test_protocol_snippet_runs_against_a_mesh() -> None:
    snippet = re.search(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert snippet
    endpoint = free_tcp_endpoint()
    code = snippet.group(1).replace("tcp/127.0.0.1:7447", endpoint)
    with (
        Mesh(specs_for(list(SERVICES)), listen=(endpoint,)) as mesh,
        zenoh.open(mesh.client_bus.to_zenoh()) as s,
    ):
        watcher = AliveWatcher(s, mesh.client_bus.keys)
        assert watcher.wait_for(list(SERVICES), timeout=30)
        watcher.close()
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(code, str(DOC), "exec"), {})
    text = out.getvalue()
    for name in SERVICES:
        assert f"flo/alive/{name}/" in text
        assert re.search(rf"^{name} \w+ \S+ up", text, re.M)
    assert text.count("bad_request") == len(SERVICES)
