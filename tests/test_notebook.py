"""notebooks/quickstart.ipynb runs top to bottom against a mesh started here, on a tiny budget."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest
import zenoh
from nbclient import NotebookClient

from common.client import AliveWatcher
from flo.jobs import DEMO_COUNTS
from flo.launcher import Mesh, ServiceSpec
from services.actors.datagen.runner import generate
from services.actors.service import ActorConfig
from services.classifier.service import ClassifierConfig
from services.learner.service import LearnerConfig

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"


def test_quickstart_notebook_runs_against_a_mesh(
    router, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = generate(
        "rope", tmp_path / "rope", counts=DEMO_COUNTS | {"test_tasks": 1}, seed=11, workers=1, progress=False
    )
    specs = [
        ServiceSpec(
            "classifier", ClassifierConfig(checkpoint_dir=str(tmp_path / "c"), goals_dir=str(tmp_path / "g"))
        ),
        ServiceSpec("actors", ActorConfig(domain="rope", stream=False)),
        ServiceSpec("learner", LearnerConfig(runs_dir=str(tmp_path / "jobs"))),
    ]
    with Mesh(specs, connect=router.listen) as m, zenoh.open(m.client_bus.to_zenoh()) as s:
        watcher = AliveWatcher(s, m.client_bus.keys)
        assert watcher.wait_for(["classifier", "actors", "learner"], timeout=60)
        watcher.close()
        monkeypatch.setenv("FLO_ENDPOINT", router.listen[0])
        monkeypatch.setenv("FLO_DATA", str(data))
        monkeypatch.setenv("FLO_BUDGET", "2")
        monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend shows the figures
        nb = nbformat.read(NOTEBOOK, as_version=4)
        NotebookClient(
            nb, timeout=180, kernel_name="python3", resources={"metadata": {"path": os.getcwd()}}
        ).execute()
    outputs = "".join(
        o.get("text", "") for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])
    )
    assert "job done" in outputs, outputs
    assert "distance to the goal shape" in outputs
    images = [o for cell in nb.cells for o in cell.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) >= 3  # the goal images, the live progress plot, the start and final frames
