"""MP4s of episodes for evaluation reports (OpenCV's writer, which the headless wheel ships with FFmpeg)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from common.files import atomic_path

SCALE = 4  # 64x64 frames are too small to watch
PAUSE_FRAMES = 5  # a black pause between episodes


def write_mp4(path: Path, episodes: Sequence[np.ndarray], fps: int = 5) -> None:
    """Write ``episodes`` (each uint8 [T, H, W, 3], RGB) one after another into an MP4 at ``path``."""
    if not episodes:
        raise ValueError("no episodes to write")
    h, w = episodes[0].shape[1:3]
    size = (w * SCALE, h * SCALE)
    with atomic_path(path, suffix=".mp4") as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV cannot write MP4 to {tmp}")
        try:
            for frames in episodes:
                for frame in frames:
                    big = cv2.resize(np.asarray(frame, np.uint8), size, interpolation=cv2.INTER_NEAREST)
                    writer.write(cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
                for _ in range(PAUSE_FRAMES):
                    writer.write(np.zeros((size[1], size[0], 3), np.uint8))
        finally:
            writer.release()
