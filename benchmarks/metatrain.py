"""Time to meta-train the rope classifier to its AUC goal on this machine's cores (goal: <= 20 minutes).

Meta-trains from scratch on ``data/rope`` (generated first when missing, not timed) with the default
settings and torch on every core, validating every ``VAL_EVERY`` iterations, and stops at the first
validation whose mean few-shot AUC reaches ``GOAL_AUC`` or when ``BUDGET_MIN`` is spent. Then the few-shot
AUC on the held-out test tasks, so the figure is about unseen goals. Printed as a ratio to the budget.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from pathlib import Path

from common.dataset import Dataset
from services.classifier.evaluate import eval_classifier, format_table
from services.classifier.train import CHECKPOINT_FILE, MetaTrainConfig, meta_train

GOAL_AUC = 0.95
BUDGET_MIN = 20.0
VAL_EVERY = 250
DATA = Path("data/rope")


def rope_dataset() -> Path:
    try:
        Dataset.open(DATA)
        return DATA
    except (FileNotFoundError, ValueError):
        from services.actors.datagen.runner import generate

        print(f"generating the rope dataset into {DATA} (not timed)", flush=True)
        return Path(generate("rope", DATA, {}, workers=os.cpu_count() or 1, progress=True))


def run() -> None:
    data = rope_dataset()
    cores = os.cpu_count() or 1
    config = MetaTrainConfig(
        iterations=100_000, val_every=VAL_EVERY, until_auc=GOAL_AUC, num_threads=cores, checkpoint_every=0
    )
    stop = threading.Event()
    timer = threading.Timer(BUDGET_MIN * 60, stop.set)
    timer.start()
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        try:
            result = meta_train(data, tmp, config, stop_event=stop, progress=False)
        finally:
            timer.cancel()
        minutes = (time.perf_counter() - start) / 60
        reached = result.completed
        auc = "n/a" if result.val_auc is None else f"{result.val_auc:.3f}"
        print(
            f"rope meta-train, {cores} threads: val AUC {auc} at iteration {result.iteration} "
            f"after {minutes:.1f} min ({'reached' if reached else 'NOT reached'} {GOAL_AUC}); "
            f"ratio to the {BUDGET_MIN:.0f} min budget {minutes / BUDGET_MIN:.2f}   goal <= 1.00"
        )
        if reached:
            rows = eval_classifier("rope", Path(tmp) / CHECKPOINT_FILE, data, out_png=Path(tmp) / "roc.png")
            print("held-out test tasks:\n" + format_table(rows))


if __name__ == "__main__":
    run()
