"""Can a frame's two objects of one colour be told apart by their outline alone? (One-colour pairs and
look-alikes are what the arrangement goal still confuses once other colours are painted out.)

    python scripts/arrange_shape_identity.py [--frames 60] [--seed 1]

For each pair of held-out objects of one colour (a and its look-alike), 5 "goal" frames of a with another
object b are drawn as the datagen draws them (random yaw and place), then ``--frames`` frames of a, b and the
look-alike. In each, the two objects of a's colour are found (``find_objects``) and the one nearer a's 5
views is taken for a, by two measures: the masked pixels of a 13 x 13 crop around the object (L1), and three
outline numbers (its size on the table, the elongation of its pixels and its height over its width, each
divided by its spread). Prints the share of frames where each measure picks a.

``--pairs``: what a goal's views do with it (services/classifier/views.py, ``goal_shapes``): for each pair of
held-out objects of one colour, a goal of 5 frames of the pair (as the datagen draws them, each in one of the
eight relations), then ``--frames`` frames of the pair in any relation; in each, whether the views paint the
same object as in the goal's examples, paint it both ways (the outlines too alike: the lower is scored), paint
the wrong one, or find fewer than two objects (paint none); "painted, not found": the painted object is not
one region of its new colour (the arm splits it), so the script cannot say which it was.
"""

from __future__ import annotations

import argparse

import numpy as np

from common.domains.arrange_pixels import HUE_NAMES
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
    parser.add_argument("--pairs", action="store_true", help="the goal's views' choice instead (see above)")
    args = parser.parse_args(argv)
    if args.pairs:
        views_choice(args.frames, args.seed)
        return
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


ONE_COLOUR_PAIRS = (("blue_prism", "blue_cylinder"), ("green_cube", "green_bar"))


def views_choice(frames: int, seed: int) -> None:
    from common.domains.arrange import RELATIONS
    from services.classifier.views import _second_painted, goal_colours, goal_shapes, paint_examples

    env = ArrangeEnv(distractor_prob=0.0)
    rng = np.random.default_rng(seed)

    def draw(a: str, b: str, relation: str) -> tuple[np.ndarray, np.ndarray]:
        env.set_scene(_scene(rng, a, b, _offset_in(rng, relation), [], 0.0))
        return env.render(), env.state()[0:2].copy()

    def painted_is_a(image: np.ndarray, hue: str, a_xy: np.ndarray) -> bool | None:
        found = [x for x in find_objects(image) if x.hue == hue]
        return None if len(found) != 1 else bool(np.linalg.norm(found[0].xy - a_xy) < 0.03)

    try:
        for a, b in ONE_COLOUR_PAIRS:
            counts = {
                "same": 0,
                "both ways": 0,
                "wrong": 0,
                "fewer than two": 0,
                "painted, not found": 0,
                "goal without shapes": 0,
            }
            unlike = 0  # goals whose examples are painted unlike (not all the same object)
            for relation in RELATIONS:
                shots, places = zip(*(draw(a, b, relation) for _ in range(5)), strict=True)
                examples = np.stack(shots)
                shapes = goal_shapes(examples, goal_colours(examples))
                if shapes is None:
                    counts["goal without shapes"] += frames
                    continue
                paint = HUE_NAMES[shapes.paint]
                painted, kept = paint_examples(examples, shapes)
                marked = [painted_is_a(f, paint, places[k]) for f, k in zip(painted, kept, strict=True)]
                if len(set(marked)) != 1:  # the examples disagree, or one's painted object is split
                    unlike += 1
                paints_a = marked.count(True) >= marked.count(False)
                drawn = [draw(a, b, str(rng.choice(RELATIONS))) for _ in range(frames)]
                out, source = _second_painted(np.stack([f for f, _ in drawn]), shapes)
                ways = np.bincount(source, minlength=frames)
                for i, (_, xy) in enumerate(drawn):
                    if ways[i] > 1:
                        counts["both ways"] += 1
                        continue
                    made = out[np.flatnonzero(source == i)[0]]
                    verdict = painted_is_a(made, paint, xy)
                    if np.array_equal(made, drawn[i][0]):
                        key = "fewer than two"
                    else:
                        key = (
                            "painted, not found"
                            if verdict is None
                            else "same"
                            if verdict == paints_a
                            else "wrong"
                        )
                    counts[key] += 1
            total = sum(counts.values())
            print(
                f"{a} and {b}, a goal in each of {len(RELATIONS)} relations, {total} frames: "
                + ", ".join(f"{k} {v / total:.0%}" for k, v in counts.items())
                + f"; goals whose examples are not all painted alike: {unlike}",
                flush=True,
            )
    finally:
        env.close()


if __name__ == "__main__":
    main()
