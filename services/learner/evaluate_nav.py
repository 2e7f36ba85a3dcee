"""``flo eval nav``: the paper's navigation success rates (Sec. 5.3), every reward on the same test tasks.

For each test task, method and trial, the goal is adapted from 5 of the task's positives (``flo``, ``pixel``,
``ae``; the ``oracle`` takes the true success as a sparse reward, a row the paper did not have), and a DQN job
learns from scratch with its own seed (the trial's), every episode starting from the task's stored start
pose. A trial succeeds when the learned greedy policy, played once from that start, visits a state with the
target in the lower third of the view (the job's policy is the one of its last weight snapshots whose greedy
episode its own reward scored best; each trial also records whether the final weights' did); a failed trial whose greedy episode its own learned reward fired on
counts as *fooled* (the policy went where the goal fires and the target is not).

``flo-queried`` (not in the default set) is FLO with live active queries: every ``query_every`` env steps the
driver takes ``queries`` of the running job's candidate successes (``flo/learner/candidates``), labels them
with the simulator's judgement (standing in for a person) and sends them to ``flo/classifier/feedback``; the
job relabels its replay buffer under each new goal version and trains on. Each trial has its own goal, and
the labels it spent are recorded. Trials are kept in ``<out>/nav-seed<S>.json`` as they finish, so a rerun
skips what is done; the Markdown table, a PNG (goal images, start, each method's first successful or
last greedy frame) and an MP4 per method (the greedy episodes of trial 0) go beside it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.client import ServiceError, forget_goal, request
from common.dataset import Dataset, Task
from common.files import atomic_path, atomic_write_bytes
from common.keys import Keys
from common.messages import FEEDBACK_WHOLE_NET, score_hits
from common.runtime import UNAVAILABLE
from services.learner.dqn import DqnSettings
from services.learner.evaluate import K_SHOT, QUERIED, RUN_TAG, goal_images
from services.learner.results import DEFAULT_CHECKPOINTS, QUERY_DEFAULTS, open_results
from services.learner.video import write_mp4

METHODS = ("flo", "pixel", "ae", "oracle")
PAPER = {"pixel": 0.330, "ae": 0.440, "flo": 0.778}
"""The paper's Fig. 5: success rate over its 9 test tasks x 5 trials (judged by a person)."""
NOOP = 3


@dataclass(frozen=True)
class NavEval:
    data: Path
    out: Path
    methods: tuple[str, ...] = METHODS
    tasks: int | None = None
    """The first N test tasks (None: all)."""
    trials: int = 5
    budget: dict[str, Any] | None = None
    """DQN budget for every job (None: the learner's defaults, 50K env steps)."""
    seed: int = 0
    """Goal-image choice; trial t runs with seed ``seed + t``."""
    concurrent: int = 2
    """Jobs in flight at once (the learner shares the navigation actors among them)."""
    timeout_s: float = 6 * 3600.0
    checkpoints: str = DEFAULT_CHECKPOINTS
    """The classifier service's checkpoint directory (recorded; a resumed run must use the same)."""
    queries: int = QUERY_DEFAULTS[0]
    """``flo-queried``: candidates labelled per query."""
    query_every: int = QUERY_DEFAULTS[1]
    """``flo-queried``: env steps between queries (the last one at least this long before the budget ends)."""
    feedback_margin: float = 0.0
    """The classifier service's ``feedback_margin`` (recorded; a resumed run must use the same)."""
    feedback_whole_net: str = FEEDBACK_WHOLE_NET
    """The classifier service's ``feedback_whole_net`` (recorded; a resumed run must use the same)."""

    @property
    def results_path(self) -> Path:
        return self.out / f"nav-seed{self.seed}.json"


def _start_image(session: zenoh.Session, keys: Keys, task: Task) -> np.ndarray:
    reply = request(
        session,
        keys.endpoint("actors", "evaluate"),
        {"domain": "nav", "actions": np.full((1, 1), NOOP, np.int64), "init": task.init, "goal": task.goal},
        timeout=60,
    )
    return np.asarray(reply["images"][0, 0])


def _status(session: zenoh.Session, keys: Keys, job_id: str, tries: int = 5) -> dict[str, Any]:
    """A job's status; a busy learner that misses one status timeout does not end hours of evaluation."""
    for attempt in range(tries):
        try:
            return request(session, keys.endpoint("learner", "status"), {"job_id": job_id}, timeout=30)
        except ServiceError as exc:
            if exc.code != UNAVAILABLE or attempt == tries - 1:
                raise
            time.sleep(2.0)
    raise AssertionError("unreachable")


def _adapt(
    session: zenoh.Session,
    keys: Keys,
    ds: Dataset,
    task: Task,
    method: str,
    spec: NavEval,
    start: np.ndarray,
    trial: int,
) -> tuple[dict[str, Any], float]:
    """The job's reward and whether the task's start already fires the goal (NaN for the oracle)."""
    if method == "oracle":
        return {"method": "oracle"}, float("nan")
    reward_method = "flo" if method == QUERIED else method
    goal = request(
        session,
        keys.endpoint("classifier", "adapt"),
        {
            "domain": "nav",
            "method": reward_method,
            "images": goal_images(ds, task, spec.seed),
            # every goal is this run's own, forgotten when it ends; a queried goal collects labels, so it is
            # one trial's alone, never one corrected before
            "name": task.task_id + (f"/{trial}" if method == QUERIED else "") + f"/{RUN_TAG}",
        },
        timeout=60,
    )
    score = request(
        session, keys.endpoint("classifier", "score"), {"goal_id": goal["goal_id"], "images": start[None]}
    )
    return {"method": reward_method, "goal_id": goal["goal_id"]}, float(score_hits(score)[0])


@dataclass
class _Queried:
    """A ``flo-queried`` trial's goal and the labels spent on it so far."""

    goal_id: str
    next_at: int
    asked: int = 0
    false: int = 0  # of them, labelled not a success
    # the job's (rewarded, rewarded_false) counters at each query: what the reward fired on between two
    # queries is one round of mining, and its exploitation should fall round over round
    counters: list[tuple[int, int]] = field(default_factory=list)


def _rounds(counters: list[tuple[int, int]], final: tuple[int, int]) -> list[list[int]]:
    """[rewarded, of them wrong] per round: before the first query, between queries, after the last."""
    marks = [(0, 0), *counters, final]
    return [[b[0] - a[0], b[1] - a[1]] for a, b in pairwise(marks)]


def _query(session: zenoh.Session, keys: Keys, job_id: str, queried: _Queried, n: int) -> None:
    """Label up to ``n`` of the job's candidate successes with the simulator's judgement; send them back."""
    reply = request(session, keys.endpoint("learner", "candidates"), {"job_id": job_id, "n": n})
    truth = np.asarray(reply["true_success"], bool)
    if len(truth):
        request(
            session,
            keys.endpoint("classifier", "feedback"),
            {"goal_id": queried.goal_id, "images": reply["images"], "labels": truth.astype(np.int64)},
            timeout=60,
        )
    queried.asked += len(truth)
    queried.false += int((~truth).sum())


def _goal_key(task: Task, method: str, trial: int) -> tuple[str, ...]:
    """One goal per task and method; a ``flo-queried`` goal is one trial's (its feedback changes it)."""
    return (task.task_id, method) + ((str(trial),) if method == QUERIED else ())


def _fires(session: zenoh.Session, keys: Keys, goal_id: str, frames: Any) -> bool:
    """Whether the goal rewards any frame of an episode (uint8 [T, 64, 64, 3])."""
    images = np.ascontiguousarray(np.asarray(frames, np.uint8))
    reply = request(session, keys.endpoint("classifier", "score"), {"goal_id": goal_id, "images": images})
    return bool(np.any(score_hits(reply)))


def run_nav_eval(
    session: zenoh.Session, keys: Keys, spec: NavEval, say: Callable[[str], None] = print
) -> dict[str, Any]:
    """Run (or finish) the evaluation on a mesh with a classifier, navigation actors and a learner."""
    ds = Dataset.open(spec.data)
    if ds.domain != "nav":
        raise ValueError(f"{spec.data} is a {ds.domain} dataset, not nav")
    tasks = ds.tasks("test")[: spec.tasks]
    try:
        dqn = DqnSettings(**(spec.budget or {}))
    except TypeError as e:
        raise ValueError(f"not a DQN budget: {e}") from None
    settings = {
        "dataset": ds.version,
        "seed": spec.seed,
        "budget": spec.budget,
        "dqn": asdict(dqn),  # with the defaults a budget leaves unset, which change
        "checkpoints": spec.checkpoints,
        "queries": [spec.queries, spec.query_every],
        "feedback_margin": spec.feedback_margin,
        "feedback_whole_net": spec.feedback_whole_net,
    }
    state = open_results(spec.results_path, settings, say)
    runs: dict[str, Any] = state["runs"]
    todo = [
        (t, m, trial)
        for trial in range(spec.trials)
        for t in tasks
        for m in spec.methods
        if f"{t.task_id}/{m}/{trial}" not in runs
    ]
    total = len(runs) + len(todo)  # with the runs of other methods a resumed file already holds
    starts: dict[str, np.ndarray] = {}
    rewards: dict[tuple[str, ...], tuple[dict[str, Any], float]] = {}  # by _goal_key
    queried: dict[str, _Queried] = {}  # job id -> its flo-queried goal (one per trial: feedback changes it)
    steps = int((spec.budget or {}).get("steps", DqnSettings().steps))
    finals: dict[str, dict[str, np.ndarray]] = {}
    episodes: dict[str, list[np.ndarray]] = {}  # method -> greedy episodes of trial 0
    running: dict[str, tuple[Task, str, int]] = {}
    started = time.monotonic()
    try:
        while todo or running:
            while todo and len(running) < spec.concurrent:
                task, method, trial = todo.pop(0)
                if task.task_id not in starts:
                    starts[task.task_id] = _start_image(session, keys, task)
                goal_key = _goal_key(task, method, trial)
                if goal_key not in rewards:
                    try:
                        rewards[goal_key] = _adapt(
                            session, keys, ds, task, method, spec, starts[task.task_id], trial
                        )
                    except (
                        ServiceError
                    ) as exc:  # e.g. no autoencoder checkpoint for this domain: reported, not fatal
                        say(f"{task.task_id} {method}: cannot adapt the goal ({exc}); its trials fail")
                        runs[f"{task.task_id}/{method}/{trial}"] = {"state": "failed", "error": str(exc)}
                        continue
                job = {
                    "domain": "nav",
                    "algorithm": "dqn",
                    "reward": rewards[goal_key][0],
                    "task": {"init": task.init, "goal": task.goal},
                    "seed": spec.seed + trial,
                    "name": f"{task.task_id}/{method}/{trial}",
                }
                if spec.budget:
                    job["budget"] = spec.budget
                try:
                    job_id = request(session, keys.endpoint("learner", "jobs"), job)["job_id"]
                except ServiceError as exc:
                    raise RuntimeError(f"the learner refused the job for {job['name']}: {exc}") from exc
                running[job_id] = (task, method, trial)
                if method == QUERIED:
                    queried[job_id] = _Queried(rewards[goal_key][0]["goal_id"], spec.query_every)
            time.sleep(1.0)
            for job_id, (task, method, trial) in list(running.items()):
                status = _status(session, keys, job_id)
                goal_key = _goal_key(task, method, trial)
                if status["state"] == "running":
                    query = queried.get(job_id)
                    at = int(status["progress"]["env_steps"])
                    if query is not None and query.next_at <= min(at, steps - spec.query_every):
                        progress = status["progress"]
                        query.counters.append((int(progress["rewarded"]), int(progress["rewarded_false"])))
                        try:
                            _query(session, keys, job_id, query, spec.queries)
                        except ServiceError as exc:  # this trial goes on without that query; said, not hidden
                            say(f"{task.task_id} {method} trial {trial}: a query failed ({exc})")
                        query.next_at = (at // spec.query_every + 1) * spec.query_every
                    continue
                del running[job_id]
                progress = status["progress"]
                record: dict[str, Any] = {
                    "state": status["state"],
                    "start_fires": rewards[goal_key][1],
                    **{k: progress[k] for k in ("dropped_stale", "gaps", "steps_per_s")},
                }
                if method != "oracle":  # the oracle's reward is the truth: it cannot be exploited
                    record |= {k: progress[k] for k in ("rewarded", "rewarded_false") if k in progress}
                if (query := queried.pop(job_id, None)) is not None:
                    record |= {"queries": query.asked, "queried_false": query.false}
                    if "rewarded" in progress:
                        final = (int(progress["rewarded"]), int(progress["rewarded_false"]))
                        record["rounds"] = _rounds(query.counters, final)
                    record |= {k: progress[k] for k in ("goal_version", "relabels", "withdrawn")}
                if status["state"] == "done":
                    result = status["result"]
                    record |= {
                        k: result[k]
                        for k in (
                            "success",
                            "first_success_step",
                            "min_target_distance",
                            "training_success_rate",
                        )
                    }
                    record |= {"seconds": result["seconds"], "env_steps": result["env_steps"]}
                    record |= {
                        k: result[k]
                        for k in ("final_weights_success", "policy_env_steps", "snapshots")
                        if k in result
                    }
                    reward = rewards[goal_key][0]
                    if "goal_id" in reward:  # where the learned reward fired on the greedy episode
                        record["greedy_fires"] = _fires(session, keys, reward["goal_id"], result["frames"])
                    if trial == 0:
                        finals.setdefault(task.task_id, {})[method] = np.asarray(result["final_image"])
                        episodes.setdefault(method, []).append(np.asarray(result["frames"]))
                else:
                    record["error"] = status.get("error")
                if query is not None:  # its goal was this trial's alone
                    forget_goal(session, keys, query.goal_id)
                runs[f"{task.task_id}/{method}/{trial}"] = record
                with atomic_path(spec.results_path) as tmp:
                    tmp.write_text(json.dumps(state, indent=1))
                say(
                    f"[{len(runs)}/{total}] {task.task_id} {method} trial {trial}: {record['state']}"
                    + (f", success {record['success']}" if "success" in record else "")
                    + f"  ({time.monotonic() - started:.0f} s)"
                )
            if time.monotonic() - started > spec.timeout_s:
                raise TimeoutError(
                    f"evaluation still running after {spec.timeout_s:.0f} s: {sorted(running)}"
                )
    finally:
        for reward, _start_fires in rewards.values():  # every goal this run adapted is its own (RUN_TAG)
            forget_goal(session, keys, reward.get("goal_id"))
    # The table shows every method the file holds, also those a run into the same --out asked for earlier.
    held = {key.split("/")[1] for key in runs}
    shown = [*spec.methods, *(m for m in (*METHODS, QUERIED) if m in held and m not in spec.methods)]
    table = summarise(runs, tasks, shown, spec.trials)
    atomic_write_bytes(spec.out / f"nav-seed{spec.seed}.md", format_table(table).encode())
    if finals:
        _figure(ds, tasks, spec, starts, finals, spec.out / f"nav-seed{spec.seed}.png")
    for method, frames in episodes.items():
        write_mp4(spec.out / f"nav-seed{spec.seed}-{method}.mp4", frames)
    return table


def summarise(
    runs: dict[str, Any], tasks: Sequence[Task], methods: Sequence[str], trials: int
) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    for method in methods:
        recs = [runs.get(f"{t.task_id}/{method}/{k}") for t in tasks for k in range(trials)]
        done = [r for r in recs if r and r["state"] == "done"]
        fires = [r["start_fires"] for r in done if not np.isnan(r["start_fires"])]
        rows[method] = {
            "trials": len(recs),
            "done": len(done),
            "failed": sum(1 for r in recs if r and r["state"] != "done"),
            "success_rate": float(np.mean([r["success"] for r in done])) if done else None,
            "final_weights_success_rate": (
                float(np.mean([r["final_weights_success"] for r in judged]))
                if (judged := [r for r in done if "final_weights_success" in r])
                else None
            ),
            "tasks_solved": sum(
                any((r := runs.get(f"{t.task_id}/{method}/{k}")) and r.get("success") for k in range(trials))
                for t in tasks
            ),
            "start_fires": float(np.mean(fires)) if fires else None,
            "fooled": (
                float(np.mean([r["greedy_fires"] and not r["success"] for r in judged]))
                if (judged := [r for r in done if "greedy_fires" in r])
                else None
            ),
            "exploited": (
                sum(r["rewarded_false"] for r in counted) / rewarded
                if (counted := [r for r in done if "rewarded" in r])
                and (rewarded := sum(r["rewarded"] for r in counted))
                else None
            ),
            "labels": (
                float(np.mean([r["queries"] for r in asked]))
                if (asked := [r for r in done if "queries" in r])
                else None
            ),
            "exploited_by_round": _exploited_by_round([r["rounds"] for r in done if "rounds" in r]),
            "steps_per_s": float(np.median([r["steps_per_s"] for r in done])) if done else None,
            "dropped_stale": sum(r["dropped_stale"] for r in done),
            "gaps": sum(r["gaps"] for r in done),
            "paper": PAPER.get(method),
        }
    return {"tasks": len(tasks), "methods": rows}


def _exploited_by_round(trials: list[list[list[int]]]) -> list[float | None] | None:
    """Pooled over trials: of what the reward fired on in round i, the share that was wrong."""
    if not trials:
        return None
    shares: list[float | None] = []
    for i in range(max(len(t) for t in trials)):
        rewarded = sum(t[i][0] for t in trials if i < len(t))
        wrong = sum(t[i][1] for t in trials if i < len(t))
        shares.append(wrong / rewarded if rewarded else None)
    return shares


def format_table(table: dict[str, Any]) -> str:
    def pct(value: float | None) -> str:
        return "—" if value is None else f"{value:.1%}"

    lines = [
        f"{table['tasks']} test tasks; success: the greedy policy visits the target in the lower third of the view "
        "(the policy: of the job's last weight snapshots, the one whose greedy episode its own reward scored best)",
        "",
        "final weights: the same for the greedy policy of the job's last weights",
        "",
        "fooled: the greedy episode failed, yet its own reward fired on it (it went where the goal fires and the "
        "target is not)",
        "",
        "exploited: of the training transitions the reward fired on, the share whose state the ground truth "
        "calls no success",
        "",
        "labels: candidate successes labelled per trial (flo-queried: the simulator answers for a person)",
        "",
        "| method | success rate | final weights | tasks solved (any trial) | start fires | fooled | exploited | labels | trials done | env steps/s, median | dropped (lag) | gaps | paper |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for method, r in table["methods"].items():
        rate = "—" if r["steps_per_s"] is None else f"{r['steps_per_s']:.0f}"
        labels = "—" if r.get("labels") is None else f"{r['labels']:.0f}"
        lines.append(
            f"| {method} | {pct(r['success_rate'])} | {pct(r.get('final_weights_success_rate'))} | "
            f"{r['tasks_solved']}/{table['tasks']} | "
            f"{pct(r['start_fires'])} | {pct(r.get('fooled'))} | {pct(r.get('exploited'))} | "
            f"{labels} | {r['done']}/{r['trials']} | {rate} | "
            f"{r['dropped_stale']} | {r['gaps']} | "
            f"{pct(r['paper'])} |"
        )
    for method, r in table["methods"].items():
        if r.get("exploited_by_round"):
            rounds = ", ".join(pct(v) for v in r["exploited_by_round"])
            lines += ["", f"{method}, exploited by round (before the first query, then after each): {rounds}"]
    return "\n".join(lines) + "\n"


def _figure(
    ds: Dataset,
    tasks: Sequence[Task],
    spec: NavEval,
    starts: dict[str, np.ndarray],
    finals: dict[str, dict[str, np.ndarray]],
    path: Path,
) -> None:
    """Rows: tasks; columns: the 5 goal images, the start, then each method's greedy frame (trial 0)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [t for t in tasks if t.task_id in finals and t.task_id in starts]
    if not shown:
        return
    cols = K_SHOT + 1 + len(spec.methods)
    fig, axes = plt.subplots(len(shown), cols, figsize=(1.2 * cols, 1.3 * len(shown)), squeeze=False)
    for row, task in zip(axes, shown, strict=True):
        for i, image in enumerate(goal_images(ds, task, spec.seed)):
            row[i].imshow(image)
            row[i].set_title("goal" if i == 0 else "", fontsize=7)
        row[K_SHOT].imshow(starts[task.task_id])
        row[K_SHOT].set_title("start", fontsize=7)
        for j, method in enumerate(spec.methods):
            if method in finals[task.task_id]:
                row[K_SHOT + 1 + j].imshow(finals[task.task_id][method])
            row[K_SHOT + 1 + j].set_title(method, fontsize=7)
        for ax in row:
            ax.axis("off")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=80)
    plt.close(fig)
