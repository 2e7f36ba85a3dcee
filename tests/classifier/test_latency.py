"""Test-time speed the service relies on: adapting K=5 goal images in 10 steps within 50 ms (p50, 1 thread).

Timing on shared machines is noisy, so this is a slow test (``make test-slow``), not part of ``make test``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from services.classifier.flo import FloClassifier
from services.classifier.model import NetConfig, build, params_of


@pytest.mark.slow
@pytest.mark.parametrize("domain", ["rope", "arrange"])
def test_adapt_k5_ten_steps_p50_within_50ms_on_one_thread(domain: str) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        net = build(NetConfig.for_domain(domain)).requires_grad_(False)
        clf = FloClassifier(net, {k: v.detach() for k, v in params_of(net).items()}, test_steps=10)
        images = np.random.default_rng(0).integers(0, 256, (5, 64, 64, 3), dtype=np.uint8)
        times = []
        for _ in range(40):
            t0 = time.perf_counter()
            adapted = clf.adapt(images)
            times.append(time.perf_counter() - t0)
        p50 = float(np.median(times[5:]))
        assert p50 <= 0.050, f"{domain}: adapt p50 {1000 * p50:.1f} ms"
        probs = clf.score(adapted, images)
        assert probs.shape == (5,)
    finally:
        torch.set_num_threads(threads)
