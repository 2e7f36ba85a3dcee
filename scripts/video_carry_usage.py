"""How much a video model with ``carry`` carries, on held-out pushes that moved an object and on the rest.

    python scripts/video_carry_usage.py MODEL [--data data/video/arrange] [--clips 200]

MODEL is a ``video.safetensors`` or a training run's ``state.pt`` (to look at a run under way). For the
first push of each held-out clip, from its true first frame: how many pixels the push carries by more than
half (summed over its steps) and the largest share any pixel is carried by. A carry that has switched itself
off (as several did while training, docs/design-notes.md) shows 0 pixels and shares near 0; one that learned
what to carry shows more pixels on pushes that moved an object than on the others.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from services.planner.train_video import VideoTrainConfig, to_frames
from services.planner.video_data import DATA_FILE, Clips
from services.planner.video_model import VideoModel, load_video_model


def load_model(path: Path) -> VideoModel:
    if path.suffix == ".pt":
        state = torch.load(path, weights_only=True)
        config = VideoTrainConfig.from_json(json.loads(state["config"])).model
        model = VideoModel(config)
        model.load_state_dict(state["params"])
        return model.eval().requires_grad_(False)
    return load_video_model(path)[0]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("model", type=Path, help="video.safetensors, or a run's state.pt")
    parser.add_argument("--data", type=Path, default=Path("data/video/arrange"), help="the rollouts")
    parser.add_argument("--clips", type=int, default=200, help="held-out clips looked at, at most")
    args = parser.parse_args()
    model = load_model(args.model)
    if not model.config.carry:
        raise SystemExit(f"{args.model} has no carry (carry = 0)")
    clips = Clips.load(args.data / DATA_FILE).split(held_out=True)
    n = min(args.clips, len(clips))
    moved = clips.moved()[:n, 0]
    shares: list[torch.Tensor] = []
    original = model.carry_shares

    def recording(*a: torch.Tensor, **k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        moving, vector = original(*a, **k)
        shares.append(moving.sum(1))
        return moving, vector

    model.carry_shares = recording  # type: ignore[method-assign,assignment]
    with torch.enable_grad():  # the whole-frame path, so that every pixel's share is seen
        model.rollout(to_frames(clips.images[:n, :1]), torch.from_numpy(clips.actions[:n, :1]))
    carried = shares[0].detach()
    for name, mask in (("pushes that moved an object", moved), ("other pushes", ~moved)):
        c = carried[torch.from_numpy(mask)]
        if len(c) == 0:
            continue
        print(
            f"{name} ({len(c)}): pixels carried by > 0.5, mean {float((c > 0.5).flatten(1).sum(1).float().mean()):.1f}; "
            f"largest share, median {float(c.flatten(1).amax(1).median()):.2f}"
        )


if __name__ == "__main__":
    main()
