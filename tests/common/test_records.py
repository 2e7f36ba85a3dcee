from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from common import codec
from common.records import ChunkBuilder, PolicyUpdate, Record, RolloutChunk, RolloutStep

STEPS = [
    RolloutStep(
        actor="a1",
        domain="nav",
        episode=2,
        step=step,
        image=np.full((64, 64, 3), step, np.uint8),
        obs=np.arange(4, dtype=np.float32) + step,
        action=np.array(step % 4),
        state=np.ones(9, np.float32),
        terminated=False,
        truncated=step == 4,
        policy_version=4,
        info={"success": 1.0} if step % 2 else {},
    )
    for step in range(3, 5)
]


def row_of(step: RolloutStep) -> dict[str, Any]:
    """A step as ``ChunkBuilder.add`` keywords (the builder knows its actor and domain)."""
    return {k: v for k, v in vars(step).items() if k not in ("actor", "domain")}


def chunk_of(steps: list[RolloutStep], seq: int = 7) -> RolloutChunk:
    builder = ChunkBuilder(steps[0].actor, steps[0].domain, capacity=len(steps))
    for st in steps:
        builder.add(**row_of(st))
    return RolloutChunk.decode(builder.encode(seq))


EXAMPLES: list[Record] = [
    chunk_of(STEPS),
    PolicyUpdate(
        version=2, domain="nav", kind="mlp", weights=[np.eye(4, dtype=np.float32), np.zeros(4, np.float32)]
    ),
    PolicyUpdate(version=0, domain="rope", kind="random"),
]


@pytest.mark.parametrize("record", EXAMPLES, ids=lambda r: type(r).__name__)
def test_round_trip(record: Record) -> None:
    back = type(record).decode(record.encode())
    for name, value in vars(record).items():
        got = getattr(back, name)
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(got, value)
        elif name == "info":
            assert got.keys() == value.keys()
            for k in value:
                np.testing.assert_array_equal(got[k], value[k])
        elif name == "weights":
            for a, b in zip(got, value, strict=True):
                np.testing.assert_array_equal(a, b)
        else:
            assert got == value


def test_wrong_type_and_missing_fields_are_codec_errors() -> None:
    wire = EXAMPLES[0].to_wire()
    with pytest.raises(codec.CodecError, match="expected a policy_update"):
        PolicyUpdate.from_wire(wire)
    del wire["seq"]
    with pytest.raises(codec.CodecError, match="missing field 'seq'"):
        RolloutChunk.from_wire(wire)
    wire = EXAMPLES[0].to_wire() | {"seq": "seven"}
    with pytest.raises(codec.CodecError, match="seq"):
        RolloutChunk.from_wire(wire)
    wire = EXAMPLES[0].to_wire() | {"image": [1, 2]}
    with pytest.raises(codec.CodecError, match="image"):
        RolloutChunk.from_wire(wire)


def test_chunk_columns_must_agree_in_length() -> None:
    wire = EXAMPLES[0].to_wire()
    with pytest.raises(codec.CodecError, match=r"state.*chunk length 2"):
        RolloutChunk.from_wire(wire | {"state": np.ones((3, 9), np.float32)})
    with pytest.raises(codec.CodecError, match="image"):
        RolloutChunk.from_wire(wire | {"image": np.zeros((2, 64, 64, 3), np.float32)})
    with pytest.raises(codec.CodecError, match="info"):
        RolloutChunk.from_wire(wire | {"info": {"success": np.ones(5, np.float32)}})
    with pytest.raises(codec.CodecError, match="non-empty"):
        RolloutChunk.from_wire(wire | {"episode": np.zeros(0, np.int64)})


def test_chunk_rows_are_the_steps_it_was_built_from() -> None:
    back = chunk_of(STEPS).steps()
    assert len(back) == len(STEPS)
    for got, want in zip(back, STEPS, strict=True):
        assert (got.episode, got.step, got.truncated, got.info) == (
            want.episode,
            want.step,
            want.truncated,
            want.info,
        )
        np.testing.assert_array_equal(got.image, want.image)
        np.testing.assert_array_equal(got.obs, want.obs)
        assert int(got.action) == int(want.action)


def test_builder_refuses_a_row_past_capacity_and_empties_on_encode() -> None:
    builder = ChunkBuilder("a1", "nav", capacity=1)
    row = row_of(STEPS[0])
    builder.add(**row)
    with pytest.raises(ValueError, match="full"):
        builder.add(**row)
    first = RolloutChunk.decode(builder.encode(0))
    assert len(builder) == 0 and len(first) == 1
    builder.add(**{**row, "step": 9})
    assert RolloutChunk.decode(builder.encode(1)).step.tolist() == [9]
    with pytest.raises(ValueError, match="no steps"):
        builder.encode(2)
