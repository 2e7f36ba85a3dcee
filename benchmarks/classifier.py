"""Classifier speed: adapt K=5 latency on one core, and scoring throughput over the bus at batch 64 against
the in-process forward pass in the same run, and the image standardisation against the ``torch.var_mean`` form
it replaced.

Uses ``runs/classifier/nav/flo.safetensors`` when it exists; otherwise meta-trains a 2-iteration checkpoint on
a tiny generated dataset (speed does not depend on how well the weights were trained).
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch
import zenoh

from common.bus import free_tcp_endpoint
from common.client import AliveWatcher, request
from flo.launcher import Mesh, ServiceSpec
from services.classifier.flo import FloClassifier, FloEnsemble, load_classifier
from services.classifier.model import STD_EPS, standardize_images, to_input
from services.classifier.service import FLO_FILE, ClassifierConfig

ADAPT_TRIALS = 40
BATCH = 64
SCORE_SECONDS = 5.0
CLIENTS = 2


def checkpoint_dir(scratch: Path) -> Path:
    existing = Path("runs/classifier")
    if (existing / "nav" / FLO_FILE).is_file():
        return existing
    from services.actors.datagen.runner import generate
    from services.classifier.train import MetaTrainConfig, meta_train

    counts = {
        "train_tasks": 4,
        "val_tasks": 2,
        "test_tasks": 1,
        "pool_negatives": 6,
        "positives": 8,
        "negatives": 8,
    }
    data = generate("nav", scratch / "nav-data", counts, workers=1, progress=False)
    meta_train(data, scratch / "ckpt" / "nav", MetaTrainConfig(iterations=2, val_every=0), progress=False)
    return scratch / "ckpt"


def adapt_latency_ms(clf: FloClassifier | FloEnsemble, images: np.ndarray, steps: int) -> np.ndarray:
    clf.adapt(images[:5], steps)  # warm-up
    out = np.empty(ADAPT_TRIALS)
    for i in range(ADAPT_TRIALS):
        start = time.perf_counter()
        clf.adapt(images[i % 8 : i % 8 + 5], steps)
        out[i] = (time.perf_counter() - start) * 1e3
    return out


def in_process_images_per_s(clf: FloClassifier | FloEnsemble, images: np.ndarray) -> float:
    adapted = clf.adapt(images[:5])
    clf.score(adapted, images[:BATCH])
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < SCORE_SECONDS:
        clf.score(adapted, images[:BATCH])
        n += BATCH
    return n / (time.perf_counter() - start)


def bus_images_per_s(ckpt: Path, scratch: Path, images: np.ndarray) -> float:
    config = ClassifierConfig(checkpoint_dir=str(ckpt), goals_dir=str(scratch / "goals"))
    with (
        Mesh([ServiceSpec("classifier", config)], listen=(free_tcp_endpoint(),), procs=True) as mesh,
        zenoh.open(mesh.client_bus.to_zenoh()) as s,
    ):
        watcher = AliveWatcher(s, mesh.client_bus.keys)
        assert watcher.wait_for(["classifier"], timeout=60)
        watcher.close()
        keys = mesh.client_bus.keys
        goal = request(s, keys.endpoint("classifier", "adapt"), {"domain": "nav", "images": images[:5]})
        msg = {"goal_id": goal["goal_id"], "images": images[:BATCH]}
        request(s, keys.endpoint("classifier", "score"), msg)
        counts = [0] * CLIENTS
        stop = time.perf_counter() + SCORE_SECONDS

        def client(i: int) -> None:  # a few clients at once, as learners and planners would be
            while time.perf_counter() < stop:
                request(s, keys.endpoint("classifier", "score"), msg)
                counts[i] += BATCH

        start = time.perf_counter()
        threads = [threading.Thread(target=client, args=(i,)) for i in range(CLIENTS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return sum(counts) / (time.perf_counter() - start)


def standardize_ms(images: np.ndarray, rounds: int = 200) -> tuple[float, float]:
    """Median ms to standardise a scoring batch: ``standardize_images`` against the ``torch.var_mean`` form it
    replaced, interleaved so that both see the same machine. Each time includes copying the batch, which the
    in-place form needs (the same copy for both)."""
    x = to_input(images[:BATCH])

    def var_mean_form(x: torch.Tensor) -> torch.Tensor:
        var, mean = torch.var_mean(x, dim=(-2, -1), keepdim=True)
        return (x - mean) / (var.sqrt() + STD_EPS)

    times: dict[str, list[float]] = {"now": [], "var_mean": []}
    with torch.no_grad():
        for _ in range(rounds):
            for name, fn in (("now", standardize_images), ("var_mean", var_mean_form)):
                started = time.perf_counter()
                fn(x.clone())
                times[name].append(time.perf_counter() - started)
    return float(np.median(times["now"])) * 1e3, float(np.median(times["var_mean"])) * 1e3


def run() -> None:
    torch.set_num_threads(1)
    images = np.random.default_rng(0).integers(0, 256, (BATCH + 16, 64, 64, 3), dtype=np.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        ckpt = checkpoint_dir(scratch)
        clf = load_classifier(ckpt / "nav" / FLO_FILE)  # an ensemble adapts every member, as the service does
        # The checkpoint's steps are what the service does; 10 (the authors' test-time count) for reference.
        for steps in sorted({clf.test_steps, 10}):
            p50, p99 = np.percentile(adapt_latency_ms(clf, images, steps), [50, 99])
            print(
                f"adapt K=5, {steps} steps, 1 thread: p50 {p50:.1f} ms p99 {p99:.1f} ms   goal p50 <= 50 ms"
            )
        now_ms, var_mean_ms = standardize_ms(images)
        print(
            f"standardise a batch of {BATCH}: {now_ms:.3f} ms, the var_mean form {var_mean_ms:.3f} ms "
            f"({var_mean_ms / now_ms:.1f}x)"
        )
        local = in_process_images_per_s(clf, images)
        remote = bus_images_per_s(ckpt, scratch, images)
        print(
            f"score batch {BATCH}: in-process {local:8.0f} img/s | over the bus {remote:8.0f} img/s "
            f"ratio {remote / local:.2f}   goal >= 0.70"
        )


if __name__ == "__main__":
    run()
