"""``flo mine rope``: the goal classifier's false positives, mined from the learner's own outcomes.

The paper's open problem (§6): an optimiser finds states the few-shot classifier takes for the goal and the
goal is not. Here the simulator's ground truth answers the active queries that a person answers in VICE-RAQ:

1. **Mine.** On a mesh whose classifier holds the current checkpoint, CEM jobs with a FLO goal run on
   ``tasks`` *training* tasks not mined before, or with ``same_tasks`` on the same ones every round
   (``keep``: each iteration's best candidates come back). A candidate the goal accepts (P >= its threshold)
   while its true shape lies ``NEGATIVE_MARGIN`` or more from the goal is a false positive. The
   **exploitation rate** is the share of jobs whose executed outcome (the best-scored candidate) is one;
   beside it, the shares of outcomes the goal accepts and of outcomes that are true successes.
2. **Add.** Up to ``per_task`` false positives a task (highest scored first, near-copies skipped), each as
   the frame CEM reached and ``renderings`` more of its shape drawn like a positive (anywhere, any
   colour), become that task's own negatives in a new dataset version (``common.dataset.extend_negatives``).
   Val and test tasks are never touched.
3. **Retrain.** Meta-training continues from the current checkpoint on the new version for ``iterations``
   (own negatives at the recipe's rate), at the lowered rate ``meta_lr``. Its threshold is chosen on
   validation episodes whose negatives hold the validation tasks' own at that rate too
   (``threshold_own_negatives``): chosen against all failures, nearly all easy, it landed anywhere between
   0.42 and 0.54 and decided whether a round's exploitation fell.
4. **Measure.** Few-shot AUC and start-fires share on the held-out test tasks (``eval_classifier``), and,
   unless ``eval_tasks`` is 0, ``flo eval rope --methods flo`` on the first ``eval_tasks`` test tasks.

After the last round a final mining pass (no additions) measures the last checkpoint's exploitation, so
every checkpoint's rate is measured on tasks it was not retrained on. The mining tasks are new each round,
so their rates differ by task as well as by checkpoint; with ``probe_tasks`` every checkpoint also runs CEM
on the same training tasks, kept out of every round's mining, which compares the checkpoints alone. With
``same_tasks`` the goals mined are the same every round (VICE-RAQ's loop on a fixed set of goals): each
round's pass is then the "after" of the round before on exactly the goals it was corrected on, while the
probe tasks say whether that carries over to goals never corrected. Each round lives in
``<out>/round-<r>/``; every step's output is kept, so rerunning the same command resumes where it stopped.
``<out>/rounds.json`` and ``rounds.md`` hold the table.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.client import forget_goal, request
from common.dataset import Dataset, Task, extend_negatives
from common.domains.rope import NEGATIVE_MARGIN, rope_distance, state_pearls
from common.files import atomic_write_bytes
from common.keys import Keys
from services.learner.evaluate import goal_images

NEAR_COPY = 0.005  # metres: a mined shape this close to one already taken adds nothing


@dataclass(frozen=True)
class MineSpec:
    data: Path
    """The dataset mining starts from (round 1's); each round writes its own version."""
    checkpoint: Path
    """The FLO checkpoint round 1 mines with."""
    out: Path
    rounds: int = 2
    tasks: int = 24
    """Training tasks mined per round (new ones each round unless ``same_tasks``)."""
    same_tasks: bool = False
    """Mine the same training tasks every round, their negatives accumulating."""
    keep: int = 10
    """Candidates kept per CEM iteration."""
    per_task: int = 8
    """False positives added per task, at most."""
    renderings: int = 2
    """Extra renderings of each mined shape (beside the frame CEM reached)."""
    iterations: int = 1500
    """Meta-training iterations per round."""
    meta_lr: float = 3e-4
    threshold_own_negatives: float | None = None
    """Share of each retrained checkpoint's threshold episodes' negatives that are the validation tasks' own
    (None: the recipe's ``own_negatives_fraction``, the share its training queries hold; 0: all failures, as
    before 2026-12-25)."""
    eval_tasks: int = 30
    probe_tasks: int = 0
    """Training tasks, the same for every checkpoint and never mined, whose exploitation is measured too."""
    budget: dict[str, int] | None = None
    """CEM budget of the mining jobs (None: the learner's defaults, those of ``flo eval rope``)."""
    seed: int = 0
    concurrent: int = 4
    threads: int = 1

    def round_dir(self, r: int) -> Path:
        return self.out / f"round-{r}"


def _shuffled_train(ds: Dataset, spec: MineSpec) -> list[Task]:
    tasks = ds.tasks("train")
    return [tasks[int(i)] for i in np.random.default_rng([spec.seed, 7]).permutation(len(tasks))]


def _pick_tasks(ds: Dataset, spec: MineSpec, r: int) -> list[Task]:
    """Round ``r``'s training tasks: a fixed shuffle of them, cut into consecutive rounds (with
    ``same_tasks``, its first ``tasks`` every round)."""
    tasks = _shuffled_train(ds, spec)
    start = 0 if spec.same_tasks else (r - 1) * spec.tasks
    if start + spec.tasks + spec.probe_tasks > len(tasks):
        raise ValueError(
            f"{len(tasks)} training tasks are too few for round {r} of {spec.tasks} "
            f"beside {spec.probe_tasks} probe tasks"
        )
    return tasks[start : start + spec.tasks]


def _probe_tasks(ds: Dataset, spec: MineSpec) -> list[Task]:
    """The probe tasks: the end of the same shuffle, which no round's mining reaches (``_pick_tasks``)."""
    tasks = _shuffled_train(ds, spec)
    return tasks[len(tasks) - spec.probe_tasks :]


def mine(
    session: zenoh.Session, keys: Keys, ds: Dataset, tasks: list[Task], spec: MineSpec, say: Any = print
) -> dict[str, Any]:
    """CEM jobs with FLO goals on ``tasks``; per job, its outcome and its false-positive candidates."""
    jobs: dict[str, Any] = {}
    todo = list(tasks)
    running: dict[str, tuple[Task, str, float]] = {}
    started = time.monotonic()
    while todo or running:
        while todo and len(running) < spec.concurrent:
            task = todo.pop(0)
            goal = request(
                session,
                keys.endpoint("classifier", "adapt"),
                {"domain": "rope", "method": "flo", "images": goal_images(ds, task, spec.seed)},
                timeout=60,
            )
            job: dict[str, Any] = {
                "domain": "rope",
                "task": {"init": task.init, "goal": task.goal},
                "reward": {"method": "flo", "goal_id": goal["goal_id"]},
                "seed": spec.seed,
                "keep": spec.keep,
                "name": f"mine/{task.task_id}",
            }
            if spec.budget:
                job["budget"] = spec.budget
            job_id = request(session, keys.endpoint("learner", "jobs"), job)["job_id"]
            running[job_id] = (task, goal["goal_id"], float(goal["threshold"]))
        time.sleep(0.5)
        for job_id, (task, goal_id, threshold) in list(running.items()):
            status = request(session, keys.endpoint("learner", "status"), {"job_id": job_id}, timeout=60)
            if status["state"] == "running":
                continue
            del running[job_id]
            forget_goal(session, keys, goal_id)
            if status["state"] != "done":
                jobs[task.task_id] = {"state": status["state"], "error": status.get("error")}
                say(f"  {task.task_id}: {status['state']} ({status.get('error')})")
                continue
            result = status["result"]
            c = result["candidates"]
            scores, distances = np.asarray(c["scores"]), np.asarray(c["distances"])
            false = (scores >= threshold) & (distances >= NEGATIVE_MARGIN)
            jobs[task.task_id] = {
                "state": "done",
                "threshold": threshold,
                "best_score": float(result["best_score"]),
                "start_distance": float(result["start_distance"]),
                "final_distance": float(result["final_distance"]),
                "exploited": bool(
                    result["best_score"] >= threshold and result["final_distance"] >= NEGATIVE_MARGIN
                ),
                "candidates": len(scores),
                "accepted": int(np.sum(scores >= threshold)),
                "false_positives": int(np.sum(false)),
                "_false": {
                    "images": np.asarray(c["images"])[false],
                    "states": np.asarray(c["states"])[false],
                    "scores": scores[false],
                },
            }
            r = jobs[task.task_id]
            say(
                f"  [{len(jobs)}/{len(tasks)}] {task.task_id}: final/start "
                f"{r['final_distance'] / r['start_distance']:.2f}, outcome "
                f"{'fooled the goal' if r['exploited'] else 'not a false positive'}; candidates accepted "
                f"{r['accepted']}/{r['candidates']}, false {r['false_positives']}  "
                f"({time.monotonic() - started:.0f} s)"
            )
    return jobs


def _summary(jobs: dict[str, Any]) -> dict[str, Any]:
    """A pass's figures. Exploitation alone can fall because the goal accepts less, not because CEM reaches
    it more often, so the share of outcomes the goal accepts and the share that are true successes (the
    oracle's verdict, within ``NEGATIVE_MARGIN``) are kept beside it, with the goal's verdict on each kind:
    the share of true successes it accepts and of the other outcomes it rejects."""
    done = [j for j in jobs.values() if j["state"] == "done"]
    ratios = [j["final_distance"] / j["start_distance"] for j in done]
    candidates = sum(j["candidates"] for j in done)

    def share(pred: Callable[[dict[str, Any]], bool], among: list[dict[str, Any]] = done) -> float | None:
        return float(np.mean([pred(j) for j in among])) if among else None

    def accepted(j: dict[str, Any]) -> bool:
        return bool(j["best_score"] >= j["threshold"])

    successes = [j for j in done if j["final_distance"] < NEGATIVE_MARGIN]
    failures = [j for j in done if j["final_distance"] >= NEGATIVE_MARGIN]

    return {
        "jobs": len(jobs),
        "done": len(done),
        "exploitation_rate": share(lambda j: j["exploited"]),
        "outcome_accepted": share(accepted),
        "outcome_success": len(successes) / len(done) if done else None,
        # a higher threshold lowers exploitation and, past some point, rejects the goal itself
        "success_accepted": share(accepted, successes),
        "failure_rejected": share(lambda j: not accepted(j), failures),
        "candidate_false_positive_rate": sum(j["false_positives"] for j in done) / max(1, candidates),
        "final_over_start_median": float(np.median(ratios)) if ratios else None,
    }


def _additions(
    ds: Dataset, jobs: dict[str, Any], spec: MineSpec, r: int
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per task: its false positives (highest scored first, near-copies skipped), each as the frame CEM
    reached plus ``renderings`` of its shape drawn like a positive."""
    from common.domains.rope import random_translation
    from services.actors.datagen.rope import _env, render_pearls

    env = _env()
    rng = np.random.default_rng([spec.seed, r, 11])
    goals = {t.task_id: np.asarray(t.goal["pearls"]) for t in ds.tasks("train")}
    added: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for task_id, job in sorted(jobs.items()):
        false = job.get("_false")
        if not false or len(false["scores"]) == 0:
            continue
        chosen: list[np.ndarray] = []
        images, states = [], []
        for i in np.argsort(-false["scores"], kind="stable"):
            shape = state_pearls(false["states"][i])
            if any(rope_distance(shape, other) < NEAR_COPY for other in chosen):
                continue
            chosen.append(shape)
            images.append(false["images"][i])
            states.append(np.asarray(false["states"][i], np.float32))
            for _ in range(spec.renderings):
                image, state = render_pearls(env, random_translation(shape, rng), rng)
                if rope_distance(state_pearls(state), goals[task_id]) >= NEGATIVE_MARGIN:
                    images.append(image)
                    states.append(state)
            if len(chosen) == spec.per_task:
                break
        added[task_id] = (np.stack(images).astype(np.uint8), np.stack(states).astype(np.float32))
    return added


def _public(jobs: dict[str, Any]) -> dict[str, Any]:
    """Jobs as written to disk: without the arrays (``_false``) the additions are made from."""
    return {k: {f: v for f, v in j.items() if not f.startswith("_")} for k, j in jobs.items()}


def _write_json(path: Path, value: Any) -> None:
    atomic_write_bytes(path, json.dumps(value, indent=1).encode())


def _classifier_mesh(args: argparse.Namespace, checkpoint: Path) -> Any:
    from flo.jobs import domain_mesh
    from services.classifier.service import ClassifierConfig

    # the classifier service looks for <checkpoint_dir>/rope/flo.safetensors
    config = ClassifierConfig(checkpoint_dir=str(checkpoint.parent.parent), pretrained=False)
    return domain_mesh(args, "rope", classifier=config)


def _checkpoint_dir(path: Path) -> Path:
    """A checkpoint where the classifier service can find it: ``<dir>/rope/flo.safetensors``."""
    if path.name == "flo.safetensors" and path.parent.name == "rope":
        return path
    raise SystemExit(f"flo mine: {path} is not a <dir>/rope/flo.safetensors checkpoint")


def run_mining(args: argparse.Namespace, spec: MineSpec, say: Any = print) -> dict[str, Any]:
    from services.classifier.evaluate import eval_classifier
    from services.classifier.train import MetaTrainConfig, meta_train
    from services.learner.evaluate import RopeEval, run_rope_eval

    spec.out.mkdir(parents=True, exist_ok=True)
    rounds_path = spec.out / "rounds.json"
    table: dict[str, Any] = json.loads(rounds_path.read_text()) if rounds_path.exists() else {"rounds": {}}
    table["spec"] = {k: str(v) if isinstance(v, Path) else v for k, v in vars(spec).items()}
    data, checkpoint = spec.data, _checkpoint_dir(spec.checkpoint)
    for r in range(1, spec.rounds + 2):
        final = r == spec.rounds + 1  # the last pass only measures the last checkpoint
        rdir = spec.round_dir(r)
        rdir.mkdir(parents=True, exist_ok=True)
        row: dict[str, Any] = table["rounds"].setdefault(str(r), {})
        row["mined_with"] = str(checkpoint)
        ds = Dataset.open(data)
        mined_path = rdir / "mined.json"
        if mined_path.exists():
            mined = json.loads(mined_path.read_text())
            mined["summary"] = _summary(mined["jobs"])  # with the figures added since it was written
        else:
            say(f"round {r}: mining {spec.tasks} training tasks with {checkpoint}")
            with _classifier_mesh(args, checkpoint) as (session, keys):
                jobs = mine(session, keys, ds, _pick_tasks(ds, spec, r), spec, say)
            added = {} if final else _additions(ds, jobs, spec, r)
            if added:
                extend_negatives(
                    ds,
                    rdir / "data",
                    added,
                    tag=f"m{r}",
                    record={"round": r, "mined_with": str(checkpoint), "margin_m": NEGATIVE_MARGIN},
                )
            mined = {
                "summary": _summary(jobs),
                "added_images": int(sum(len(a[0]) for a in added.values())),
                "added_tasks": len(added),
                "jobs": _public(jobs),
            }
            _write_json(mined_path, mined)
        row |= {"mining": mined["summary"], "added_images": mined["added_images"]}
        say(
            f"round {r}: exploitation {mined['summary']['exploitation_rate']:.0%} of "
            f"{mined['summary']['done']} jobs; {mined['added_images']} negatives added"
        )
        _write_json(rounds_path, table)
        probe_path = rdir / "probe.json"
        if spec.probe_tasks and "probe" not in row:
            if probe_path.exists():
                probe = json.loads(probe_path.read_text())
            else:
                say(f"round {r}: {spec.probe_tasks} probe tasks with {checkpoint}")
                with _classifier_mesh(args, checkpoint) as (session, keys):
                    probe = mine(session, keys, ds, _probe_tasks(ds, spec), spec, say)
                _write_json(probe_path, _public(probe))
            row["probe"] = _summary(probe)
            _write_json(rounds_path, table)
            say(f"round {r}: exploitation on the probe tasks {row['probe']['exploitation_rate']:.0%}")
        if final:
            break
        if mined["added_images"]:
            data = rdir / "data"
        ckpt_dir = rdir / "classifier" / "rope"
        if not (ckpt_dir / "flo.safetensors").exists():
            say(f"round {r}: meta-training {spec.iterations} iterations from {checkpoint}")
            from services.classifier.flo import load_classifier

            # The checkpoint's own recipe, continued from its parameters at a lower rate.
            recipe = MetaTrainConfig.from_json(load_classifier(checkpoint).meta["train"])
            config = replace(
                recipe,
                iterations=spec.iterations,
                init_from=str(checkpoint),
                meta_lr=spec.meta_lr,
                lr_drops=(),
                until_auc=None,
                seed=recipe.seed + r,
                threshold_own_negatives=(
                    recipe.own_negatives_fraction
                    if spec.threshold_own_negatives is None
                    else spec.threshold_own_negatives
                ),
                val_every=min(500, spec.iterations),
                checkpoint_every=min(500, spec.iterations),
                num_threads=spec.threads,
            )
            result = meta_train(data, ckpt_dir, config, progress=True)
            if not result.completed:
                raise RuntimeError(f"meta-training of round {r} stopped at {result.iteration}")
        checkpoint = ckpt_dir / "flo.safetensors"
        if "test_auc" not in row:
            rows = {x.method: x for x in eval_classifier("rope", checkpoint, data, include_oracle=False)}
            row |= {"test_auc": rows["flo"].auc, "test_start_fires": rows["flo"].start_fires}
            _write_json(rounds_path, table)
        say(
            f"round {r}: held-out AUC {row['test_auc']:.3f}, test starts firing {row['test_start_fires']:.0%}"
        )
        if spec.eval_tasks and "eval" not in row:
            eval_spec = RopeEval(
                data=spec.data,
                out=rdir / "eval",
                methods=("flo",),
                tasks=spec.eval_tasks,
                seed=spec.seed,
                checkpoints=str(checkpoint.parent.parent),
            )
            with _classifier_mesh(args, checkpoint) as (session, keys):
                result_table = run_rope_eval(session, keys, eval_spec, say=say)
            row["eval"] = result_table["methods"]["flo"] | {"start_median": result_table["start_median"]}
            _write_json(rounds_path, table)
    atomic_write_bytes(spec.out / "rounds.md", format_rounds(table).encode())
    return table


def format_rounds(table: dict[str, Any]) -> str:
    lines = [
        "| round | mined with | exploitation (mining jobs) | outcome accepted, true success, successes accepted "
        "(mining jobs) "
        "| exploitation (probe tasks) | candidates accepted & false | negatives added | held-out AUC after "
        "| test starts firing after | FLO final/start after (eval rope) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def pct(v: Any) -> str:
        return "—" if v is None else f"{v:.0%}"

    for r, row in sorted(table["rounds"].items(), key=lambda kv: int(kv[0])):
        m = row.get("mining", {})
        probe = row.get("probe")
        ev = row.get("eval") or {}
        head = (
            f"| {r} | {row.get('mined_with', '')} | {pct(m.get('exploitation_rate'))} of {m.get('done', 0)} | "
            f"{pct(m.get('outcome_accepted'))}, {pct(m.get('outcome_success'))}, "
            f"{pct(m.get('success_accepted'))} | "
            + ("—" if probe is None else f"{pct(probe['exploitation_rate'])} of {probe['done']}")
            + f" | {pct(m.get('candidate_false_positive_rate'))} | {row.get('added_images', '—')} | "
        )
        lines.append(
            head + f"{row['test_auc']:.3f} | {pct(row.get('test_start_fires'))} | "
            if "test_auc" in row
            else head + "— | — | "
        )
        lines[-1] += "—" if not ev else f"{ev['final_over_start_median']:.2f} ({ev['done']}/{ev['tasks']}) |"
        if not ev:
            lines[-1] += " |"
    return "\n".join(lines) + "\n"


def cmd_mine(args: argparse.Namespace) -> int:
    from services.classifier.service import checkpoint_path

    base = Path(args.checkpoint) if args.checkpoint else checkpoint_path("runs/classifier", "rope", "flo")
    if base is None:
        raise SystemExit(
            "flo mine: no rope FLO checkpoint; train one (flo meta-train rope) or give --checkpoint"
        )
    if args.threshold_own_negatives is not None and not 0.0 <= args.threshold_own_negatives <= 1.0:
        raise SystemExit(
            f"flo mine: --threshold-own-negatives must be in [0, 1], got {args.threshold_own_negatives}"
        )
    spec = MineSpec(
        data=Path(args.data),
        checkpoint=base,
        out=Path(args.out),
        rounds=args.rounds,
        tasks=args.tasks,
        keep=args.keep,
        per_task=args.per_task,
        renderings=args.renderings,
        iterations=args.iterations,
        meta_lr=args.meta_lr,
        threshold_own_negatives=args.threshold_own_negatives,
        eval_tasks=args.eval_tasks,
        probe_tasks=args.probe_tasks,
        same_tasks=args.same_tasks,
        seed=args.seed,
        threads=args.threads,
    )
    if args.cem:
        try:
            budget = {k: int(v) for k, v in (part.split("=") for part in args.cem.split(","))}
        except ValueError as exc:
            raise SystemExit(
                f"flo mine: --cem takes name=value pairs, e.g. iterations=3,population=64 ({exc})"
            ) from exc
        spec = replace(spec, budget=budget)
    if args.quick:
        spec = replace(spec, budget={"iterations": 3, "population": 32, "elites": 4, "horizon": 2})
    table = run_mining(args, spec)
    print(format_rounds(table))
    print(f"rounds: {spec.out / 'rounds.json'} (and rounds.md; each round's files in round-<r>/)")
    return 0
