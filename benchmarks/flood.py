"""Queries under a flood of maximum-size requests: one client's small ``score`` requests (1 image) against
the classifier, idle and while two other clients send 1024-image ``score`` requests (12.6 MB each, the
largest allowed) in a loop. Printed: the small requests' median and p99 latency in both phases and the p99
ratio (goal: within 3x of idle). Classifier in its own process; the shipped rope FLO checkpoint.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from common.bus import free_tcp_endpoint
from common.client import AliveWatcher, request
from common.messages import MAX_SCORE_IMAGES
from flo.launcher import Mesh, ServiceSpec
from services.classifier.service import ClassifierConfig

SMALL_REQUESTS = 200
PHASE_S = 20.0
FLOODERS = 2


def _latencies(s: zenoh.Session, key: str, goal: str, image: np.ndarray) -> np.ndarray:
    """At least ``SMALL_REQUESTS`` requests, one at a time, for at least ``PHASE_S``."""
    out: list[float] = []
    phase = time.perf_counter()
    while len(out) < SMALL_REQUESTS or time.perf_counter() - phase < PHASE_S:
        started = time.perf_counter()
        request(s, key, {"goal_id": goal, "images": image}, timeout=60)
        out.append((time.perf_counter() - started) * 1e3)
    return np.asarray(out)


def run() -> None:
    rng = np.random.default_rng(0)
    examples = rng.integers(0, 256, (5, 64, 64, 3), dtype=np.uint8)
    small = rng.integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)
    big = rng.integers(0, 256, (MAX_SCORE_IMAGES, 64, 64, 3), dtype=np.uint8)
    with tempfile.TemporaryDirectory(prefix="flo-bench-flood-") as scratch:
        config = ClassifierConfig(
            checkpoint_dir=str(Path(scratch) / "none"), goals_dir=str(Path(scratch) / "g")
        )
        with Mesh([ServiceSpec("classifier", config)], listen=(free_tcp_endpoint(),), procs=True) as mesh:
            sessions = [zenoh.open(mesh.client_bus.to_zenoh()) for _ in range(1 + FLOODERS)]
            try:
                s = sessions[0]
                keys = mesh.client_bus.keys
                watcher = AliveWatcher(s, keys)
                assert watcher.wait_for(["classifier"], timeout=60)
                watcher.close()
                adapt, score = keys.endpoint("classifier", "adapt"), keys.endpoint("classifier", "score")
                mine = request(s, adapt, {"domain": "rope", "images": examples})["goal_id"]
                theirs = request(s, adapt, {"domain": "rope", "images": examples})["goal_id"]
                _latencies(s, score, mine, small)  # warm-up
                idle = _latencies(s, score, mine, small)
                stop = threading.Event()
                sent = [0] * FLOODERS

                def flood(i: int) -> None:
                    while not stop.is_set():
                        request(sessions[1 + i], score, {"goal_id": theirs, "images": big}, timeout=120)
                        sent[i] += 1

                threads = [threading.Thread(target=flood, args=(i,), daemon=True) for i in range(FLOODERS)]
                for t in threads:
                    t.start()
                time.sleep(1.0)
                flooded = _latencies(s, score, mine, small)
                stop.set()
                for t in threads:
                    t.join(timeout=120)
            finally:
                for session in sessions:
                    session.close()
    p99_idle, p99_flood = np.percentile(idle, 99), np.percentile(flooded, 99)
    print(f"small score requests, idle ({len(idle)}): median {np.median(idle):.1f} ms, p99 {p99_idle:.1f} ms")
    print(
        f"while {FLOODERS} clients send {MAX_SCORE_IMAGES}-image requests ({sum(sent)} answered; {len(flooded)} "
        f"small ones): median "
        f"{np.median(flooded):.1f} ms, p99 {p99_flood:.1f} ms"
    )
    print(f"p99 flooded / idle: {p99_flood / p99_idle:.2f}x   goal <= 3x")
