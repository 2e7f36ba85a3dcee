"""Objects of an arrangement frame, found by their colour and moved by a learned response to the push.

Why. The pixel model (:mod:`services.planner.video_model`) draws the arm well but not a pushed object at its
new place: it fades where it was, and the goal classifier then fires on 0-1 of 11 predictions of frames where
the relation holds, against 7 of 11 true frames (``scripts/arrange_model_gap.py``). Moving pixels along the
push inside that model (its ``carry``) learned to carry mostly table. So this layer takes the objects out of
the model's hands:

- :func:`find_objects`: the task objects and distractors are the only strongly coloured things on the table
  (:mod:`common.domains.arrange_pixels`), so each object is a connected region of pixels of one catalogue
  hue. Its place on the table is its centroid
  put back on the table plane through the env camera (:func:`unproject`), its size from its area there.
- :class:`PushResponse`: a small net learned from the video dataset, from where an object is against the
  push (along it and across it, in the push's frame on the table), the push's length and the object's size,
  to how far it moves along and across the push. Only an object the pusher can reach moves (within
  ``REACH`` of the push's segment, the env's own test for contact plus a margin); elsewhere the net is not
  asked, so what no push touches stays exactly where it is.
- :func:`compose`: each predicted frame is the pixel model's (arm, table), with the objects' old pixels and
  any faded object colour it drew replaced by the table behind them (inpainted from the last frame), and
  each object's own pixels pasted at its moved place (far objects first; the arm, where the pixel model
  draws it, stays on top).

Objects keep their state through a rollout (their table positions), so the next step moves them from where
the last step left them, not from a redrawn frame. An object the arm half hides in the newest frame is
completed from the frame before (:func:`complete_objects`). Optional, not in the shipped model: an
:class:`ArmMemory` that draws the arm as the dataset shows it, and :func:`separate`, which keeps objects from
passing through each other. Not modelled: an object turning, and an object dragged by a finger that starts
on it (docs/design-notes.md, "Objects moved whole").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor, nn

from common.domains import IMAGE_SIZE
from common.domains.arrange_pixels import (
    _BACK,
    _RIGHT,
    _UP,
    BLOB_Z,
    CAMERA_POS,
    HUE_NAMES,
    MIN_AREA,
    _focal,
    colour_index,
    hsv,
    unproject,
)
from services.planner.video_data import PUSH_LENGTH, PUSH_REACH

REACH = 0.08  # m: an object this far from a push's segment cannot be touched (bound + pusher + margin)
TABLE_LIMIT = 0.25  # m: the rim keeps object centres inside this
UNIT = 0.1  # m: lengths given to and taken from the net, a whole push
SIZE_UNIT = 0.05  # m
RESPONSE_FEATURES = 4  # along, across, push length, object size
# the arm is dark grey: value (0-255) below this and HSV saturation (in %) below ARM_SATURATION_PCT
ARM_VALUE_U8 = 115
ARM_SATURATION_PCT = 30
GHOST_SATURATION_PCT = 40  # a pixel the pixel model changed to something this saturated is a faded object
GHOST_CHANGE = 40  # summed over RGB (0-255), against the last frame
GHOST_MARGIN = 4  # pixels around an object's old place where the pixel model's faded copies are looked for


def project(xy: Tensor, z: float = BLOB_Z, size: int = IMAGE_SIZE) -> Tensor:
    """Table points [..., 2] at height ``z`` -> image points [..., 2] (column, row from the top left)."""
    pos = torch.as_tensor(CAMERA_POS, dtype=xy.dtype)
    d = torch.cat([xy, torch.full_like(xy[..., :1], z)], -1) - pos
    back, right, up = (torch.as_tensor(v, dtype=xy.dtype) for v in (_BACK, _RIGHT, _UP))
    depth = -(d @ back)
    f = _focal(size)
    return size / 2 + torch.stack([f * (d @ right) / depth, -f * (d @ up) / depth], -1)


@dataclass(frozen=True)
class Blob:
    """One object as a frame shows it."""

    hue: str
    rows: np.ndarray  # int [n]: its pixels
    cols: np.ndarray
    colours: np.ndarray  # uint8 [n, 3]
    centroid: np.ndarray  # float [2]: column, row
    xy: np.ndarray  # float [2]: on the table (m)
    size: float  # m: radius of a disc of its area, at the metres a pixel spans across the image there

    @property
    def area(self) -> int:
        return len(self.rows)


def dark_grey(pixels: np.ndarray) -> np.ndarray:
    """bool [...]: which uint8 pixels [..., 3] look like the arm (dark and grey); integer tests, as these run
    on every candidate frame. The floor looks the same (:func:`arm_mask` tells them apart)."""
    mx = pixels.max(-1).astype(np.int16)
    return (mx < ARM_VALUE_U8) & ((mx - pixels.min(-1)) * 100 <= ARM_SATURATION_PCT * mx)


def find_objects(image: np.ndarray) -> list[Blob]:
    """The objects in one uint8 frame [H, W, 3]: connected regions of one catalogue hue, largest first."""
    index = colour_index(hsv(image))
    size = image.shape[0]
    blobs = []
    for k, name in enumerate(HUE_NAMES):
        count, labels = cv2.connectedComponents((index == k).astype(np.uint8), connectivity=8)
        for label in range(1, count):
            rows, cols = np.nonzero(labels == label)
            if len(rows) < MIN_AREA:
                continue
            blobs.append(_blob(name, rows, cols, image[rows, cols], size))
    return sorted(blobs, key=lambda b: -b.area)


COMPLETE_SHIFT = 10  # px: how far an object may have moved between an earlier frame and the newest
COMPLETE_GROWTH = 1.2  # an earlier view completes an object when it shows this much more of it
COMPLETE_COVER = 0.8  # and holds this share of what the newest frame shows of it


def complete_objects(blobs: list[Blob], last: np.ndarray, earlier: list[np.ndarray]) -> list[Blob]:
    """``blobs`` of ``last`` with the parts the arm hides there filled in from ``earlier`` frames (newest
    first), where one shows more of the same object: the arm often stands on the object it just pushed, so
    the newest frame shows it in pieces, and pieces moved whole stay pieces in every predicted frame.

    An earlier region of the same hue is laid over the object at the shift (within ``COMPLETE_SHIFT``) that
    covers most of what the newest frame shows; it completes the object only if it covers
    ``COMPLETE_COVER`` of it, and only with pixels that the newest frame shows dark and grey (the arm)."""
    if not earlier or not blobs:
        return blobs
    h, w = last.shape[:2]
    hidden = dark_grey(last)
    views = [find_objects(frame) for frame in earlier]
    span = np.arange(-COMPLETE_SHIFT, COMPLETE_SHIFT + 1)
    dy, dx = (a.reshape(-1) for a in np.meshgrid(span, span, indexing="ij"))
    shown_any = np.zeros((h, w), bool)
    for blob in blobs:
        shown_any[blob.rows, blob.cols] = True
    open_table = ~hidden & ~shown_any
    out = []
    for blob in blobs:
        best: Blob | None = None
        shown = np.zeros((h, w), bool)
        shown[blob.rows, blob.cols] = True
        for view in views:
            for old in view:
                if old.hue != blob.hue or old.area < COMPLETE_GROWTH * blob.area:
                    continue
                mask = np.zeros((h + 2 * COMPLETE_SHIFT, w + 2 * COMPLETE_SHIFT), bool)
                mask[old.rows + COMPLETE_SHIFT, old.cols + COMPLETE_SHIFT] = True
                # old shifted by (dy, dx) covers a new pixel (r, c) where mask has (r - dy, c - dx)
                covered = mask[
                    blob.rows[None] - dy[:, None] + COMPLETE_SHIFT,
                    blob.cols[None] - dx[:, None] + COMPLETE_SHIFT,
                ].mean(1)
                # of the shifts that cover it, the one that puts the least of the earlier view on what the
                # newest frame shows as neither this object nor the arm
                landed_r, landed_c = old.rows[None] + dy[:, None], old.cols[None] + dx[:, None]
                inside = (landed_r >= 0) & (landed_r < h) & (landed_c >= 0) & (landed_c < w)
                seen = inside & open_table[landed_r.clip(0, h - 1), landed_c.clip(0, w - 1)]
                fit = np.where(covered >= COMPLETE_COVER, covered - seen.mean(1), -np.inf)
                k = int(np.argmax(fit))
                if not np.isfinite(fit[k]):
                    continue
                rows, cols = old.rows + dy[k], old.cols + dx[k]
                inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
                rows, cols, colours = rows[inside], cols[inside], old.colours[inside]
                extra = ~shown[rows, cols] & hidden[rows, cols]
                if not extra.any():
                    continue
                all_rows = np.concatenate([blob.rows, rows[extra]])
                all_cols = np.concatenate([blob.cols, cols[extra]])
                all_colours = np.concatenate([blob.colours, colours[extra]])
                if best is None or len(all_rows) > best.area:
                    best = _blob(blob.hue, all_rows, all_cols, all_colours, h)
            if best is not None:
                break
        out.append(best if best is not None else blob)
    return out


def _blob(hue: str, rows: np.ndarray, cols: np.ndarray, colours: np.ndarray, size: int) -> Blob:
    centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
    xy = unproject(centroid, size=size)
    metres_per_px = float(np.linalg.norm(unproject(centroid + np.array([1.0, 0.0]), size=size) - xy))
    return Blob(hue, rows, cols, colours, centroid, xy, math.sqrt(len(rows) / math.pi) * metres_per_px)


# ---- the learned response to a push ---------------------------------------------------------------------


def push_ends(actions: Tensor) -> tuple[Tensor, Tensor]:
    """[..., 4] pushes -> where each starts and ends on the table, [..., 2] each in m (the env clips a
    push's end to the table)."""
    start = actions[..., :2] * PUSH_REACH
    return start, (start + actions[..., 2:] * PUSH_LENGTH).clamp(-PUSH_REACH, PUSH_REACH)


def push_frame(actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """[B, 4] pushes -> start [B, 2] and unit direction [B, 2] on the table, length [B] in m."""
    start, end = push_ends(actions)
    vector = end - start
    length = vector.norm(dim=-1)
    return start, vector / length.clamp_min(1e-6).unsqueeze(-1), length


def response_features(xy: Tensor, size: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Objects at ``xy`` [B, K, 2] of ``size`` [B, K] against pushes [B, 4] -> the net's input [B, K, 4],
    whether the pusher can reach each [B, K], and the push's unit vector and its normal [B, 1, 2] each."""
    start, unit, length = push_frame(actions)
    normal = torch.stack([-unit[:, 1], unit[:, 0]], -1)
    rel = xy - start[:, None]
    along = (rel * unit[:, None]).sum(-1)
    across = (rel * normal[:, None]).sum(-1)
    nearest_along = along.clamp(torch.zeros_like(length)[:, None], length[:, None])
    distance = torch.hypot(along - nearest_along, across)
    reach = (distance < REACH) & (length[:, None] > 1e-3)
    features = torch.stack(
        [along / UNIT, across / UNIT, (length / UNIT)[:, None].expand_as(along), size / SIZE_UNIT], -1
    )
    return features, reach, unit[:, None], normal[:, None]


CONTACT_SHARE = 0.9  # two objects touch when their centres are this share of their sizes' sum apart


def separate(xy: Tensor, size: Tensor, moved: Tensor) -> Tensor:
    """Objects at ``xy`` [B, K, 2] of ``size`` [B, K] after a push that moved those marked in ``moved``
    [B, K]: an object that a moved one overlaps is pushed out of its way, along the line between their
    centres, by the overlap. Objects do not pass through each other; without this the model slid a pushed
    object over its neighbour, and CEM planned with pairs drawn on top of each other that the simulator
    keeps apart (one pass: a pushed neighbour does not push a third). A fixed rule, not learned; off in the
    shipped model, with which it planned no better (docs/design-notes.md, "Objects moved whole")."""
    if xy.shape[1] < 2:
        return xy
    gap = xy[:, None, :, :] - xy[:, :, None, :]  # [B, pusher k, pushed j, 2]: from k to j
    distance = gap.norm(dim=-1).clamp_min(1e-6)
    reach = CONTACT_SHARE * (size[:, :, None] + size[:, None, :])
    overlap = (reach - distance).clamp_min(0.0) * moved[:, :, None]
    overlap = overlap * (1 - torch.eye(xy.shape[1], dtype=xy.dtype))  # an object does not push itself
    shove = (overlap / distance).unsqueeze(-1) * gap
    return xy + shove.sum(1) * ~moved.unsqueeze(-1)


class PushResponse(nn.Module):
    """How far a push moves each object it can reach: (along, across) the push, in ``UNIT``s."""

    def __init__(self, hidden: int = 64, shove: bool = False) -> None:
        super().__init__()
        self.shove = shove
        self.net = nn.Sequential(
            nn.Linear(RESPONSE_FEATURES, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 2),
        )

    def displacement(self, xy: Tensor, size: Tensor, actions: Tensor) -> Tensor:
        """[B, K, 2] table displacement of objects at ``xy`` [B, K, 2] of ``size`` [B, K] by pushes [B, 4];
        exactly zero for those the push cannot reach."""
        features, reach, unit, normal = response_features(xy, size, actions)
        out = self.net(features) * reach.unsqueeze(-1)
        return (out[..., :1] * unit + out[..., 1:] * normal) * UNIT

    def forward(self, xy: Tensor, size: Tensor, actions: Tensor) -> Tensor:
        """Where the objects are after the push [B, K, 2]: each moved by the net (then, with ``shove``, any
        object a moved one would overlap pushed out of its way: :func:`separate`)."""
        step = self.displacement(xy, size, actions)
        moved = step.norm(dim=-1, keepdim=True) > 1e-4
        after = separate(xy + step, size, moved[..., 0]) if self.shove else xy + step
        # only what moved is kept on the table: an object no push reached stays exactly where it was
        return torch.where(moved | (after != xy), after.clamp(-TABLE_LIMIT, TABLE_LIMIT), xy)

    def rollout(self, xy: Tensor, size: Tensor, actions: Tensor) -> Tensor:
        """Objects at ``xy`` [B, K, 2] and pushes [B, T, 4] -> their places after each push [B, T, K, 2]."""
        out = []
        for t in range(actions.shape[1]):
            xy = self(xy, size, actions[:, t])
            out.append(xy)
        return torch.stack(out, 1)


# ---- the arm, as the dataset shows it ------------------------------------------------------------------

ARM_CELL = 0.02  # m: the arm memory keeps one arm per cell of this side over the pusher's reach
ARM_PIXELS = 480  # at most this many pixels per remembered arm (a whole arm over the table: 150-350)
FINGER_Z = 0.035  # m: the height of the finger's visible part, to put its place on the image
FLOOR_SHARE = 0.9  # a pixel dark and grey in this share of the dataset's frames is floor, not arm


def arm_mask(image: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """bool [..., H, W]: the arm's pixels of uint8 frames [..., H, W, 3]: dark and grey, and not floor."""
    return dark_grey(image) & ~floor


class ArmMemory(nn.Module):
    """The arm's look after a push, remembered from the dataset: per cell of the pusher's final place on the
    table, the pixels (row, column, grey level; -1 where unused) of one frame whose pusher ended there at the
    table's height (the frame among the nearest few that shows the most of the arm, the least hidden by
    objects). A predicted frame takes the nearest cell's arm, moved on the image by the difference between
    where the push ends and where that frame's did. The arm's pose is a function of where its finger is, so
    this draws it as crisply as the dataset shows it, where a pixel model draws a blur between poses."""

    ends: Tensor
    rows: Tensor
    cols: Tensor
    grey: Tensor
    tint: Tensor
    floor: Tensor

    def __init__(self, cells: int, size: int = IMAGE_SIZE) -> None:
        super().__init__()
        self.register_buffer("ends", torch.zeros(cells, 2))
        self.register_buffer("rows", torch.full((cells, ARM_PIXELS), -1.0))
        self.register_buffer("cols", torch.full((cells, ARM_PIXELS), -1.0))
        self.register_buffer("grey", torch.zeros(cells, ARM_PIXELS))
        self.register_buffer("tint", torch.ones(3))
        self.register_buffer("floor", torch.zeros(size, size))

    def fill(self, images: np.ndarray, states: np.ndarray) -> int:
        """From frames uint8 [N, H, W, 3] and their states [N, 14] (pusher xyz at 10:13); returns the cells
        filled (at most as many as the memory holds; the rest stay empty and are never the nearest). What
        the memory held before is forgotten."""
        self.rows.fill_(-1.0)
        self.cols.fill_(-1.0)
        self.grey.zero_()
        self.ends.fill_(1e3)  # empty cells: never the nearest
        floor = dark_grey(images).mean(0) > FLOOR_SHARE
        finger = states[:, 10:13]
        low = np.flatnonzero(finger[:, 2] < 0.01)  # on the table, not resting on an object
        side = round(2 * PUSH_REACH / ARM_CELL)
        cell = np.clip(((finger[low, :2] + PUSH_REACH) / ARM_CELL).astype(int), 0, side - 1)
        key = cell[:, 0] * side + cell[:, 1]
        chosen = []
        for k in np.unique(key):
            members = low[key == k]
            centre = (np.array([k // side, k % side]) + 0.5) * ARM_CELL - PUSH_REACH
            nearest = members[np.argsort(np.linalg.norm(finger[members, :2] - centre, axis=1))[:5]]
            counts = [(arm_mask(images[i], floor)).sum() for i in nearest]
            chosen.append(int(nearest[int(np.argmax(counts))]))
        chosen = chosen[: len(self.ends)]
        pixels: list[np.ndarray] = []
        for j, i in enumerate(chosen):
            r, c = np.nonzero(arm_mask(images[i], floor))
            r, c = r[:ARM_PIXELS], c[:ARM_PIXELS]
            self.rows[j, : len(r)] = torch.from_numpy(r.astype(np.float32))
            self.cols[j, : len(c)] = torch.from_numpy(c.astype(np.float32))
            self.grey[j, : len(r)] = torch.from_numpy(images[i, r, c].max(-1).astype(np.float32))
            self.ends[j] = torch.from_numpy(finger[i, :2].astype(np.float32))
            pixels.append(images[i, r, c].astype(np.float64))
        colours = np.concatenate(pixels) if sum(map(len, pixels)) else np.ones((1, 3))  # no arm seen: grey
        self.tint.copy_(torch.from_numpy(colours.mean(0) / max(colours.max(1).mean(), 1e-6)).float())
        self.floor.copy_(torch.from_numpy(floor.astype(np.float32)))
        return len(chosen)

    def draw(self, ends: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pushes' ends [F, 2] (table, m) -> each frame's arm pixels: flat pixel index [F, P] (-1: none),
        RGB uint8 [F, P, 3], and the finger's row on the image [F]."""
        stored = self.ends.double().numpy()  # float copies: a model cast to bfloat16 may hold these
        nearest = np.argmin(((ends[:, None] - stored[None]) ** 2).sum(-1), axis=1)
        at = project(torch.as_tensor(ends, dtype=torch.float64), FINGER_Z, size).numpy()
        was = project(torch.as_tensor(stored[nearest], dtype=torch.float64), FINGER_Z, size).numpy()
        shift = np.rint(at - was).astype(np.int64)
        rows = self.rows.float().numpy()[nearest].astype(np.int64)
        cols = self.cols.float().numpy()[nearest].astype(np.int64)
        used = rows >= 0
        rows, cols = rows + shift[:, 1:], cols + shift[:, :1]
        inside = used & (rows >= 0) & (rows < size) & (cols >= 0) & (cols < size)
        index = np.where(inside, rows * size + cols, -1)
        grey = self.grey.float().numpy()[nearest].astype(np.float32)
        rgb = (
            np.clip(grey[..., None] * self.tint.float().numpy()[None, None], 0, 255).round().astype(np.uint8)
        )
        return index, rgb, at[:, 1]


# ---- the predicted frame ------------------------------------------------------------------------------


def compose(
    last: np.ndarray,
    blobs: list[Blob],
    places: np.ndarray,
    drawn: np.ndarray,
    arm: ArmMemory | None = None,
    ends: np.ndarray | None = None,
) -> np.ndarray:
    """Frames with the objects moved: ``last`` uint8 [H, W, 3] (the frame the objects were found in),
    ``places`` [B, T, K, 2] their table positions after each push, ``drawn`` uint8 [B, T, H, W, 3] the pixel
    model's frames, which are changed in place and returned (see the module docstring).

    Only pixels near the objects' old places are looked at for what to clear (``GHOST_MARGIN``; the pixel
    model's faded objects stay near where they were), and only the pixels an object lands on for the arm:
    about a fifth of a frame, so that the layer costs less than the pixel model does.

    With an ``arm`` memory and the pushes' ``ends`` [B, T, 2] (table, m), the pixel model's frame is kept only
    on the floor: the table is the last frame's, its objects and arm taken out (inpainted), and on it the
    objects the finger is in front of, then the remembered arm, then the objects in front of the finger."""
    if arm is not None and ends is not None:
        return _compose_with_arm(last, blobs, places, drawn, arm, ends)
    b, t, h, w, _ = drawn.shape
    if not blobs:
        return drawn
    found = np.zeros((h, w), np.uint8)
    for blob in blobs:
        found[blob.rows, blob.cols] = 1
    old = cv2.dilate(found, np.ones((3, 3), np.uint8))  # and their anti-aliased edges
    table = cv2.inpaint(np.ascontiguousarray(last), old, 3, cv2.INPAINT_TELEA).reshape(h * w, 3)
    near = np.flatnonzero(cv2.dilate(found, np.ones((2 * GHOST_MARGIN + 1,) * 2, np.uint8)))
    frames = drawn.reshape(b * t, h * w, 3)
    pixels = frames[:, near]  # [BT, R, 3]
    mx = pixels.max(-1).astype(np.int16)
    faded = (mx - pixels.min(-1)) * 100 > GHOST_SATURATION_PCT * mx  # an object's colour, faded
    changed = (
        np.abs(pixels.astype(np.int16) - last.reshape(h * w, 3)[near].astype(np.int16)).sum(-1) > GHOST_CHANGE
    )
    clear = (old.reshape(-1)[near].astype(bool) | (faded & changed)) & ~dark_grey(pixels)
    frame_of, which = np.nonzero(clear)
    frames[frame_of, near[which]] = table[near[which]]
    moved, shift = _on_image(blobs, places, h)
    for k in np.argsort(moved[:, :, 1].mean(0)):  # far objects first: a nearer one covers it
        _paste(frames, blobs[k], shift[:, k], w, h, under_arm=True)
    return drawn


def _on_image(blobs: list[Blob], places: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Objects' table places [B, T, K, 2] -> where they are on the image [B * T, K, 2] (column, row) and
    their shift from where the frame shows them, in whole pixels."""
    moved = project(torch.as_tensor(places.reshape(-1, 2), dtype=torch.float64), size=size).numpy()
    moved = moved.reshape(-1, len(blobs), 2)
    start = np.stack([blob.centroid for blob in blobs])
    return moved, np.rint(moved - start[None]).astype(np.int64)


def _paste(
    frames: np.ndarray,
    blob: Blob,
    shift: np.ndarray,
    w: int,
    h: int,
    only: np.ndarray | None = None,
    under_arm: bool = False,
) -> None:
    """``blob``'s pixels into ``frames`` [F, H * W, 3], moved by ``shift`` [F, 2] (columns, rows), in the
    frames where ``only`` [F] is true (all without it); ``under_arm``: not where a frame shows the arm."""
    rows = blob.rows[None] + shift[:, 1:]
    cols = blob.cols[None] + shift[:, :1]
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    if only is not None:
        inside &= only[:, None]
    pixel = np.where(inside, rows * w + cols, 0)
    if under_arm:
        inside &= ~dark_grey(frames[np.arange(len(frames))[:, None], pixel])
    frame_of, which = np.nonzero(inside)
    frames[frame_of, pixel[frame_of, which]] = blob.colours[which]


def _compose_with_arm(
    last: np.ndarray,
    blobs: list[Blob],
    places: np.ndarray,
    drawn: np.ndarray,
    arm: ArmMemory,
    ends: np.ndarray,
) -> np.ndarray:
    b, t, h, w, _ = drawn.shape
    floor = arm.floor.numpy() > 0.5
    covered = arm_mask(last, floor).astype(np.uint8)
    for blob in blobs:
        covered[blob.rows, blob.cols] = 1
    hidden = cv2.dilate(covered, np.ones((3, 3), np.uint8))  # and their anti-aliased edges
    table = cv2.inpaint(np.ascontiguousarray(last), hidden, 3, cv2.INPAINT_TELEA).reshape(h * w, 3)
    frames = drawn.reshape(b * t, h * w, 3)
    on_table = np.flatnonzero(~floor.reshape(-1))
    frames[:, on_table] = table[on_table]
    index, rgb, finger_row = arm.draw(ends.reshape(b * t, 2), h)
    if blobs:
        moved, shift = _on_image(blobs, places, h)
        in_front = moved[:, :, 1] > finger_row[:, None]  # nearer the camera than the finger
        order = np.argsort(moved[:, :, 1].mean(0))  # far objects first
        for k in order:
            _paste(frames, blobs[k], shift[:, k], w, h, ~in_front[:, k])
    frame_of, which = np.nonzero(index >= 0)
    frames[frame_of, index[frame_of, which]] = rgb[frame_of, which]
    if blobs:
        for k in order:
            _paste(frames, blobs[k], shift[:, k], w, h, in_front[:, k])
    return drawn


def objects_state(blobs: list[Blob]) -> tuple[Tensor, Tensor]:
    """Table positions [1, K, 2] and sizes [1, K] of ``blobs``, float32."""
    if not blobs:
        return torch.zeros(1, 0, 2), torch.zeros(1, 0)
    xy = torch.as_tensor(np.stack([b.xy for b in blobs]), dtype=torch.float32)[None]
    return xy, torch.tensor([[b.size for b in blobs]], dtype=torch.float32)


def predict_objects(
    response: PushResponse,
    last: np.ndarray,
    actions: np.ndarray,
    drawn: np.ndarray,
    arm: ArmMemory | None = None,
    earlier: list[np.ndarray] | None = None,
) -> np.ndarray:
    """The pixel model's frames ``drawn`` uint8 [B, T, H, W, 3] after pushes ``actions`` [B, T, 4] from
    ``last`` uint8 [H, W, 3], with the objects of ``last`` moved by ``response`` (and the arm drawn from the
    ``arm`` memory, where given); ``earlier`` frames (newest first) complete what the arm hides in ``last``."""
    blobs = complete_objects(find_objects(last), last, earlier or [])
    xy, size = objects_state(blobs)
    b = len(actions)
    dtype = next(response.parameters()).dtype
    acts = torch.as_tensor(np.asarray(actions, np.float32)).to(dtype)
    with torch.inference_mode():
        places = response.rollout(xy.to(dtype).expand(b, -1, -1), size.to(dtype).expand(b, -1), acts)
    ends = None if arm is None else push_ends(torch.as_tensor(np.asarray(actions, np.float64)))[1].numpy()
    return compose(last, blobs, places.double().numpy(), drawn, arm, ends)


# ---- learning the response from the video dataset -----------------------------------------------------

MATCH_PX = 5.0  # an object of the state is the region whose centroid is nearest its image, within this


@dataclass(frozen=True)
class ResponseExamples:
    """Objects the pusher could reach, as the frame before a push shows them, and how far the push moved
    each in truth (the clips' states): ``xy`` [N, 2], ``size`` [N], ``actions`` [N, 4], ``moved`` [N, 2]."""

    xy: np.ndarray
    size: np.ndarray
    actions: np.ndarray
    moved: np.ndarray

    def __len__(self) -> int:
        return len(self.xy)


def response_examples(images: np.ndarray, states: np.ndarray, actions: np.ndarray) -> ResponseExamples:
    """From clips (``images`` uint8 [N, T+1, H, W, 3], ``states`` [N, T+1, 14], ``actions`` [N, T, 4]):
    each object found in a frame, matched to the state's object whose image is nearest, with that object's
    true displacement by the next push; only those within the push's reach (the others do not move, which
    the layer knows without learning it)."""
    from common.domains.arrange import N_SLOTS

    xy, size, acts, moved = [], [], [], []
    n, steps = actions.shape[:2]
    for i in range(n):
        present = 2 + int(states[i, 0, -1])
        for t in range(steps):
            blobs = find_objects(images[i, t])
            if not blobs:
                continue
            slots = states[i, t, : 2 * N_SLOTS].reshape(N_SLOTS, 2)[:present]
            on_image = project(torch.as_tensor(slots, dtype=torch.float64), size=images.shape[2]).numpy()
            centroids = np.stack([b.centroid for b in blobs])
            gap = np.linalg.norm(on_image[:, None] - centroids[None], axis=-1)  # [slots, blobs]
            for slot in range(present):
                k = int(gap[slot].argmin())
                if gap[slot, k] > MATCH_PX or int(gap[:, k].argmin()) != slot:
                    continue
                xy.append(blobs[k].xy)
                size.append(blobs[k].size)
                acts.append(actions[i, t])
                after = states[i, t + 1, 2 * slot : 2 * slot + 2]
                moved.append(after - slots[slot])
    x = ResponseExamples(
        np.asarray(xy, np.float32).reshape(-1, 2),
        np.asarray(size, np.float32),
        np.asarray(acts, np.float32).reshape(-1, 4),
        np.asarray(moved, np.float32).reshape(-1, 2),
    )
    _, reach, _, _ = response_features(
        torch.from_numpy(x.xy)[:, None], torch.from_numpy(x.size)[:, None], torch.from_numpy(x.actions)
    )
    keep = reach[:, 0].numpy()
    return ResponseExamples(x.xy[keep], x.size[keep], x.actions[keep], x.moved[keep])


def response_error(response: PushResponse, examples: ResponseExamples) -> tuple[float, float]:
    """Median distance (m) between the predicted and the true place of the examples' objects, and the same
    for leaving them where they were (the baseline)."""
    with torch.inference_mode():
        d = response.displacement(
            torch.from_numpy(examples.xy)[:, None],
            torch.from_numpy(examples.size)[:, None],
            torch.from_numpy(examples.actions),
        )[:, 0].numpy()
    return float(np.median(np.linalg.norm(d - examples.moved, axis=1))), float(
        np.median(np.linalg.norm(examples.moved, axis=1))
    )


def train_response(
    response: PushResponse,
    examples: ResponseExamples,
    iterations: int = 3000,
    batch: int = 256,
    lr: float = 3e-3,
    seed: int = 0,
) -> list[float]:
    """Fit ``response`` to ``examples`` (Huber loss on the displacement, in cm); returns the loss every
    100 iterations."""
    if not len(examples):
        raise ValueError("no objects within a push's reach in these clips")
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(response.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iterations, eta_min=lr / 10)
    xy, size = torch.from_numpy(examples.xy), torch.from_numpy(examples.size)
    acts, moved = torch.from_numpy(examples.actions), torch.from_numpy(examples.moved)
    losses = []
    response.train()
    for it in range(iterations):
        i = torch.from_numpy(rng.integers(len(examples), size=batch))
        d = response.displacement(xy[i, None], size[i, None], acts[i])[:, 0]
        loss = nn.functional.huber_loss(d * 100, moved[i] * 100, delta=1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        schedule.step()
        if it % 100 == 0:
            losses.append(loss.item())
    response.eval()
    return losses
