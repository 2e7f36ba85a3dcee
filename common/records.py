"""Typed, frozen message records with one encoding: a record is a msgpack map of its fields (arrays as the
codec's ``{dtype, shape, data}`` maps). Stream records also carry ``type``, the record's name, so a stream
consumer can check it; request and reply records (:mod:`common.messages`) are plain maps, as clients in
any language write them.

``from_wire`` checks every field's presence and type, and a record's ``__post_init__`` its values, so a
record that exists is valid; both raise :class:`~common.codec.CodecError` (a service answers ``bad_request``).
A field's ``metadata["expect"]`` words its type error (``"images must be <expect>, got str"``); a field
with ``metadata["omit_none"]`` is left out of the map while it is None."""

from __future__ import annotations

import dataclasses
import functools
import time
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
    tagged: ClassVar[bool] = True
    """Whether the map carries ``type`` (stream records do; requests and replies do not)."""

    def to_wire(self) -> dict[str, Any]:
        assert dataclasses.is_dataclass(self)
        fields = {
            f.name: value
            for f in dataclasses.fields(self)
            if (value := getattr(self, f.name)) is not None or not f.metadata.get("omit_none")
        }
        return {"type": self.type_name, **fields} if self.tagged else fields

    def encode(self) -> bytes:
        return codec.encode(self.to_wire())

    @classmethod
    def from_wire(cls: type[R], message: dict[str, Any]) -> R:
        """Build the record from a decoded message, checking every field's presence and type."""
        if cls.tagged and message.get("type") != cls.type_name:
            raise codec.CodecError(f"expected a {cls.type_name} record, got {message.get('type')!r}")
        hints = _type_hints(cls)  # type: ignore[arg-type]  # classes are hashable
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if f.name not in message:
                if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                    continue
                raise codec.CodecError(f"{cls.type_name}: missing field {f.name!r}")
            values[f.name] = _check(cls.type_name, f, message[f.name], hints[f.name])
        return cls(**values)

    @classmethod
    def decode(cls: type[R], payload: bytes) -> R:
        return cls.from_wire(codec.decode(payload))


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)  # resolving annotations costs ~0.1 ms: once per class


def _check(record: str, f: dataclasses.Field[Any], value: Any, hint: Any) -> Any:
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
        if base is int and isinstance(value, float) and value.is_integer():  # 3.0 from a JSON-minded client
            return int(value)
        if base in (str, bool, dict, list) and isinstance(value, base):
            return value
        if base is bool and isinstance(value, int) and value in (0, 1):  # 0/1 from a client without bools
            return bool(value)
        if base is Any:
            return value
    if "expect" in f.metadata:
        raise codec.CodecError(f"{f.name} must be {f.metadata['expect']}, got {type(value).__name__}")
    raise codec.CodecError(f"{record}.{f.name}: expected {hint}, got {type(value).__name__}")


@dataclass(frozen=True)
class RolloutStep:
    """One environment step from an actor: a row of a :class:`RolloutChunk`.

    ``step`` 0 is the observation after reset (its ``action`` row is zeros and means nothing)."""

    actor: str
    domain: str
    episode: int
    step: int
    image: np.ndarray  # uint8 [64, 64, 3]
    obs: np.ndarray  # the policy's observation (empty where the image is the observation)
    action: np.ndarray  # the action that led here
    state: np.ndarray  # ground truth (oracles and evaluation only)
    terminated: bool
    truncated: bool
    policy_version: int
    info: dict[str, float] = field(default_factory=dict)


# Per-step columns of a chunk, each with the chunk's length as its first dimension, and their dtypes
# (None: the action column takes the actor's action-space dtype).
COLUMN_DTYPES: dict[str, np.dtype[Any] | None] = {
    "episode": np.dtype(np.int64),
    "step": np.dtype(np.int64),
    "image": np.dtype(np.uint8),
    "obs": np.dtype(np.float32),
    "action": None,
    "state": np.dtype(np.float32),
    "terminated": np.dtype(bool),
    "truncated": np.dtype(bool),
    "policy_version": np.dtype(np.int64),
}
CHUNK_COLUMNS = tuple(COLUMN_DTYPES)


@dataclass(frozen=True)
class RolloutChunk(Record):
    """Consecutive environment steps of one actor, on ``flo/rollouts/<actor>``, one array per field.

    One message per step would spend more on the bus than on a 0.2 ms navigation step; a chunk pays the per-
    message cost once for up to ``chunk_steps`` steps. ``seq`` increases by one per chunk of an actor
    instance, so a consumer detects a gap. Row ``i`` of every column is step ``i`` of the chunk; ``info``
    maps a metric name to float32 ``[N]`` (NaN where a step did not report it)."""

    type_name: ClassVar[str] = "rollout_chunk"
    actor: str
    domain: str
    seq: int
    episode: np.ndarray  # int64 [N]
    step: np.ndarray  # int64 [N]
    image: np.ndarray  # uint8 [N, 64, 64, 3]
    obs: np.ndarray  # float32 [N, ...]
    action: np.ndarray  # [N, ...]
    state: np.ndarray  # float32 [N, D]
    terminated: np.ndarray  # bool [N]
    truncated: np.ndarray  # bool [N]
    policy_version: np.ndarray  # int64 [N]
    info: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    """The :attr:`PolicyUpdate.source` every row was acted under ("" before any update): a learner keeps only
    the chunks of its own job's policy."""

    def __post_init__(self) -> None:
        n = len(self.episode) if self.episode.ndim == 1 else -1
        if n < 1:
            raise codec.CodecError(f"{self.type_name}: episode must be a non-empty 1-d array")
        for name in CHUNK_COLUMNS:
            column = getattr(self, name)
            if column.ndim < 1 or column.shape[0] != n:
                raise codec.CodecError(
                    f"{self.type_name}.{name}: shape {list(column.shape)} does not start with the chunk length {n}"
                )
        if self.image.dtype != np.uint8 or self.image.ndim != 4:
            raise codec.CodecError(f"{self.type_name}.image: expected uint8 [N, H, W, 3]")
        for name, column in self.info.items():
            if not (isinstance(column, np.ndarray) and column.shape == (n,)):
                raise codec.CodecError(f"{self.type_name}.info[{name!r}]: expected an array of shape [{n}]")

    def __len__(self) -> int:
        return len(self.episode)

    def steps(self) -> list[RolloutStep]:
        """The chunk's rows as steps (views into the chunk's arrays, no copies of images)."""
        return [
            RolloutStep(
                actor=self.actor,
                domain=self.domain,
                episode=int(self.episode[i]),
                step=int(self.step[i]),
                image=self.image[i],
                obs=self.obs[i],
                action=self.action[i],
                state=self.state[i],
                terminated=bool(self.terminated[i]),
                truncated=bool(self.truncated[i]),
                policy_version=int(self.policy_version[i]),
                info={k: float(v[i]) for k, v in self.info.items() if not np.isnan(v[i])},
            )
            for i in range(len(self))
        ]


class ChunkBuilder:
    """Collects one actor's steps into preallocated chunk columns: one copy per row and no per-step objects,
    which matters at 0.2 ms a step."""

    def __init__(self, actor: str, domain: str, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("a chunk holds at least one step")
        self.actor, self.domain, self.capacity = actor, domain, capacity
        self.columns: dict[str, np.ndarray] = {}
        self.infos: list[dict[str, float]] = []
        self.first_added = 0.0  # time.monotonic() of the oldest row

    def __len__(self) -> int:
        return len(self.infos)

    def age_s(self) -> float:
        """Seconds since the oldest row was added (meaningless while empty)."""
        return time.monotonic() - self.first_added

    def add(self, info: dict[str, float], **row: Any) -> None:
        """One step: every name of ``CHUNK_COLUMNS`` as a keyword, with the same shapes and dtypes each time."""
        i = len(self.infos)
        if i >= self.capacity:
            raise ValueError(f"chunk is full ({self.capacity} steps); encode it first")
        if not self.columns:
            for name in CHUNK_COLUMNS:
                value = np.asarray(row[name])
                dtype = COLUMN_DTYPES[name] or value.dtype
                self.columns[name] = np.empty((self.capacity, *value.shape), dtype)
        for name in CHUNK_COLUMNS:
            self.columns[name][i] = row[name]
        if i == 0:
            self.first_added = time.monotonic()
        self.infos.append(info)

    def encode(self, seq: int, source: str = "") -> bytes:
        """The steps so far as one :class:`RolloutChunk` message; the builder is empty afterwards."""
        n = len(self.infos)
        if n == 0:
            raise ValueError("no steps to encode")
        names = sorted({k for info in self.infos for k in info})
        chunk = RolloutChunk(
            actor=self.actor,
            domain=self.domain,
            seq=seq,
            **{name: column[:n] for name, column in self.columns.items()},
            info={k: np.array([info.get(k, np.nan) for info in self.infos], np.float32) for k in names},
            source=source,
        )
        self.infos = []
        return chunk.encode()  # before any later add overwrites the rows


@dataclass(frozen=True)
class PolicyUpdate(Record):
    """Versioned policy weights from the learner, on ``flo/policy``.

    ``kind`` is ``random`` (no weights) or ``mlp``: ``weights`` lists ``[W0, b0, W1, b1, ...]`` of an MLP with
    ReLU between layers, applied to the observation; discrete domains act by argmax, continuous by tanh.

    A learner job's update also carries how to act with it: ``epsilon`` (the exploration schedule's value
    at this version: a random action with that probability), ``explore_mu`` (0: each random action lasts one
    step; above 1: it is held for a zeta(``explore_mu``)-distributed number of steps, ez-greedy, see
    :mod:`common.explore`; discrete actions only), ``options`` (the env's ``reset`` options: the
    job's scene, where every episode starts), ``actors`` (the instances it is meant for; empty: every
    actor of the domain) and ``step_limits`` (per instance: it acts until it has taken that many steps under
    this ``source``, then waits for a newer update; absent: no limit). The limits are the learner's flow
    control: it sets them a window ahead of the steps it has received from each actor, so actors never run
    further ahead of its training than that, and nothing has to block on the bus for it."""

    type_name: ClassVar[str] = "policy_update"
    version: int
    domain: str
    kind: str
    weights: list[Any] = field(default_factory=list)
    source: str = ""
    """The publishing learner's run (unique per start): versions count up within one source, so an actor
    takes a newer version of its source, or any version of a new source (a learner restarted at 1)."""
    epsilon: float = 0.0
    options: dict[str, Any] = field(default_factory=dict)
    actors: list[str] = field(default_factory=list)
    step_limits: dict[str, int] = field(default_factory=dict)
    explore_mu: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.epsilon <= 1.0:
            raise codec.CodecError(f"{self.type_name}.epsilon must be in [0, 1], got {self.epsilon}")
        if not (self.explore_mu == 0.0 or 1.0 < self.explore_mu <= 10.0):
            raise codec.CodecError(
                f"{self.type_name}.explore_mu must be 0 or in (1, 10], got {self.explore_mu}"
            )
        if not all(isinstance(v, int) and v >= 0 for v in self.step_limits.values()):
            raise codec.CodecError(f"{self.type_name}.step_limits must map instances to ints >= 0")

    def for_actor(self, instance: str, domain: str) -> bool:
        """Whether the actor ``instance`` of ``domain`` should act with this update."""
        return self.domain == domain and (not self.actors or instance in self.actors)
