"""Goal feedback latency: one ``flo/classifier/feedback`` request that corrects a fooled rope goal, over the
bus (classifier in its own process, one torch thread), against an ``adapt`` request in the same run.

Each trial adapts a fresh goal from a rope test task's 5 positives with its threshold just under one of the
task's negatives, so that negative fools it, then sends that image labelled 0: the reply comes once the
goal is re-adapted (the inner loop, then the corrective steps until the image no longer fires) and saved.
Goal: feedback <= 100 ms. Uses the shipped rope checkpoint.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from common.bus import free_tcp_endpoint
from common.client import AliveWatcher, request
from common.dataset import Dataset
from flo.launcher import Mesh, ServiceSpec
from services.actors.datagen.runner import generate
from services.classifier.service import ClassifierConfig

TRIALS = 20
COUNTS = {
    "train_tasks": 1,
    "val_tasks": 1,
    "test_tasks": 4,
    "positives": 10,
    "path_negatives": 10,
    "pool_negatives": 4,
    "val_pool_negatives": 4,
    "test_pool_negatives": 40,
}


def run() -> None:
    with tempfile.TemporaryDirectory(prefix="flo-bench-feedback-") as scratch:
        ds = Dataset.open(
            generate("rope", Path(scratch) / "rope", COUNTS, seed=606, workers=1, progress=False)
        )
        config = ClassifierConfig(
            checkpoint_dir=str(Path(scratch) / "none"), goals_dir=str(Path(scratch) / "g")
        )
        with (
            Mesh([ServiceSpec("classifier", config)], listen=(free_tcp_endpoint(),), procs=True) as mesh,
            zenoh.open(mesh.client_bus.to_zenoh()) as s,
        ):
            watcher = AliveWatcher(s, mesh.client_bus.keys)
            assert watcher.wait_for(["classifier"], timeout=60)
            watcher.close()
            keys = mesh.client_bus.keys
            adapt_ms, feedback_ms, steps, settled = [], [], [], 0
            tasks = ds.tasks("test")
            for trial in range(TRIALS + 1):  # the first is a warm-up
                task = tasks[trial % len(tasks)]
                examples = np.ascontiguousarray(ds.images[task.positives[:5]])
                negatives = np.ascontiguousarray(ds.images[ds.negatives(task)])
                probe = request(
                    s, keys.endpoint("classifier", "adapt"), {"domain": "rope", "images": examples}
                )
                p_neg = request(
                    s,
                    keys.endpoint("classifier", "score"),
                    {"goal_id": probe["goal_id"], "images": negatives},
                )["probs"]
                p_pos = request(
                    s, keys.endpoint("classifier", "score"), {"goal_id": probe["goal_id"], "images": examples}
                )["probs"]
                below = np.argsort(-np.where(p_neg < p_pos.min(), p_neg, -1.0))
                fp = int(below[trial // len(tasks) % 5])  # a different fooling negative each round
                threshold = float(p_neg[fp]) * 0.999
                started = time.perf_counter()
                goal = request(
                    s,
                    keys.endpoint("classifier", "adapt"),
                    {"domain": "rope", "images": examples, "threshold": threshold},
                )["goal_id"]
                adapted = time.perf_counter()
                reply = request(
                    s,
                    keys.endpoint("classifier", "feedback"),
                    {"goal_id": goal, "images": negatives[fp : fp + 1], "labels": [0]},
                )
                done = time.perf_counter()
                request(s, keys.endpoint("classifier", "forget"), {"goal_id": goal})
                request(s, keys.endpoint("classifier", "forget"), {"goal_id": probe["goal_id"]})
                if trial == 0:
                    continue
                adapt_ms.append((adapted - started) * 1e3)
                feedback_ms.append((done - adapted) * 1e3)
                steps.append(reply["steps"])
                settled += bool(reply["settled"])
    fb, ad = np.asarray(feedback_ms), np.asarray(adapt_ms)
    print(
        f"feedback over the bus: median {np.median(fb):.1f} ms, p90 {np.percentile(fb, 90):.1f} ms "
        f"({np.median(steps):.0f} corrective steps median, max {max(steps)}; settled {settled}/{TRIALS})"
    )
    print(f"adapt over the bus (baseline, same goals): median {np.median(ad):.1f} ms")
    print(f"feedback / adapt: {np.median(fb) / np.median(ad):.2f}x   goal: feedback <= 100 ms")
