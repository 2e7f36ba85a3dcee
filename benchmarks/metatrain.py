"""Time to meta-train the rope classifier to its AUC goal on held-out test tasks (goal: <= 20 minutes).

Meta-trains from scratch on ``data/rope`` (generated first when missing, not timed) with the default settings
and torch on every core, in chunks of ``CHUNK`` iterations (a resumed run continues exactly; the timed part
of a chunk includes its resume, final validation and threshold choice, so the figure errs high). After each
chunk, untimed, the checkpoint's few-shot ROC AUC on the test tasks; it stops at the first that reaches
``GOAL_AUC`` or when ``BUDGET_MIN`` of training time is spent. The test tasks only measure here, nothing is
chosen on them. Printed as a ratio to the budget.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from common.dataset import Dataset, DatasetError
from services.classifier.evaluate import eval_classifier
from services.classifier.train import CHECKPOINT_FILE, MetaTrainConfig, meta_train

GOAL_AUC = 0.95
BUDGET_MIN = 20.0
CHUNK = 500
DATA = Path("data/rope")


def rope_dataset() -> Path:
    try:
        Dataset.open(DATA)
        return DATA
    except DatasetError:
        from services.actors.datagen.runner import generate

        print(f"generating the rope dataset into {DATA} (not timed)", flush=True)
        return Path(generate("rope", DATA, {}, workers=os.cpu_count() or 1, progress=True))


def run() -> None:
    data = rope_dataset()
    cores = os.cpu_count() or 1
    config = MetaTrainConfig(val_every=0, checkpoint_every=0, num_threads=cores)
    trained_s, iteration, auc = 0.0, 0, 0.0
    with tempfile.TemporaryDirectory() as tmp:
        while trained_s < BUDGET_MIN * 60 and auc < GOAL_AUC:
            iteration += CHUNK
            start = time.perf_counter()
            result = meta_train(data, tmp, replace(config, iterations=iteration), progress=False)
            trained_s += time.perf_counter() - start
            rows = eval_classifier(
                "rope", Path(tmp) / CHECKPOINT_FILE, data, out_png=Path(tmp) / "roc.png", include_oracle=False
            )
            auc = next(r.auc for r in rows if r.method == "flo")
            print(
                f"  iteration {iteration:6d}: {trained_s / 60:5.1f} min, val AUC {result.val_auc:.3f}, "
                f"test AUC {auc:.3f}",
                flush=True,
            )
    minutes = trained_s / 60
    print(
        f"rope meta-train, {cores} threads: test AUC {auc:.3f} at iteration {iteration} after {minutes:.1f} min "
        f"({'reached' if auc >= GOAL_AUC else 'NOT reached'} {GOAL_AUC}); "
        f"ratio to the {BUDGET_MIN:.0f} min budget {minutes / BUDGET_MIN:.2f}   goal <= 1.00"
    )


if __name__ == "__main__":
    run()
