"""Typed, frozen message records with one encoding: a record is a msgpack map of its fields (arrays as the
codec's ``{dtype, shape, data}`` maps) plus ``type``, the record's name, so a stream consumer can check it."""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import numpy as np

from common import codec

R = TypeVar("R", bound="Record")


class Record:
    """Base of every wire record; subclasses are frozen dataclasses."""

    type_name: ClassVar[str] = ""

    def to_wire(self) -> dict[str, Any]:
        assert dataclasses.is_dataclass(self)
        return {"type": self.type_name, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)}}

    def encode(self) -> bytes:
        return codec.encode(self.to_wire())

    @classmethod
    def from_wire(cls: type[R], message: dict[str, Any]) -> R:
        """Build the record from a decoded message, checking every field's presence and type."""
        if message.get("type") != cls.type_name:
            raise codec.CodecError(f"expected a {cls.type_name} record, got {message.get('type')!r}")
        hints = typing.get_type_hints(cls)
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if f.name not in message:
                if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                    continue
                raise codec.CodecError(f"{cls.type_name}: missing field {f.name!r}")
            values[f.name] = _check(cls.type_name, f.name, message[f.name], hints[f.name])
        return cls(**values)

    @classmethod
    def decode(cls: type[R], payload: bytes) -> R:
        return cls.from_wire(codec.decode(payload))


def _check(record: str, name: str, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    options = typing.get_args(hint) if origin in (typing.Union, types.UnionType) else (hint,)
    for option in options:
        base = typing.get_origin(option) or option
        if option is type(None) and value is None:
            return None
        if base is np.ndarray and isinstance(value, np.ndarray):
            return value
        if base is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if base is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if base in (str, bool, dict, list) and isinstance(value, base):
            return value
    raise codec.CodecError(f"{record}.{name}: expected {hint}, got {type(value).__name__}")


@dataclass(frozen=True)
class RolloutStep(Record):
    """One environment step from an actor, on ``flo/rollouts/<actor>``.

    ``seq`` increases by one per message of an actor instance, so a consumer detects gaps; ``step`` 0 is the
    observation after reset (``action`` is then empty)."""

    type_name: ClassVar[str] = "rollout_step"
    actor: str
    domain: str
    seq: int
    episode: int
    step: int
    image: np.ndarray  # uint8 [64, 64, 3]
    obs: np.ndarray  # the policy's observation
    action: np.ndarray  # the action that led here
    state: np.ndarray  # ground truth (oracles and evaluation only)
    terminated: bool
    truncated: bool
    policy_version: int
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PolicyUpdate(Record):
    """Versioned policy weights from the learner, on ``flo/policy``.

    ``kind`` is ``random`` (no weights) or ``mlp``: ``weights`` lists ``[W0, b0, W1, b1, ...]`` of an MLP with
    ReLU between layers, applied to the observation; discrete domains act by argmax, continuous by tanh."""

    type_name: ClassVar[str] = "policy_update"
    version: int
    domain: str
    kind: str
    weights: list[Any] = field(default_factory=list)
