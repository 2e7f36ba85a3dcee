"""Checkpoint files, written atomically and read without unpickling.

- Classifier checkpoint (what the service loads): one ``.safetensors`` file, the parameters as tensors and
  a JSON document under the metadata key ``"flo"`` (format, net and inner-loop config, threshold, dataset
  version, training config, iteration). A net meta-trained with learned step sizes also holds
  ``inner_lr/<parameter>`` tensors, used in place of the inner-loop config's scalar rate.
- Ensemble of classifiers (``flo ensemble``): format ``flo-ensemble``, member i's tensors named ``m<i>/...``
  and each member's own metadata in the document's ``members`` list.
- Training state (resume after an interrupt): ``torch.save`` of a dict of tensors and plain values, read
  back with ``torch.load(weights_only=True)``; RNG states that are not tensors are stored as JSON strings.

Every write goes through ``common.files.atomic_path``: a temporary file in the destination's directory,
moved into place with ``os.replace``, so a crash mid-write leaves the previous file intact.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import Tensor

from common.files import atomic_path

FORMAT = "flo-classifier"
FORMAT_VERSION = 1
META_KEY = "flo"


class CheckpointError(ValueError):
    """A file is not a checkpoint this code can read."""


Q4_GROUP = 32
"""Weights per float16 scale in 4-bit storage, at most: a row whose length it does not divide gets the largest
power of two that does (8 at least)."""
Q4_MIN_ELEMENTS = 65_536
"""Smaller tensors stay float16 under ``int4`` storage: they are a small part of any file."""
Q4_SUFFIX, Q4_SCALE_SUFFIX = "#q4", "#q4scale"


def save_tensors(
    path: str | Path,
    tensors: dict[str, Tensor],
    meta: dict[str, Any],
    kind: str = FORMAT,
    dtype: torch.dtype = torch.float32,
    int4: bool = False,
) -> Path:
    """Tensors plus a JSON metadata document in one safetensors file. ``dtype`` float16 halves a file that is
    shipped (the loaders' ``load_state_dict`` casts back to the modules' float32). ``int4`` stores every matrix
    of ``Q4_MIN_ELEMENTS`` or more in 4 bits (:func:`quantize_int4`) and the rest in float16: what makes the
    autoencoders, whose first dense layer alone has 3.3M weights, fit the package. :func:`load_tensors`
    restores the 4-bit ones to float32."""
    doc = {"format": kind, "format_version": FORMAT_VERSION, **meta}
    flat: dict[str, Tensor] = {}
    for name, value in tensors.items():
        value = value.detach().to("cpu", torch.float32)
        if int4 and value.dim() == 2 and value.numel() >= Q4_MIN_ELEMENTS and _q4_group(value.shape[1]) >= 8:
            flat[name + Q4_SUFFIX], flat[name + Q4_SCALE_SUFFIX] = quantize_int4(value)
        else:
            flat[name] = value.to(torch.float16 if int4 else dtype).contiguous()
    with atomic_path(path) as tmp:
        save_file(flat, tmp, metadata={META_KEY: json.dumps(doc)})
    return Path(path)


def load_tensors(
    path: str | Path, kind: str | tuple[str, ...] = FORMAT
) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Inverse of ``save_tensors``; refuses files of a format not in ``kind`` or of a newer version."""
    kinds = (kind,) if isinstance(kind, str) else kind
    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get(META_KEY)
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (OSError, RuntimeError, SafetensorError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from e
    if raw is None:
        raise CheckpointError(f"{path}: no '{META_KEY}' metadata; not a {' or '.join(kinds)} checkpoint")
    meta = json.loads(raw)
    if meta.get("format") not in kinds:
        expected = " or ".join(repr(k) for k in kinds)
        raise CheckpointError(f"{path}: format {meta.get('format')!r}, expected {expected}")
    if int(meta.get("format_version", -1)) > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format version {meta['format_version']} is newer than {FORMAT_VERSION}"
        )
    for name in [k for k in tensors if k.endswith(Q4_SUFFIX)]:
        base = name[: -len(Q4_SUFFIX)]
        scale = tensors.pop(base + Q4_SCALE_SUFFIX, None)
        if scale is None:
            raise CheckpointError(f"{path}: 4-bit tensor {base!r} has no scales")
        tensors[base] = dequantize_int4(tensors.pop(name), scale)
    return tensors, meta


def quantize_int4(weight: Tensor) -> tuple[Tensor, Tensor]:
    """A matrix as symmetric 4-bit integers, two to a byte, with one float16 scale per group of ``Q4_GROUP``
    weights (or fewer, see there) of a row: ``(packed uint8 [rows, cols / 2], scales float16 [rows, cols / Q4_GROUP])``."""
    rows, cols = weight.shape
    group = _q4_group(cols)
    if group < 2:
        raise ValueError(f"a row of {cols} weights cannot be packed two to a byte")
    groups = weight.reshape(rows, cols // group, group)
    scale = (groups.abs().amax(dim=2, keepdim=True) / 7).to(torch.float16)
    safe = scale.float().clamp_min(torch.finfo(torch.float16).tiny)
    q = (groups / safe).round().clamp(-8, 7).to(torch.int16).reshape(rows, cols) + 8  # 0..15
    packed = (q[:, 0::2] | (q[:, 1::2] << 4)).to(torch.uint8)
    return packed.contiguous(), scale.reshape(rows, cols // group).contiguous()


def _q4_group(cols: int) -> int:
    return math.gcd(cols, Q4_GROUP)


def dequantize_int4(packed: Tensor, scale: Tensor) -> Tensor:
    rows, half = packed.shape
    if scale.dim() != 2 or scale.shape[0] != rows or (2 * half) % scale.shape[1]:
        raise CheckpointError(f"4-bit tensor of {tuple(packed.shape)} with scales of {tuple(scale.shape)}")
    as_int = packed.to(torch.int16)
    q = torch.stack([as_int & 0xF, as_int >> 4], dim=2).reshape(rows, 2 * half) - 8
    group = 2 * half // scale.shape[1]
    return (q.reshape(rows, -1, group).float() * scale.float().unsqueeze(2)).reshape(rows, 2 * half)


def save_state(path: str | Path, state: dict[str, Any]) -> Path:
    """Training state for resuming (tensors, numbers, strings, nested dicts/lists of those)."""
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    return Path(path)


def load_state(path: str | Path) -> dict[str, Any]:
    state = torch.load(Path(path), weights_only=True, map_location="cpu")
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: training state is not a dict")
    return state
