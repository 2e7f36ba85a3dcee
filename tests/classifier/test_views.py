"""An arrangement goal's views (``views = "pairs"``, services/classifier/views.py) on real MuJoCo frames: a
frame of the pair alone is scored as it is; objects of other colours are painted out about as the simulator
shows the table without them; a look-alike of one of the pair makes one view per pair; and a FLO goal
with views keeps its colours through feedback and through its checkpoint."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from common.domains.arrange_pixels import HUE_NAMES, HUE_TABLE, colour_index, hsv
from flo import cli
from services.actors.envs.arrange import ArrangeEnv
from services.classifier.flo import FloClassifier, load_classifier
from services.classifier.service import FLO_FILE, PRETRAINED
from services.classifier.views import best_views, goal_colours, goal_views, score_views

ARRANGE = PRETRAINED / "arrange" / FLO_FILE
PAIR = [
    {"id": "red_disc", "pos": [-0.06, 0.02], "yaw": 0.3},
    {"id": "green_bar", "pos": [0.08, 0.02], "yaw": 1.0},
]
OTHERS = [
    {"id": "blue_prism", "pos": [0.0, 0.15], "yaw": 0.5},
    {"id": "orange_cylinder", "pos": [0.12, -0.13], "yaw": 0.0},
]
LOOK_ALIKE = {"id": "red_cube", "pos": [-0.12, -0.12], "yaw": 0.2}
ARM_AWAY = [0.2, -0.2, 0.2]


@pytest.fixture(scope="module")
def env() -> Iterator[ArrangeEnv]:
    env = ArrangeEnv()
    yield env
    env.close()


def frame(env: ArrangeEnv, objects: list[dict[str, Any]], hidden: tuple[str, ...] = ()) -> np.ndarray:
    env.set_scene({"objects": objects, "pusher": ARM_AWAY})
    return env.counterfactual_frame(hidden=hidden) if hidden else env.render()


def hues_shown(image: np.ndarray) -> set[str]:
    index = colour_index(hsv(image))
    return {HUE_NAMES[k] for k in np.unique(index) if k >= 0 and (index == k).sum() >= 4}


def test_a_frame_of_the_pair_alone_is_scored_as_it_is(env: ArrangeEnv) -> None:
    alone = frame(env, PAIR)
    views, owner, _pair = goal_views(alone[None], frozenset({"red", "green"}))
    assert owner.tolist() == [0]
    assert np.array_equal(views[0], alone)


def test_other_colours_are_painted_out_about_as_the_simulator_shows_the_table_without_them(
    env: ArrangeEnv,
) -> None:
    crowded = frame(env, PAIR + OTHERS)
    without = frame(env, PAIR + OTHERS, hidden=("blue_prism", "orange_cylinder"))
    views, owner, _pair = goal_views(crowded[None], frozenset({"red", "green"}))
    assert owner.tolist() == [0]
    assert hues_shown(crowded) == {"red", "green", "blue", "orange"}
    assert hues_shown(views[0]) == {"red", "green"}
    off = np.abs(views[0].astype(int) - without.astype(int)).max(-1)
    changed = np.any(views[0] != crowded, -1)
    assert changed.sum() > 40  # two objects' worth of pixels
    # the painted pixels take the table's colour to within a few levels, and the pair is untouched
    assert np.median(off[changed]) < 12, np.median(off[changed])
    pair = colour_index(hsv(crowded)) >= 0
    pair &= np.isin(colour_index(hsv(crowded)), [HUE_NAMES.index("red"), HUE_NAMES.index("green")])
    assert np.array_equal(views[0][pair], crowded[pair])


def test_a_look_alike_of_one_of_the_pair_makes_a_view_of_each_pair(env: ArrangeEnv) -> None:
    crowded = frame(env, [*PAIR, LOOK_ALIKE, OTHERS[0]])
    views, owner, pair = goal_views(crowded[None], frozenset({"red", "green"}))
    assert owner.tolist() == [0, 0, 0]  # red_disc + green_bar, red_disc + red_cube, red_cube + green_bar
    assert pair.all()
    red = [(colour_index(hsv(v)) == HUE_NAMES.index("red")).sum() for v in views]
    green = [(colour_index(hsv(v)) == HUE_NAMES.index("green")).sum() for v in views]
    assert sorted(g > 0 for g in green) == [False, True, True]
    assert all(r > 0 for r in red) and all("blue" not in hues_shown(v) for v in views)


def test_without_pairs_a_look_alike_stays_in_the_one_view(env: ArrangeEnv) -> None:
    crowded = frame(env, [*PAIR, LOOK_ALIKE, OTHERS[0]])
    views, owner, pair = goal_views(crowded[None], frozenset({"red", "green"}), "colours")
    assert owner.tolist() == [0] and not pair.any()
    assert hues_shown(views[0]) == {"red", "green"}
    red = HUE_NAMES.index("red")
    assert (colour_index(hsv(views[0])) == red).sum() == (colour_index(hsv(crowded)) == red).sum()


def test_strict_fires_on_a_crowded_frame_only_where_both_kinds_of_view_do(env: ArrangeEnv) -> None:
    crowded = frame(env, [*PAIR, LOOK_ALIKE])
    views, owner, pair = goal_views(crowded[None], frozenset({"red", "green"}), "strict")
    assert owner.tolist() == [0, 0, 0, 0] and pair.tolist() == [False, True, True, True]
    colours_view = goal_views(crowded[None], frozenset({"red", "green"}), "colours")[0][0]
    assert np.array_equal(views[0], colours_view)
    for probs, expected in (([0.9, 0.2, 0.7, 0.1], 0.7), ([0.3, 0.2, 0.8, 0.1], 0.3)):
        scored = score_views(
            lambda f, p=probs: np.array(p, np.float32), crowded[None], "strict", frozenset({"red", "green"})
        )
        assert scored[0] == pytest.approx(expected)
    assert np.array_equal(
        best_views(
            lambda f: np.array([0.3, 0.2, 0.8, 0.1], np.float32),
            crowded[None],
            "strict",
            frozenset({"red", "green"}),
        )[0],
        colours_view,
    )


def test_noise_is_painted_but_never_split_into_more_views_than_a_scene_could_make() -> None:
    noise = np.random.default_rng(0).integers(0, 256, (8, 64, 64, 3), dtype=np.uint8)
    colours = goal_colours(noise[:5])
    views, owner, _pair = goal_views(noise, colours, "strict")
    assert len(views) <= len(noise) * 11  # a colours view and the 10 pairs of 5 objects, at most
    assert sorted(set(owner.tolist())) == list(range(len(noise)))


def test_frames_scored_together_are_split_as_each_alone(env: ArrangeEnv) -> None:
    # views find objects in all frames at once (stacked); a frame's views must not depend on its neighbours
    noise = np.random.default_rng(1).integers(0, 256, (6, 64, 64, 3), dtype=np.uint8)
    scenes = [frame(env, PAIR), frame(env, [*PAIR, LOOK_ALIKE]), frame(env, [*PAIR, *OTHERS, LOOK_ALIKE])]
    batch = np.concatenate([np.stack(scenes), noise])
    for colours in (frozenset({"red", "green"}), frozenset({"green"})):
        together = goal_views(batch, colours, "strict")
        alone = [goal_views(image[None], colours, "strict") for image in batch]
        assert np.bincount(together[1]).tolist() == [len(views) for views, _, _ in alone]
        assert np.array_equal(together[0], np.concatenate([views for views, _, _ in alone]))


def test_a_goals_colours_are_those_every_example_shows(env: ArrangeEnv) -> None:
    examples = np.stack([frame(env, PAIR), frame(env, PAIR + OTHERS[:1]), frame(env, PAIR + OTHERS[1:])])
    assert goal_colours(examples) == frozenset({"red", "green"})


def test_a_flo_goal_with_views_keeps_its_colours_through_feedback_and_its_checkpoint(
    env: ArrangeEnv, tmp_path: Any
) -> None:
    clf = FloClassifier.from_checkpoint(ARRANGE)
    clf.views = None
    examples = np.stack([frame(env, PAIR), frame(env, PAIR + OTHERS[:1])])
    alone, crowded = frame(env, PAIR), frame(env, PAIR + OTHERS)
    plain = clf.adapt(examples)
    clf.views = "pairs"
    goal = clf.adapt(examples)
    assert goal.colours == frozenset({"red", "green"})
    # without distractors the same probability; with them, the painted-out frame's
    assert clf.score(goal, alone[None])[0] == pytest.approx(FloClassifier.score(clf, goal, alone[None])[0])
    views, _, _ = goal_views(crowded[None], goal.colours)
    clf.views = None
    expected = clf.score(plain, views)[0]
    clf.views = "pairs"
    assert clf.score(goal, crowded[None])[0] == pytest.approx(expected, abs=1e-6)
    # a frame of the pair the other way round, with distractors, marked wrong
    swapped = [{**PAIR[0], "pos": PAIR[1]["pos"]}, {**PAIR[1], "pos": PAIR[0]["pos"]}]
    wrong = frame(env, swapped + OTHERS)
    refined, _steps, probs = clf.refine(goal, examples, wrong[None], np.array([0]), threshold=0.5)
    assert refined.colours == goal.colours
    assert clf.score(refined, wrong[None])[0] < 0.5
    assert probs == pytest.approx(clf.score(refined, np.concatenate([examples, wrong[None]])), abs=1e-4)

    assert load_classifier(ARRANGE).views == "strict"  # as shipped
    args = ["views", "arrange", "--from", str(ARRANGE), "--runs", str(tmp_path), "--views", "pairs"]
    assert cli.main(args) == 0
    assert load_classifier(tmp_path / "arrange" / FLO_FILE).views == "pairs"
    assert (
        cli.main(
            [
                "views",
                "arrange",
                "--from",
                str(tmp_path / "arrange" / FLO_FILE),
                "--runs",
                str(tmp_path / "off"),
                "--views",
                "none",
            ]
        )
        == 0
    )
    assert load_classifier(tmp_path / "off" / "arrange" / FLO_FILE).views is None
    rope = PRETRAINED / "rope" / FLO_FILE
    assert cli.main(["views", "rope", "--from", str(rope), "--runs", str(tmp_path / "rope")]) == 2
    assert (
        cli.main(["views", "nav", "--from", str(ARRANGE), "--runs", str(tmp_path / "nav"), "--views", "none"])
        == 2
    )


ONE_COLOUR = ("blue_prism", "blue_cylinder")


def one_colour_frames(env: ArrangeEnv, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames of a blue prism left of a blue cylinder as the datagen places them, and the prism's place."""
    from services.actors.datagen.arrange import _offset_in, _scene

    rng = np.random.default_rng(seed)
    frames, places = [], []
    while len(frames) < count:
        env.set_scene(_scene(rng, *ONE_COLOUR, _offset_in(rng, "left"), [], 0.0))
        frames.append(env.render())
        places.append(env.state()[:2].copy())
    return np.stack(frames), np.stack(places)


def painted_at(frames: np.ndarray, hue: str) -> list[np.ndarray | None]:
    from services.planner.objects import find_objects

    found = [[b for b in find_objects(f) if b.hue == hue] for f in frames]
    return [blobs[0].xy if len(blobs) == 1 else None for blobs in found]


def test_a_one_colour_pair_is_told_apart_by_outline_and_its_second_painted(env: ArrangeEnv) -> None:
    from services.classifier.views import _second_painted, goal_shapes, paint_examples

    examples, prisms = one_colour_frames(env, 5, seed=0)
    assert goal_shapes(np.stack([frame(env, PAIR)] * 5), frozenset({"red", "green"})) is None  # two colours
    shapes = goal_shapes(examples, goal_colours(examples))
    assert shapes is not None and HUE_NAMES[shapes.paint] == "yellow"  # the farthest hue from blue
    # the examples: in each, one object painted, and the same one (prism or cylinder) in all
    shown, kept = paint_examples(examples, shapes)
    assert len(kept) >= 3
    painted = painted_at(shown, "yellow")
    is_prism = [p is not None and np.linalg.norm(p - prism) < 0.03 for p, prism in zip(painted, prisms[kept])]
    assert all(p is not None for p in painted) and len(set(is_prism)) == 1
    # fresh frames: where the outlines are clear (one way scored), the same object is painted
    frames, prisms = one_colour_frames(env, 30, seed=1)
    out, source = _second_painted(frames, shapes)
    once = np.bincount(source, minlength=len(frames)) == 1
    assert once.sum() >= 20
    decided = [
        (np.linalg.norm(place - prism) < 0.03) == is_prism[0]
        for image, at, prism in zip(out, source, prisms[source])
        if once[at] and (place := painted_at(image[None], "yellow")[0]) is not None
    ]
    assert len(decided) >= 20 and sum(decided) >= 0.9 * len(decided)  # the arm over one fools it at times
    # only pixels of the pair's hue change (the painted object's, its dark sides and edge), only in hue, and
    # the other object keeps its colour
    before = hsv(frames[source])
    changed = (out != frames[source]).any(-1)
    assert (HUE_TABLE[before[..., 0]] == HUE_NAMES.index("blue"))[changed].all()
    assert np.abs(hsv(out)[..., 2].astype(int) - before[..., 2])[changed].max() <= 2
    kept_blue = ((colour_index(before) == HUE_NAMES.index("blue")) & ~changed).sum((1, 2))
    assert (kept_blue[changed.any((1, 2))] >= 4).all()


def test_a_one_colour_goal_with_shapes_keeps_them_and_scores_the_lower_where_outlines_are_unclear(
    env: ArrangeEnv, tmp_path: Any
) -> None:
    examples, _ = one_colour_frames(env, 5, seed=0)
    frames, _ = one_colour_frames(env, 12, seed=2)
    args = ["views", "arrange", "--from", str(ARRANGE), "--runs", str(tmp_path)]
    assert cli.main(args) == 0
    clf = load_classifier(tmp_path / "arrange" / FLO_FILE)
    assert clf.views == "strict" and clf.shapes
    goal = clf.adapt(examples)
    assert goal.shapes is not None
    from services.classifier.views import _second_painted, paint_examples

    # scored: each frame's lowest over the ways it is painted
    painted, source = _second_painted(frames, goal.shapes)
    clf.views = None
    each = clf.score(goal, painted)
    lowest = np.full(len(frames), np.inf, np.float32)
    np.minimum.at(lowest, source, each)
    clf.views = "strict"
    assert clf.score(goal, frames) == pytest.approx(lowest, abs=1e-6)
    # adapted on its examples painted, as its frames are
    clf.views, clf.shapes = None, False
    shown, _kept = paint_examples(examples, goal.shapes)
    assert clf.score(goal, shown) == pytest.approx(clf.score(clf.adapt(shown), shown), abs=1e-5)
    clf.views, clf.shapes = "strict", True
    refined, _steps, _probs = clf.refine(goal, examples, frames[:1], np.array([0]), threshold=0.5)
    assert refined.shapes is goal.shapes
    assert cli.main([*args[:-1], str(tmp_path / "no"), "--no-shapes"]) == 0
    assert not load_classifier(tmp_path / "no" / "arrange" / FLO_FILE).shapes
