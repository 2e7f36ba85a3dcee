"""Ship a trained goal classifier: copy ``<runs>/<domain>/{flo,ae}.safetensors`` into
``services/classifier/pretrained/<domain>/`` with a card that says how it was made and what it scored.

    python scripts/ship_classifier.py rope --command "flo meta-train rope --until-auc 0.95" \\
        --ae-command "flo train-ae rope"
    python scripts/ship_classifier.py nav --ae-only --ae-command "flo train-ae nav"   # beside the shipped FLO

The card records the commands, the dataset id, the commit, the date, each file's size and sha256, and the
few-shot test AUC (K = 5, held-out test tasks of ``--data``) at evaluation seeds 0 and 1, of the files as
shipped. The autoencoder (4M parameters, 15.9 MB in float32) is shipped with its large matrices in 4 bits
and the rest in float16 (2.5 MB), so that one per domain fits the package; the card also records how far the
shipped autoencoder's distances lie from the float32 one's on the test images (``ae_storage``).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.dataset import Dataset
from common.files import atomic_write_bytes
from services.classifier.autoencoder import AE_FORMAT
from services.classifier.checkpoint import load_tensors, save_tensors
from services.classifier.evaluate import eval_classifier
from services.classifier.service import AE_FILE, FLO_FILE, PRETRAINED


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("domain", choices=["rope", "nav", "arrange"])
    parser.add_argument("--runs", default="runs/classifier", help="checkpoint root (default runs/classifier)")
    parser.add_argument("--data", help="dataset the checkpoint was trained on (default data/<domain>)")
    parser.add_argument("--command", help="the exact command that made the FLO checkpoint")
    parser.add_argument("--ae-command", help="the exact command that made the autoencoder, if shipped")
    parser.add_argument(
        "--datagen", help="the exact command that made --data (default: flo datagen's defaults)"
    )
    parser.add_argument(
        "--ae-only",
        action="store_true",
        help="add --runs' autoencoder beside the FLO checkpoint already shipped, keeping its card's record",
    )
    args = parser.parse_args(argv)
    source = Path(args.runs) / args.domain
    data = Path(args.data or f"data/{args.domain}")
    if args.ae_only:
        return ship_autoencoder(args.domain, source, data, args.ae_command)
    if args.command is None:
        parser.error("--command is required (the exact command that made the FLO checkpoint)")
    if not (source / FLO_FILE).is_file():
        print(f"no {FLO_FILE} in {source}", file=sys.stderr)
        return 2
    target = PRETRAINED / args.domain
    target.mkdir(parents=True, exist_ok=True)
    # Without --ae-command the shipped autoencoder stays, and so does what its card says of it.
    kept = _kept_autoencoder(target) if args.ae_command is None else {}
    files = {}
    for name, command in ((FLO_FILE, args.command), (AE_FILE, args.ae_command)):
        if command is None or not (source / name).is_file():
            continue
        if name == AE_FILE:
            _store_autoencoder(source / name, target / name)
        else:
            shutil.copyfile(source / name, target / name)
        files[name] = _file_record(target / name, command)
    ae_storage = (
        _ae_storage_check(source / AE_FILE, target / AE_FILE, Dataset.open(data))
        if AE_FILE in files
        else None
    )
    # Measured on the files as shipped (the autoencoder in 4 bits).
    aucs, ae_aucs, starts = _test_aucs(args.domain, target, data, source)
    card = {
        "domain": args.domain,
        "files": files | kept.pop("files", {}),
        "dataset": Dataset.open(data).version,
        "datagen": args.datagen
        or f"flo datagen {args.domain}" + ("" if args.data is None else f" --out {args.data}"),
        "commit": _commit(),
        "date": datetime.date.today().isoformat(),
        "test_auc": aucs,
        **({"ae_test_auc": ae_aucs} if ae_aucs else {}),
        **({"ae_storage": ae_storage} if ae_storage else {}),
        "test_start_fires": starts,
        **kept,
    }
    atomic_write_bytes(target / "card.json", (json.dumps(card, indent=1) + "\n").encode())
    print(json.dumps(card, indent=1))
    return 0


def _kept_autoencoder(target: Path) -> dict[str, Any]:
    """The shipped autoencoder's part of the card in ``target``: its file record, storage check and the
    dataset, commit and date it was shipped with (its test AUC is measured again with the new card)."""
    card_path = target / "card.json"
    if not (target / AE_FILE).is_file() or not card_path.is_file():
        return {}
    card = json.loads(card_path.read_text())
    if AE_FILE not in card.get("files", {}):
        return {}
    shipped = card.get("ae_shipped") or {k: card[k] for k in ("dataset", "commit", "date") if k in card}
    return {
        "files": {AE_FILE: card["files"][AE_FILE]},
        **({"ae_storage": card["ae_storage"]} if "ae_storage" in card else {}),
        "ae_shipped": shipped,
    }


def ship_autoencoder(domain: str, source: Path, data: Path, command: str | None) -> int:
    """``--ae-only``: the autoencoder of ``source`` in 4 bits beside the shipped FLO checkpoint; the card gains
    its file record, test AUC, storage check and the dataset, commit and date it was shipped with."""
    target = PRETRAINED / domain
    card_path = target / "card.json"
    if command is None or not (source / AE_FILE).is_file() or not card_path.is_file():
        print(f"--ae-only needs --ae-command, {source / AE_FILE} and a shipped {card_path}", file=sys.stderr)
        return 2
    card = json.loads(card_path.read_text())
    _store_autoencoder(source / AE_FILE, target / AE_FILE)
    card["files"][AE_FILE] = _file_record(target / AE_FILE, command)
    card["ae_storage"] = _ae_storage_check(source / AE_FILE, target / AE_FILE, Dataset.open(data))
    card["ae_test_auc"] = _test_aucs(domain, target, data, source)[1]
    card["ae_shipped"] = {
        "dataset": Dataset.open(data).version,
        "commit": _commit(),
        "date": str(datetime.date.today()),
    }
    atomic_write_bytes(card_path, (json.dumps(card, indent=1) + "\n").encode())
    print(json.dumps(card, indent=1))
    return 0


def _store_autoencoder(source: Path, target: Path) -> None:
    """4M parameters: its large matrices in 4 bits keep the package budget (``_ae_storage_check`` measures
    what that costs)."""
    tensors, meta = load_tensors(source, kind=AE_FORMAT)
    meta = {k: v for k, v in meta.items() if k not in ("format", "format_version")}
    save_tensors(target, tensors, meta | {"stored_as": "int4"}, kind=AE_FORMAT, int4=True)


def _file_record(path: Path, command: str) -> dict[str, Any]:
    blob = path.read_bytes()
    return {"command": command, "bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()}


def _test_aucs(
    domain: str, target: Path, data: Path, plots: Path
) -> tuple[dict[str, float], dict[str, float], dict[str, float | None]]:
    """FLO's and the autoencoder's few-shot test AUC and FLO's start-fires share, seeds 0 and 1, of the files
    in ``target`` as shipped; ROC plots go to ``plots``."""
    aucs, ae_aucs, starts = {}, {}, {}
    for seed in (0, 1):
        png = plots / f"ship-roc-seed{seed}.png"
        rows = eval_classifier(domain, target / FLO_FILE, data, seed=seed, out_png=png)
        flo = next(r for r in rows if r.method == "flo")
        aucs[f"seed{seed}"] = round(flo.auc, 4)
        starts[f"seed{seed}"] = None if flo.start_fires is None else round(flo.start_fires, 4)
        ae = next((r for r in rows if r.method == "ae"), None)
        if ae is not None:
            ae_aucs[f"seed{seed}"] = round(ae.auc, 4)
    return aucs, ae_aucs, starts


def _commit() -> str:
    return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()


def _ae_storage_check(original: Path, shipped: Path, data: Dataset, k: int = 5) -> dict[str, float]:
    """The AE baseline's distances under both files (every test image's code to each test task's nearest goal
    code, its first ``k`` positives as the goal): their median relative difference and rank correlation."""
    from scipy.stats import spearmanr

    from services.classifier.autoencoder import encode, load_autoencoder

    tasks = data.tasks("test")
    ids = np.unique(np.concatenate([t.positives for t in tasks] + [data.pool("test")]))
    row = {int(i): n for n, i in enumerate(ids)}
    distances = []
    for path in (original, shipped):
        codes = torch.from_numpy(encode(load_autoencoder(path)[0], np.asarray(data.images[ids])))
        goals = [codes[[row[int(i)] for i in t.positives[:k]]] for t in tasks]
        distances.append(torch.cat([torch.cdist(codes, g).min(dim=1).values for g in goals]).numpy())
    relative = np.abs(distances[1] - distances[0]) / np.maximum(distances[0], 1e-6)
    return {
        "median_relative_distance_difference": round(float(np.median(relative)), 4),
        "distance_rank_correlation": round(float(spearmanr(distances[0], distances[1])[0]), 4),
    }


if __name__ == "__main__":
    sys.exit(main())
