"""``flo train-video-model arrange``: collect rollouts from arrangement actors over the bus, train the
planner's video model on them, report its held-out error against copying the last frame.

Files go where the planner service looks for them: the dataset in ``<data>/rollouts.npz`` (``--data``,
default ``data/video/<domain>``; collected first when missing), the model in
``<runs>/<domain>/video.safetensors`` (``--runs``, default ``runs/planner/video``) beside its resumable state,
``eval.md``, ``strip.png`` and ``tb/``. Ctrl-C saves the state; the same command resumes.

Collection talks to the actors only over the bus: those of a running mesh with ``--connect``, otherwise
``--actors`` arrangement actors started here as threads on an embedded router, as ``flo check`` starts its
services. ``--in-process`` steps envs in this process instead (no bus; for quick trials).

The training and collection flags are named after fields of ``VideoTrainConfig`` and ``CollectConfig`` and
default to nothing: a flag left out keeps the field's default, written once, in the dataclass.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from common.bus import add_bus_args, bus_config_from, free_tcp_endpoint, open_session
from common.entry import install_signal_handlers

COLLECT_PREFIX = "collect_"  # dest prefix of the collection flags (both configs have a seed)
PRETRAINED = Path(__file__).resolve().parent / "pretrained"


def _given(args: argparse.Namespace, cls: Any, prefix: str = "") -> dict[str, Any]:
    """The flags given whose dest is ``prefix`` + a field of the dataclass ``cls``."""
    names = {f.name for f in dataclasses.fields(cls)}
    values = vars(args)
    return {
        k[len(prefix) :]: v for k, v in values.items() if k.startswith(prefix) and k[len(prefix) :] in names
    }


@contextlib.contextmanager
def _bus_session(args: argparse.Namespace, stop: threading.Event) -> Iterator[tuple[Any, Any]]:
    """A session with arrangement actors on the bus: the mesh at ``--connect``, or ``--actors`` of them
    started here on an embedded router (threads of this process, gone when it exits)."""
    bus = bus_config_from(args)
    if bus.connect:
        with open_session(bus) as session:
            yield session, bus.keys
        return
    # Imported only here: these actors are started the way `flo check` starts services, and the planner
    # otherwise knows them only through the bus.
    from common.bus import EmbeddedRouter
    from common.entry import run_service
    from services.actors.service import ActorConfig, ActorService

    endpoint = bus.listen[0] if bus.listen else free_tcp_endpoint()
    with EmbeddedRouter(listen=(endpoint,), prefix=bus.prefix) as router:
        client = router.client_config()
        actors_stop = threading.Event()
        threads = [
            threading.Thread(
                target=run_service,
                args=(ActorService, client, ActorConfig(domain="arrange", seed=i), actors_stop, f"video{i}"),
                name=f"flo-actors-video{i}",
                daemon=True,
            )
            for i in range(args.actors)
        ]
        print(f"collecting from {args.actors} arrange actors on an embedded router at {endpoint}", flush=True)
        for thread in threads:
            thread.start()
        try:
            with open_session(client) as session:
                yield session, client.keys
        finally:
            actors_stop.set()
            for thread in threads:
                thread.join(10.0)


def _dataset(args: argparse.Namespace, stop: threading.Event) -> Any:
    from services.planner.video_data import (
        DATA_FILE,
        Clips,
        CollectConfig,
        collect_in_process,
        collect_over_bus,
    )

    path = Path(args.data or f"data/video/{args.domain}") / DATA_FILE
    if path.exists():
        return Clips.load(path)
    config = CollectConfig(**_given(args, CollectConfig, COLLECT_PREFIX))
    if args.in_process:
        clips = collect_in_process(config, progress=True)
    else:
        with _bus_session(args, stop) as (session, keys):
            clips = collect_over_bus(session, keys, config, stop=stop, progress=True)
    clips.save(path)
    print(f"wrote {path}: {clips}", flush=True)
    return clips


def cmd_train_video_model(args: argparse.Namespace) -> int:
    from services.classifier.checkpoint import CheckpointError
    from services.planner.train_video import VideoTrainConfig, evaluate_checkpoint, train_video_model
    from services.planner.video_data import CollectError
    from services.planner.video_model import CHECKPOINT_FILE, VideoModelConfig

    stop = threading.Event()
    install_signal_handlers(stop)  # Ctrl-C saves a resumable state; rerun the same command to continue
    try:
        clips = _dataset(args, stop)
    except (CollectError, ValueError) as exc:
        print(f"flo train-video-model: {exc}", file=sys.stderr)
        return 2
    if args.collect_only:
        return 0
    out = Path(args.runs) / args.domain
    try:
        if args.eval_only:
            evaluation = evaluate_checkpoint(out / CHECKPOINT_FILE, clips, out, args.eval_horizon)
        else:
            model = VideoModelConfig(**{**_init_architecture(args), **_given(args, VideoModelConfig)})
            config = VideoTrainConfig(**{**_given(args, VideoTrainConfig), "model": model})
            result = train_video_model(
                clips, out, config, stop_event=stop, progress=True, command=_command_line()
            )
            if not result.completed or result.evaluation is None:
                print(
                    f"stopped at iteration {result.iteration}; rerun the same command to resume",
                    file=sys.stderr,
                )
                return 1
            evaluation = result.evaluation
            print(f"wrote {result.checkpoint}")
    except (CheckpointError, ValueError) as exc:
        print(f"flo train-video-model: {exc}", file=sys.stderr)
        return 2
    print(evaluation.table())
    print(f"table {out / 'eval.md'}, strip {out / 'strip.png'}")
    verdict = "beats" if evaluation.beats_copy() else "does NOT beat"
    print(f"the model {verdict} copying the last frame at every step on the held-out clips")
    if args.ship:
        print(f"shipped to {_ship(args, out, clips)}")
    return 0


def _init_architecture(args: argparse.Namespace) -> dict[str, Any]:
    """The architecture of ``--init-from``'s model (nothing without it), which the run then defaults to."""
    if getattr(args, "init_from", None) is None:
        return {}
    from services.planner.video_model import load_video_model

    if not Path(args.init_from).is_file():
        raise ValueError(f"--init-from {args.init_from}: no such file")
    return dataclasses.asdict(load_video_model(args.init_from)[0].config)


def _command_line() -> str | None:
    """This process's ``flo`` command line (without ``--ship``), the recipe a model's card quotes; None when
    the command runs inside another program (a test)."""
    entry = Path(sys.argv[0])
    if entry.name != "flo" and entry.parent.name != "flo":
        return None
    return " ".join(["flo", *(a for a in sys.argv[1:] if a != "--ship")])


def _ship(args: argparse.Namespace, out: Path, clips: Any) -> Path:
    import torch

    from services.planner.train_video import ship_video_model
    from services.planner.video_model import CHECKPOINT_FILE, benchmark, load_video_model

    torch.set_num_threads(1)
    # timed from a real frame: the object layer finds nothing to move in noise
    ms = benchmark(load_video_model(out / CHECKPOINT_FILE)[0], frame=clips.images[0, 0])
    return ship_video_model(out, PRETRAINED / args.domain, ms, data=clips.meta)  # quotes the training command


class _Defaults(argparse.HelpFormatter):
    """Appends to each flag named after a config field that field's default, so each default is written
    once, in its dataclass (imported only when help is shown: the model module imports torch)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        from services.planner.train_video import VideoTrainConfig
        from services.planner.video_data import CollectConfig
        from services.planner.video_model import VideoModelConfig

        defaults = {f"{COLLECT_PREFIX}{f.name}": f.default for f in dataclasses.fields(CollectConfig)}
        for cls in (VideoTrainConfig, VideoModelConfig):
            defaults.update({f.name: f.default for f in dataclasses.fields(cls)})
        text = action.help or ""
        value = defaults.get(action.dest, dataclasses.MISSING)
        if action.option_strings and value is not dataclasses.MISSING and not isinstance(value, bool):
            text += f" (default: {value})".replace("%", "%%")
        return text


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "train-video-model",
        help="collect pushing rollouts over the bus, train the planner's video model (resumable)",
        formatter_class=_Defaults,
        argument_default=argparse.SUPPRESS,
    )
    p.add_argument("domain", choices=["arrange"])
    p.add_argument("--data", default=None, help="dataset directory (default data/video/<domain>)")
    p.add_argument(
        "--runs", default="runs/planner/video", help="checkpoint root (default runs/planner/video)"
    )
    p.add_argument("--collect-only", action="store_true", default=False, help="collect the dataset and exit")
    p.add_argument(
        "--eval-only",
        action="store_true",
        default=False,
        help="evaluate <runs>/<domain>/video.safetensors on the held-out clips (table, strip) and exit",
    )
    p.add_argument(
        "--ship",
        action="store_true",
        default=False,
        help="then copy the model into services/planner/pretrained/<domain>/ with its card (recipe, scores)",
    )
    p.add_argument(
        "--in-process", action="store_true", default=False, help="collect from envs stepped here, not the bus"
    )
    p.add_argument(
        "--actors",
        type=int,
        default=2,
        metavar="N",
        help="arrange actors to start when not --connect (default 2)",
    )
    g = p.add_argument_group("collection, when the dataset is missing")

    def collect(flag: str, kind: type, text: str) -> None:
        dest = COLLECT_PREFIX + flag.removeprefix("--collect-").removeprefix("--").replace("-", "_")
        g.add_argument(flag, dest=dest, type=kind, metavar="X", help=text)

    collect("--clips", int, "clips in all")
    collect("--clip-steps", int, "pushes per clip")
    collect("--aimed-share", float, "share of the clips from aimed episodes")
    collect("--aim-prob", float, "in those, the chance that a push is aimed")
    collect("--held-out", float, "share of episodes held out")
    collect("--collect-seed", int, "scenes and pushes")
    t = p.add_argument_group("training")
    t.add_argument("--iterations", type=int, metavar="N", help="Adam steps")
    t.add_argument("--batch", type=int, metavar="N", help="windows per step")
    t.add_argument("--context", type=int, choices=[1, 2], help="context frames")
    t.add_argument("--horizon", type=int, metavar="N", help="pushes predicted per window")
    t.add_argument("--lr", type=float, help="Adam rate at the start")
    t.add_argument("--final-lr", type=float, help="Adam rate at the end of the cosine")
    t.add_argument("--seed", type=int, help="initialisation and window sampling")
    t.add_argument("--threads", dest="num_threads", type=int, metavar="N", help="torch threads")
    t.add_argument("--eval-every", type=int, metavar="N", help="iterations between held-out evaluations")
    t.add_argument("--checkpoint-every", type=int, metavar="N", help="iterations between state saves")
    t.add_argument(
        "--eval-horizon", type=int, metavar="N", help="steps evaluated, None for as many as the clips hold"
    )
    t.add_argument("--loss", choices=["mse", "l1"], help="per-pixel training loss")
    t.add_argument(
        "--init-from",
        metavar="VIDEO_SAFETENSORS",
        help="start a fresh run from this trained model (its architecture unless --width/--hidden/--carry/"
        "--objects say otherwise; carrying or objects may be added to a model without)",
    )
    t.add_argument("--width", type=int, metavar="N", help="model: token features")
    t.add_argument("--hidden", type=int, metavar="N", help="model: recurrent state per token")
    t.add_argument(
        "--carry",
        type=int,
        metavar="N",
        help="model: carry pixels along the push, by 1/N, 2/N ... of it (0: nothing carried)",
    )
    t.add_argument(
        "--objects",
        type=int,
        metavar="N",
        help="model: find objects by colour and move them whole by a learned push response of N hidden units "
        "(0: pixels only); with --init-from a model without and --iterations 0, only the response is learned",
    )
    t.add_argument(
        "--arm",
        type=int,
        metavar="N",
        help="model, with --objects: draw the arm from a memory of N cells of the dataset's arms (576: 2 cm cells "
        "over the pusher's reach); 0: the pixel model draws it",
    )
    t.add_argument(
        "--shove",
        action="store_true",
        help="model, with --objects: an object a pushed one would overlap is pushed out of its way",
    )
    t.add_argument(
        "--response-iterations", type=int, metavar="N", help="Adam steps of the object layer's push response"
    )
    add_bus_args(p)
    p.set_defaults(func=cmd_train_video_model, eval_horizon=None)
