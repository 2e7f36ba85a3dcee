"""The same arrangement net, reading each channel's point inside a window around its peak.

    python scripts/arrange_window_readout.py --sigma 1.0 --out runs/arrange-window1

Writes ``OUT/arrange/flo.safetensors``: the weights of ``--checkpoint`` (default: the shipped one) unchanged,
its ``NetConfig.window`` set to ``--sigma``, so that each soft-argmax point is taken within a Gaussian window of
that many cells around the channel's strongest cell. Nothing is retrained: where one object lights a channel the
point is nearly the one the net was trained on, and an object far from it, which a whole-map expected position
would be pulled toward, is left out (docs/design-notes.md, "What a false firing with distractors fires on").
Any ``flo eval`` takes the directory with ``--checkpoints OUT``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.classifier.checkpoint import FORMAT, load_tensors, save_tensors
from services.classifier.service import FLO_FILE, PRETRAINED


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=PRETRAINED / "arrange" / FLO_FILE)
    parser.add_argument("--sigma", type=float, required=True, help="window width in cells (> 0)")
    parser.add_argument("--out", type=Path, required=True, help="a checkpoint directory for --checkpoints")
    args = parser.parse_args(argv)
    if args.sigma <= 0:
        raise SystemExit("--sigma must be above 0")
    tensors, meta = load_tensors(args.checkpoint, kind=FORMAT)
    if meta["net"].get("arch") != "arrange" or meta["net"].get("peaks"):
        raise SystemExit(f"{args.checkpoint}: not a soft-argmax arrangement net with one point per channel")
    meta = {k: v for k, v in meta.items() if k not in ("format", "format_version")}
    meta["net"] = {**meta["net"], "window": args.sigma}
    meta["window_from"] = str(args.checkpoint)
    path = save_tensors(args.out / "arrange" / FLO_FILE, tensors, meta)
    print(f"wrote {path}: {args.checkpoint} reading its points in a window of {args.sigma} cells")


if __name__ == "__main__":
    main()
