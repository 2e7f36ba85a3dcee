"""``flo meta-train``, ``flo train-ae`` and ``flo eval-classifier``.

Files go where the classifier service looks for them: ``<runs>/<domain>/flo.safetensors`` and
``<runs>/<domain>/ae.safetensors`` (``--runs`` defaults to ``runs/classifier``)."""

from __future__ import annotations

import argparse
import sys
import threading
from dataclasses import replace
from pathlib import Path

from common.service import install_signal_handlers

DOMAINS = ("rope", "arrange", "nav")


def _dirs(args: argparse.Namespace) -> tuple[Path, Path]:
    data = Path(args.data or f"data/{args.domain}")
    return data, Path(args.runs) / args.domain


def cmd_meta_train(args: argparse.Namespace) -> int:
    from common.dataset import Dataset
    from services.classifier.checkpoint import CheckpointError
    from services.classifier.model import NetConfig
    from services.classifier.train import MetaTrainConfig, meta_train

    data, out = _dirs(args)
    try:
        domain = Dataset.open(data).domain
    except ValueError as exc:  # DatasetError
        print(f"flo meta-train: {exc}", file=sys.stderr)
        return 2
    if domain != args.domain:
        print(f"flo meta-train: {data} is a {domain} dataset, not {args.domain}", file=sys.stderr)
        return 2
    net = None  # the paper's net for the domain, as meta_train builds it
    if args.filters is not None:
        if args.filters < 1:
            print("flo meta-train: --filters must be at least 1", file=sys.stderr)
            return 2
        paper = NetConfig.for_domain(domain)
        net = None if args.filters == paper.filters else replace(paper, filters=args.filters)
    config = MetaTrainConfig(
        net=net,
        iterations=args.iterations,
        first_order=args.first_order,
        val_every=args.val_every,
        checkpoint_every=args.checkpoint_every,
        num_threads=args.threads,
        seed=args.seed,
        vgg_path=args.vgg,
        until_auc=args.until_auc,
        test_steps=args.test_steps,
        meta_lr=args.meta_lr,
        lr_drops=tuple(args.lr_drop_at),
        lr_drop_factor=args.lr_drop_factor,
        learn_inner_lr=args.learn_inner_lr,
        init_from=args.init_from,
    )
    stop = threading.Event()
    install_signal_handlers(stop)  # Ctrl-C saves a resumable state; rerun the same command to continue
    try:
        result = meta_train(data, out, config, stop_event=stop, progress=True)
    except CheckpointError as exc:  # a state or --init-from checkpoint this run cannot use
        print(f"flo meta-train: {exc}", file=sys.stderr)
        return 2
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
    path = train_autoencoder(
        data, out / "ae.safetensors", AEConfig(iterations=args.iterations), stop_event=stop
    )
    print(f"wrote {path}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from services.classifier.evaluate import eval_classifier, format_table

    data, out = _dirs(args)
    png = out / f"roc-seed{args.seed}.png"
    rows = eval_classifier(args.domain, out / "flo.safetensors", data, seed=args.seed, out_png=png)
    print(format_table(rows))
    print(f"ROC curves: {png}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("domain", choices=DOMAINS)
        p.add_argument("--data", help="dataset directory (default data/<domain>)")
        p.add_argument("--runs", default="runs/classifier", help="checkpoint root (default runs/classifier)")
        p.add_argument("--seed", type=int, default=0)

    mt = sub.add_parser("meta-train", help="meta-train the FLO goal classifier (resumable)")
    common(mt)
    mt.add_argument("--iterations", type=int, default=50_000, help="meta-iterations (authors: 50,000)")
    mt.add_argument("--first-order", action="store_true", help="first-order MAML (default: second order)")
    mt.add_argument("--val-every", type=int, default=500)
    mt.add_argument("--checkpoint-every", type=int, default=500)
    mt.add_argument("--threads", type=int, default=1, help="torch threads")
    mt.add_argument(
        "--test-steps", type=int, default=1, help="inner steps when adapting at validation and test time"
    )
    mt.add_argument("--meta-lr", type=float, default=1e-3, help="Adam learning rate (authors: 1e-3)")
    mt.add_argument(
        "--lr-drop-at",
        type=int,
        nargs="*",
        default=[],
        metavar="IT",
        help="iterations at which the Adam rate is multiplied by --lr-drop-factor (may change on resume)",
    )
    mt.add_argument("--lr-drop-factor", type=float, default=0.3)
    mt.add_argument(
        "--filters",
        type=int,
        help="filters per conv layer instead of the paper's (16 rope and navigation, 32 arrangement)",
    )
    mt.add_argument("--vgg", help="local VGG-16 weights to initialise the first conv layer from")
    mt.add_argument(
        "--learn-inner-lr",
        action="store_true",
        help="Meta-SGD: meta-learn a step size per parameter (starting at the inner rate)",
    )
    mt.add_argument(
        "--init-from",
        metavar="CHECKPOINT",
        help="start from this FLO checkpoint's parameters (same network) instead of a random init",
    )
    mt.add_argument(
        "--until-auc",
        type=float,
        metavar="AUC",
        help="finish early at the first validation whose mean few-shot AUC reaches AUC",
    )
    mt.set_defaults(func=cmd_meta_train)

    ae = sub.add_parser("train-ae", help="train the autoencoder baseline on the meta-training images")
    common(ae)
    ae.add_argument("--iterations", type=int, default=5_000)
    ae.set_defaults(func=cmd_train_ae)

    ev = sub.add_parser("eval-classifier", help="few-shot ROC AUC / accuracy / FPR on held-out test tasks")
    common(ev)
    ev.set_defaults(func=cmd_eval)
