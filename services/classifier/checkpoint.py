"""Checkpoint files, written atomically and read without unpickling.

- Classifier checkpoint (what the service loads): one ``.safetensors`` file, the parameters as tensors and
  a JSON document under the metadata key ``"flo"`` (format, net and inner-loop config, threshold, dataset
  version, training config, iteration). A net meta-trained with learned step sizes also holds
  ``inner_lr/<parameter>`` tensors, used in place of the inner-loop config's scalar rate.
- Training state (resume after an interrupt): ``torch.save`` of a dict of tensors and plain values, read
  back with ``torch.load(weights_only=True)``; RNG states that are not tensors are stored as JSON strings.

Every write goes through ``common.files.atomic_path``: a temporary file in the destination's directory,
moved into place with ``os.replace``, so a crash mid-write leaves the previous file intact.
"""

from __future__ import annotations

import json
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


def save_tensors(
    path: str | Path,
    tensors: dict[str, Tensor],
    meta: dict[str, Any],
    kind: str = FORMAT,
    dtype: torch.dtype = torch.float32,
) -> Path:
    """Tensors plus a JSON metadata document in one safetensors file. ``dtype`` float16 halves a file that is
    shipped (the loaders' ``load_state_dict`` casts back to the modules' float32)."""
    doc = {"format": kind, "format_version": FORMAT_VERSION, **meta}
    flat = {k: v.detach().to("cpu", dtype).contiguous() for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        save_file(flat, tmp, metadata={META_KEY: json.dumps(doc)})
    return Path(path)


def load_tensors(path: str | Path, kind: str = FORMAT) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Inverse of ``save_tensors``; refuses files of another format or a newer version."""
    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get(META_KEY)
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (OSError, RuntimeError, SafetensorError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from e
    if raw is None:
        raise CheckpointError(f"{path}: no '{META_KEY}' metadata; not a {kind} checkpoint")
    meta = json.loads(raw)
    if meta.get("format") != kind:
        raise CheckpointError(f"{path}: format {meta.get('format')!r}, expected {kind!r}")
    if int(meta.get("format_version", -1)) > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format version {meta['format_version']} is newer than {FORMAT_VERSION}"
        )
    return tensors, meta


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
