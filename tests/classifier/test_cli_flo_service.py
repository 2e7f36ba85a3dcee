"""End to end on real data: a tiny navigation dataset, `flo meta-train` for a few iterations (a narrow net with
learned step sizes), then the classifier service adapting a FLO goal from that checkpoint and scoring images
with it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zenoh

from common.client import AliveWatcher, request, request_all
from common.dataset import Dataset
from flo.cli import main
from flo.launcher import Mesh, ServiceSpec
from services.actors.datagen.runner import generate
from services.classifier.flo import FloClassifier
from services.classifier.service import ClassifierConfig

TINY = {
    "train_tasks": 4,
    "val_tasks": 2,
    "test_tasks": 1,
    "pool_negatives": 6,
    "positives": 8,
    "negatives": 8,
}


def test_meta_train_cli_then_flo_goal_over_the_bus(router, tmp_path: Path) -> None:
    data = generate("nav", tmp_path / "nav", TINY, seed=2, workers=1, progress=False)
    runs = tmp_path / "runs"
    argv = [
        "meta-train",
        "nav",
        "--data",
        str(data),
        "--runs",
        str(runs),
        "--iterations",
        "3",
        "--val-every",
        "0",
        "--filters",
        "4",
        "--learn-inner-lr",
    ]
    assert main(argv) == 0
    trained = FloClassifier.from_checkpoint(runs / "nav" / "flo.safetensors")
    assert trained.net.config.filters == 4 and trained.lrs is not None  # the service adapts with these
    assert main([*argv[:2], "--data", str(data), "--runs", str(tmp_path / "r2"), "--filters", "0"]) == 2
    assert main(["meta-train", "rope", "--data", str(data), "--runs", str(tmp_path / "r2")]) == 2  # a nav set
    ds = Dataset.open(data)
    task = ds.tasks("test")[0]
    config = ClassifierConfig(checkpoint_dir=str(runs), goals_dir=str(tmp_path / "goals"))
    with (
        Mesh([ServiceSpec("classifier", config)], connect=router.listen) as mesh,
        zenoh.open(mesh.client_bus.to_zenoh()) as s,
    ):
        watcher = AliveWatcher(s, mesh.client_bus.keys)
        assert watcher.wait_for(["classifier"], timeout=30)
        watcher.close()
        keys = mesh.client_bus.keys
        positives = np.ascontiguousarray(ds.images[task.positives[:5]])
        goal = request(
            s, keys.endpoint("classifier", "adapt"), {"domain": "nav", "images": positives, "name": task.name}
        )
        assert goal["method"] == "flo" and goal["k"] == 5 and 0.0 <= goal["threshold"] <= 1.0
        scored = request(
            s, keys.endpoint("classifier", "score"), {"goal_id": goal["goal_id"], "images": positives}
        )
        probs, rewards = scored["probs"], scored["rewards"]
        assert probs.shape == (5,) and np.all((probs >= 0) & (probs <= 1))
        assert np.all(
            (rewards == 0) | (rewards == probs)
        )  # Sec. 4.2: 0 below the threshold, else the probability
        # A threshold given at adaptation is the goal's reward cut-off: above every probability, all rewards are 0.
        strict = request(
            s,
            keys.endpoint("classifier", "adapt"),
            {"domain": "nav", "images": positives, "threshold": float(probs.max()) + 1e-3},
        )
        cut = request(
            s, keys.endpoint("classifier", "score"), {"goal_id": strict["goal_id"], "images": positives}
        )
        np.testing.assert_allclose(cut["probs"], probs, atol=1e-5)
        assert np.all(cut["rewards"] == 0)
        # Which checkpoint served: the trained one under checkpoint_dir, named by goals and info.
        served = str(runs / "nav" / "flo.safetensors")
        listed = request(s, keys.endpoint("classifier", "goals"))["goals"]
        assert {g["checkpoint"] for g in listed} == {served}
        infos = [r for r in request_all(s, keys.info_all("classifier")) if r.get("ok")]
        assert infos[0]["config"]["checkpoints"] == {"nav/flo": served}
