"""Can a frame's two objects of one colour be told apart by their outline alone? (One-colour pairs and
look-alikes are what the arrangement goal still confuses once other colours are painted out.)

    python scripts/arrange_shape_identity.py [--frames 60] [--seed 1]

For each pair of held-out objects of one colour (a and its look-alike), 5 "goal" frames of a with another
object b are drawn as the datagen draws them (random yaw and place), then ``--frames`` frames of a, b and the
look-alike. In each, the two objects of a's colour are found (``find_objects``) and the one nearer a's 5
views is taken for a, by two measures: the masked pixels of a 13 x 13 crop around the object (L1), and three
outline numbers (its size on the table, the elongation of its pixels and its height over its width, each
divided by its spread). Prints the share of frames where each measure picks a.
"""

from __future__ import annotations

import argparse

import numpy as np

from services.actors.datagen.arrange import _offset_in, _scene
from services.actors.envs.arrange import ArrangeEnv
from services.planner.objects import Blob, find_objects

CROP = 6  # px either side of the centroid
SPREAD = np.array([0.3, 0.3, 0.15])  # the outline numbers' typical spread over yaw and place
CASES = (
    ("blue_prism", "blue_cylinder", "red_disc"),
    ("blue_cylinder", "blue_prism", "yellow_cube"),
    ("green_bar", "green_cube", "purple_cylinder"),
    ("green_cube", "green_bar", "orange_bar"),
)


def crop(image: np.ndarray, blob: Blob) -> np.ndarray:
    mask = np.zeros(image.shape[:2], bool)
    mask[blob.rows, blob.cols] = True
    r, c = round(float(blob.centroid[1]) - 0.5), round(float(blob.centroid[0]) - 0.5)
    padded = np.pad(image * mask[..., None], ((CROP, CROP), (CROP, CROP), (0, 0)))
    return padded[r : r + 2 * CROP + 1, c : c + 2 * CROP + 1].astype(np.float32) / 255


def outline(blob: Blob) -> np.ndarray:
    rows, cols = blob.rows.astype(float), blob.cols.astype(float)
    low, high = np.sort(np.linalg.eigvalsh(np.cov(np.stack([rows, cols]))))
    height = (rows.max() - rows.min() + 1) / (cols.max() - cols.min() + 1)
    return np.array([blob.size * 100, np.sqrt(high / max(low, 1e-3)), height])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=60, help="frames of a, b and the look-alike per case")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    env = ArrangeEnv(distractor_prob=0.0)
    rng = np.random.default_rng(args.seed)
    try:
        for a, alike, b in CASES:
            hue = a.split("_")[0]
            views: list[tuple[np.ndarray, np.ndarray]] = []
            while len(views) < 5:
                env.set_scene(_scene(rng, a, b, _offset_in(rng, "left"), [], 0.0))
                image = env.render()
                found = [x for x in find_objects(image) if x.hue == hue]
                if len(found) == 1:
                    views.append((crop(image, found[0]), outline(found[0])))
            right, shown = {"crop": 0, "outline": 0}, 0
            for _ in range(args.frames):
                placed = _scene(rng, a, b, _offset_in(rng, "left"), [alike], 1.0)
                if len(placed["objects"]) < 3:
                    continue
                env.set_scene(placed)
                image, state = env.render(), env.state()
                found = [x for x in find_objects(image) if x.hue == hue]
                if len(found) != 2:  # one hidden or both merged
                    continue
                shown += 1
                truth = int(np.argmin([np.linalg.norm(x.xy - state[0:2]) for x in found]))
                by_crop = [min(np.abs(crop(image, x) - v[0]).sum() for v in views) for x in found]
                by_outline = [min(np.abs((outline(x) - v[1]) / SPREAD).sum() for v in views) for x in found]
                right["crop"] += int(np.argmin(by_crop) == truth)
                right["outline"] += int(np.argmin(by_outline) == truth)
            print(
                f"{a} against its look-alike {alike}, {shown} frames: picked by the crop "
                f"{right['crop'] / shown:.0%}, by the outline {right['outline'] / shown:.0%}",
                flush=True,
            )
    finally:
        env.close()


if __name__ == "__main__":
    main()
