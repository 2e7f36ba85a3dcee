"""The planner's action-conditioned video-prediction model: from context frames and a sequence of pushes,
the frames that follow.

A frame is cut into 8x8-pixel patches, 64 tokens on an 8x8 grid. One step, per token unless said:

- the last frame's patch goes through a linear encoder;
- the push goes through an "action map": a learned embedding of the token's position plus the push's
  start, end and vector, two layers deep, so a token can tell whether the arm or the pushed object will
  cover it (the camera is fixed, so positions can be learned outright);
- a token-mixing layer (a learned 64x64 matrix, as in MLP-Mixer) reaches across the whole frame, and a
  GRU per token carries a state from step to step (what the arm hid, what was pushed where);
- a decoder gives each pixel generated RGB and two masks: one mixes the last frame with the latest true
  frame (the context's newest, SNA's background source), the other mixes the result with the generated
  pixels.

With ``carry``, pixels of the last frame are carried along the push's image before the masks: each pixel says
how much of it the push carries (an object in the arm's way) and how far, as a share of the push, and is
moved there whole, so that a pushed object keeps its own pixels at its new place (:meth:`VideoModel._carry`).

Most of a frame does not change after a push, and the masks copy it exactly; that is what beats copying the
last frame, which is wrong wherever the arm or an object moved. The true frame brings back what the arm
covered in a predicted frame, which the last frame has lost (without it, objects the arm passed over faded
from step to step). The masks start near zero, so a fresh model is close to copying the last frame. Steps
are predicted autoregressively (each prediction is the next step's input), as the planner uses them.

The design is set by the speed budget: the planner's CEM predicts ~200 candidates x 3-5 steps x 3
iterations per replanning step, so a frame must cost about 0.5 ms at batch 200 on one thread (``benchmark``
measures it). A convolutional U-Net at 8-64 px with a mask decoder cost about 3 ms a frame on our two-core
machines, four times this model measured beside it, and mostly in memory traffic rather than arithmetic.
Here every layer is a matrix product over tokens, a large batch runs in chunks of ``CHUNK`` candidates so
that its activations stay in cache, and patches are channel-major (colour, row, column), so the masks
broadcast over colours without a copy.

Images here are float32 [B, 3, H, W] in [0, 1] (``services.classifier.model.to_input`` of uint8 frames),
what the goal classifiers take; :func:`predict_images` is the uint8 wrapper the planner calls.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from common.domains import IMAGE_SIZE
from common.domains.arrange_pixels import CAMERA_FOVY, CAMERA_POS, CAMERA_UP  # noqa: F401 (re-exported for tests)
from services.classifier.checkpoint import CheckpointError, load_tensors, save_tensors
from services.planner.objects import (
    ArmMemory,
    PushResponse,
    predict_objects,
    project,
    push_ends,
)
from services.planner.video_data import PUSH_LENGTH, PUSH_REACH

VIDEO_FORMAT = "flo-video-model"
CHECKPOINT_FILE = "video.safetensors"
ACTION_DIM = 4
PUSH_FEATURES = 6  # start, end and vector of a push (push_features)
CHUNK = 40  # candidates per forward pass at inference: larger batches fall out of cache and run slower
MASK_BIAS = -3.0  # initial mask logits: a fresh model copies ~90% of the last frame
CARRY_BIAS = 0.0  # initial logit of a pixel in the push's way being carried: half of it, at first
# Geometry of a pixel against the push, on the image (:func:`push_geometry`): distances across the push's line
# are in units of CARRY_REACH pixels, about an object's half width plus the pusher's radius at 64 px.
CARRY_REACH = 4.0
GEOMETRY_FEATURES = 3
PIXEL_FEATURES = GEOMETRY_FEATURES + 4  # and the pixel's colour and saturation (max - min of its RGB)
# The prior on how far a carried pixel goes (:meth:`VideoModel.carry_shares`), in whole pushes: an object ends
# ``video_data.CONTACT`` (3.5 cm of a 10 cm push) ahead of the pusher's end; the spread is about one step.
CARRY_CONTACT = 0.35
CARRY_SPREAD = 0.2
# Only pixels in the push's way may be carried: from CARRY_FROM to CARRY_TO of the way along it (a pixel
# the pusher starts on is carried; one past the end is not) and within CARRY_WIDTH (in CARRY_REACH) of its
# line, all three learned from these. The edges are linear ramps over CARRY_EDGE (along) and
# 1 / WAY_ACROSS_RAMP (across), so nothing at all is carried outside them, and planning computes the carry
# in a window around the way. Without the gate, carrying what is outside the push's way blurred every
# object, and a fresh model learned to carry nothing (docs/design-notes.md).
CARRY_FROM = -0.3
CARRY_TO = 1.2
CARRY_WIDTH = 1.0
CARRY_EDGE = 0.1
WAY_ACROSS_RAMP = 4.0  # the across ramp rises from 0 to 1 over 1/4 of CARRY_REACH
GEOMETRY_HIDDEN = 16


@dataclass(frozen=True)
class VideoModelConfig:
    """Architecture of the video model (widths are per token)."""

    patch: int = 8
    """Patch side in pixels; the image is a grid of (image_size / patch)^2 tokens."""
    width: int = 80
    """Features of the encoded frame and of the action map."""
    hidden: int = 64
    """The recurrent state."""
    action_width: int = 64
    """Hidden layer of the action map."""
    decoder: int = 96
    """Hidden layer of the decoder."""
    carry: int = 0
    """How far a carried pixel may move: 1/carry, 2/carry ... of the push's length on the image (0: nothing
    is carried, the model of 2026-12-16). See :meth:`VideoModel._carry`."""
    objects: int = 0
    """Hidden width of the object layer's push response (:mod:`services.planner.objects`): objects found by
    colour in the newest context frame are moved whole by it and pasted over the predicted frames (0: none,
    the pixels alone: the model shipped until 2026-12-23)."""
    shove: bool = False
    """With ``objects``: an object that a pushed one would overlap is pushed out of its way
    (:func:`services.planner.objects.separate`)."""
    arm: int = 0
    """With ``objects``: cells of the object layer's arm memory (:class:`services.planner.objects.ArmMemory`;
    576 covers the pusher's reach in 2 cm cells), which then draws the arm and keeps the pixel model's frame
    only on the floor (0: the pixel model draws the arm)."""
    image_size: int = IMAGE_SIZE

    @property
    def grid(self) -> int:
        return self.image_size // self.patch

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> VideoModelConfig:
        unknown = sorted(set(doc) - {f.name for f in fields(cls)})
        if unknown:  # e.g. "shifts", the copies that ``carry`` replaced (2026-12-23)
            raise CheckpointError(f"a video model with settings this code does not have: {unknown}")
        return cls(**doc)


TOP_Z = 0.03  # m: about the height of the objects' tops, which is what the camera sees of them


def push_on_image(actions: Tensor, size: int) -> tuple[Tensor, Tensor, Tensor]:
    """[B, 4] pushes -> the push's start and end on the image, [B, 2] each (column, row in pixels from the
    top left corner), at the height of the objects' tops (pinhole projection of the env's camera), and its
    length on the table [B], in whole pushes (the env clips a push's end to the table)."""
    start, end = push_ends(actions)
    return project(start, TOP_Z, size), project(end, TOP_Z, size), (end - start).norm(dim=1) / PUSH_LENGTH


def push_geometry(
    actions: Tensor, size: int, origin: Tensor | None = None, window: int | None = None
) -> tuple[Tensor, Tensor]:
    """[B, 4] pushes -> each pixel's place against the push on the image, [B, 3, W, W]: how far along it (0
    at its start, 1 at its end), how far across its line (in CARRY_REACH pixels) and the push's length on the
    table (in whole pushes); and the push's vector on the image [B, 2] (columns, rows). The pixels are the
    whole image (W = size), or a ``window`` of W pixels from ``origin`` [B, 2] (column, row) per push."""
    start, end, table_length = push_on_image(actions, size)
    vector = end - start
    length = vector.norm(dim=1, keepdim=True).clamp_min(1e-3)
    along_unit = vector / length
    w = size if window is None else window
    offsets = torch.arange(w, dtype=actions.dtype) + 0.5
    corner = start.new_zeros(len(actions), 2) if origin is None else origin.to(actions.dtype)
    dx = offsets.view(1, 1, w) + (corner[:, 0] - start[:, 0]).view(-1, 1, 1)
    dy = offsets.view(1, w, 1) + (corner[:, 1] - start[:, 1]).view(-1, 1, 1)
    ux, uy = along_unit[:, 0].view(-1, 1, 1), along_unit[:, 1].view(-1, 1, 1)
    along = (dx * ux + dy * uy) / length.view(-1, 1, 1)
    across = (dy * ux - dx * uy) / CARRY_REACH
    return torch.stack([along, across, table_length.view(-1, 1, 1).expand_as(along)], 1), vector


def push_features(actions: Tensor) -> Tensor:
    """[..., 4] arrangement actions -> [..., 6]: the push's start and end on the table (in units of the push
    reach, as the env clips the end) and its vector. The end is given outright because the arm's pose after
    a push is a function of it."""
    start, vector = actions[..., :2], actions[..., 2:]
    end = (start + vector * (PUSH_LENGTH / PUSH_REACH)).clamp(-1.0, 1.0)
    return torch.cat([start, end, vector], -1)


def to_tokens(frames: Tensor, patch: int) -> Tensor:
    """Images [B, 3, H, W] -> tokens [N, B, 3 * patch^2]: N patches row-major, token-major (see
    :class:`VideoModel`), each patch channel-major."""
    b, c, h, w = frames.shape
    x = frames.reshape(b, c, h // patch, patch, w // patch, patch).permute(2, 4, 0, 1, 3, 5)
    return x.reshape((h // patch) * (w // patch), b, c * patch * patch)


def from_tokens(tokens: Tensor, patch: int, size: int, channels: int = 3) -> Tensor:
    """Inverse of :func:`to_tokens`: [N, B, channels * patch^2] -> [B, channels, size, size]."""
    g, b = size // patch, tokens.shape[1]
    x = tokens.reshape(g, g, b, channels, patch, patch).permute(2, 3, 0, 4, 1, 5)
    return x.reshape(b, channels, size, size)


def _window(images: Tensor, origin: Tensor, w: int) -> Tensor:
    """[B, C, H, W] -> [B, C, w, w]: each image's window from its ``origin`` [B, 2] (column, row)."""
    b = images.shape[0]
    rows = origin[:, 1:] + torch.arange(w)
    cols = origin[:, :1] + torch.arange(w)
    return images[torch.arange(b).view(b, 1, 1), :, rows.unsqueeze(2), cols.unsqueeze(1)].permute(0, 3, 1, 2)


class TokenMix(nn.Module):
    """A learned linear map across tokens, the same for every feature (MLP-Mixer's token mixing)."""

    def __init__(self, tokens: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(tokens)
        self.weight = nn.Parameter(torch.empty(tokens, tokens).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(tokens, 1))

    def forward(self, x: Tensor) -> Tensor:  # [N, B, F], token-major: one matrix product, no copies
        n = x.shape[0]
        return torch.addmm(self.bias, self.weight, x.reshape(n, -1)).view_as(x)


class VideoModel(nn.Module):
    """See the module docstring; :meth:`rollout` is the whole model, :meth:`step` one frame.

    Inside, tensors are token-major, [tokens, batch, features]: per-token layers are matrix products over
    rows either way, and token mixing is then one matrix product without a transpose."""

    def __init__(self, config: VideoModelConfig = VideoModelConfig()) -> None:
        super().__init__()
        if config.image_size % config.patch:
            raise ValueError(f"image size {config.image_size} is not a multiple of the patch {config.patch}")
        self.config = config
        tokens, pixels = config.grid**2, config.patch**2
        w, hid, aw, dec = config.width, config.hidden, config.action_width, config.decoder
        self.encode = nn.Linear(3 * pixels, w)
        self.position = nn.Parameter(torch.randn(tokens, 1, aw) * 0.5)
        self.action_in = nn.Linear(PUSH_FEATURES, aw)
        self.action_out = nn.Linear(aw, w)
        self.mix_in = TokenMix(tokens)
        self.input_gru = nn.Linear(w, 3 * hid)  # update and reset gates, candidate: the input's part
        self.state_gates = nn.Linear(hid, 2 * hid, bias=False)
        self.state_candidate = nn.Linear(hid, hid, bias=False)
        self.mix_state = TokenMix(tokens)
        self.decode_state = nn.Linear(hid, dec)
        self.decode_frame = nn.Linear(w, dec, bias=False)
        self.generate = nn.Linear(dec, 3 * pixels)
        self.mask = nn.Linear(dec, pixels)
        self.background = nn.Linear(dec, pixels)
        nn.init.constant_(self.mask.bias, MASK_BIAS)
        nn.init.constant_(self.background.bias, MASK_BIAS)
        if config.carry:
            # the logit of each pixel being carried and the token's logits over how far (k / carry of the
            # push), from the decoder (what is there), plus a small per-pixel net on where the pixel is
            # against the push and on its colour (named for the geometry alone, which it first had)
            self.carry_decode = nn.Linear(dec, pixels + config.carry)
            nn.init.zeros_(self.carry_decode.weight)
            nn.init.zeros_(self.carry_decode.bias)
            self.carry_geometry = nn.Sequential(
                nn.Linear(PIXEL_FEATURES, GEOMETRY_HIDDEN),
                nn.ReLU(),
                nn.Linear(GEOMETRY_HIDDEN, config.carry + 1),
            )
            out_layer = cast(nn.Linear, self.carry_geometry[2])
            nn.init.zeros_(out_layer.weight)
            with torch.no_grad():
                out_layer.bias.zero_()[0] = CARRY_BIAS
            self.carry_way = nn.Parameter(torch.tensor([CARRY_FROM, CARRY_TO, CARRY_WIDTH]))
            self.carry_contact = nn.Parameter(torch.tensor(CARRY_CONTACT))
            self.carry_spread = nn.Parameter(torch.tensor(CARRY_SPREAD))
        if config.objects:
            self.object_response = PushResponse(config.objects, config.shove)
        if config.arm:
            if not config.objects:
                raise ValueError("the arm memory is part of the object layer: give objects too")
            self.arm_memory = ArmMemory(config.arm, config.image_size)

    def with_pixel_dtype(self, dtype: torch.dtype) -> VideoModel:
        """This model, its pixel layers cast to ``dtype`` (bfloat16 for the planner's candidates) and its
        object layer kept exactly as it is: bfloat16 would step table positions by ~1 mm, and casting back
        does not restore what the rounding took."""
        layer = {
            name: {k: v.clone() for k, v in getattr(self, name).state_dict().items()}
            for name in ("object_response", "arm_memory")
            if hasattr(self, name)
        }
        self.to(dtype)
        for name, weights in layer.items():
            getattr(self, name).float().load_state_dict(weights)
        return self

    def initial_state(self, batch: int) -> Tensor:
        return self.position.new_zeros(self.config.grid**2, batch, self.config.hidden)

    def step(
        self, last: Tensor, observed: Tensor, action: Tensor, state: Tensor, out: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Tokens of the frame after ``action`` [B, 4] from tokens of ``last`` [N, B, 3 * patch^2] and of the
        latest true frame ``observed`` (written into ``out`` when given: no copy to stack the steps); returns
        them and the next state."""
        n, b, _ = last.shape
        hid, pixels = self.config.hidden, self.config.patch**2
        frame = F.relu(self.encode(last))
        push = F.relu(self.position + self.action_in(push_features(action)))
        z = F.relu(frame + self.action_out(push))
        z = z + F.relu(self.mix_in(z))
        zin = self.input_gru(z)
        update, reset = torch.sigmoid(zin[..., : 2 * hid] + self.state_gates(state)).chunk(2, -1)
        candidate = torch.tanh(zin[..., 2 * hid :] + self.state_candidate(reset * state))
        state = torch.lerp(state, candidate, update)
        s = state + F.relu(self.mix_state(state))
        d = F.relu(self.decode_state(s) + self.decode_frame(frame))
        generated = torch.sigmoid(self.generate(d)).view(n, b, 3, pixels)
        mask = torch.sigmoid(self.mask(d)).view(n, b, 1, pixels)
        keep = torch.sigmoid(self.background(d)).view(n, b, 1, pixels)
        moved = last.view(n, b, 3, pixels)
        if self.config.carry:
            moved = self._carry(moved, action, d)
        base = torch.lerp(moved, observed.view(n, b, 3, pixels), keep)
        if out is None:
            return torch.lerp(base, generated, mask).view(n, b, 3 * pixels), state
        torch.lerp(base, generated, mask, out=out.view(n, b, 3, pixels))
        return out, state

    def _carry(self, last: Tensor, action: Tensor, d: Tensor) -> Tensor:
        """``last`` [N, B, 3, P] with copies of the pixels the push carries laid over it where they land (the
        shares from :meth:`carry_shares`; alpha compositing), before the masks. The frame is left as it is
        where a pixel was carried from: what shows there once the object has gone is for the masks to draw,
        so that carrying the table over the table costs nothing. (With generated pixels put where a pixel
        left, and with the copies laid over the masks' frame instead, a fresh carry learned to carry nothing
        at all: docs/design-notes.md.) Nothing comes in from outside the frame."""
        n, b, _, pixels = last.shape
        k, size, p = self.config.carry, self.config.image_size, self.config.patch
        image = from_tokens(last.reshape(n, b, 3 * pixels), p, size)
        start, end, _ = push_on_image(action.float(), size)
        fractions = torch.arange(1, k + 1, dtype=torch.float32) / k
        shift = (
            (fractions.view(1, k, 1) * (end - start).view(b, 1, 2)).round().long()
        )  # [B, k, 2]: cols, rows
        margin = int(shift.abs().max()) + 1
        if torch.is_grad_enabled():  # in training: the whole frame, every copy in one gather
            moving, _ = self.carry_shares(image, action, d)
            padded = size + 2 * margin
            source = F.pad(torch.cat([image, torch.ones_like(image[:, :1])], 1), (margin,) * 4)
            moving = F.pad(moving, (margin,) * 4)
            top, left = margin - shift[..., 1], margin - shift[..., 0]
            grid = torch.arange(size).view(size, 1) * padded + torch.arange(size).view(1, size)
            index = ((top * padded + left).view(b, k, 1, 1) + grid).view(b, k, 1, size * size)
            colours = source.flatten(2).unsqueeze(1).expand(b, k, 4, padded * padded)
            shares = moving.flatten(2).unsqueeze(2).gather(3, index)
            moved = (shares * colours.gather(3, index.expand(b, k, 4, size * size))).sum(1)
            moved = moved.view(b, 4, size, size)
        else:
            # planning: only the window around the push's way (outside it nothing is carried, ~1/5 of the
            # frame), each copy added where it lands, one candidate and step at a time
            origin, w = self._way_window(start, end - start)
            window = _window(image, origin, w)
            moving, _ = self.carry_shares(window, action, d, origin)
            source = torch.cat([window, torch.ones_like(window[:, :1])], 1)
            landed = image.new_zeros(b, 4, size + 2 * margin, size + 2 * margin)
            corner, steps = (origin + margin).tolist(), shift.tolist()
            for i in range(b):
                for j in range(k):
                    row, col = corner[i][1] + steps[i][j][1], corner[i][0] + steps[i][j][0]
                    landed[i, :, row : row + w, col : col + w].addcmul_(moving[i, j : j + 1], source[i])
            moved = landed[:, :, margin : margin + size, margin : margin + size]
        colour, cover = moved[:, :3], moved[:, 3:]
        # where carried pixels pile up (cover > 1), their colours are averaged
        scale = 1.0 / cover.clamp_min(1.0)
        out = colour * scale + (1.0 - cover * scale) * image
        return to_tokens(out.contiguous(), p).view(n, b, 3, pixels)

    def _way_window(self, start: Tensor, vector: Tensor) -> tuple[Tensor, int]:
        """The smallest square window, the same size for every push, that holds each push's way (where
        :meth:`carry_shares` may carry anything): its top left corners [B, 2] (column, row) and its side."""
        size = self.config.image_size
        lo, hi, width = self.carry_way.detach().float().tolist()
        across = (abs(width) + 0.25 / WAY_ACROSS_RAMP) * CARRY_REACH  # pixels, to where the ramp ends
        normal = torch.stack([-vector[:, 1], vector[:, 0]], 1) / vector.norm(dim=1, keepdim=True).clamp_min(
            1e-3
        )
        ends = [start + a * vector for a in (lo - CARRY_EDGE / 2, hi + CARRY_EDGE / 2)]
        corners = torch.stack([e + sign * across * normal for e in ends for sign in (-1.0, 1.0)], 1)
        low = corners.amin(1).floor().long() - 1
        high = corners.amax(1).ceil().long() + 1
        w = min(size, int((high - low).max()))
        return low.clamp(0, size - w), w

    def carry_shares(
        self, image: Tensor, action: Tensor, d: Tensor, origin: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """The share of each pixel of the last frame ``image`` [B, 3, W, W] the push ``action`` [B, 4] carries
        by each step, 1/k ... k/k of the push (k = ``carry``): [B, k, W, W], and the push on the image [B, 2]
        (columns, rows). ``image`` is the whole frame, or a window of it from ``origin`` [B, 2] (column, row).

        A pixel is carried by a share c and, of that, by each step with softmax weights; both come from the
        decoder's ``d`` [N, B, decoder] (per pixel for c, per token for the steps) plus a small net, per pixel,
        on where the pixel is against the push and what colour it is (objects are saturated, the table and
        arm grey). Only pixels in the push's way are carried: c is gated by ramps, 0 to 1, on how far along
        the push a pixel is (``carry_way`` from and to, learned) and how far across it (its width).

        How far a pixel goes starts from a prior with two learned numbers: an object ahead of the pusher
        ends ``carry_contact`` (in whole pushes) ahead of the push's end, so a pixel ``along`` of the way is
        moved by 1 - along + carry_contact of the push, within about ``carry_spread``."""
        b, w = image.shape[0], image.shape[-1]
        k, size, p, g, pixels = (
            self.config.carry,
            self.config.image_size,
            self.config.patch,
            self.config.grid,
            self.config.patch**2,
        )
        geometry, vector = push_geometry(action.float(), size, origin, w)  # float32 even in a bfloat16 model
        # all in image layout [B, C, W, W]: the per-pixel net as two 1x1 convolutions (matrix products over
        # whole rows of pixels), and a softmax over channels, many times faster than one over a last
        # dimension of k
        first, second = cast(nn.Linear, self.carry_geometry[0]), cast(nn.Linear, self.carry_geometry[2])
        saturation = image.amax(1, keepdim=True) - image.amin(1, keepdim=True)
        features = torch.cat([geometry.to(d.dtype), image, saturation], 1).flatten(2)
        hidden = torch.matmul(first.weight, features).add_(first.bias.view(-1, 1))
        logits = (
            torch.matmul(second.weight, hidden.relu_()).add_(second.bias.view(-1, 1)).view(b, k + 1, w, w)
        )
        decoded = self.carry_decode(d)
        own = from_tokens(decoded[..., :pixels].contiguous(), p, size, channels=1)
        per_token = decoded[..., pixels:].permute(1, 2, 0).reshape(b, k, g, g)
        if origin is None:
            token_steps = per_token.repeat_interleave(p, 2).repeat_interleave(p, 3)
        else:
            own = _window(own, origin, w)
            rows = (origin[:, 1:] + torch.arange(w)) // p
            cols = (origin[:, :1] + torch.arange(w)) // p
            token_steps = per_token[torch.arange(b).view(b, 1, 1), :, rows.unsqueeze(2), cols.unsqueeze(1)]
            token_steps = token_steps.permute(0, 3, 1, 2)
        along, across = geometry[:, :1].to(d.dtype), geometry[:, 1:2].to(d.dtype)
        lo, hi, width = self.carry_way.to(d.dtype)
        in_way = (
            ((along - lo) / CARRY_EDGE + 0.5).clamp(0.0, 1.0)
            * ((hi - along) / CARRY_EDGE + 0.5).clamp(0.0, 1.0)
            * ((width - across.abs()) * WAY_ACROSS_RAMP + 0.5).clamp(0.0, 1.0)
        )
        # a push under a pixel long on the image carries nothing: its steps would lay pixels on themselves
        moves = (vector.norm(dim=1) >= 1.0).to(d.dtype).view(b, 1, 1, 1)
        carried = (in_way * moves) * torch.sigmoid(logits[:, :1] + own)
        fractions = (torch.arange(1, k + 1, dtype=torch.float32) / k).to(d.dtype).view(1, k, 1, 1)
        length = geometry[:, 2:].to(d.dtype)  # in whole pushes
        expected = (1.0 - along + self.carry_contact / length.clamp_min(0.1)).clamp(0.0, 1.0)
        prior = -((fractions - expected) / (self.carry_spread.abs() + 1e-3)).square()
        steps = logits[:, 1:] + token_steps + prior
        return carried * torch.softmax(steps, dim=1), vector

    def rollout_tokens(self, context: Tensor, actions: Tensor) -> Tensor:
        """Context tokens [C, N, B, 3 * patch^2] and pushes [B, C - 1 + T, 4] -> tokens [C - 1 + T, N, B, ...]
        of the frame after every push (see :meth:`rollout_all`)."""
        c, b = context.shape[0], context.shape[2]
        if c < 1 or actions.shape[0] != b or actions.shape[1] < c - 1 or actions.shape[-1] != ACTION_DIM:
            raise ValueError(
                f"need >= 1 context frame and pushes [B, >= C - 1, 4] for its batch of {b}, "
                f"got {c} frames and pushes {list(actions.shape)}"
            )
        last, state = context[0], self.initial_state(b)
        if torch.is_grad_enabled():  # autograd cannot track writes into one buffer
            out = []
            for t in range(actions.shape[1]):
                predicted, state = self.step(last, context[min(t, c - 1)], actions[:, t], state)
                out.append(predicted)
                last = context[t + 1] if t + 1 < c else predicted
            return torch.stack(out)
        frames = last.new_empty(actions.shape[1], *last.shape)
        for t in range(actions.shape[1]):
            _, state = self.step(last, context[min(t, c - 1)], actions[:, t], state, out=frames[t])
            last = context[t + 1] if t + 1 < c else frames[t]
        return frames

    def rollout_all(self, frames: Tensor, actions: Tensor) -> Tensor:
        """Frames [B, C, 3, H, W] (C >= 1 context frames in [0, 1], oldest first) and pushes [B, C - 1 + T, 4]
        (the C - 1 between the context frames, then the T to predict) -> [B, C - 1 + T, 3, H, W]: the frame
        after every push. The first C - 1 are one-step predictions of context frames (each step's input is
        the true frame there); the last T are autoregressive (each prediction is the next step's input)."""
        b, c = frames.shape[:2]
        p, size = self.config.patch, self.config.image_size
        context = to_tokens(frames.transpose(0, 1).flatten(0, 1), p).unflatten(1, (c, b)).transpose(0, 1)
        tokens = self.rollout_tokens(context, actions)
        k = tokens.shape[0]
        return from_tokens(tokens.transpose(0, 1).flatten(1, 2), p, size).unflatten(0, (k, b)).transpose(0, 1)

    def rollout(self, frames: Tensor, actions: Tensor) -> Tensor:
        """Like :meth:`rollout_all`, only the T predicted frames: [B, T, 3, H, W]."""
        return self.rollout_all(frames, actions)[:, frames.shape[1] - 1 :]


def predict_images(model: VideoModel, frames: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """uint8 context frames [B, C, H, W, 3] and pushes [B, C - 1 + T, 4] -> uint8 predictions
    [B, T, H, W, 3], in chunks of ``CHUNK`` candidates (see the module docstring). Context frames that every
    candidate shares (``np.broadcast_to`` of one context, as CEM's are) are converted once. A model cast to
    bfloat16 computes in it (``scripts/video_precision.py`` measures what that costs in error)."""
    frames = np.asarray(frames)
    if frames.ndim != 5 or frames.shape[-1] != 3:
        raise ValueError(f"expected uint8 frames [B, C, H, W, 3], got shape {list(frames.shape)}")
    dtype = model.encode.weight.dtype
    acts = torch.as_tensor(np.asarray(actions, np.float32)).to(dtype)
    p, c = model.config.patch, frames.shape[1]
    shared = None
    if frames.strides[0] == 0:  # contiguous: layers take a broadcast batch for a batched product, 3x slower
        shared = _images_to_tokens(frames[:1], p).to(dtype).expand(-1, -1, min(CHUNK, len(frames)), -1)
        shared = shared.contiguous()
    out = []
    with torch.inference_mode():
        for i in range(0, len(frames), CHUNK):
            b = len(frames[i : i + CHUNK])
            if shared is None:
                context = _images_to_tokens(frames[i : i + CHUNK], p).to(dtype)
            else:
                context = shared if b == shared.shape[2] else shared[:, :, :b].contiguous()
            y = model.rollout_tokens(context, acts[i : i + CHUNK])[c - 1 :]
            # rounds (y is in [0, 1]); in float32: bfloat16 would round 255.5 (a value of 1) to 256, which wraps
            out.append(_tokens_to_images(y.float().mul_(255.0).add_(0.5).to(torch.uint8), p))
    drawn = np.concatenate(out)
    if not model.config.objects:
        return drawn
    pushes = np.asarray(actions, np.float32)[:, c - 1 :]
    response, arm = model.object_response, (model.arm_memory if model.config.arm else None)
    if shared is not None:  # one context: its objects are found once
        return predict_objects(response, frames[0, -1], pushes, drawn, arm, list(frames[0, -2::-1]))
    return np.concatenate(
        [
            predict_objects(
                response, frames[j, -1], pushes[j : j + 1], drawn[j : j + 1], arm, list(frames[j, -2::-1])
            )
            for j in range(len(frames))
        ]
    )


# Moving colour-interleaved bytes one by one is what costs here: a plain permute between images and tokens
# ran at ~0.1 ms a frame, a fifth of the model's budget. So OpenCV splits or merges the colour planes, and
# patches move as whole machine words (a row of 8 pixels of one colour is one int64), 2-3x faster.
_WORDS = {8: torch.int64, 4: torch.int32, 2: torch.int16, 1: torch.uint8}


def _word(patch: int) -> torch.dtype:
    return _WORDS[next(u for u in (8, 4, 2, 1) if patch % u == 0)]


def _images_to_tokens(images: np.ndarray, patch: int) -> Tensor:
    """uint8 images [B, C, H, W, 3] -> float tokens [C, N, B, 3 * patch^2] in [0, 1]."""
    b, c, h, w, _ = images.shape
    g, p = h // patch, patch
    planes = np.stack(cv2.split(np.ascontiguousarray(images).reshape(b * c * h, w, 3)))
    words = torch.from_numpy(planes).view(3, b, c, g, p, g, p).view(_word(p))
    # [3, B, C, gy, py, gx, px] -> [C, gy, gx, B, 3, py, px]
    tokens = words.permute(2, 3, 5, 1, 0, 4, 6).contiguous().view(torch.uint8)
    return tokens.reshape(c, g * g, b, 3 * p * p).float().div_(255.0)


def _tokens_to_images(tokens: Tensor, patch: int) -> np.ndarray:
    """uint8 tokens [T, N, B, 3 * patch^2] -> uint8 images [B, T, H, W, 3]."""
    t, n, b = tokens.shape[:3]
    g, p = math.isqrt(n), patch
    size = g * p
    words = tokens.view(t, g, g, b, 3, p, p).view(_word(p))
    # [T, gy, gx, B, 3, py, px] -> [3, B, T, gy, py, gx, px]: colour planes of every frame stacked
    planes = words.permute(4, 3, 0, 1, 5, 2, 6).contiguous().view(torch.uint8).reshape(3, b * t * size, size)
    a = planes.numpy()
    return np.asarray(cv2.merge([a[0], a[1], a[2]])).reshape(b, t, size, size, 3)


# ---- checkpoints ---------------------------------------------------------------------------------------


def save_video_model(
    path: str | Path, model: VideoModel, meta: dict[str, Any], dtype: torch.dtype = torch.float32
) -> Path:
    """The model's tensors and ``meta`` (plus its architecture under ``"model"``) in one safetensors file of
    kind ``flo-video-model``; float16 halves a shipped file."""
    doc = {**meta, "model": asdict(model.config)}
    return save_tensors(path, dict(model.state_dict()), doc, kind=VIDEO_FORMAT, dtype=dtype)


def load_video_model(path: str | Path) -> tuple[VideoModel, dict[str, Any]]:
    """A model in eval mode without gradients, and the checkpoint's metadata; CheckpointError when the
    file is not a video model."""
    tensors, meta = load_tensors(path, kind=VIDEO_FORMAT)
    model = VideoModel(VideoModelConfig.from_json(meta["model"]))
    model.load_state_dict({k: v.float() for k, v in tensors.items()})
    return model.eval().requires_grad_(False), meta


def benchmark(
    model: VideoModel, batch: int = 200, steps: int = 5, repeats: int = 5, frame: np.ndarray | None = None
) -> float:
    """Milliseconds per predicted frame (best of ``repeats``) for ``batch`` candidates of ``steps`` pushes
    from one uint8 context frame (``frame`` [H, W, 3], else noise), through :func:`predict_images`. CPU time
    of this process, so that other work on a shared machine does not count; with one torch thread, what one
    core spends. (The object layer finds no objects in noise: time it on a real frame.)"""
    rng = np.random.default_rng(0)
    size = model.config.image_size
    one = rng.integers(0, 256, (size, size, 3), dtype=np.uint8) if frame is None else frame
    frames = np.broadcast_to(one[None, None], (batch, 1, size, size, 3))
    actions = rng.uniform(-1, 1, (batch, steps, ACTION_DIM)).astype(np.float32)
    predict_images(model, frames, actions)  # warm-up: the first calls pick kernels and allocate
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        predict_images(model, frames, actions)
        best = min(best, time.process_time() - t0)
    return 1000.0 * best / (batch * steps)
