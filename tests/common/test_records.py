from __future__ import annotations

import numpy as np
import pytest

from common import codec
from common.records import PolicyUpdate, Record, RolloutStep

EXAMPLES: list[Record] = [
    RolloutStep(
        actor="a1",
        domain="nav",
        seq=7,
        episode=2,
        step=3,
        image=np.zeros((64, 64, 3), np.uint8),
        obs=np.arange(4, dtype=np.float32),
        action=np.array(1),
        state=np.ones(9, np.float32),
        terminated=False,
        truncated=True,
        policy_version=4,
        info={"success": 1.0},
    ),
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
        RolloutStep.from_wire(wire)
    wire = EXAMPLES[0].to_wire() | {"seq": "seven"}
    with pytest.raises(codec.CodecError, match="seq"):
        RolloutStep.from_wire(wire)
    wire = EXAMPLES[0].to_wire() | {"image": [1, 2]}
    with pytest.raises(codec.CodecError, match="image"):
        RolloutStep.from_wire(wire)
