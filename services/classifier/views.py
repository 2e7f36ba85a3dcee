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
from collections.abc import Callable, Iterator

import cv2
import numpy as np

from common.domains.arrange_pixels import HUE_NAMES, MIN_AREA, colour_index, hsv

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
    """bool [N, H, W] -> uint8 [N * (H + GAP), W]: the frames stacked, so that one OpenCV call does them all."""
    n, h, w = masks.shape
    tall = np.zeros((n, h + GAP, w), np.uint8)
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


def _goal_objects(index: np.ndarray, hues: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Which of the goal's objects each pixel of the frames that may be crowded shows: those frames' indices,
    and int32 [n, H, W] object ids (unique in the batch; -1 for none). Pieces of one hue within ``JOIN`` are
    one object, which the arm often splits in two; fewer than ``MIN_AREA`` pixels are none. A planner's
    frames mostly hold two objects, so the ids (an int per pixel) are made only where a frame holds more."""
    n, h, _ = index.shape
    found = []  # per hue: its mask, its components' labels (tall) and own areas
    objects = np.zeros(n, np.int64)
    for k in hues:
        mask = index == k
        tall = _tall(mask)
        count, labels = cv2.connectedComponents(cv2.dilate(tall, np.ones((JOIN, JOIN), np.uint8)))
        pixels = np.flatnonzero(tall.view(bool))  # the hue's own pixels (as bool: 10x faster than uint8)
        own = labels.astype(np.int32, copy=False).reshape(-1)[pixels]
        area = np.bincount(own, minlength=count)
        frame_of = np.zeros(count, np.int64)
        frame_of[own] = pixels // tall[: h + GAP].size
        real = np.flatnonzero(area >= MIN_AREA)  # smaller: an edge of something else
        objects += np.bincount(frame_of[real[real > 0]], minlength=n)
        found.append((mask, labels, area))
    frames = np.flatnonzero(objects > 2)
    ids = np.full((len(frames), *index.shape[1:]), -1, np.int32)
    base = 0
    for mask, labels, area in found:
        own = _frames(labels, n, h)[frames].astype(np.int32, copy=False)
        keep = mask[frames] & (area[own] >= MIN_AREA)
        ids[keep] = base + own[keep]
        base += len(area)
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


class GoalParams(dict):  # type: ignore[type-arg]
    """A single net's adapted parameters, with the colours its views keep (``copy.copy`` keeps them)."""

    colours: frozenset[str] | None = None


def colours_of(adapted: object) -> frozenset[str] | None:
    return getattr(adapted, "colours", None)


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
    score: Callable[[np.ndarray], np.ndarray], images: np.ndarray, views: str, colours: frozenset[str] | None
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per ``CHUNK`` images: their views, the image each comes from, each view's P(goal) from ``score`` and
    each image's (:func:`_combine`)."""
    for start in range(0, len(images), CHUNK):
        part = images[start : start + CHUNK]
        frames, owner, pair = _views_of(part, views, colours)
        probs = score(frames)
        yield frames, owner, probs, _combine(probs, owner, pair, len(part))


def score_views(
    score: Callable[[np.ndarray], np.ndarray],
    images: np.ndarray,
    views: str | None,
    colours: frozenset[str] | None,
) -> np.ndarray:
    """P(goal) of ``images`` from ``score`` (P(goal) of frames) on their views (on them as they are without)."""
    if views is None or not len(images):
        return score(images)
    return np.concatenate([combined for *_, combined in _scored(score, images, views, colours)])


def best_views(
    score: Callable[[np.ndarray], np.ndarray],
    images: np.ndarray,
    views: str | None,
    colours: frozenset[str] | None,
) -> np.ndarray:
    """Each image's view that ``score`` (P(goal) of frames) likes best: what feedback on an image corrects,
    as that view is what made the goal fire on it (or not). Under ``strict``, a crowded frame's colours view
    where it is the lower of the two it fires on."""
    if views is None or not len(images):
        return images
    out = []
    for frames, owner, probs, combined in _scored(score, images, views, colours):
        # the view whose probability is the image's: the first of its views at that value
        match = np.flatnonzero(probs == combined[owner])
        out.append(frames[match[np.unique(owner[match], return_index=True)[1]]])
    return np.concatenate(out)
