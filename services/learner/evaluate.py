"""``flo eval rope``: the paper's rope table (Sec. 5.2), every reward on the same test tasks, over the bus.

For each test task and method, the goal is adapted from 5 of the task's positives (``flo``, ``pixel``,
``ae``; the ``oracle`` needs none), a CEM job runs with that reward from the task's start scene, and its
result is the true final distance to the goal shape. The table gives the median (25th, 75th percentile)
final distance per method, the start distance, the ratios the paper's figures can be compared by (our units
differ), and the share of tasks whose start image already fires the method's goal (a goal that is met
before any move cannot be a useful reward). Results are kept in ``<out>/rope-seed<S>.json`` as they come, so a
rerun skips what is done; the Markdown table, a PNG of goal, start and final frames, and an MP4 per method
(the best primitive sequence of the first ``VIDEO_TASKS`` tasks played again, frame by frame) go beside it.
"""

from __future__ import annotations

import json
import time
import uuid
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.client import ServiceError, forget_goal, request
from common.dataset import Dataset, Task
from common.domains.rope import NEGATIVE_MARGIN, cut_by_view, rope_distance
from common.files import atomic_path, atomic_write_bytes
from common.keys import Keys
from common.messages import FEEDBACK_WHOLE_NET
from services.learner.results import DEFAULT_CHECKPOINTS, ROPE_QUERIES, open_results
from services.learner.video import write_mp4

METHODS = ("flo", "pixel", "ae", "oracle")
QUERIED = "flo-queried"
"""FLO with active queries: after each CEM job the goal's ``queries`` best-scored candidates are labelled by
the true shape (standing in for a person) and sent as feedback, then CEM runs again with the corrected goal,
``query_rounds`` times (so it spends that many more CEM budgets than the others). Not in the default set."""
K_SHOT = 5
EVALUATE_WAIT_S = 300.0
"""An actor answers an evaluate after the CEM shares queued before it (up to 256 rollouts each)."""
RUN_TAG = uuid.uuid4().hex[:8]  # this process's runs: the goals they adapt are theirs alone
VIDEO_TASKS = 3
PAPER = {
    "pixel": (0.54, 0.34, 0.70),
    "ae": (0.59, 0.50, 0.69),
    "flo": (0.27, 0.18, 0.34),
    "oracle": (0.16, 0.13, 0.23),
}
"""The paper's Table 1: median (25th, 75th percentile) final rope distance, in its own units."""


@dataclass(frozen=True)
class RopeEval:
    data: Path
    out: Path
    methods: tuple[str, ...] = METHODS
    tasks: int | None = None
    """The first N test tasks (None: all)."""
    budget: dict[str, int] | None = None
    """CEM budget for every job (None: the learner's defaults)."""
    seed: int = 0
    concurrent: int = 4
    """Jobs in flight at once."""
    timeout_s: float = 1800.0
    queries: int = ROPE_QUERIES
    """flo-queried: candidates labelled per round."""
    query_rounds: int = 2
    feedback_margin: float = 0.0
    """The classifier service's ``feedback_margin`` (recorded; a resumed run must use the same)."""
    feedback_whole_net: str = FEEDBACK_WHOLE_NET
    """The classifier service's ``feedback_whole_net`` (recorded; a resumed run must use the same)."""
    checkpoints: str = DEFAULT_CHECKPOINTS
    """The classifier service's checkpoint directory (recorded; a resumed run must use the same)."""

    @property
    def results_path(self) -> Path:
        return self.out / f"rope-seed{self.seed}.json"


def goal_positives(task: Task, seed: int) -> np.ndarray:
    """The ``K_SHOT`` positives (dataset indices, sorted) that show a task's goal at evaluation ``seed``: the
    same for every method, and for ``flo mine``'s jobs."""
    rng = np.random.default_rng([seed, zlib.crc32(task.task_id.encode())])
    return np.sort(rng.choice(task.positives, K_SHOT, replace=False))


def goal_images(ds: Dataset, task: Task, seed: int) -> np.ndarray:
    """uint8 [K_SHOT, 64, 64, 3]: the images of ``goal_positives``, as a goal is adapted from them."""
    return np.ascontiguousarray(ds.images[goal_positives(task, seed)])


def _start_image(session: zenoh.Session, keys: Keys, task: Task) -> np.ndarray:
    """The start scene's frame: row 0 of any evaluation from it."""
    reply = request(
        session,
        keys.endpoint("actors", "evaluate"),
        {"domain": "rope", "actions": np.zeros((1, 1, 4), np.float32), "init": task.init},
        timeout=EVALUATE_WAIT_S,
    )
    return np.asarray(reply["images"][0, 0])


def run_rope_eval(
    session: zenoh.Session, keys: Keys, spec: RopeEval, say: Callable[[str], None] = print
) -> dict[str, Any]:
    """Run (or finish) the evaluation on a mesh that has a classifier, rope actors and a learner."""
    ds = Dataset.open(spec.data)
    if ds.domain != "rope":
        raise ValueError(f"{spec.data} is a {ds.domain} dataset, not rope")
    tasks = ds.tasks("test")[: spec.tasks]
    settings = {
        "dataset": ds.version,
        "seed": spec.seed,
        "budget": spec.budget,
        "checkpoints": spec.checkpoints,
        "feedback_margin": spec.feedback_margin,
        "feedback_whole_net": spec.feedback_whole_net,
    }
    state = open_results(spec.results_path, settings, say)
    runs: dict[str, Any] = state["runs"]
    todo: list[tuple[Task, str]] = [
        (t, m) for t in tasks for m in spec.methods if f"{t.task_id}/{m}" not in runs
    ]
    images: dict[str, dict[str, np.ndarray]] = {}  # task -> "start" and each method's final frame
    episodes: dict[str, list[np.ndarray]] = {}  # method -> frames of its best sequences, for the MP4
    running: dict[str, tuple[Task, str, float]] = {}
    # flo-queried: job id -> (goal id, round, queries so far, [final/start, exploited] of each round so far)
    queried: dict[str, tuple[str, int, int, list[list[float]]]] = {}
    own_goals: dict[str, str] = {}  # job id -> the goal of a job not queried, forgotten when the job ends
    started = time.monotonic()
    try:
        while todo or running:
            while todo and len(running) < spec.concurrent:
                task, method = todo.pop(0)
                frames = images.setdefault(task.task_id, {})
                if "start" not in frames:
                    frames["start"] = _start_image(session, keys, task)
                job_id, fires, goal_id = _submit(session, keys, ds, task, method, spec, frames["start"])
                running[job_id] = (task, method, fires)
                if method == QUERIED and goal_id is not None:
                    queried[job_id] = (goal_id, 0, 0, [])
                elif goal_id is not None:
                    own_goals[job_id] = goal_id
            time.sleep(0.5)
            for job_id, (task, method, fires) in list(running.items()):
                status = request(session, keys.endpoint("learner", "status"), {"job_id": job_id})
                if status["state"] == "running":
                    continue
                del running[job_id]
                forget_goal(session, keys, own_goals.pop(job_id, None))
                if job_id in queried and status["state"] == "done":
                    goal_id, round_, asked, rounds = queried.pop(job_id)
                    rounds = [*rounds, _round_record(status["result"], spec.queries)]
                    if round_ < spec.query_rounds:  # label its best candidates, correct the goal, run again
                        try:
                            asked += _query(
                                session, keys, goal_id, status["result"]["candidates"], spec.queries
                            )
                        except ServiceError as exc:  # reported as this run's failure; the others go on
                            runs[f"{task.task_id}/{method}"] = {
                                "state": "failed",
                                "error": f"feedback: {exc}",
                            }
                            continue
                        again = _job(
                            task, {"method": "flo", "goal_id": goal_id}, spec, f"{task.task_id}/{method}"
                        )
                        again["keep"] = spec.queries
                        new_id = request(session, keys.endpoint("learner", "jobs"), again)["job_id"]
                        running[new_id] = (task, method, fires)
                        queried[new_id] = (goal_id, round_ + 1, asked, rounds)
                        continue
                    status["result"]["queries"] = asked
                    status["result"]["rounds"] = rounds
                    forget_goal(session, keys, goal_id)
                record: dict[str, Any] = {"state": status["state"], "start_fires": fires}
                if status["state"] == "done":
                    result = status["result"]
                    record |= {
                        k: result[k]
                        for k in ("start_distance", "final_distance", "final_over_start", "seconds")
                    }
                    record |= {k: result[k] for k in ("queries", "rounds") if k in result}
                    record["final_cut_by_view"] = cut_by_view(np.asarray(result["final_image"]))
                    images[task.task_id][method] = np.asarray(result["final_image"])
                    if len(episodes.setdefault(method, [])) < VIDEO_TASKS:
                        episodes[method].append(_replay(session, keys, task, result["actions"], spec.seed))
                else:
                    record["error"] = status.get("error")
                runs[f"{task.task_id}/{method}"] = record
                with atomic_path(spec.results_path) as tmp:
                    tmp.write_text(json.dumps(state, indent=1))
                done = sum(1 for t in tasks for m in spec.methods if f"{t.task_id}/{m}" in runs)
                say(
                    f"[{done}/{len(tasks) * len(spec.methods)}] {task.task_id} {method}: {record['state']}"
                    + (
                        f", final/start {record['final_over_start']:.2f}"
                        if "final_over_start" in record
                        else ""
                    )
                    + f"  ({time.monotonic() - started:.0f} s)"
                )
            if time.monotonic() - started > spec.timeout_s:
                raise TimeoutError(
                    f"evaluation still running after {spec.timeout_s:.0f} s: {sorted(running)}"
                )
    finally:
        for goal_id in [*own_goals.values(), *(q[0] for q in queried.values())]:
            forget_goal(session, keys, goal_id)
    table = summarise(runs, tasks, spec.methods)
    atomic_write_bytes(spec.out / f"rope-seed{spec.seed}.md", format_table(table).encode())
    if images:
        _figure(ds, tasks, spec, images, spec.out / f"rope-seed{spec.seed}.png")
    for method, clips in episodes.items():
        write_mp4(spec.out / f"rope-seed{spec.seed}-{method}.mp4", clips, fps=2)
    return table


def _replay(session: zenoh.Session, keys: Keys, task: Task, actions: Any, seed: int) -> np.ndarray:
    """The frames of one primitive sequence from the task's start: uint8 [T+1, 64, 64, 3]."""
    reply = request(
        session,
        keys.endpoint("actors", "evaluate"),
        {"domain": "rope", "actions": np.asarray(actions, np.float32)[None], "init": task.init, "seed": seed},
        timeout=EVALUATE_WAIT_S,
    )
    return np.asarray(reply["images"][0])


def _job(task: Task, reward: dict[str, Any], spec: RopeEval, name: str) -> dict[str, Any]:
    job: dict[str, Any] = {
        "domain": "rope",
        "task": {"init": task.init, "goal": task.goal},
        "reward": reward,
        "seed": spec.seed,
        "name": name,
    }
    if spec.budget:
        job["budget"] = spec.budget
    return job


def _best_labelled(candidates: dict[str, Any], n: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``n`` best-scored candidates (indices) and the true shape's label of each (1: the goal)."""
    best = np.argsort(-np.asarray(candidates["scores"]), kind="stable")[:n]
    return best, (np.asarray(candidates["distances"])[best] < NEGATIVE_MARGIN).astype(np.int64)


def _round_record(result: dict[str, Any], n: int) -> list[float]:
    """One CEM run of a queried goal: [its final/start, the share of its ``n`` best-scored candidates (what
    a query labels) that the true shape rejects]: the exploitation a round of mining should bring down."""
    _best, labels = _best_labelled(result["candidates"], n)
    return [float(result["final_over_start"]), float((labels == 0).mean()) if len(labels) else float("nan")]


def _query(session: zenoh.Session, keys: Keys, goal_id: str, candidates: dict[str, Any], n: int) -> int:
    """Label the ``n`` best-scored candidates by their true distance and send them as feedback."""
    best, labels = _best_labelled(candidates, n)
    images = np.ascontiguousarray(np.asarray(candidates["images"])[best])
    request(
        session,
        keys.endpoint("classifier", "feedback"),
        {"goal_id": goal_id, "images": images, "labels": labels},
        timeout=60,
    )
    return len(best)


def _submit(
    session: zenoh.Session,
    keys: Keys,
    ds: Dataset,
    task: Task,
    method: str,
    spec: RopeEval,
    start: np.ndarray,
) -> tuple[str, float, str | None]:
    """Start one job; returns its id, whether the task's start already fires the goal (NaN: no goal) and
    the goal's id."""
    job = _job(task, {}, spec, f"{task.task_id}/{method}")
    fires = float("nan")
    goal_id: str | None = None
    if method == "oracle":
        job["reward"] = {"method": "oracle"}
    else:
        goal = request(
            session,
            keys.endpoint("classifier", "adapt"),
            {
                "domain": "rope",
                "method": "flo" if method == QUERIED else method,
                "images": goal_images(ds, task, spec.seed),
                # every goal is this run's own, forgotten when its job ends (a queried goal collects labels:
                # never one corrected before)
                "name": f"{job['name']}/{RUN_TAG}",
            },
            timeout=60,
        )
        goal_id = goal["goal_id"]
        job["reward"] = {"method": "flo" if method == QUERIED else method, "goal_id": goal_id}
        if method == QUERIED:
            job["keep"] = spec.queries
        if goal.get("threshold") is not None:
            score = request(
                session,
                keys.endpoint("classifier", "score"),
                {"goal_id": goal["goal_id"], "images": start[None]},
            )
            value = score["probs"][0] if "probs" in score else score["distances"][0]
            fires = float(value >= goal["threshold"] if "probs" in score else value <= goal["threshold"])
    try:
        return request(session, keys.endpoint("learner", "jobs"), job)["job_id"], fires, goal_id
    except ServiceError as exc:
        raise RuntimeError(f"the learner refused the job for {job['name']}: {exc}") from exc


def summarise(runs: dict[str, Any], tasks: Sequence[Task], methods: Sequence[str]) -> dict[str, Any]:
    """Per method: median and quartiles of the final distance, the start's, ratios, start-fires share."""
    rows: dict[str, Any] = {}
    starts = [rope_distance(np.asarray(t.init["pearls"]), np.asarray(t.goal["pearls"])) for t in tasks]
    for method in methods:
        recs = [runs.get(f"{t.task_id}/{method}") for t in tasks]
        done = [r for r in recs if r and r["state"] == "done"]
        finals = np.array([r["final_distance"] for r in done])
        ratios = np.array([r["final_over_start"] for r in done])
        fires = [r["start_fires"] for r in done if not np.isnan(r["start_fires"])]
        cut = [r["final_cut_by_view"] for r in done if "final_cut_by_view" in r]
        rows[method] = {
            "tasks": len(tasks),
            "done": len(done),
            "failed": sum(1 for r in recs if r and r["state"] != "done"),
            "final_median": float(np.median(finals)) if len(finals) else None,
            "final_q25": float(np.percentile(finals, 25)) if len(finals) else None,
            "final_q75": float(np.percentile(finals, 75)) if len(finals) else None,
            "final_over_start_median": float(np.median(ratios)) if len(ratios) else None,
            "final_over_start_worst": float(np.max(ratios)) if len(ratios) else None,
            "start_fires": float(np.mean(fires)) if fires else None,
            "final_cut_by_view": float(np.mean(cut)) if cut else None,
            "paper": PAPER.get(method),
            **_by_round([r["rounds"] for r in done if "rounds" in r]),
        }
    return {"start_median": float(np.median(starts)), "methods": rows}


def _by_round(tasks: list[list[list[float]]]) -> dict[str, list[float]]:
    """flo-queried, per round over tasks: the median final/start, and the mean exploitation."""
    if not tasks:
        return {}
    n = max(len(t) for t in tasks)
    return {
        "final_over_start_by_round": [
            float(np.median([t[i][0] for t in tasks if i < len(t)])) for i in range(n)
        ],
        "exploited_by_round": [float(np.nanmean([t[i][1] for t in tasks if i < len(t)])) for i in range(n)],
    }


def format_table(table: dict[str, Any]) -> str:
    def cell(value: float | None, fmt: str = "{:.3f}") -> str:
        return "—" if value is None else fmt.format(value)

    lines = [
        f"Start distance, median over tasks: {table['start_median']:.3f} m",
        "",
        "| method | final distance, median (25th, 75th) [m] | final / start, median | worst | start fires "
        "| finals cut by the view | runs done | paper (its units) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for method, r in table["methods"].items():
        paper = r["paper"]
        lines.append(
            f"| {method} | {cell(r['final_median'])} ({cell(r['final_q25'])}, {cell(r['final_q75'])}) | "
            f"{cell(r['final_over_start_median'], '{:.2f}')} | {cell(r.get('final_over_start_worst'), '{:.2f}')} | "
            f"{cell(r['start_fires'], '{:.0%}')} | {cell(r.get('final_cut_by_view'), '{:.0%}')} | "
            f"{r['done']}/{r['tasks']} | {'' if paper is None else f'{paper[0]} ({paper[1]}, {paper[2]})'} |"
        )
    for method, r in table["methods"].items():
        if r.get("exploited_by_round"):
            ratios = ", ".join(f"{v:.2f}" for v in r["final_over_start_by_round"])
            wrong = ", ".join(f"{v:.0%}" for v in r["exploited_by_round"])
            lines += [
                "",
                f"{method} by round (the first CEM run, then one after each correction): final/start, median "
                f"{ratios}; of its best-scored candidates, the share the true shape rejects {wrong}",
            ]
    return "\n".join(lines) + "\n"


def _figure(
    ds: Dataset, tasks: Sequence[Task], spec: RopeEval, finals: dict[str, dict[str, np.ndarray]], path: Path
) -> None:
    """Rows: tasks; columns: the 5 goal images, the start, then each method's final frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [t for t in tasks if len(finals.get(t.task_id, {})) > 1]
    columns = ["start", *spec.methods]
    cols = K_SHOT + len(columns)
    fig, axes = plt.subplots(len(shown), cols, figsize=(1.2 * cols, 1.3 * len(shown)), squeeze=False)
    for row, task in zip(axes, shown, strict=True):
        for i, image in enumerate(goal_images(ds, task, spec.seed)):
            row[i].imshow(image)
            row[i].set_title("goal" if i == 0 else "", fontsize=7)
        for j, name in enumerate(columns):
            if name in finals[task.task_id]:
                row[K_SHOT + j].imshow(finals[task.task_id][name])
            row[K_SHOT + j].set_title(name, fontsize=7)
        for ax in row:
            ax.axis("off")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=80)
    plt.close(fig)
