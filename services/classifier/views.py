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


def _goal_objects(index: np.ndarray, hues: list[int]) -> np.ndarray:
    """int32 [N, H, W]: which of the goal's objects each pixel shows (an id unique in the batch), -1 for none.
    Pieces of one hue within ``JOIN`` are one object, which the arm often splits in two; fewer than
    ``MIN_AREA`` pixels are none."""
    n, h, _ = index.shape
    ids = np.full(index.shape, -1, np.int32)
    base = 0
    for k in hues:
        mask = index == k
        count, labels = cv2.connectedComponents(cv2.dilate(_tall(mask), np.ones((JOIN, JOIN), np.uint8)))
        own = _frames(labels, n, h)[mask]
        area = np.bincount(own, minlength=count)
        ids[mask] = np.where(area[own] >= MIN_AREA, base + own, -1)  # smaller: an edge of something else
        base += count
    return ids


def goal_views(
    images: np.ndarray, colours: frozenset[str], views: str = "pairs"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frames a goal of ``colours`` scores for ``images`` (uint8 [N, H, W, 3]; see the module and
    ``VIEWS``), the index of the image each comes from, and which of them are views of a pair of a crowded
    frame."""
    images = np.asarray(images)
    hsv_images = hsv(images)
    sat, value = hsv_images[..., 1], hsv_images[..., 2]
    index = colour_index(hsv_images)
    hues = [HUE_NAMES.index(c) for c in sorted(colours) if c in HUE_NAMES]
    goal = np.isin(index, hues)
    other = (index >= 0) & ~goal
    if views == "colours":
        ids = np.full(index.shape, -1, np.int32)
    else:
        ids = _goal_objects(index, hues)
    frame_of, pixel = np.nonzero((ids >= 0).reshape(len(images), -1))
    keys = np.unique(frame_of.astype(np.int64) << 32 | ids.reshape(len(images), -1)[frame_of, pixel])
    frame_of, object_id = keys >> 32, (keys & 0xFFFFFFFF).astype(np.int32)
    per_frame = np.split(object_id, np.searchsorted(frame_of, np.arange(1, len(images))))
    # more than MAX_OBJECTS is no arrangement scene (noise, say): its frame is not split, only painted
    crowded = np.array([2 < len(o) <= MAX_OBJECTS for o in per_frame])
    as_is = ~other.any((1, 2)) & ~crowded
    if as_is.all():
        return images, np.arange(len(images)), np.zeros(len(images), bool)
    owner: list[int] = []  # per view: its image
    keep: list[tuple[int, int]] = []  # and the two of the goal's objects it keeps (-1: all of them)
    for n, objects in enumerate(per_frame):
        kept = list(itertools.combinations(objects.tolist(), 2)) if crowded[n] else []
        if not kept or views == "strict":
            kept.insert(0, (-1, -1))
        owner += [n] * len(kept)
        keep += kept
    owner_a, keep_a = np.asarray(owner), np.asarray(keep, np.int32)
    frames = images[owner_a]  # a copy, changed below where a view paints something out
    todo = np.flatnonzero(~as_is[owner_a])
    source = owner_a[todo]
    away = other[source]
    split = np.flatnonzero(keep_a[todo, 0] >= 0)  # views of a crowded frame: its other goal objects too
    if len(split):
        own, two = ids[source[split]], keep_a[todo[split]]
        away[split] |= (own >= 0) & (own != two[:, :1, None]) & (own != two[:, 1:, None])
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
