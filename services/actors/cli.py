"""``flo datagen`` and ``flo contact-sheet``: meta-training data for the three domains."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from services.actors.datagen.runner import (
    GENERATOR_MODULES,
    DatagenError,
    contact_sheet,
    generate,
    load_generator,
)


def _counts(pairs: list[str]) -> dict[str, int]:
    counts = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not value.lstrip("-").isdigit():
            raise DatagenError(f"--count takes KEY=INT, got {pair!r}")
        counts[key.strip()] = int(value)
    return counts


def cmd_datagen(args: argparse.Namespace) -> int:
    if args.list_counts:
        print(f"{args.domain} counts (defaults): {load_generator(args.domain).defaults}")
        return 0
    try:
        out = generate(
            args.domain,
            args.out,
            counts=_counts(args.count),
            seed=args.seed,
            workers=args.workers,
            progress=True,
        )
    except DatagenError as exc:
        print(f"flo datagen: {exc}", file=sys.stderr)
        return 2
    from common.dataset import Dataset

    print(Dataset.open(out))
    return 0


def cmd_contact_sheet(args: argparse.Namespace) -> int:
    try:
        path = contact_sheet(args.dataset, args.task, args.out)
    except (DatagenError, ValueError) as exc:
        print(f"flo contact-sheet: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    gen = sub.add_parser(
        "datagen",
        help="generate a domain's meta-training data (resumable: rerun the same command after an interrupt)",
        description="Generate meta-training tasks and held-out test tasks as Appendix B of the paper describes.",
    )
    gen.add_argument("domain", choices=sorted(GENERATOR_MODULES))
    gen.add_argument("--out", required=False, default=None, help="output directory (default data/<domain>)")
    gen.add_argument("--seed", type=int, default=0, help="run seed; test tasks use their own seed stream")
    gen.add_argument("--workers", type=int, default=os.cpu_count() or 2, help="worker processes")
    gen.add_argument(
        "--count", action="append", default=[], metavar="KEY=N", help="override a count (small sets)"
    )
    gen.add_argument(
        "--list-counts", action="store_true", help="print the domain's counts and their defaults"
    )
    gen.set_defaults(func=lambda a: cmd_datagen(_default_out(a)))

    sheet = sub.add_parser(
        "contact-sheet", help="PNG grid of a task's positives (top) and negatives (bottom)"
    )
    sheet.add_argument("dataset", help="dataset directory")
    sheet.add_argument("task", help="task id (see manifest.json)")
    sheet.add_argument("--out", default="contact-sheet.png")
    sheet.set_defaults(func=cmd_contact_sheet)


def _default_out(args: argparse.Namespace) -> argparse.Namespace:
    if args.out is None:
        args.out = os.path.join("data", args.domain)
    logging.getLogger("services.actors.datagen.runner").setLevel(logging.INFO)
    return args
