"""``flo eval arrange``: visual MPC on the arrangement test tasks, every goal method, three settings (paper
Sec. 5.1), through the services on the bus.

Each test task of the dataset (held-out objects) is run in three settings:

- ``single``: the task's start scene with its two objects only;
- ``distractors``: the same with distractors: the scene's own, or two held-out objects placed at random;
- ``sequence``: two tasks in sequence on the same two objects, the task's relation first and then the
  relation of the other test task of its pair (a compound goal, paper Sec. 4.3). Success: the first relation
  held at some step, and the second holds at the end.

``flo-queried`` (not in the default set) is FLO whose firings a person confirms or rejects, the simulator's
ground truth standing in for the person: each job waits on up to ``confirm`` firings (``MpcSettings.confirm``),
the driver sends the frame's true label to ``flo/classifier/feedback``, and the episode acts on the firing
only if the corrected goal still fires; otherwise it plans on against the corrected goal. Its table rows give
the labels spent and, confirmation by confirmation, the share of firings the relation rejected (what the
planner found that fools the goal; it should fall as the goal is corrected).

Each method adapts its goal from 5 of the task's success images (5 per subgoal). ``pixel`` and ``ae`` goals
get a threshold so that their cascade can fire: the median distance, to the goal, of 10 other success
images of the task (held out from the 5), which calibrates them as FLO's threshold is calibrated on
validation tasks. ``--flo-threshold calibrated`` gives FLO goals the same rule (``calibrated_threshold``);
``--calibration-fires`` sets the share of the 10 that fire (0.3 by default: 74 of 100 single-setting
episodes over five seeds, against 67 at the median; docs/design-notes.md, "A stricter calibrated
threshold"). ``oracle`` plans with the true distance (``--model sim`` only).

Success is the ground truth's (``relation_holds`` on the executed states); a failure is the classifier's
fault when it fired where the relation did not hold or did not fire where it held, else the planner's (with
``--model learned``: the planner's or the video model's). Results, a Markdown table, a figure and an MP4 per
setting go under ``runs/eval/``; a rerun resumes.
"""

from __future__ import annotations

import json
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.client import ServiceError, forget_goal, request
from common.dataset import Dataset, Task
from common.files import atomic_path, atomic_write_bytes
from common.keys import Keys
from services.learner.evaluate import QUERIED
from services.learner.results import CONFIRM_DEFAULT, DEFAULT_CHECKPOINTS, DEFAULT_VIDEO_MODEL, open_results

SETTINGS = ("single", "distractors", "sequence")
METHODS = ("flo", "pixel", "ae", "oracle")
K_SHOT = 5
CALIBRATION_IMAGES = 10
VIDEO_EPISODES = 4  # per setting
EVALUATE_WAIT_S = 300.0


@dataclass(frozen=True)
class ArrangeEval:
    data: Path
    out: Path
    methods: tuple[str, ...] = ("flo", "pixel", "ae")
    settings: tuple[str, ...] = SETTINGS
    model: str = "learned"
    tasks: int | None = None
    budget: dict[str, int] | None = None
    """MPC budget of every job (None: the planner's defaults)."""
    seed: int = 0
    flo_threshold: str = "checkpoint"
    """``checkpoint``: FLO goals fire at the threshold chosen on validation tasks (the paper's way);
    ``calibrated``: at the p that ``calibration_fires`` of the task's 10 held-out success images reach, the
    rule pixel and AE get."""
    calibration_fires: float = 0.3
    """The share of the task's held-out success images a calibrated threshold fires on (0.5: at their
    median p, or distance; more fires on more of the relation and on more that is not). 0.3, where it was
    0.5: it plans better in every setting measured (docs/design-notes.md, "A stricter calibrated
    threshold")."""
    confirm: int = CONFIRM_DEFAULT
    """``flo-queried``: firings per episode the simulator confirms or rejects (the job's ``confirm``)."""
    concurrent: int = 2
    timeout_s: float = 3 * 3600.0
    checkpoints: str = DEFAULT_CHECKPOINTS
    """The classifier service's checkpoint directory (recorded; a resumed run must use the same)."""
    video_model: str = DEFAULT_VIDEO_MODEL
    """The planner's ``model_dir`` (recorded, as ``checkpoints`` is)."""

    @property
    def results_path(self) -> Path:
        return self.out / f"arrange-{self.model}-seed{self.seed}.json"


def _rng(seed: int, *names: str) -> np.random.Generator:
    return np.random.default_rng([seed, *(zlib.crc32(n.encode()) for n in names)])


def _goal_images(ds: Dataset, task: Task, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """5 success images of the task and up to 10 others of it (for calibrating distance thresholds)."""
    picks = _rng(seed, task.task_id).permutation(task.positives)
    shots, rest = np.sort(picks[:K_SHOT]), np.sort(picks[K_SHOT : K_SHOT + CALIBRATION_IMAGES])
    return np.ascontiguousarray(ds.images[shots]), np.ascontiguousarray(ds.images[rest])


def calibrated_threshold(probs: np.ndarray, fires: float) -> float:
    """The p that ``fires`` of a goal's held-out success images reach (``--calibration-fires``)."""
    return float(np.quantile(probs, 1.0 - fires))


def single_setting_goal(
    ds: Dataset, clf: Any, task: Task, fires: float = 0.5
) -> tuple[Any, float, dict[str, Any], np.ndarray]:
    """A test task of the single setting as the in-process scripts take it (``scripts/arrange_*.py``): its
    FLO goal (``clf``, a FloClassifier, adapted to the task's 5 goal images of seed 0), the threshold
    ``--flo-threshold calibrated --calibration-fires FIRES`` gives it (0.5 by default, the median p of 10
    other success images, at which the scripts' figures were measured), the start scene with its two
    objects, and the goal images."""
    if task.init is None or task.goal is None:
        raise ValueError(f"{task.task_id}: not an arrangement task with a start and a goal")
    shots, others = _goal_images(ds, task, 0)
    adapted = clf.adapt(shots)
    threshold = calibrated_threshold(clf.score(adapted, others), fires)
    init = {"objects": [dict(o) for o in task.init["objects"][:2]], "pusher": task.init["pusher"]}
    return adapted, threshold, init, shots


def _partner(tasks: Sequence[Task], task: Task) -> Task:
    """The other test task of the same object pair (its second relation)."""
    same = [t for t in tasks if t.meta.get("unit") == task.meta.get("unit") and t.task_id != task.task_id]
    if not same:
        raise ValueError(f"{task.task_id}: no other test task on its pair for the sequence setting")
    return same[0]


def scene(ds: Dataset, tasks: Sequence[Task], task: Task, setting: str, seed: int) -> dict[str, Any]:
    """The episode's ``{init, goals, subgoal_tasks}`` for one task and setting."""
    from services.actors.envs.arrange import TEST_OBJECTS, object_shape, sample_free_xy

    assert task.init is not None and task.goal is not None
    objects = [dict(o) for o in task.init["objects"]]
    init = {"objects": objects[:2], "pusher": list(task.init["pusher"])}
    if setting == "single":
        return {"init": init, "goals": [task.goal], "subgoal_tasks": [task]}
    if setting == "sequence":
        other = _partner(tasks, task)
        return {"init": init, "goals": [task.goal, other.goal], "subgoal_tasks": [task, other]}
    distractors = objects[2:]
    if not distractors:
        rng = _rng(seed, task.task_id, "distractors")
        placed = [(np.array(o["pos"]), object_shape(o["id"]).radius) for o in objects[:2]]
        pool = [o for o in TEST_OBJECTS if o not in (task.goal["a"], task.goal["b"])]
        for i in rng.choice(len(pool), size=2, replace=False):
            radius = object_shape(pool[int(i)]).radius
            xy = sample_free_xy(rng, radius, placed)
            if xy is not None:
                placed.append((xy, radius))
                distractors.append(
                    {"id": pool[int(i)], "pos": xy.tolist(), "yaw": float(rng.uniform(0, np.pi))}
                )
    init["objects"] = objects[:2] + distractors
    return {"init": init, "goals": [task.goal], "subgoal_tasks": [task]}


def _adapt(
    session: zenoh.Session,
    keys: Keys,
    ds: Dataset,
    subgoal_tasks: Sequence[Task],
    method: str,
    spec: ArrangeEval,
    name: str,
) -> str | None:
    """The goal's id (None for the oracle). Distance goals get their calibrated threshold."""
    if method == "oracle":
        return None
    method = _adapted_as(method)
    shots, held_out = zip(*(_goal_images(ds, t, spec.seed) for t in subgoal_tasks), strict=True)
    adapt = keys.endpoint("classifier", "adapt")
    threshold = None
    if method in ("pixel", "ae") or (method == "flo" and spec.flo_threshold == "calibrated"):
        bounds = []
        for examples, others in zip(shots, held_out, strict=True):
            single = request(
                session, adapt, {"domain": "arrange", "method": method, "images": examples}, timeout=60
            )
            scored = request(
                session,
                keys.endpoint("classifier", "score"),
                {"goal_id": single["goal_id"], "images": others},
            )
            if method == "flo":  # fires at p >= threshold
                bounds.append(calibrated_threshold(scored["probs"], spec.calibration_fires))
            else:  # fires at distance <= threshold
                bounds.append(float(np.quantile(scored["distances"], spec.calibration_fires)))
            forget_goal(session, keys, single["goal_id"])
        threshold = float(np.mean(bounds))
    images: Any = list(shots) if len(shots) > 1 else shots[0]
    message: dict[str, Any] = {"domain": "arrange", "method": method, "images": images, "name": name}
    if threshold is not None:
        message["threshold"] = threshold
    return str(request(session, adapt, message, timeout=60)["goal_id"])


def _adapted_as(method: str) -> str:
    """The classifier's method for an evaluation method: a ``flo-queried`` goal is a FLO goal like any
    other, one episode's own because its feedback changes it."""
    return "flo" if method == QUERIED else method


def _parts(runs: dict[str, Any]) -> list[list[str]]:
    """``task/setting/method`` keys, split."""
    return [key.split("/") for key in runs]


def run_arrange_eval(
    session: zenoh.Session, keys: Keys, spec: ArrangeEval, say: Callable[[str], None] = print
) -> dict[str, Any]:
    """Run (or finish) the evaluation on a mesh with a classifier, arrangement actors and a planner."""
    ds = Dataset.open(spec.data)
    if ds.domain != "arrange":
        raise ValueError(f"{spec.data} is a {ds.domain} dataset, not arrange")
    if "oracle" in spec.methods and spec.model != "sim":
        raise ValueError("the oracle plans with the simulator's states: use --model sim")
    all_tests = ds.tasks("test")
    tasks = all_tests[: spec.tasks]
    settings = {
        "dataset": ds.version,
        "seed": spec.seed,
        "model": spec.model,
        "flo_threshold": spec.flo_threshold,
        "calibration_fires": spec.calibration_fires,
        "checkpoints": spec.checkpoints,
        "video_model": spec.video_model,
        "budget": spec.budget or {},
    }
    state = open_results(spec.results_path, settings, say)
    runs: dict[str, Any] = state["runs"]
    todo = [
        (t, s, m)
        for s in spec.settings
        for t in tasks
        for m in spec.methods
        if f"{t.task_id}/{s}/{m}" not in runs
    ]
    shown: dict[str, list[dict[str, Any]]] = {}  # setting -> episodes kept for the figure and the MP4
    faults: dict[str, list[dict[str, Any]]] = {}  # setting -> the false firings of this run's episodes
    running: dict[str, tuple[Task, str, str, str | None, dict[str, Any]]] = {}
    # flo-queried job -> its labels by (step, subgoal) of the firing: the label and what the correction did
    answered: dict[str, dict[tuple[int, int], dict[str, Any]]] = {}
    started = time.monotonic()
    total = len(tasks) * len(spec.settings) * len(spec.methods)
    ids = {t.task_id for t in tasks}
    while todo or running:
        while todo and len(running) < spec.concurrent:
            task, setting, method = todo.pop(0)
            name = f"{task.task_id}/{setting}/{method}"
            try:
                episode = scene(ds, all_tests, task, setting, spec.seed)
            except ValueError as exc:  # a pair with one test task has no sequence
                runs[name] = {"state": "skipped", "error": str(exc)}
                _save(spec, state)
                say(f"{name}: skipped: {exc}")
                continue
            try:
                goal_id = _adapt(session, keys, ds, episode["subgoal_tasks"], method, spec, name)
            except ServiceError as exc:  # e.g. no AE checkpoint for arrange: the method fails, the rest go on
                runs[name] = {"state": "failed", "error": f"adapt: {exc}"}
                _save(spec, state)
                say(f"{name}: failed to adapt its goal: {exc}")
                continue
            job: dict[str, Any] = {
                "domain": "arrange",
                "algorithm": "mpc",
                "model": spec.model,
                "task": {"init": episode["init"], "goal": episode["goals"]},
                "reward": {"method": method}
                if goal_id is None
                else {"method": _adapted_as(method), "goal_id": goal_id},
                "seed": spec.seed,
                "name": name,
            }
            if spec.budget or method == QUERIED:
                job["budget"] = (spec.budget or {}) | ({"confirm": spec.confirm} if method == QUERIED else {})
            try:
                job_id = request(session, keys.endpoint("planner", "jobs"), job)["job_id"]
            except ServiceError as exc:
                forget_goal(session, keys, goal_id)
                runs[name] = {"state": "failed", "error": f"the planner refused the job: {exc}"}
                _save(spec, state)
                say(f"{name}: the planner refused the job: {exc}")
                continue
            running[job_id] = (task, setting, method, goal_id, episode)
        time.sleep(0.5)
        for job_id, (task, setting, method, goal_id, episode) in list(running.items()):
            try:
                status = request(session, keys.endpoint("planner", "status"), {"job_id": job_id}, timeout=30)
            except ServiceError as exc:
                if exc.code != "not_found":
                    continue  # a planner restarting: ask again (the evaluation's own timeout bounds it)
                status = {"state": "failed", "error": f"the planner lost the job: {exc}"}
            if status["state"] == "running":
                awaiting = status["progress"].get("awaiting")
                if method == QUERIED and awaiting is not None and goal_id is not None:
                    _answer(session, keys, goal_id, status["progress"], answered.setdefault(job_id, {}), say)
                continue
            del running[job_id]
            labels = answered.pop(job_id, {})
            forget_goal(session, keys, goal_id)
            name = f"{task.task_id}/{setting}/{method}"
            record: dict[str, Any] = {"state": status["state"]}
            if status["state"] == "done":
                result = status["result"]
                record |= {
                    k: result[k]
                    for k in ("success", "fault", "false_positive", "missed", "steps", "final_distances")
                }
                record |= {k: result[k] for k in ("lookalike", "midpoint", "final_state", "false_firings")}
                # the pushes executed, so that an episode can be replayed on the simulator (MuJoCo is
                # deterministic): scripts/arrange_false_firing_ablation.py
                record["actions"] = np.asarray(result["actions"], np.float64).round(6).tolist()
                confirmations = result.get("confirmations", [])
                # the start's firing as the goal first scored it (a verdict may have taken it back)
                start_fires = bool(result["fired"][0]) or any(c["step"] == 0 for c in confirmations)
                record |= {"start_fires": start_fires, "plan_seconds": result["plan_seconds"]}
                if method == QUERIED:
                    record |= {"confirm": spec.confirm, "confirmations": confirmations}
                    record["feedback"] = [labels[k] for k in sorted(labels)]
                record["seconds"] = result["seconds"]
                if result["false_firings"] and "frames" in result:
                    fired_at = result["false_firings"][0]
                    subgoal = episode["subgoal_tasks"][result["active"][fired_at]]
                    faults.setdefault(setting, []).append(
                        {
                            "name": name,
                            "goal": _goal_images(ds, subgoal, spec.seed)[0][0],
                            "frame": np.asarray(result["frames"][fired_at]),
                        }
                    )
                kept = shown.setdefault(setting, [])
                if "frames" in result and len(kept) < VIDEO_EPISODES * len(spec.methods):
                    kept.append(
                        {
                            "name": name,
                            "method": method,
                            "frames": np.asarray(result["frames"]),
                            "goals": [_goal_images(ds, t, spec.seed)[0] for t in episode["subgoal_tasks"]],
                            "success": result["success"],
                        }
                    )
            else:
                record["error"] = status.get("error")
            runs[name] = record
            _save(spec, state)
            # of this run's tasks, settings and methods (the file may hold other methods' runs too)
            done = sum(1 for t, s, m in _parts(runs) if s in spec.settings and m in spec.methods and t in ids)
            outcome = (
                ("success" if record["success"] else f"failed ({record['fault']} fault)")
                if record["state"] == "done"
                else f"{record['state']}: {record.get('error')}"
            )
            say(f"[{done}/{total}] {name}: {outcome}  ({time.monotonic() - started:.0f} s)")
        if time.monotonic() - started > spec.timeout_s:
            raise TimeoutError(f"evaluation still running after {spec.timeout_s:.0f} s: {sorted(running)}")
    table = summarise(runs, tasks, spec)
    stem = spec.out / f"arrange-{spec.model}-seed{spec.seed}"
    atomic_write_bytes(stem.with_suffix(".md"), format_table(table).encode())
    if faults:
        fault_figure(faults, stem.parent / f"{stem.name}-false-firings.png")
    if shown:
        _figure(shown, stem.with_suffix(".png"))
        from services.learner.video import write_mp4

        for setting, episodes in shown.items():
            write_mp4(stem.parent / f"{stem.name}-{setting}.mp4", [e["frames"] for e in episodes], fps=2)
    return table


def _answer(
    session: zenoh.Session,
    keys: Keys,
    goal_id: str,
    progress: dict[str, Any],
    answered: dict[tuple[int, int], dict[str, Any]],
    say: Callable[[str], None],
) -> None:
    """Label the firing a job waits on with the ground truth of that observation (the person's answer);
    ``answered`` gains the label and whether the correction put the frame (and the goal's examples) on
    their side of the threshold (``settled``)."""
    awaiting = progress["awaiting"]
    key = (int(awaiting["step"]), int(awaiting["subgoal"]))
    if key in answered:
        return
    holds = bool(progress["holds"][key[1]])
    answered[key] = {"step": key[0], "subgoal": key[1], "label": int(holds)}
    message = {
        "goal_id": goal_id,
        "images": np.ascontiguousarray(np.asarray(awaiting["image"], np.uint8)[None]),
        "labels": np.array([int(holds)], np.int64),
        "subgoal": key[1],
    }
    try:
        reply = request(session, keys.endpoint("classifier", "feedback"), message, timeout=60)
    except ServiceError as exc:  # the job acts on the firing when its wait runs out: said, not hidden
        answered[key]["error"] = str(exc)
        say(f"feedback on {goal_id} failed: {exc}")
        return
    answered[key] |= {
        "settled": bool(reply["settled"]),
        "p_before": float(reply["probs_before"][-1]),
        "p_after": float(reply["probs_after"][-1]),
    }


def _save(spec: ArrangeEval, state: dict[str, Any]) -> None:
    with atomic_path(spec.results_path) as tmp:
        tmp.write_text(json.dumps(state, indent=1))


def summarise(runs: dict[str, Any], tasks: Sequence[Task], spec: ArrangeEval) -> dict[str, Any]:
    table: dict[str, Any] = {"model": spec.model, "settings": {}}
    # every method the results file holds (an earlier run may have had others), in the usual order
    held = {key.split("/")[2] for key in runs}
    methods = [m for m in (*METHODS, QUERIED) if m in held or m in spec.methods]
    for setting in spec.settings:
        rows = {}
        for method in methods:
            records = [runs.get(f"{t.task_id}/{setting}/{method}") for t in tasks]
            done = [r for r in records if r is not None and r["state"] == "done"]
            successes = sum(bool(r["success"]) for r in done)
            rows[method] = {
                "tasks": len(tasks),
                "done": len(done),
                "success": successes / len(done) if done else None,
                "classifier_faults": sum(r["fault"] == "classifier" for r in done),
                "planner_faults": sum(r["fault"] == "planner" for r in done),
                "start_fires": sum(r["start_fires"] for r in done),
                # results written before look-alikes and midpoints were judged have no such fields
                "lookalikes": sum(r["lookalike"] for r in done)
                if all("lookalike" in r for r in done)
                else None,
                "midpoints": sum(r["midpoint"] for r in done) if all("midpoint" in r for r in done) else None,
                "labels": float(np.mean([len(r["confirmations"]) for r in done]))
                if done and method == QUERIED
                else None,
                "false_by_confirmation": _false_by_confirmation(done) if method == QUERIED else None,
                "plan_seconds": float(np.median([r["plan_seconds"] for r in done if r["plan_seconds"]]))
                if any(r["plan_seconds"] for r in done)
                else None,
            }
        table["settings"][setting] = rows
    return table


def _false_by_confirmation(done: Sequence[dict[str, Any]]) -> list[list[int]]:
    """[firings asked about, of them where the relation did not hold] for the 1st, 2nd, ... confirmation of
    each episode: the planner's exploitation of the goal, round by round of its corrections."""
    rounds: list[list[int]] = []
    for r in done:
        for i, c in enumerate(r["confirmations"]):
            if i == len(rounds):
                rounds.append([0, 0])
            rounds[i][0] += 1
            rounds[i][1] += int(not c["holds"])
    return rounds


def format_table(table: dict[str, Any]) -> str:
    lines = [
        f"Object arrangement, visual MPC (model: {table['model']}); success by the ground-truth relation",
        "",
        "| setting | method | success | done | classifier faults | of them on a look-alike / midpoint | planner faults "
        "| start fires | s / replan | labels / episode |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    exploited = []
    for setting, rows in table["settings"].items():
        for method, r in rows.items():
            success = "-" if r["success"] is None else f"{100 * r['success']:.0f} %"
            seconds = "-" if r["plan_seconds"] is None else f"{r['plan_seconds']:.2f}"
            labels = "-" if r.get("labels") is None else f"{r['labels']:.1f}"
            lookalikes = "-" if r.get("lookalikes") is None else str(r["lookalikes"])
            if r.get("midpoints") is not None:
                lookalikes += f" / {r['midpoints']}"
            lines.append(
                f"| {setting} | {method} | {success} | {r['done']}/{r['tasks']} | {r['classifier_faults']} | "
                f"{lookalikes} | {r['planner_faults']} | {r['start_fires']} | {seconds} | {labels} |"
            )
            if r.get("false_by_confirmation"):
                shares = ", ".join(f"{bad}/{asked}" for asked, bad in r["false_by_confirmation"])
                exploited.append(f"- {setting}, {method}: {shares}")
    if exploited:
        lines += ["", "Firings a person was asked about, by confirmation (1st, 2nd, ...): wrong / asked", ""]
        lines += exploited
    return "\n".join(lines) + "\n"


FALSE_FIRINGS_PER_ROW = 4


def fault_figure(faults: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """Every false firing of the run, a setting after another: a goal image of the subgoal, then the frame
    of the episode's first false firing (the result's ``false_firings``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = FALSE_FIRINGS_PER_ROW
    rows = [items[i : i + n] for items in faults.values() for i in range(0, len(items), n)]
    fig, axes = plt.subplots(len(rows), 2 * n, figsize=(2 * n * 1.1, len(rows) * 1.3), squeeze=False)
    for row, chunk in zip(axes, rows, strict=True):
        for ax in row:
            ax.axis("off")
        for k, fault in enumerate(chunk):
            row[2 * k].imshow(fault["goal"])
            row[2 * k].set_title(fault["name"].rsplit("/", 1)[0], fontsize=4, loc="left")
            row[2 * k + 1].imshow(fault["frame"])
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100, bbox_inches="tight")
    plt.close(fig)


def _figure(shown: dict[str, list[dict[str, Any]]], path: Path, frames_shown: int = 6) -> None:
    """Per kept episode: its goal images (2 per subgoal) beside frames of the executed trajectory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = [e for setting in shown.values() for e in setting]
    cols = 4 + frames_shown
    fig, axes = plt.subplots(len(episodes), cols, figsize=(cols * 1.1, len(episodes) * 1.2), squeeze=False)
    for row, e in zip(axes, episodes, strict=True):
        goals = [g[i] for g in e["goals"] for i in range(2)][:4]
        picks = np.linspace(0, len(e["frames"]) - 1, min(frames_shown, len(e["frames"]))).astype(int)
        images = goals + [None] * (4 - len(goals)) + [e["frames"][i] for i in picks]
        for ax in row:
            ax.axis("off")
        for ax, image in zip(row, images, strict=False):
            if image is not None:
                ax.imshow(image)
        row[0].set_title(e["name"] + (" ok" if e["success"] else " x"), fontsize=5, loc="left")
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100, bbox_inches="tight")
    plt.close(fig)
