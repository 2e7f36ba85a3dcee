"""``flo eval arrange``'s goals: each method's threshold, as the classifier service holds it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.client import AliveWatcher, request
from common.dataset import Dataset
from flo.launcher import Mesh, ServiceSpec
from services.actors.datagen.runner import generate
from services.classifier.flo import FloClassifier
from services.classifier.service import FLO_FILE, PRETRAINED, ClassifierConfig
from services.planner.evaluate import ArrangeEval, _adapt, _goal_images

# one held-out pair, two relations; 16 success images a task: the 5 shots and the 10 that calibrate
COUNTS = {"train_tasks": 1, "val_tasks": 1, "test_tasks": 2, "test_pairs": 1, "relations_per_pair": 2}
COUNTS |= {"positives": 16, "negatives": 10}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    out = tmp_path_factory.mktemp("arrange")
    return Dataset.open(generate("arrange", out / "data", counts=COUNTS, seed=31, progress=False))


def _threshold(session: zenoh.Session, keys, goal_id: str) -> float:
    goals = request(session, keys.endpoint("classifier", "goals"), {})["goals"]
    return float(next(g for g in goals if g["goal_id"] == goal_id)["threshold"])


@pytest.mark.parametrize("rule", ["checkpoint", "calibrated"])
def test_flo_goals_fire_at_the_checkpoint_threshold_or_at_the_held_out_positives_median(
    router, dataset: Dataset, tmp_path: Path, rule: str
) -> None:
    clf = FloClassifier.from_checkpoint(PRETRAINED / "arrange" / FLO_FILE)
    task = dataset.tasks("test")[0]
    shots, held_out = _goal_images(dataset, task, seed=0)
    assert len(shots) == 5 and len(held_out) == 10
    expected = (
        clf.threshold if rule == "checkpoint" else float(np.median(clf.score(clf.adapt(shots), held_out)))
    )
    config = ClassifierConfig(checkpoint_dir=str(tmp_path / "none"), goals_dir=str(tmp_path / "goals"))
    spec = ArrangeEval(data=dataset.path, out=tmp_path / "eval", flo_threshold=rule)
    with (
        Mesh([ServiceSpec("classifier", config)], connect=router.listen) as mesh,
        zenoh.open(mesh.client_bus.to_zenoh()) as s,
    ):
        keys = mesh.client_bus.keys
        watcher = AliveWatcher(s, keys)
        assert watcher.wait_for(["classifier"], timeout=30)
        watcher.close()
        goal_id = _adapt(s, keys, dataset, [task], "flo", spec, "test")
        assert goal_id is not None
        assert _threshold(s, keys, goal_id) == pytest.approx(expected, abs=1e-4)
        # the calibration goal is forgotten: only the goal the episode uses is left
        goals = request(s, keys.endpoint("classifier", "goals"), {})["goals"]
        assert [g["goal_id"] for g in goals] == [goal_id]
