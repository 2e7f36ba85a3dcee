"""``flo eval rope``, ``flo eval nav`` and ``flo demo``: the experiments on a mesh of service processes.

Each starts (unless ``--connect`` names a running router) an embedded router, the classifier, two actors of
the domain and the learner, each its own process, then drives them over the bus like any client.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import zenoh

from common.bus import bus_config_from, free_tcp_endpoint, open_session
from common.client import AliveWatcher
from common.keys import Keys
from common.messages import FEEDBACK_WHOLE_NET, MAX_CANDIDATES
from flo.launcher import Mesh, ServiceSpec
from services.learner.results import DEFAULT_CHECKPOINTS, DEFAULT_VIDEO_MODEL, QUERY_DEFAULTS, ROPE_QUERIES

DEMO_COUNTS = {
    "train_tasks": 1,
    "val_tasks": 1,
    "test_tasks": 3,
    "positives": 10,
    "path_negatives": 2,
    "pool_negatives": 5,
    "val_pool_negatives": 5,
    "test_pool_negatives": 5,
}
DEMO_SEED = 2026  # test tasks made with a seed that no shipped classifier was trained or validated on
DEMO_BUDGET = {"iterations": 4, "population": 64, "elites": 8, "horizon": 3}
ARRANGE_QUICK_BUDGET = {"iterations": 2, "population": 100, "elites": 8, "horizon": 2, "steps": 6}
NAV_QUICK_STEPS = 20_000  # env steps per DQN trial in `flo eval nav --quick` (the paper's: 50K)


@contextlib.contextmanager
def domain_mesh(
    args: argparse.Namespace, domain: str = "rope", classifier: Any = None, planner: Any = None
) -> Iterator[tuple[zenoh.Session, Keys]]:
    """A session on a mesh with a classifier (``classifier``: its config, default the service's), two
    actors of ``domain`` and a learner (a planner for arrange; ``planner``: its config): the one at
    ``--connect``, or one started here as processes."""
    from services.actors.service import ActorConfig

    bus = bus_config_from(args)
    if bus.connect and (classifier is not None or planner is not None):
        raise SystemExit("flo: this command starts its own services; it cannot use --connect")
    if bus.connect:
        with open_session(bus) as session:
            yield session, bus.keys
        return
    endpoint = free_tcp_endpoint()
    stream = domain == "nav"  # DQN learns from streamed episodes; CEM and MPC only ask for evaluations
    driver = "planner" if domain == "arrange" else "learner"
    specs = [
        ServiceSpec("classifier", classifier),
        ServiceSpec("actors", ActorConfig(domain=domain, stream=stream)),
        ServiceSpec("actors", ActorConfig(domain=domain, stream=stream)),
        ServiceSpec(driver, planner),
    ]
    print(
        f"starting a mesh on {endpoint}: classifier, 2 {domain} actors, {driver} (one process each)",
        flush=True,
    )
    with Mesh(specs, listen=(endpoint,), procs=True) as mesh, open_session(mesh.client_bus) as session:
        watcher = AliveWatcher(session, mesh.client_bus.keys)
        started = time.monotonic()
        if not watcher.wait_for(["classifier", "actors", "actors", driver], timeout=120):
            raise RuntimeError(f"services did not come alive: alive {sorted(watcher.alive)}")
        watcher.close()
        print(f"all alive in {time.monotonic() - started:.1f} s", flush=True)
        yield session, mesh.client_bus.keys


def _eval_classifier(args: argparse.Namespace) -> Any:
    """The classifier config of `flo eval --checkpoints DIR` (None for the default: the service's own, which
    also lets the evaluation run on a mesh at --connect)."""
    from services.classifier.service import ClassifierConfig, whole_net_domains

    try:
        whole_net_domains(args.feedback_whole_net)
    except ValueError as exc:
        raise SystemExit(f"flo: --feedback-whole-net: {exc}") from None
    default = args.checkpoints == DEFAULT_CHECKPOINTS
    if default and args.feedback_margin == 0.0 and args.feedback_whole_net == FEEDBACK_WHOLE_NET:
        return None
    if not default and not Path(args.checkpoints).is_dir():
        raise SystemExit(f"flo: --checkpoints {args.checkpoints}: no such directory")
    return ClassifierConfig(
        checkpoint_dir=args.checkpoints,
        feedback_margin=args.feedback_margin,
        feedback_whole_net=args.feedback_whole_net,
    )


def _listed(
    text: str, allowed: Sequence[str], what: str, shown: Sequence[str] | None = None
) -> tuple[str, ...]:
    """A comma-separated option's names, each one of ``allowed`` (the error lists ``shown``, default all)."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in allowed]
    if unknown or not names:
        raise SystemExit(f"flo: unknown {what} {unknown}; choose from {', '.join(shown or allowed)}")
    return names


def _methods(text: str) -> tuple[str, ...]:
    from services.learner.evaluate import METHODS, QUERIED

    return _listed(text, (*METHODS, QUERIED), "methods", shown=METHODS)


def cmd_eval(args: argparse.Namespace) -> int:
    from services.learner.evaluate import RopeEval, format_table, run_rope_eval

    if args.domain == "nav":
        return _eval_nav(args)
    if args.domain == "arrange":
        return _eval_arrange(args)
    spec = RopeEval(
        data=Path(args.data or "data/rope"),
        out=Path(args.out),
        methods=_methods(args.methods),
        tasks=5 if args.quick and args.tasks is None else args.tasks,
        budget=DEMO_BUDGET if args.quick else None,
        seed=args.seed,
        checkpoints=args.checkpoints,
        query_rounds=args.query_rounds,
        queries=ROPE_QUERIES if args.queries is None else args.queries,
        feedback_margin=args.feedback_margin,
        feedback_whole_net=args.feedback_whole_net,
    )
    if not 1 <= spec.queries <= MAX_CANDIDATES:
        raise SystemExit(f"flo: --queries is 1 to {MAX_CANDIDATES}")
    with domain_mesh(args, "rope", classifier=_eval_classifier(args)) as (session, keys):
        table = run_rope_eval(session, keys, spec)
    print(format_table(table))
    print(f"results: {spec.results_path} (and .md, .png, .mp4 beside it)")
    return 0


def _eval_nav(args: argparse.Namespace) -> int:
    from services.learner.evaluate_nav import NavEval, format_table, run_nav_eval

    steps = args.steps or (NAV_QUICK_STEPS if args.quick else None)
    spec = NavEval(
        data=Path(args.data or "data/nav"),
        out=Path(args.out),
        methods=_methods(args.methods),
        tasks=args.tasks,
        trials=args.trials or (1 if args.quick else 5),
        budget=({"steps": steps} if steps else {}) | (args.budget or {}) or None,
        seed=args.seed,
        checkpoints=args.checkpoints,
        queries=QUERY_DEFAULTS[0] if args.queries is None else args.queries,
        query_every=args.query_every,
        feedback_margin=args.feedback_margin,
        feedback_whole_net=args.feedback_whole_net,
    )
    if not (1 <= spec.queries <= MAX_CANDIDATES and spec.query_every >= 1):
        raise SystemExit(f"flo: --queries is 1 to {MAX_CANDIDATES} and --query-every at least 1 env step")
    with domain_mesh(args, "nav", classifier=_eval_classifier(args)) as (session, keys):
        table = run_nav_eval(session, keys, spec)
    print(format_table(table))
    print(f"results: {spec.results_path} (and .md, .png, .mp4 beside it)")
    return 0


def _eval_arrange(args: argparse.Namespace) -> int:
    from services.planner.evaluate import (
        METHODS,
        QUERIED,
        SETTINGS,
        ArrangeEval,
        format_table,
        run_arrange_eval,
    )
    from services.planner.mpc import MAX_CONFIRM

    methods = _listed(args.methods, (*METHODS, QUERIED), "methods", shown=METHODS)
    if args.methods == "flo,pixel,ae,oracle" and args.model != "sim":
        methods = ("flo", "pixel", "ae")  # the default list: the oracle needs the simulator
    settings = _listed(args.settings, SETTINGS, "settings")
    spec = ArrangeEval(
        data=Path(args.data or "data/arrange-big"),
        out=Path(args.out),
        methods=methods,
        settings=settings,
        flo_threshold=args.flo_threshold,
        calibration_fires=args.calibration_fires,
        model=args.model,
        tasks=4 if args.quick and args.tasks is None else args.tasks,
        budget={**(ARRANGE_QUICK_BUDGET if args.quick else {}), **(args.budget or {})} or None,
        seed=args.seed,
        checkpoints=args.checkpoints,
        confirm=args.confirm,
        video_model=args.video_model,
    )
    if not 0.0 < spec.calibration_fires < 1.0:
        raise SystemExit(
            "flo: --calibration-fires is a share of the held-out success images, between 0 and 1"
        )
    if not 1 <= spec.confirm <= MAX_CONFIRM:
        raise SystemExit(f"flo: --confirm is 1 to {MAX_CONFIRM} firings an episode")
    planner = None
    if args.video_model != DEFAULT_VIDEO_MODEL:
        from services.planner.service import PlannerConfig
        from services.planner.video_model import CHECKPOINT_FILE

        if not (Path(args.video_model) / "arrange" / CHECKPOINT_FILE).is_file():
            raise SystemExit(f"flo: --video-model {args.video_model}: no arrange/{CHECKPOINT_FILE} there")
        planner = PlannerConfig(model_dir=args.video_model)
    with domain_mesh(args, "arrange", classifier=_eval_classifier(args), planner=planner) as (session, keys):
        table = run_arrange_eval(session, keys, spec)
    print(format_table(table))
    print(f"results: {spec.results_path} (and .md, .png, .mp4 beside it)")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Five images of success in, behaviour out: rope CEM with FLO, pixel and oracle rewards."""
    from services.actors.datagen.runner import generate
    from services.learner.evaluate import RopeEval, format_table, run_rope_eval

    started = time.monotonic()
    methods = _methods(args.methods)
    with tempfile.TemporaryDirectory(prefix="flo-demo-") as scratch:
        print(f"demo: generating {DEMO_COUNTS['test_tasks']} rope test tasks (seed {DEMO_SEED})", flush=True)
        data = generate("rope", Path(scratch) / "rope", counts=DEMO_COUNTS, seed=DEMO_SEED, progress=False)
        out = Path(args.out)
        spec = RopeEval(
            data=data, out=out, methods=methods, tasks=args.tasks, budget=DEMO_BUDGET, seed=DEMO_SEED
        )
        if spec.results_path.exists():
            spec.results_path.unlink()  # the demo's tasks are new every time: nothing to resume
        with domain_mesh(args, "rope") as (session, keys):
            table = run_rope_eval(session, keys, spec)
    print(format_table(table))
    print(
        f"demo: figure {out / f'rope-seed{DEMO_SEED}.png'}; {time.monotonic() - started:.0f} s in all",
        flush=True,
    )
    failed = [m for m, r in table["methods"].items() if r["done"] < r["tasks"]]
    if failed:
        print(f"demo: jobs failed for {failed}", file=sys.stderr)
        return 1
    return 0
