"""Few-shot goal classification on held-out tasks: FLO against pixel and autoencoder distances.

For each test task (several episodes): adapt on K random positives, score the task's other positives and
as many of its negatives, and compare. Reported per method: ROC AUC over all pooled query images, the mean
of per-task AUCs, and accuracy, false- and true-positive rate at a threshold. FLO's threshold is the one
stored in its checkpoint; the distance baselines' are chosen the same way (``choose_threshold`` on
validation tasks), so every method is judged as a classifier with a threshold fitted off the test tasks.

Where test tasks record the image of their start scene (``meta["start_image"]``, written by datagen), each
episode's adapted classifier also scores it: ``start_fires`` is the share of episodes in which it fires
there (confidence at or above the threshold), a goal "reached" before anything was done.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sklearn.metrics import roc_auc_score, roc_curve

from common.dataset import Dataset, Task
from common.files import atomic_path
from services.classifier.baselines import AEMetric, FloMetric, GoalMetric, PixelMetric, oracle_for
from services.classifier.episodes import Episode, EpisodeSampler, gather
from services.classifier.flo import load_classifier
from services.classifier.reward import choose_threshold

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EpisodeScores:
    scores: list[np.ndarray]
    """Per episode: confidence of each query image."""
    labels: list[np.ndarray]
    """Per episode: 1 = goal."""
    start_scores: list[float] = field(default_factory=list)
    """Per episode whose task records a ``meta["start_image"]``: confidence on that image."""

    def pooled(self) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate(self.scores), np.concatenate(self.labels)


def score_episodes(
    metric_for: Callable[[Task | None], GoalMetric],
    data: np.ndarray,
    episodes: Sequence[Episode],
    tasks: dict[str, Task],
) -> EpisodeScores:
    """Adapt on each episode's support and score its query, and the start image of its task where ``tasks``
    holds the task and it records one; ``data`` is images (or states for the oracle)."""
    scores, labels, starts = [], [], []
    for ep in episodes:
        task = tasks.get(ep.task_id)
        metric = metric_for(task)
        goal = metric.adapt(gather(data, ep.support))
        scores.append(np.asarray(metric.score(goal, gather(data, ep.query)).confidence, dtype=np.float64))
        labels.append(ep.labels)
        start = task.meta.get("start_image") if task is not None else None
        if start is not None:
            starts.append(float(metric.score(goal, gather(data, np.array([int(start)]))).confidence[0]))
    return EpisodeScores(scores, labels, starts)


def task_aucs(result: EpisodeScores) -> list[float]:
    return [
        float(roc_auc_score(y, s))
        for s, y in zip(result.scores, result.labels, strict=True)
        if 0 < y.sum() < len(y)
    ]


def pooled_auc(result: EpisodeScores) -> float:
    s, y = result.pooled()
    return float(roc_auc_score(y, s))


@dataclass(frozen=True)
class EvalRow:
    method: str
    auc: float
    """ROC AUC over every test query image pooled."""
    mean_task_auc: float
    """Mean of per-episode AUCs (how well one adapted classifier ranks its own task's images)."""
    threshold: float
    """On the method's confidence (FLO: probability; distances: -distance)."""
    accuracy: float
    """At the threshold, pooled; queries are balanced, so this is also balanced accuracy."""
    fpr: float
    tpr: float
    episodes: int
    tasks: int
    start_fires: float | None = None
    """Share of the episodes of tasks with a start image in which the adapted classifier fires (confidence >=
    threshold) on that image; None when no test task records one."""
    start_episodes: int = 0
    """Episodes behind ``start_fires``."""


def _row(method: str, result: EpisodeScores, threshold: float, n_tasks: int) -> EvalRow:
    s, y = result.pooled()
    pred = s >= threshold
    pos = y == 1
    starts = np.asarray(result.start_scores, dtype=np.float64)
    return EvalRow(
        method=method,
        auc=pooled_auc(result),
        mean_task_auc=float(np.mean(task_aucs(result))),
        threshold=float(threshold),
        accuracy=float(np.mean(pred == pos)),
        fpr=float(np.sum(pred & ~pos) / max(1, np.sum(~pos))),
        tpr=float(np.sum(pred & pos) / max(1, np.sum(pos))),
        episodes=len(result.scores),
        tasks=n_tasks,
        start_fires=float(np.mean(starts >= threshold)) if len(starts) else None,
        start_episodes=len(starts),
    )


def plot_roc(results: dict[str, EpisodeScores], out_png: str | Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5), dpi=120)
    for name, result in results.items():
        s, y = result.pooled()
        fpr, tpr, _ = roc_curve(y, s)
        ax.plot(fpr, tpr, label=f"{name} (AUC {pooled_auc(result):.3f})")
    ax.plot([0, 1], [0, 1], color="0.7", lw=0.8, ls="--")
    ax.set(xlabel="false-positive rate", ylabel="true-positive rate", title=title, xlim=(0, 1), ylim=(0, 1))
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    with atomic_path(out_png, suffix=".png") as tmp:  # savefig takes the format from the name
        fig.savefig(tmp)
    plt.close(fig)
    return Path(out_png)


EPISODES_PER_TASK = 3
"""Episodes drawn from each test (and validation) task."""


def eval_classifier(
    domain: str,
    checkpoint: str | Path,
    dataset_dir: str | Path,
    seed: int = 0,
    out_png: str | Path | None = None,
    include_oracle: bool = True,
) -> list[EvalRow]:
    """Rows for FLO, pixel distance, the autoencoder (when ``ae.safetensors`` sits beside ``checkpoint``)
    and, for rope and arrangement, the state oracle; writes ROC curves to ``out_png`` (default
    ``<checkpoint>-roc.png``)."""
    ds = Dataset.open(dataset_dir)
    if ds.domain != domain:
        raise ValueError(f"{dataset_dir} is a {ds.domain} dataset, not {domain}")
    clf = load_classifier(checkpoint)
    if clf.meta.get("domain") != domain:
        raise ValueError(f"{checkpoint} was trained on {clf.meta.get('domain')}, not {domain}")
    if clf.meta.get("dataset_version") != ds.version:
        log.warning(
            "checkpoint trained on dataset %s, evaluating on %s", clf.meta.get("dataset_version"), ds.version
        )
    k = int(clf.meta["train"]["k_shot"])
    metrics: dict[str, GoalMetric] = {"flo": FloMetric(clf), "pixel": PixelMetric()}
    ae_path = Path(checkpoint).with_name("ae.safetensors")
    if ae_path.exists():
        from services.classifier.autoencoder import load_autoencoder

        metrics["ae"] = AEMetric(load_autoencoder(ae_path)[0])

    test = EpisodeSampler(ds, ds.tasks("test"), k)
    val = EpisodeSampler(ds, ds.tasks("val"), k)
    all_tasks = {t.task_id: t for t in test.tasks + val.tasks}
    test_eps = test.eval_episodes(np.random.default_rng([seed, 1]), EPISODES_PER_TASK)
    val_eps = val.eval_episodes(np.random.default_rng([seed, 2]), EPISODES_PER_TASK)

    rows, results = [], {}
    for name, metric in metrics.items():

        def fixed(_task: Task | None, m: GoalMetric = metric) -> GoalMetric:
            return m

        result = score_episodes(fixed, ds.images, test_eps, all_tasks)
        if name == "flo":
            threshold = clf.threshold
        else:
            v = score_episodes(fixed, ds.images, val_eps, all_tasks)
            threshold = choose_threshold(v.scores, v.labels).threshold
        rows.append(_row(name, result, threshold, len(test.tasks)))
        results[name] = result
    if include_oracle and domain in ("rope", "arrange"):

        def oracle(task: Task | None) -> GoalMetric:
            return oracle_for(domain, task.goal if task is not None else None)

        result = score_episodes(oracle, ds.states, test_eps, all_tasks)
        v = score_episodes(oracle, ds.states, val_eps, all_tasks)
        rows.append(_row("oracle", result, choose_threshold(v.scores, v.labels).threshold, len(test.tasks)))
        results["oracle"] = result
    out_png = (
        Path(out_png)
        if out_png is not None
        else Path(checkpoint).with_name(Path(checkpoint).stem + "-roc.png")
    )
    plot_roc(results, out_png, f"{domain}: {k}-shot goal classification, test tasks")
    return rows


def format_table(rows: Sequence[EvalRow]) -> str:
    """A fixed-width text table of ``rows`` (for the CLI and reports)."""
    head = (
        f"{'method':<8} {'AUC':>6} {'taskAUC':>7} {'acc':>6} {'FPR':>6} {'TPR':>6} {'thresh':>8} {'eps':>5}"
        f" {'start':>6}"
    )
    lines = [head]
    for r in rows:
        start = f"{r.start_fires:6.3f}" if r.start_fires is not None else f"{'-':>6}"
        lines.append(
            f"{r.method:<8} {r.auc:6.3f} {r.mean_task_auc:7.3f} {r.accuracy:6.3f} {r.fpr:6.3f} "
            f"{r.tpr:6.3f} {r.threshold:8.3f} {r.episodes:5d} {start}"
        )
    if any(r.start_fires is not None for r in rows):
        lines.append("start: share of episodes whose adapted classifier fires on the task's start image")
    return "\n".join(lines)
