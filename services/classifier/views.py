"""An arrangement goal scored on its own objects alone: ``views = "colours"``, ``"pairs"`` or ``"strict"``.

Why. An arrangement goal reads its pair through soft-argmax points, expected positions over the whole
image, and any other object on the table pulls them: with distractors, 12 of 14 false firings the planner
acted on stopped when one distractor was taken off the table, two in three of them of neither of the goal's
colours and 8-27 cm from the pair (docs/design-notes.md, "Pushed examples, and an AND calibrated per goal").
Without distractors the same goal errs only at its relation's edge. So a goal scores a frame as the frame
without the objects it is not about:

- its colours are the catalogue hues of the objects that every one of its example frames shows
  (:func:`goal_colours`): its pair's, and a distractor's only if it is in all of them;
- every object of another hue is painted out (the table filled in from around it): ``colours``;
- ``pairs`` also splits a frame where more than two objects of its hues remain (a look-alike of a or b) into
  one view per pair of them, the others painted out too; the goal's probability is the highest over the
  views. That trades firing on look-alikes straddling the relation's place for firing on a look-alike in it
  (docs/design-notes.md, "The goal's own pair alone: views");
- ``strict`` scores such a frame both ways and takes the lower: it fires only where its colours view fires
  and one of its pair views does, so that neither kind of look-alike fools it alone.

A frame whose objects are all of the goal's hues and at most two is scored as it is, so a goal without
distractors scores exactly as before. Objects are found by colour (:mod:`common.domains.arrange_pixels`):
pieces of one hue that the arm splits are one object, and an object's dark shaded sides, which the colour
test leaves out, are painted out with it. Every step but the object count is batched, as the planner's
candidates are ~2,000 frames a step.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from common.domains.arrange_pixels import (
    HUE_NAMES,
    HUE_TABLE,
    MIN_AREA,
    OBJECT_HUES,
    colour_index,
    hsv,
    metres_per_px,
)

VIEWS = ("colours", "pairs", "strict")
"""colours: other colours painted out, one view a frame; pairs: the same, and a frame where more than two of
the goal's objects remain is a view per pair of them instead; strict: such a frame is both, and fires only where
its colours view and one of its pair views fire."""
CHUNK = 2048  # images given views at once: a view's masks are several arrays of its size
MAX_OBJECTS = 5  # the most objects of a goal's colours a frame is split among (an arrangement has 5 at most)
JOIN = 3  # px: pieces of one hue this close (a square of this side) are one object, which the arm split
# HSV in OpenCV's 0-255
SHADED_SATURATION = 77  # an object's dark sides are saturated (0.3); the table (0.1) and the arm are not
SHADED_VALUE = 77  # and dark, which the rim beside an object (saturation 0.5) is not
SHADED_REACH = 5  # px: a square of this side around an object's colour holds its shaded sides
TABLE_VALUE = 115  # the table is brighter than this (0.45); the arm and the floor are not, and do not fill it


GAP = 6  # rows of nothing between frames stacked into one image: no dilation or object reaches across


def _tall(masks: np.ndarray) -> np.ndarray:
    """bool [N, H, W] -> uint8 [N * (H + GAP), W] (other arrays keep their type): the frames stacked, so that
    one OpenCV call does them all."""
    n, h, w = masks.shape
    tall = np.zeros((n, h + GAP, w), np.uint8 if masks.dtype == bool else masks.dtype)
    tall[:, :h] = masks
    return tall.reshape(-1, w)


def _frames(tall: np.ndarray, n: int, h: int) -> np.ndarray:
    return tall.reshape(n, h + GAP, -1)[:, :h]


def _grow(masks: np.ndarray, side: int) -> np.ndarray:
    """bool [N, H, W] grown by a square of ``side`` pixels."""
    n, h, _ = masks.shape
    return _frames(cv2.dilate(_tall(masks), np.ones((side, side), np.uint8)), n, h) > 0


def _table_rows(images: np.ndarray, table: np.ndarray) -> np.ndarray:
    """float32 [N, H, 3]: each row's mean colour over its ``table`` pixels (bool [N, H, W]); a row with none
    takes the frame's mean. The table's shading runs along the camera's rows, so a painted-out object gets its
    row's table colour."""
    n, h, w, _ = images.shape
    flat, mask = images.reshape(-1, w, 3), table.reshape(-1, w).astype(np.uint8)
    shown = cv2.bitwise_and(flat, flat, mask=mask)
    sums = cv2.reduce(shown, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).reshape(n, h, 3).astype(np.float32)
    counts = cv2.reduce(mask, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).reshape(n, h, 1).astype(np.float32)
    frame = sums.sum(1, keepdims=True) / np.maximum(counts.sum(1, keepdims=True), 1)
    return np.where(counts > 0, sums / np.maximum(counts, 1), frame)


def goal_colours(examples: np.ndarray) -> frozenset[str]:
    """The hues of the objects that every one of a goal's example frames (uint8 [K, H, W, 3]) shows."""
    index = colour_index(hsv(np.asarray(examples)))
    shown = [{HUE_NAMES[k] for k in np.unique(frame) if k >= 0} for frame in index]
    return frozenset.intersection(*map(frozenset, shown))


class _Pieces(NamedTuple):
    """The connected regions of bool masks [N, H, W] stacked tall (:func:`_pieces`)."""

    labels: np.ndarray  # int32 [N * (H + GAP), W]: each pixel's region (of the grown masks), 0 for none
    pixels: np.ndarray  # int [P]: the masks' own pixels, flat in ``labels``
    own: np.ndarray  # int32 [P]: and their regions
    area: np.ndarray  # int [R]: each region's own pixels
    frame: np.ndarray  # int [R]: each region's frame
    real: np.ndarray  # int [M]: the regions that are objects: at least MIN_AREA pixels (smaller: an edge)


def _pieces(mask: np.ndarray, join: int) -> _Pieces:
    """The regions of ``mask``, pieces within ``join`` pixels (a square of that side) one region."""
    _, h, w = mask.shape
    tall = _tall(mask)
    count, labels = cv2.connectedComponents(cv2.dilate(tall, np.ones((join, join), np.uint8)))
    labels = labels.astype(np.int32, copy=False)
    pixels = np.flatnonzero(tall.view(bool))  # as bool: 10x faster than uint8
    own = labels.reshape(-1)[pixels]
    area = np.bincount(own, minlength=count)
    frame_of = np.zeros(count, np.int64)
    frame_of[own] = pixels // (w * (h + GAP))
    real = np.flatnonzero(area >= MIN_AREA)
    return _Pieces(labels, pixels, own, area, frame_of, real[real > 0])


def _goal_objects(index: np.ndarray, hues: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Which of the goal's objects each pixel of the frames that may be crowded shows: those frames' indices,
    and int32 [n, H, W] object ids (unique in the batch; -1 for none). Pieces of one hue within ``JOIN`` are
    one object, which the arm often splits in two; fewer than ``MIN_AREA`` pixels are none. A planner's
    frames mostly hold two objects, so the ids (an int per pixel) are made only where a frame holds more."""
    n, h, _ = index.shape
    found = []  # per hue: its mask and its regions
    objects = np.zeros(n, np.int64)
    for k in hues:
        mask = index == k
        pieces = _pieces(mask, JOIN)
        objects += np.bincount(pieces.frame[pieces.real], minlength=n)
        found.append((mask, pieces))
    frames = np.flatnonzero(objects > 2)
    ids = np.full((len(frames), *index.shape[1:]), -1, np.int32)
    base = 0
    for mask, pieces in found:
        own = _frames(pieces.labels, n, h)[frames]
        keep = mask[frames] & (pieces.area[own] >= MIN_AREA)
        ids[keep] = base + own[keep]
        base += len(pieces.area)
    return frames, ids


def _goal_masks(images: np.ndarray, hues: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """HSV of ``images``, their colour index, and which pixels show one of the goal's hues (``hues``)."""
    hsv_images = hsv(images)
    index = colour_index(hsv_images)
    table = np.zeros(256, np.uint8)  # over the index's bytes: -1 (none) is 255
    table[hues] = 1
    goal = cv2.LUT(index.view(np.uint8).reshape(-1, index.shape[-1]), table).reshape(index.shape) > 0
    return hsv_images, index, goal


def goal_views(
    images: np.ndarray, colours: frozenset[str], views: str = "pairs"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frames a goal of ``colours`` scores for ``images`` (uint8 [N, H, W, 3]; see the module and
    ``VIEWS``), the index of the image each comes from, and which of them are views of a pair of a crowded
    frame."""
    images = np.asarray(images)
    hues = [HUE_NAMES.index(c) for c in sorted(colours) if c in HUE_NAMES]
    hsv_images, index, goal = _goal_masks(images, hues)
    other = (index >= 0) & ~goal
    # fewer than MIN_AREA pixels of other hues in all is no object, only a fringe between two (a predicted
    # frame's blur): nothing to paint out
    painted = other.sum((1, 2)) >= MIN_AREA
    if views == "colours":
        crowded_frames, ids = np.zeros(0, np.int64), np.zeros((0, *index.shape[1:]), np.int32)
    else:
        crowded_frames, ids = _goal_objects(index, hues)
    per_frame: dict[int, np.ndarray] = {}
    for n, own in zip(crowded_frames.tolist(), ids, strict=True):
        objects = np.unique(own[own >= 0])
        if len(objects) <= MAX_OBJECTS:  # more is no arrangement scene (noise, say): only painted
            per_frame[n] = objects
    crowded = np.zeros(len(images), bool)
    crowded[list(per_frame)] = True
    as_is = ~painted & ~crowded
    if as_is.all():
        return images, np.arange(len(images)), np.zeros(len(images), bool)
    owner: list[int] = []  # per view: its image
    keep: list[tuple[int, int]] = []  # and the two of the goal's objects it keeps (-1: all of them)
    for n in range(len(images)):
        kept = list(itertools.combinations(per_frame[n].tolist(), 2)) if n in per_frame else []
        if not kept or views == "strict":
            kept.insert(0, (-1, -1))
        owner += [n] * len(kept)
        keep += kept
    owner_a, keep_a = np.asarray(owner), np.asarray(keep, np.int32)
    frames = images[owner_a]  # a copy, changed below where a view paints something out
    todo = np.flatnonzero(~as_is[owner_a])
    source = owner_a[todo]
    away = other[source] & painted[source, None, None]
    split = np.flatnonzero(keep_a[todo, 0] >= 0)  # views of a crowded frame: its other goal objects too
    if len(split):
        row_of = np.full(len(images), -1)
        row_of[crowded_frames] = np.arange(len(crowded_frames))
        own, two = ids[row_of[source[split]]], keep_a[todo[split]]
        away[split] |= (own >= 0) & (own != two[:, :1, None]) & (own != two[:, 1:, None])
    sat, value = hsv_images[..., 1], hsv_images[..., 2]
    shaded = ((sat > SHADED_SATURATION) & (value < SHADED_VALUE))[source]
    erase = _grow(away, 3) | (_grow(away, SHADED_REACH) & shaded)  # an object's edges and dark sides too
    erase &= ~goal[source] | away  # a kept object's own pixels stay
    needed = np.unique(source)
    table = ~_grow(((index >= 0) | (sat > SHADED_SATURATION))[needed], 3) & (value[needed] > TABLE_VALUE)
    rows = np.zeros((len(images), images.shape[1], 3), np.float32)
    rows[needed] = _table_rows(images[needed], table)
    v, r, c = np.nonzero(erase)
    frames[todo[v], r, c] = np.rint(rows[source[v], r]).astype(np.uint8)
    return frames, owner_a, keep_a[:, 0] >= 0


# ---- a one-colour pair's two objects, told apart by outline -------------------------------------------------
# A goal whose pair is of one colour (a blue prism right of a blue cylinder) reads two objects that its colour
# channels cannot tell apart, so it fires on its pair swapped as often as in place. Its views paint the second
# of the pair in another catalogue colour, told from the first by outline as in its examples: a two-colour
# pair, which the net reads well.
SHAPE_SCALE = np.array([0.3, 0.3, 0.3])  # a prior on each outline number's spread within one object
PRIOR_WEIGHT = 2.0  # examples' worth of that prior, beside a goal's own
AMBIGUOUS = 2.0  # nats: a second likelier than the next by less than this: both are scored, the lower kept
TINTED_SATURATION = 40  # a pixel of an object's hue this saturated (0.16, its edge) is repainted with it
ARM_SATURATION = 77  # the arm is grey (saturation under 0.3) and darker than the table (TABLE_VALUE)
HIDDEN_CONTACT = 2  # arm pixels beside an object that make it maybe part hidden
HIDDEN_SPREAD = 4.0  # a maybe part-hidden object's outline numbers count as this much less certain
MIN_SHOWN = 2  # examples that must show the two apart, untouched by the arm (which hides or splits one)


@dataclass(frozen=True)
class GoalShapes:
    """A one-colour goal's two objects as its examples show them: their hue, each example's outline numbers
    of the first and of the second (float [K, 3]: size on the table in cm, elongation, height over width),
    each object's numbers as a normal distribution (mean and spread, [2, 3]: first, second), and the hue the
    second is painted (:func:`goal_shapes`)."""

    hue: int
    first: np.ndarray
    second: np.ndarray
    mean: np.ndarray
    spread: np.ndarray
    paint: int


def _fit(numbers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and spread of one object's outline numbers [..., K, 3] over K examples, the spread drawn toward
    ``SHAPE_SCALE``: 5 examples say little about a spread (a bar's height over width varies with its yaw, a
    cube's hardly)."""
    mean = numbers.mean(-2)
    squares = ((numbers - mean[..., None, :]) ** 2).sum(-2)
    k = numbers.shape[-2]
    return mean, np.sqrt((squares + PRIOR_WEIGHT * SHAPE_SCALE**2) / (k - 1 + PRIOR_WEIGHT))


def _unlikeness(numbers: np.ndarray, mean: np.ndarray, spread: np.ndarray) -> np.ndarray:
    """Negative log-likelihood (nats, up to a constant) of outline numbers [..., 3] under one object's."""
    return (((numbers - mean) / spread) ** 2 / 2 + np.log(spread)).sum(-1)


class _Objects(NamedTuple):
    """The objects of one hue in a batch of frames (:func:`_outlines`)."""

    frame: np.ndarray  # int [M]: each one's frame
    numbers: np.ndarray  # float [M, 3]: size on the table in cm, elongation, height over width
    label: np.ndarray  # int32 [M]: its label in ``labels``
    labels: np.ndarray  # int32 [N, H, W]: which object each pixel (or its near neighbour) shows, 0 for none
    hidden: np.ndarray  # bool [M]: the arm touches it, so part of it may be under the arm


def _outlines(mask: np.ndarray, arm: np.ndarray) -> _Objects:
    """The objects of bool masks [N, H, W] (at least ``MIN_AREA`` pixels), and which of them the arm (bool
    [N, H, W]) touches. Pieces within ``JOIN`` are one object (the arm splits one in two), except in a frame
    where that leaves fewer than two: there two objects nearly touch (one in front of the other), and only
    touching pieces are one."""
    frame_of, numbers, label, labels = _outlines_at(mask, JOIN)
    few = np.flatnonzero(np.bincount(frame_of, minlength=len(mask)) < 2)
    if len(few):
        apart_frame, apart_numbers, apart_label, apart_labels = _outlines_at(mask[few], 1)
        offset = int(labels.max()) + 1
        keep = ~np.isin(frame_of, few)
        labels[few] = np.where(apart_labels > 0, apart_labels + offset, 0)
        frame_of = np.concatenate([frame_of[keep], few[apart_frame]])
        numbers = np.concatenate([numbers[keep], apart_numbers])
        label = np.concatenate([label[keep], apart_label + offset]).astype(np.int32)
    # arm pixels beside each object (a label image grown by a pixel: float32 holds labels exactly)
    n, h, _ = mask.shape
    near = _frames(cv2.dilate(_tall(labels.astype(np.float32)), np.ones((3, 3), np.uint8)), n, h)
    touching = np.bincount(near[arm].astype(np.int64), minlength=int(labels.max()) + 1)
    return _Objects(frame_of, numbers, label, labels, touching[label] >= HIDDEN_CONTACT)


def _outlines_at(mask: np.ndarray, join: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each object's frame, outline numbers and label, and the labels, with pieces within ``join`` pixels
    one object."""
    n, h, w = mask.shape
    pieces = _pieces(mask, join)
    rows = ((pieces.pixels // w) % (h + GAP)).astype(np.float64)
    cols = (pieces.pixels % w).astype(np.float64)
    real, a = pieces.real, pieces.area[pieces.real].astype(np.float64)

    def mean(values: np.ndarray) -> np.ndarray:
        """Each object's mean of ``values`` over its own pixels."""
        return np.bincount(pieces.own, values, minlength=len(pieces.area))[real] / a

    mean_r, mean_c = mean(rows), mean(cols)
    var_r = mean(rows**2) - mean_r**2 + 1 / 12  # a pixel's own extent: a lone row is not a line
    var_c = mean(cols**2) - mean_c**2 + 1 / 12
    cov = mean(rows * cols) - mean_r * mean_c
    spread = np.sqrt(((var_r - var_c) / 2) ** 2 + cov**2)  # the covariance's eigenvalues: mid +- spread
    mid = (var_r + var_c) / 2
    elongation = np.sqrt((mid + spread) / np.maximum(mid - spread, 1e-3))
    cm = metres_per_px(mean_r + 0.5) * 100  # per pixel, across the image where the object stands
    size = np.sqrt(a / math.pi) * cm
    numbers = np.stack([size, elongation, np.sqrt(var_r / var_c)], 1)
    return pieces.frame[real], numbers, real.astype(np.int32), _frames(pieces.labels, n, h)


def _hue_and_arm(hsv_frames: np.ndarray, hue: int) -> tuple[np.ndarray, np.ndarray]:
    """Which pixels of HSV frames show objects of ``hue``, and which the arm."""
    arm = (hsv_frames[..., 1] < ARM_SATURATION) & (hsv_frames[..., 2] < TABLE_VALUE)
    return colour_index(hsv_frames) == hue, arm


def goal_shapes(examples: np.ndarray, colours: frozenset[str]) -> GoalShapes | None:
    """A goal of one colour whose examples (uint8 [K, H, W, 3]) show two objects of it, at least
    ``MIN_SHOWN`` of them exactly two that the arm does not touch: the two told apart, the first and the second
    in each of those chosen so that each is most alike across them (the most likely under one normal
    distribution each). None for any other goal."""
    if len(colours) != 1 or next(iter(colours)) not in HUE_NAMES:
        return None
    hue = HUE_NAMES.index(next(iter(colours)))
    found = _outlines(*_hue_and_arm(hsv(np.asarray(examples)), hue))
    hidden_in = np.bincount(found.frame, found.hidden, minlength=len(examples))
    two = np.flatnonzero((np.bincount(found.frame, minlength=len(examples)) == 2) & (hidden_in == 0))
    if len(two) < MIN_SHOWN:
        return None
    shown = np.isin(found.frame, two)
    pairs = found.numbers[shown][np.argsort(found.frame[shown], kind="stable")].reshape(len(two), 2, -1)
    # which of each example's two is the first: the way (of 2^(K-1)) under which the two fit best
    flips = np.array(list(itertools.product((False, True), repeat=len(two) - 1)), bool)
    flips = np.concatenate([np.zeros((len(flips), 1), bool), flips], 1)
    ways = np.where(flips[:, :, None, None], pairs[None, :, ::-1], pairs[None])  # [W, K, 2, 3]
    mean, spread = _fit(ways.transpose(0, 2, 1, 3))  # [W, 2, 3]
    fits = _unlikeness(ways, mean[:, None], spread[:, None]).sum((1, 2))
    best = int(np.argmin(fits))
    # the second is painted the catalogue colour farthest in hue from the pair's, which nothing can mistake
    degrees = np.array([OBJECT_HUES[c] for c in HUE_NAMES])
    away = np.abs((degrees - degrees[hue] + 180.0) % 360.0 - 180.0)
    chosen = ways[best]
    return GoalShapes(
        hue, chosen[:, 0].copy(), chosen[:, 1].copy(), mean[best], spread[best], int(np.argmax(away))
    )


def _painted_labels(found: _Objects, count: int, shapes: GoalShapes) -> list[list[int]]:
    """Per frame, the labels of the objects to paint, one made frame each (none where fewer than two of the
    hue show): the likeliest second with the others' likeliest first, and the next where it is less than
    ``AMBIGUOUS`` less likely. An object the arm touches says less of which it is."""
    spread = np.where(found.hidden[:, None, None], HIDDEN_SPREAD, 1.0) * shapes.spread  # [M, 2, 3]
    first = _unlikeness(found.numbers, shapes.mean[0], spread[:, 0])
    second = _unlikeness(found.numbers, shapes.mean[1], spread[:, 1])
    order = np.argsort(found.frame, kind="stable")
    starts = np.searchsorted(found.frame[order], np.arange(count + 1))
    out: list[list[int]] = []
    for n in range(count):
        objects = order[starts[n] : starts[n + 1]]
        if len(objects) < 2:
            out.append([])
            continue
        # painting object i: its cost as the second, and the best of the others as the first
        others = np.array([np.delete(first[objects], i).min() for i in range(len(objects))])
        cost = second[objects] + others
        ranked = np.argsort(cost, kind="stable")
        chosen = ranked[:2] if cost[ranked[1]] - cost[ranked[0]] < AMBIGUOUS else ranked[:1]
        out.append([int(found.label[objects[i]]) for i in chosen])
    return out


def _second_painted(frames: np.ndarray, shapes: GoalShapes) -> tuple[np.ndarray, np.ndarray]:
    """``frames`` (views) as a goal of ``shapes`` scores them: where two or more objects of its hue show,
    the one most like its second (the others most like its first) painted in the second's colour; where that
    choice is closer than ``AMBIGUOUS`` to the next, both are made. Returns the frames and the index of the
    frame each comes from."""
    hsv_frames = hsv(frames)
    mask, arm = _hue_and_arm(hsv_frames, shapes.hue)
    found = _outlines(mask, arm)
    source: list[int] = []
    painted: list[int] = []  # per made frame: the label painted (-1: none)
    for n, choices in enumerate(_painted_labels(found, len(frames), shapes)):
        for choice in choices or [-1]:
            source.append(n)
            painted.append(choice)
    source_a = np.asarray(source)
    return _paint(
        frames, hsv_frames, mask, found.labels, source_a, np.asarray(painted, np.int32), shapes
    ), source_a


def _paint(
    frames: np.ndarray,
    hsv_frames: np.ndarray,
    of_hue: np.ndarray,
    labels: np.ndarray,
    source: np.ndarray,
    painted: np.ndarray,
    shapes: GoalShapes,
) -> np.ndarray:
    """Frames made from ``frames[source]``, each with the object of its ``painted`` label (-1: none) in
    ``labels`` (``_outlines``') painted in the second's colour: its pixels, and its dark sides and edge,
    which are of its hue though less saturated, up to the other objects of the hue."""
    out = frames[source]
    todo = np.flatnonzero(painted >= 0)
    if not len(todo):
        return out
    at = source[todo]
    own = (labels[at] == painted[todo, None, None]) & of_hue[at]  # labels are of the grown masks
    others = _grow((labels[at] > 0) & of_hue[at] & ~own, 3)
    shown = hsv_frames[at]
    tinted = (HUE_TABLE[shown[..., 0]] == shapes.hue) & (shown[..., 1] > TINTED_SATURATION)
    repaint = own | (_grow(own, SHADED_REACH) & tinted & ~others)
    v, r, c = np.nonzero(repaint)
    pixels = hsv_frames[at[v], r, c]
    pixels[:, 0] = round(OBJECT_HUES[HUE_NAMES[shapes.paint]] / 2) % 180
    out[todo[v], r, c] = cv2.cvtColor(pixels[:, None], cv2.COLOR_HSV2RGB)[:, 0]
    return out


def paint_examples(examples: np.ndarray, shapes: GoalShapes | None) -> tuple[np.ndarray, np.ndarray]:
    """A goal's examples as it adapts to them: with ``shapes``, each one's second painted: in one that
    :func:`goal_shapes` measured, the object it took for it; in another (the arm touches one of the pair, or
    splits one), the one its frames would have where that is clear. The others are left out: the goal would
    learn its pair either way round from them. Returns the examples kept, painted, and which they are."""
    if shapes is None:
        return examples, np.arange(len(examples))
    examples = np.asarray(examples)
    hsv_frames = hsv(examples)
    mask, arm = _hue_and_arm(hsv_frames, shapes.hue)
    found = _outlines(mask, arm)
    painted = np.full(len(examples), -1, np.int32)
    as_frames = _painted_labels(found, len(examples), shapes)
    for k in range(len(examples)):
        objects = np.flatnonzero(found.frame == k)
        if len(objects) == 2 and not found.hidden[objects].any():  # measured: its second is in shapes
            off = np.abs(found.numbers[objects, None] - shapes.second[None]).sum(-1).min(1)
            painted[k] = found.label[objects[np.argmin(off)]]
        elif len(as_frames[k]) == 1:
            painted[k] = as_frames[k][0]
    kept = np.flatnonzero(painted >= 0)
    return _paint(examples, hsv_frames, mask, found.labels, kept, painted[kept], shapes), kept


class GoalParams(dict):  # type: ignore[type-arg]
    """A single net's adapted parameters, with the colours its views keep and, for a one-colour pair, its
    two objects' outlines (``copy.copy`` keeps both)."""

    colours: frozenset[str] | None = None
    shapes: GoalShapes | None = None


def colours_of(adapted: object) -> frozenset[str] | None:
    return getattr(adapted, "colours", None)


def shapes_of(adapted: object) -> GoalShapes | None:
    return getattr(adapted, "shapes", None)


def _views_of(
    images: np.ndarray, views: str, colours: frozenset[str] | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if views not in VIEWS:
        raise ValueError(f"views {views!r}: expected one of {VIEWS} or none")
    if colours is None:
        raise ValueError("a goal scored on views needs its colours: score only what adapt returned")
    return goal_views(images, colours, views)


def _combine(probs: np.ndarray, owner: np.ndarray, pair: np.ndarray, count: int) -> np.ndarray:
    """Each image's P(goal) from its views': its one view's, or the best of its pair views, or under
    ``strict`` (a frame with both) the lower of its colours view's and that best."""
    whole = np.full(count, np.nan, probs.dtype)
    whole[owner[~pair]] = probs[~pair]
    best_pair = np.full(count, np.nan, probs.dtype)
    np.fmax.at(best_pair, owner[pair], probs[pair])
    return np.fmin(whole, best_pair)  # fmin and fmax pass over the NaN of a kind a frame lacks


def _scored(
    score: Callable[[np.ndarray], np.ndarray],
    images: np.ndarray,
    views: str,
    colours: frozenset[str] | None,
    shapes: GoalShapes | None,
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per ``CHUNK`` images: their views, the image each comes from, each view's P(goal) from ``score`` and
    each image's (:func:`_combine`). With ``shapes``, a view whose two objects of the goal's colour could be
    told apart either way is scored both ways and takes the lower (the frame returned is that one)."""
    for start in range(0, len(images), CHUNK):
        part = images[start : start + CHUNK]
        frames, owner, pair = _views_of(part, views, colours)
        if shapes is None:
            probs = score(frames)
        else:
            painted, view = _second_painted(frames, shapes)
            painted_probs = score(painted)
            lowest = np.lexsort((painted_probs, view))  # by view, then by P(goal)
            kept = lowest[np.unique(view[lowest], return_index=True)[1]]
            frames, probs = painted[kept], painted_probs[kept]
        yield frames, owner, probs, _combine(probs, owner, pair, len(part))


def score_views(
    score: Callable[[np.ndarray], np.ndarray],
    images: np.ndarray,
    views: str | None,
    colours: frozenset[str] | None,
    shapes: GoalShapes | None = None,
) -> np.ndarray:
    """P(goal) of ``images`` from ``score`` (P(goal) of frames) on their views (on them as they are without)."""
    if views is None or not len(images):
        return score(images)
    return np.concatenate([combined for *_, combined in _scored(score, images, views, colours, shapes)])


def best_views(
    score: Callable[[np.ndarray], np.ndarray],
    images: np.ndarray,
    views: str | None,
    colours: frozenset[str] | None,
    shapes: GoalShapes | None = None,
) -> np.ndarray:
    """Each image's view that ``score`` (P(goal) of frames) likes best: what feedback on an image corrects,
    as that view is what made the goal fire on it (or not). Under ``strict``, a crowded frame's colours view
    where it is the lower of the two it fires on."""
    if views is None or not len(images):
        return images
    out = []
    for frames, owner, probs, combined in _scored(score, images, views, colours, shapes):
        # the view whose probability is the image's: the first of its views at that value
        match = np.flatnonzero(probs == combined[owner])
        out.append(frames[match[np.unique(owner[match], return_index=True)[1]]])
    return np.concatenate(out)
