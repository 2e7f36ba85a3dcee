"""Two threads scoring two goals with one FloClassifier at once, as the classifier's loop, adapter and bulk
worker do: how many of their results differ from scoring alone. ``--shared-net`` computes with the one net
both threads share (what the classifier did before each thread got its own copy), to show the race.

    python scripts/thread_race_check.py [--shared-net]
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.classifier.flo import FloEnsemble, load_classifier
from services.classifier.service import PRETRAINED

ROUNDS = 15


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared-net", action="store_true", help="both threads compute with the one net")
    args = parser.parse_args()
    torch.set_num_threads(1)
    shipped = load_classifier(PRETRAINED / "rope" / "flo.safetensors")
    clf = shipped.members[0] if isinstance(shipped, FloEnsemble) else shipped  # one net
    if args.shared_net:
        clf._own_net = lambda: clf.net  # type: ignore[method-assign]
    rng = np.random.default_rng(9)
    goals = [clf.adapt(rng.integers(0, 256, (5, 64, 64, 3), dtype=np.uint8)) for _ in range(2)]
    images = rng.integers(0, 256, (96, 64, 64, 3), dtype=np.uint8)
    alone = [clf.score(goal, images) for goal in goals]
    wrong = [0, 0]

    def work(i: int) -> None:
        for _ in range(ROUNDS):
            wrong[i] += not np.allclose(clf.score(goals[i], images), alone[i], rtol=1e-5, atol=1e-6)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    net = "one shared net" if args.shared_net else "a net per thread"
    print(f"{net}: {sum(wrong)} of {2 * ROUNDS} concurrent scorings differ from scoring alone")


if __name__ == "__main__":
    main()
