"""``flo meta-train``, ``flo train-ae`` and ``flo eval-classifier``.

Files go where the classifier service looks for them: ``<runs>/<domain>/flo.safetensors`` and
``<runs>/<domain>/ae.safetensors`` (``--runs`` defaults to ``runs/classifier``).

The training flags are named (``dest``) after fields of ``MetaTrainConfig`` and ``AEConfig`` and default to
nothing: a flag left out keeps the field's default, so each default is written once, in the dataclass.
Those modules import torch, so they are imported only when a command runs or its ``--help`` is shown."""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Callable
from dataclasses import MISSING, fields, replace
from pathlib import Path
from typing import Any, TypeVar

from common.domains import NAMES
from common.entry import install_signal_handlers

T = TypeVar("T")


def _dirs(args: argparse.Namespace) -> tuple[Path, Path]:
    data = Path(args.data or f"data/{args.domain}")
    return data, Path(args.runs) / args.domain


def config_from_args(cls: Callable[..., T], args: argparse.Namespace, **extra: Any) -> T:
    """``cls`` (a dataclass) from the flags given whose ``dest`` is one of its fields, plus ``extra``; every
    other field keeps its default. Lists (``nargs``) become tuples, as the frozen configs hold them."""
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in vars(args).items() if k in names}
    return cls(**given, **extra)


def _meta_train_config_cls() -> type:
    from services.classifier.train import MetaTrainConfig

    return MetaTrainConfig


def _ae_config_cls() -> type:
    from services.classifier.autoencoder import AEConfig

    return AEConfig


def _defaults_from(load: Callable[[], type]) -> type[argparse.HelpFormatter]:
    """A help formatter that appends to each flag named after a field of the dataclass ``load()`` returns
    that field's default (when it is a value worth showing: not a flag's False, None or empty)."""

    class Formatter(argparse.HelpFormatter):
        def _get_help_string(self, action: argparse.Action) -> str | None:
            text = action.help or ""
            defaults = {f.name: f.default for f in fields(load()) if f.default is not MISSING}
            value = defaults.get(action.dest)
            if action.option_strings and value is not None and value is not False and value != ():
                text += f" (default: {value})".replace("%", "%%")
            return text

    return Formatter


def cmd_meta_train(args: argparse.Namespace) -> int:
    from common.dataset import Dataset
    from services.classifier.checkpoint import CheckpointError
    from services.classifier.model import NetConfig
    from services.classifier.train import MetaTrainConfig, meta_train

    def refuse(message: str) -> int:
        print(f"flo meta-train: {message}", file=sys.stderr)
        return 2

    data, out = _dirs(args)
    try:
        domain = Dataset.open(data).domain
    except ValueError as exc:  # DatasetError
        return refuse(str(exc))
    if domain != args.domain:
        return refuse(f"{data} is a {domain} dataset, not {args.domain}")
    net = None  # the paper's net for the domain, as meta_train builds it
    paper = NetConfig.for_domain(domain)
    if args.filters is not None:
        if args.filters < 1:
            return refuse("--filters must be at least 1")
        net = None if args.filters == paper.filters else replace(paper, filters=args.filters)
    if args.peaks:
        if paper.arch != "arrange" or args.peaks < 0:
            return refuse("--peaks is a positive count, for arrange's soft-argmax net")
        net = replace(net or paper, peaks=args.peaks)
    if args.pairs:
        if paper.arch != "arrange" or args.pairs < 0 or args.peaks:
            return refuse("--pairs is a positive width, for arrange's net, and not with --peaks")
        net = replace(net or paper, pairs=args.pairs, pairs_pool=args.pairs_pool)
    elif args.pairs_pool != "mean":
        return refuse("--pairs-pool is for a net with --pairs")
    if args.window:
        if paper.arch != "arrange" or args.window < 0 or args.peaks:
            return refuse("--window is a positive width, for arrange's net, and not with --peaks")
        net = replace(net or paper, window=args.window)
    if args.centre:
        if args.centre < 0:
            return refuse("--centre is a zoom above 0")
        net = replace(net or paper, centre=args.centre, view_mask=args.view_mask)
    elif args.view_mask:
        return refuse("--view-mask is a channel of the centred silhouette: give --centre too")
    config = config_from_args(MetaTrainConfig, args, net=net)
    stop = threading.Event()
    install_signal_handlers(stop)  # Ctrl-C saves a resumable state; rerun the same command to continue
    try:
        result = meta_train(data, out, config, stop_event=stop, progress=True)
    except (CheckpointError, ValueError) as exc:  # a state, checkpoint or setting this run cannot use
        return refuse(str(exc))
    if not result.completed:
        print(f"stopped at iteration {result.iteration}; rerun the same command to resume", file=sys.stderr)
        return 1
    print(f"wrote {result.checkpoint}: val AUC {result.val_auc}, reward threshold {result.threshold}")
    return 0


def cmd_train_ae(args: argparse.Namespace) -> int:
    from services.classifier.autoencoder import AEConfig, train_autoencoder

    data, out = _dirs(args)
    stop = threading.Event()
    install_signal_handlers(stop)
    path = train_autoencoder(data, out / "ae.safetensors", config_from_args(AEConfig, args), stop_event=stop)
    print(f"wrote {path}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from services.classifier.evaluate import eval_classifier, format_table
    from services.classifier.service import PRETRAINED

    data, out = _dirs(args)
    # beside the checkpoint, unless that is the installed package's shipped one
    shipped = out.resolve().is_relative_to(PRETRAINED)
    png = (Path("runs/eval-classifier") / args.domain if shipped else out) / f"roc-seed{args.seed}.png"
    rows = eval_classifier(args.domain, out / "flo.safetensors", data, seed=args.seed, out_png=png)
    print(format_table(rows))
    print(f"ROC curves: {png}")
    return 0


def cmd_ensemble(args: argparse.Namespace) -> int:
    from services.classifier.flo import FloEnsemble

    _data, out = _dirs(args)
    try:
        ensemble = FloEnsemble.from_members(args.members, quorum=args.quorum, offsets=args.offsets)
    except (OSError, ValueError) as exc:  # CheckpointError is a ValueError
        print(f"flo ensemble: {exc}", file=sys.stderr)
        return 2
    if ensemble.meta.get("domain") != args.domain:
        print(
            f"flo ensemble: the members are {ensemble.meta.get('domain')} nets, not {args.domain}",
            file=sys.stderr,
        )
        return 2
    datasets = {m.meta.get("dataset_version") for m in ensemble.members}
    if len(datasets) > 1:
        print(f"note: the members were meta-trained on different datasets: {sorted(map(str, datasets))}")
    path = ensemble.save(out / "flo.safetensors", sources=[str(m) for m in args.members])
    thresholds = ", ".join(f"{m.threshold:.3f}" for m in ensemble.members)
    n = len(ensemble.members)
    where = "all do" if ensemble.quorum == n else f"{ensemble.quorum} of them do"
    scale = "their thresholds" if ensemble.offsets == "validation" else "each goal's median on its examples"
    print(f"{path}: {n} members (their thresholds {thresholds}); fires where {where}, from {scale}")
    return 0


def cmd_views(args: argparse.Namespace) -> int:
    from services.classifier.checkpoint import FORMAT, load_tensors, save_tensors
    from services.classifier.flo import ENSEMBLE_FORMAT, load_classifier

    _data, out = _dirs(args)
    views = None if args.views == "none" else args.views
    if views is not None and args.domain != "arrange":
        print(f"flo views: views find arrangement objects by colour; {args.domain} has none", file=sys.stderr)
        return 2
    try:
        tensors, meta = load_tensors(args.source, kind=(FORMAT, ENSEMBLE_FORMAT))
        if meta.get("domain") != args.domain:
            raise ValueError(f"{args.source} is a {meta.get('domain')} checkpoint, not {args.domain}")
        shapes = views is not None and args.shapes
        settings = {"views": views, "shapes": shapes}
        path = save_tensors(out / "flo.safetensors", tensors, {**meta, **settings}, kind=meta["format"])
        load_classifier(path)  # what the service will load
    except (OSError, ValueError) as exc:  # CheckpointError is a ValueError
        print(f"flo views: {exc}", file=sys.stderr)
        return 2
    how = "whole frames" if views is None else f"views '{views}' (services/classifier/views.py)"
    if shapes:
        how += ", a one-colour pair's two objects told apart by outline"
    print(f"{path}: {args.source}, its goals scoring {how}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("domain", choices=NAMES)
        p.add_argument("--data", default=None, help="dataset directory (default data/<domain>)")
        p.add_argument("--runs", default="runs/classifier", help="checkpoint root (default runs/classifier)")

    def config_parser(name: str, help: str, load: Callable[[], type]) -> argparse.ArgumentParser:
        """A subcommand whose flags default to nothing (the config's defaults apply; ``--help`` shows them)."""
        p = sub.add_parser(
            name, help=help, formatter_class=_defaults_from(load), argument_default=argparse.SUPPRESS
        )
        common(p)
        return p

    mt = config_parser("meta-train", "meta-train the FLO goal classifier (resumable)", _meta_train_config_cls)
    mt.add_argument("--seed", type=int, help="initialisation, task sampling and augmentation")
    mt.add_argument("--iterations", type=int, help="meta-iterations")
    mt.add_argument("--first-order", action="store_true", help="first-order MAML (default: second order)")
    mt.add_argument("--val-every", type=int, help="iterations between validations; 0: only at the end")
    mt.add_argument("--checkpoint-every", type=int, help="iterations between saves of the resumable state")
    mt.add_argument("--threads", dest="num_threads", type=int, metavar="N", help="torch threads")
    mt.add_argument("--test-steps", type=int, help="inner steps when adapting at validation and test time")
    mt.add_argument("--meta-lr", type=float, help="Adam learning rate")
    mt.add_argument(
        "--own-negatives-fraction",
        type=float,
        metavar="F",
        help="share of each query's negatives drawn from the task's own (rope: its start and path shapes)",
    )
    mt.add_argument(
        "--similar-negatives-fraction",
        type=float,
        metavar="F",
        help="share of each query's negatives drawn from look-alike concepts' positives (nav: same colour or shape)",
    )
    mt.add_argument(
        "--same-colour-task-fraction",
        type=float,
        metavar="F",
        help="arrangement: share of each meta-batch's tasks whose two objects share a colour",
    )
    mt.add_argument(
        "--permute-colours",
        action="store_true",
        help="augment: one random RGB channel order per task and meta-iteration",
    )
    mt.add_argument(
        "--feature-pretrain",
        dest="feature_pretrain_iterations",
        type=int,
        metavar="N",
        help="first train the conv layers N steps on what --feature-pretrain-target says (fresh runs)",
    )
    mt.add_argument(
        "--feature-pretrain-target",
        choices=["concept", "position", "shape", "shape+colour"],  # pretrain.TARGETS (it imports torch)
        help="what --feature-pretrain teaches: each positive's concept (default) or, for arrangement, where "
        "the object of each colour and shape stands (position), of each shape in any colour (shape), or "
        "both of those (shape+colour: shapes with the channels permuted, colours without)",
    )
    mt.add_argument(
        "--feature-aux-weight",
        type=float,
        metavar="W",
        help="keep --feature-pretrain-target's loss, times W, beside the query loss through meta-training",
    )
    mt.add_argument(
        "--lr-drop-at",
        dest="lr_drops",
        type=int,
        nargs="*",
        metavar="IT",
        help="iterations at which the Adam rate is multiplied by --lr-drop-factor (may change on resume)",
    )
    mt.add_argument("--lr-drop-factor", type=float, help="factor applied at each --lr-drop-at")
    mt.add_argument(
        "--filters",
        type=int,
        default=None,
        help="filters per conv layer instead of the paper's (16 rope and navigation, 32 arrangement)",
    )
    mt.add_argument(
        "--centre",
        type=float,
        default=0.0,
        metavar="ZOOM",
        help="the net sees each image as its object's silhouette, centred on its centre of mass and magnified "
        "ZOOM times: for goals that are a shape anywhere in any colour (rope; default: the image as it is)",
    )
    mt.add_argument(
        "--view-mask",
        action="store_true",
        default=False,
        help="with --centre: the third channel shows where the camera's view was, so the net can tell a rope "
        "cut by the view's edge from a shorter one",
    )
    mt.add_argument(
        "--peaks",
        type=int,
        default=0,
        metavar="N",
        help="arrange: read each channel's N strongest peaks (a point and a mass each) instead of one "
        "soft-argmax point, so that two objects of one colour are two points (default: one point)",
    )
    mt.add_argument(
        "--pairs",
        type=int,
        default=0,
        metavar="N",
        help="arrange: beside the soft-argmax points, a relation head of width N over every pair of cells "
        "of the last feature map, so that each object is its own cells (default: points only)",
    )
    mt.add_argument(
        "--pairs-pool",
        choices=("mean", "max"),
        default="mean",
        help="how --pairs pools its pairs: their mean, or each unit's strongest pair (default: mean)",
    )
    mt.add_argument(
        "--window",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="arrange: take each channel's soft-argmax point within a Gaussian window of SIGMA cells around "
        "its strongest cell, so that a far object does not pull it (default: over the whole map)",
    )
    mt.add_argument(
        "--vgg",
        dest="vgg_path",
        metavar="PATH",
        help="local VGG-16 weights to initialise the first conv layer from",
    )
    mt.add_argument(
        "--learn-inner-lr",
        action="store_true",
        help="Meta-SGD: meta-learn a step size per parameter (starting at the inner rate)",
    )
    mt.add_argument(
        "--init-from",
        metavar="CHECKPOINT",
        help="start from this FLO checkpoint's parameters instead of a random init (same convs; a head "
        "that differs takes what fits, and one widened by --pairs starts as the checkpoint's)",
    )
    mt.add_argument(
        "--until-auc",
        type=float,
        metavar="AUC",
        help="finish early at the first validation whose mean few-shot AUC reaches AUC",
    )
    mt.set_defaults(func=cmd_meta_train)

    ae = config_parser(
        "train-ae", "train the autoencoder baseline on the meta-training images", _ae_config_cls
    )
    ae.add_argument("--seed", type=int, help="initialisation and sampling")
    ae.add_argument("--iterations", type=int, help="Adam steps")
    ae.set_defaults(func=cmd_train_ae)

    en = sub.add_parser(
        "ensemble",
        help="one FLO checkpoint from several meta-trained ones: its goals fire only where enough members' do",
    )
    common(en)
    en.add_argument(
        "--members", nargs="+", required=True, metavar="CHECKPOINT", help="FLO checkpoints (2 or more)"
    )
    en.add_argument(
        "--quorum",
        type=int,
        metavar="K",
        help="a goal fires where at least K members fire (default: all of them)",
    )
    en.add_argument(
        "--offsets",
        choices=("validation", "goal"),
        default="validation",
        help="where each member's vote is taken from: its validation threshold, or per goal its median logit "
        "on the goal's examples (members on one footing for every goal; use with a calibrated threshold)",
    )
    en.set_defaults(func=cmd_ensemble)

    vw = sub.add_parser(
        "views",
        help="a FLO checkpoint whose arrangement goals score each frame on their own pair alone, other "
        "objects painted out",
    )
    common(vw)
    vw.add_argument("--from", dest="source", required=True, metavar="CHECKPOINT", help="a FLO checkpoint")
    vw.add_argument(
        "--views",
        choices=("strict", "colours", "pairs", "none"),
        default="strict",
        help="colours: objects of colours that the goal's examples do not all show are painted out; pairs: the "
        "same, and where more than two objects of its colours remain, each pair of them is a view (the goal's "
        "highest over them); strict (default; the shipped arrangement goal's): such a frame fires only where "
        "both its colours view and one of its pair views fire; none: whole frames",
    )
    vw.add_argument(
        "--shapes",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="with views: a goal whose pair is of one colour tells its two objects apart by outline, as its "
        "examples show them, and scores each frame with the second painted in another colour (default: on)",
    )
    vw.set_defaults(func=cmd_views)

    ev = sub.add_parser("eval-classifier", help="few-shot ROC AUC / accuracy / FPR on held-out test tasks")
    common(ev)
    ev.add_argument("--seed", type=int, default=0, help="which test episodes are drawn (default 0)")
    ev.set_defaults(func=cmd_eval)
