"""What predicting the planner's candidate frames in bfloat16 costs the video model in error.

Collects fresh arrangement clips in this process (random and aimed pushes, as the training data; a seed the
shipped model was not trained on), predicts every clip's frames from its first with the model in float32 and
cast to bfloat16, through ``predict_images`` as the planner does, and prints per predicted step the mean
squared error against the true frames (on [0, 1]) of each, of copying the first frame, the same on the
clips where an object moved, and how far the two predictions lie apart in 0-255 levels. Also the CPU
seconds each precision took on one thread.

    python scripts/video_precision.py [--model services/planner/pretrained/arrange/video.safetensors]
        [--clips 300] [--steps 3] [--seed 91]
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import numpy as np
import torch

from services.planner.video_data import CollectConfig, collect_in_process
from services.planner.video_model import load_video_model, predict_images

DEFAULT_MODEL = Path("services/planner/pretrained/arrange/video.safetensors")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--clips", type=int, default=300)
    parser.add_argument("--steps", type=int, default=3, help="pushes predicted per clip (the planner's: 3)")
    parser.add_argument("--seed", type=int, default=91)
    args = parser.parse_args()
    torch.set_num_threads(1)
    clips = collect_in_process(CollectConfig(clips=args.clips, clip_steps=args.steps, seed=args.seed), True)
    model, _meta = load_video_model(args.model)
    models = {"float32": model, "bfloat16": copy.deepcopy(model).with_pixel_dtype(torch.bfloat16)}
    truth = clips.images[:, 1:].astype(np.float32) / 255.0
    predicted, seconds = {}, {}
    for name, m in models.items():
        predict_images(m, clips.images[:8, :1], clips.actions[:8])  # warm-up
        started = time.process_time()
        predicted[name] = predict_images(m, clips.images[:, :1], clips.actions)
        seconds[name] = time.process_time() - started
    copied = np.broadcast_to(clips.images[:, :1].astype(np.float32) / 255.0, truth.shape)
    moved = clips.moved()
    print(f"{len(clips)} clips of {args.steps} pushes, {args.model}")
    print(
        "| step | float32 MSE x1000 | bfloat16 | copy first | float32, moved | bfloat16, moved | levels apart (mean, p99.9) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for t in range(args.steps):
        err = {
            n: ((p[:, t].astype(np.float32) / 255.0 - truth[:, t]) ** 2).mean(axis=(1, 2, 3))
            for n, p in predicted.items()
        }
        copy_err = ((copied[:, t] - truth[:, t]) ** 2).mean(axis=(1, 2, 3))
        apart = np.abs(predicted["float32"][:, t].astype(int) - predicted["bfloat16"][:, t].astype(int))
        on = moved[:, t]
        print(
            f"| {t + 1} | {1000 * err['float32'].mean():.3f} | {1000 * err['bfloat16'].mean():.3f} | "
            f"{1000 * copy_err.mean():.3f} | {1000 * err['float32'][on].mean():.3f} | "
            f"{1000 * err['bfloat16'][on].mean():.3f} | {apart.mean():.2f}, {np.percentile(apart, 99.9):.0f} |"
        )
    frames = len(clips) * args.steps
    print(
        f"CPU on one thread: float32 {1000 * seconds['float32'] / frames:.3f} ms a frame, "
        f"bfloat16 {1000 * seconds['bfloat16'] / frames:.3f} ({seconds['bfloat16'] / seconds['float32']:.2f}x)"
    )


if __name__ == "__main__":
    main()
