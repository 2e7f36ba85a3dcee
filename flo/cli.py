"""The ``flo`` command: ``up``, ``demo`` and ``status`` live here; each service package may add its own
subcommands in ``services/<name>/cli.py`` with ``register(subparsers)``.

This package is the composition layer: it knows every service, ``common/`` knows none."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import logging
import os
import sys
import threading
from typing import Any

import zenoh

from common import __version__
from common.bus import (
    DEFAULT_ROUTER,
    DEFAULT_SECURE_ROUTER,
    add_bus_args,
    bus_config_from,
    free_tcp_endpoint,
    open_session,
)
from common.client import AliveWatcher, request_all
from common.entry import configure_logging, install_signal_handlers
from common.keys import SERVICES, Keys
from common.messages import FEEDBACK_WHOLE_NET
from flo import jobs
from flo.launcher import Mesh, specs_for
from services.learner.results import (
    CONFIRM_DEFAULT,
    DEFAULT_CHECKPOINTS,
    DEFAULT_VIDEO_MODEL,
    QUERY_DEFAULTS,
    ROPE_QUERIES,
)

log = logging.getLogger("flo")


def _print_event(service: str, instance: str, up: bool) -> None:
    print(f"{'alive' if up else 'gone '}  {service}/{instance}", flush=True)


def _print_infos(session: zenoh.Session, keys: Keys) -> int:
    infos = [r for r in request_all(session, keys.info_all()) if r.get("ok")]
    for info in sorted(infos, key=lambda r: (r["name"], r["instance"])):
        print(
            f"info   {info['name']}/{info['instance']}: version {info['version']}, up {info['uptime_s']:.1f} s, "
            f"pid {info['pid']}, restarts {info.get('restarts', 0)}"
            + (f" (last: {info['last_exit']})" if info.get("last_exit") else "")
            + f", config {info['config']}",
            flush=True,
        )
    return len(infos)


def cmd_up(args: argparse.Namespace) -> int:
    services = _parse_services(args.services)
    stop = threading.Event()
    install_signal_handlers(stop)
    bus = bus_config_from(args)
    connect = tuple(bus.connect)  # an existing router (flag or FLO_ZENOH_CONNECT): no embedded one
    listen = tuple(bus.listen) or ((DEFAULT_SECURE_ROUTER,) if bus.secure else (DEFAULT_ROUTER,))
    mesh = Mesh(
        specs_for(services, actors=args.actors),
        listen=listen,
        connect=connect,
        procs=args.procs,
        prefix=bus.prefix,
        stop=stop,
        restart=args.procs and args.restart,
        secure=bus.secure,
    )
    with mesh, open_session(mesh.client_bus) as session:
        watcher = AliveWatcher(session, mesh.client_bus.keys)
        print(
            f"flo up: {', '.join(services)} ({'processes' if args.procs else 'threads'}) via {(connect or listen)[0]}",
            flush=True,
        )
        while not stop.is_set():
            event = watcher.next_event(0.2)
            if event:
                _print_event(*event)
            for line in mesh.supervise():
                print(f"flo up: {line}", flush=True)
            if not mesh.restart and not mesh.alive():
                log.error("a service exited; stopping")
                break
        watcher.close()
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    """A Zenoh router and nothing else, for a mesh whose services run elsewhere (other hosts, containers)."""
    stop = threading.Event()
    install_signal_handlers(stop)
    bus = bus_config_from(args)
    listen = tuple(bus.listen) or ((DEFAULT_SECURE_ROUTER,) if bus.secure else (DEFAULT_ROUTER,))
    # --connect here links this router to other routers (one per site, say)
    router = dataclasses.replace(bus, mode="router", listen=listen)
    with open_session(router):
        extra = f", linked to {', '.join(router.connect)}" if router.connect else ""
        print(f"flo router: listening on {', '.join(listen)}{extra}", flush=True)
        stop.wait()
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    """Start the embedded router and all four services in one process, show them alive, query each."""
    services = list(SERVICES)
    endpoint = args.listen or free_tcp_endpoint()
    mesh = Mesh(specs_for(services), listen=(endpoint,))
    print(f"check: embedded router on {endpoint}; starting {', '.join(services)}", flush=True)
    with mesh, open_session(mesh.client_bus) as session:
        watcher = AliveWatcher(session, mesh.client_bus.keys)
        if not watcher.wait_for(services, timeout=30.0, on_event=_print_event):
            missing = set(services) - {s for s, _ in watcher.alive}
            print(f"check: services did not come alive: {sorted(missing)}", file=sys.stderr)
            return 1
        count = _print_infos(session, mesh.client_bus.keys)
        watcher.close()
        if count < len(services):
            print(f"check: only {count} of {len(services)} services answered info", file=sys.stderr)
            return 1
    print("check: all services alive and answering; stopped cleanly", flush=True)
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    """List the services alive on a running mesh and their info."""
    bus = bus_config_from(args)
    with open_session(bus) as session:
        watcher = AliveWatcher(session, bus.keys)
        while watcher.next_event(0.5):
            pass
        for service, instance in sorted(watcher.alive):
            print(f"alive  {service}/{instance}")
        _print_infos(session, bus.keys)
        watcher.close()
    return 0


def cmd_certs(args: argparse.Namespace) -> int:
    from common.security import USERS, SecurityError, make_certs

    hosts = tuple(h.strip() for h in args.hosts.split(",") if h.strip())
    try:
        out = make_certs(args.dir, hosts)
    except SecurityError as exc:
        print(f"flo certs: {exc}", file=sys.stderr)
        return 2
    print(
        f"flo certs: CA, router certificate for {', '.join(hosts)} and passwords for {', '.join(USERS)} in {out}"
    )
    print(f"  router:   flo up --secure {out} --listen tls/{hosts[0]}:7447")
    print(f"  services: python -m services.<name> --secure {out} --connect tls/{hosts[0]}:7447")
    return 0


def _parse_services(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [n for n in names if n not in SERVICES]
    if unknown or not names:
        raise SystemExit(f"flo: unknown services {unknown}; choose from {', '.join(SERVICES)}")
    return names


def _cmd_mine(args: argparse.Namespace) -> int:
    from flo.mine import cmd_mine

    return cmd_mine(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flo", description="Few-shot learned objectives for robots, on a Zenoh bus."
    )
    parser.add_argument("--version", action="version", version=f"flo {__version__}")
    parser.add_argument("--log-level", default=os.environ.get("FLO_LOG_LEVEL", "WARNING"))
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    up = sub.add_parser("up", help="start the embedded router and services; run until SIGINT/SIGTERM")
    up.add_argument("--services", default=",".join(SERVICES), help="comma-separated services to start")
    up.add_argument(
        "--procs", action="store_true", help="one process per service (default: threads of one process)"
    )
    up.add_argument("--actors", type=int, default=1, help="number of actor instances")
    up.add_argument(
        "--no-restart",
        dest="restart",
        action="store_false",
        help="with --procs: stop everything when a service exits (default: start it again, with backoff)",
    )
    add_bus_args(up)
    up.set_defaults(func=cmd_up)

    router = sub.add_parser(
        "router",
        help="run only a Zenoh router (services elsewhere connect to it); until SIGINT/SIGTERM",
    )
    add_bus_args(router)
    router.set_defaults(func=cmd_router)

    check = sub.add_parser("check", help="start every service in-process, show it alive, query it, exit")
    check.add_argument("--listen", help="embedded router endpoint (default: a free loopback port)")
    check.set_defaults(func=cmd_check)

    demo = sub.add_parser(
        "demo", help="the main job: few-shot rope goals in, CEM behaviour out, FLO against pixel and oracle"
    )
    demo.add_argument(
        "--methods", default="flo,pixel,oracle", help="rewards to compare (flo, pixel, ae, oracle)"
    )
    demo.add_argument("--tasks", type=int, help="only the first N of the demo's 3 test tasks")
    demo.add_argument("--out", default="runs/demo", help="where the table and figure go")
    add_bus_args(demo)
    demo.set_defaults(func=jobs.cmd_demo)

    ev = sub.add_parser(
        "eval",
        help="the paper's tables: rope CEM, navigation DQN or arrangement MPC with every reward on the test tasks",
    )
    ev.add_argument("domain", choices=["rope", "nav", "arrange"])
    ev.add_argument("--data", help="dataset (default data/<domain>); its test split is used")
    ev.add_argument("--methods", default="flo,pixel,ae,oracle", help="rewards to compare")
    ev.add_argument("--tasks", type=int, help="only the first N test tasks")
    ev.add_argument(
        "--quick",
        action="store_true",
        help="rope: 5 tasks and a small CEM budget; nav: 1 trial of 20K env steps per task and method; "
        "arrange: 4 tasks and a small MPC budget",
    )
    ev.add_argument(
        "--model",
        choices=["learned", "sim"],
        default="learned",
        help="arrange: plan with the video model or the simulator itself (tells planner from classifier faults)",
    )
    ev.add_argument(
        "--settings",
        default="single,distractors,sequence",
        help="arrange: which of single, distractors, sequence to run (default all three)",
    )
    ev.add_argument(
        "--flo-threshold",
        choices=["checkpoint", "calibrated"],
        default="checkpoint",
        help="arrange: FLO fires at the checkpoint's threshold (default) or, as pixel and AE do, at a score "
        "that --calibration-fires of 10 held-out success images of the task reach",
    )
    ev.add_argument(
        "--calibration-fires",
        type=float,
        default=0.3,
        help="arrange: the share of the 10 held-out success images a calibrated threshold (pixel, AE, and FLO "
        "with --flo-threshold calibrated) fires on (default %(default)s; 0.5 is their median score)",
    )
    ev.add_argument("--trials", type=int, help="nav: DQN runs per task and method (default 5)")
    ev.add_argument("--steps", type=int, help="nav: env steps per DQN run (default 50,000)")
    ev.add_argument(
        "--budget",
        type=_json_object,
        help="nav: other DQN settings for every job, as JSON, e.g. '{\"gamma\": 0.95}'; arrange: MPC settings, "
        "e.g. '{\"stop_on_goal\": 1}' (keys as a job's budget)",
    )
    ev.add_argument(
        "--queries",
        type=int,
        help="method flo-queried: candidate successes labelled per query (the simulator answers; nav: per "
        f"query of a running DQN job, default {QUERY_DEFAULTS[0]}; rope: after each CEM run, default "
        f"{ROPE_QUERIES})",
    )
    ev.add_argument(
        "--query-every",
        type=int,
        default=QUERY_DEFAULTS[1],
        help="nav, method flo-queried: env steps between two queries of a running DQN job (default %(default)s)",
    )
    ev.add_argument(
        "--query-rounds",
        type=int,
        default=2,
        help="rope, method flo-queried: corrections of the goal, each followed by another CEM run (default "
        "%(default)s)",
    )
    ev.add_argument(
        "--confirm",
        type=int,
        default=CONFIRM_DEFAULT,
        help="arrange, method flo-queried: firings per episode that wait for a verdict, given by the simulator "
        "standing in for a person (default %(default)s)",
    )
    ev.add_argument(
        "--feedback-margin",
        type=float,
        default=0.0,
        help="method flo-queried: how far (in logits) below its threshold the classifier pushes a frame "
        "labelled wrong (default %(default)s: just under it; needs the evaluation's own mesh)",
    )
    ev.add_argument(
        "--feedback-whole-net",
        default=FEEDBACK_WHOLE_NET,
        metavar="DOMAINS",
        help="method flo-queried: domains (comma-separated) whose corrections move every layer of the goal's "
        "net, not the head alone (default %(default)r; '' : the head everywhere; needs the evaluation's own "
        "mesh)",
    )
    ev.add_argument(
        "--video-model",
        default=DEFAULT_VIDEO_MODEL,
        metavar="DIR",
        help="arrange: the planner's video model, DIR/arrange/video.safetensors (default: %(default)s, else the "
        "shipped one; recorded in the results)",
    )
    ev.add_argument("--seed", type=int, default=0, help="goal-image choice and the jobs' seed (nav: + trial)")
    ev.add_argument("--out", default="runs/eval", help="results directory (resumable)")
    ev.add_argument(
        "--checkpoints",
        default=DEFAULT_CHECKPOINTS,
        help="the classifier's checkpoint directory, holding <domain>/flo.safetensors (default: %(default)s; "
        "a domain it lacks falls back to the shipped checkpoint, as in the service)",
    )
    add_bus_args(ev)
    ev.set_defaults(func=jobs.cmd_eval)

    mine = sub.add_parser(
        "mine",
        help="mine the rope goal classifier's false positives from CEM jobs on training tasks, retrain, repeat",
        description=(
            "Rounds of: CEM jobs with FLO goals on training tasks; what the goal accepts and the true shape "
            "rejects becomes those tasks' negatives (a new dataset version); meta-training continues from "
            "the current checkpoint; held-out AUC, starts firing and the FLO rope table are recorded. "
            "Resumable: rerun the same command."
        ),
    )
    mine.add_argument("domain", choices=["rope"])
    mine.add_argument("--data", default="data/rope", help="the dataset round 1 starts from")
    mine.add_argument(
        "--checkpoint",
        help="the FLO checkpoint round 1 mines with (default: runs/classifier's, else shipped)",
    )
    mine.add_argument("--out", default="runs/mine/rope", help="rounds' datasets, checkpoints and tables")
    mine.add_argument("--rounds", type=int, default=2)
    mine.add_argument("--tasks", type=int, default=24, help="training tasks mined per round")
    mine.add_argument("--keep", type=int, default=10, help="candidates kept per CEM iteration")
    mine.add_argument("--per-task", type=int, default=8, help="false positives added per task, at most")
    mine.add_argument("--renderings", type=int, default=2, help="extra renderings of each mined shape")
    mine.add_argument("--iterations", type=int, default=1500, help="meta-training iterations per round")
    mine.add_argument("--meta-lr", type=float, default=3e-4, help="Adam rate of the continued meta-training")
    mine.add_argument(
        "--threshold-own-negatives",
        type=float,
        help="share of the retrained checkpoints' threshold episodes' negatives that are the validation tasks' "
        "own (default: the recipe's own_negatives_fraction; 0: all failures, the choice before 2026-12-25)",
    )
    mine.add_argument(
        "--eval-tasks", type=int, default=30, help="test tasks of each round's FLO rope table (0: none)"
    )
    mine.add_argument(
        "--probe-tasks",
        type=int,
        default=0,
        help="training tasks, never mined, on which every round's checkpoint runs CEM too: its exploitation "
        "on the same tasks each round (default 0: none)",
    )
    mine.add_argument(
        "--same-tasks",
        action="store_true",
        help="mine the same training tasks every round (their negatives accumulate): each round's pass "
        "measures the last round's checkpoint on the goals it was corrected on",
    )
    mine.add_argument(
        "--cem",
        default="",
        help="the mining jobs' CEM budget, e.g. iterations=3,population=64 (default: the learner's, as in flo eval rope)",
    )
    mine.add_argument("--quick", action="store_true", help="a tiny CEM budget (for trying the pipeline)")
    mine.add_argument("--seed", type=int, default=0)
    mine.add_argument("--threads", type=int, default=1, help="torch threads for meta-training")
    add_bus_args(mine)
    mine.set_defaults(func=_cmd_mine)

    certs = sub.add_parser(
        "certs",
        help="make a lab's CA, router certificate and per-service passwords for --secure (openssl)",
    )
    certs.add_argument("dir", help="new directory for them (keep it private; give each host what it needs)")
    certs.add_argument(
        "--hosts",
        default="localhost,127.0.0.1",
        help="comma-separated host names and addresses the router certificate is valid for",
    )
    certs.set_defaults(func=cmd_certs)

    status = sub.add_parser("status", help="show the services alive on a running mesh")
    add_bus_args(status)
    status.set_defaults(func=cmd_status)

    for name in SERVICES:
        try:
            module = importlib.import_module(f"services.{name}.cli")
        except ModuleNotFoundError as exc:
            if exc.name != f"services.{name}.cli":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.log_level)
    result: int = args.func(args)
    return result


def _json_object(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from exc
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("expected a JSON object")
    return value


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["main"]
