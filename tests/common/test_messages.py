"""Request and reply records: each round-trips through the wire encoding, and bad values are refused with the
documented messages, before any service sees them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common import codec
from common.messages import (
    AdaptReply,
    AdaptRequest,
    EvaluateReply,
    EvaluateRequest,
    ForgetRequest,
    GoalInfo,
    GoalsReply,
    Message,
    ScoreReply,
    ScoreRequest,
)

IMAGES = np.zeros((5, 64, 64, 3), np.uint8)
F32 = np.arange(5, dtype=np.float32)

EXAMPLES: list[Message] = [
    AdaptRequest(domain="rope", images=IMAGES, method="pixel", name="g", steps=3, threshold=0.5),
    AdaptRequest(domain="arrange", images=[IMAGES, IMAGES[:2]], threshold=1.0),
    AdaptReply(goal_id="abc", threshold=None, k=5, method="pixel", subgoals=1),
    ScoreRequest(goal_id="abc", images=IMAGES, active=1),
    ScoreReply(rewards=F32, active=1, next_active=2, subgoals=2, advanced=True, done=True, probs=F32),
    ScoreReply(rewards=-F32, active=0, next_active=0, subgoals=1, advanced=False, done=False, distances=F32),
    GoalsReply(goals=[GoalInfo("abc", "g", "nav", "flo", 5, 1, 1.5, 0.7).to_wire()]),
    ForgetRequest(goal_id="abc"),
    EvaluateRequest(actions=np.zeros((2, 3, 4), np.float32), init={"pearls": [[0.0, 0.0]]}, seed=4),
    EvaluateReply(states=np.zeros((2, 4, 3), np.float32), metrics={"success": F32[:4]}, policy_version=2),
]


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


@pytest.mark.parametrize("record", EXAMPLES, ids=lambda r: type(r).__name__)
def test_round_trip(record: Message) -> None:
    wire = codec.decode(record.encode())
    assert "type" not in wire  # plain maps, as any client writes them
    back = type(record).from_wire(wire)
    for f in dataclasses.fields(record):
        assert _same(getattr(back, f.name), getattr(record, f.name)), f.name


def test_optional_reply_fields_are_left_out_rather_than_nil() -> None:
    wire = codec.decode(EXAMPLES[4].encode())
    assert "probs" in wire and "distances" not in wire


@pytest.mark.parametrize(
    ("cls", "fields", "message"),
    [
        (
            AdaptRequest,
            {"domain": "rope", "images": IMAGES.astype(np.float32)},
            "images must be uint8 RGB, got dtype float32",
        ),
        (
            AdaptRequest,
            {"domain": "rope", "images": IMAGES[:, :32]},
            "images must have shape [N,64,64,3], got [5, 32, 64, 3]",
        ),
        (AdaptRequest, {"domain": "rope", "images": IMAGES[:0]}, "images must hold 1 to 64 images, got 0"),
        (
            AdaptRequest,
            {"domain": "rope", "images": "five pictures"},
            "images must be a uint8 array [N,64,64,3], got str",
        ),
        (
            AdaptRequest,
            {"domain": "rope", "images": IMAGES, "threshold": float("nan")},
            "threshold must be a finite number, got nan",
        ),
        (
            AdaptRequest,
            {"domain": "rope", "images": IMAGES, "steps": 101},
            "steps must be an int in [0, 100], got 101",
        ),
        (AdaptRequest, {"domain": "chess", "images": IMAGES}, "unknown domain 'chess'; expected one of"),
        (AdaptRequest, {"domain": "rope", "images": IMAGES, "method": "magic"}, "unknown method 'magic'"),
        (
            ScoreRequest,
            {"goal_id": "g", "images": np.zeros((1025, 64, 64, 3), np.uint8)},
            "images must hold 1 to 1024 images, got 1025",
        ),
        (ScoreRequest, {"goal_id": "g", "images": IMAGES, "active": -1}, "active must be an int in"),
        (EvaluateRequest, {"actions": np.full((1, 2), np.nan)}, "actions contain NaN or infinity"),
        (EvaluateRequest, {"actions": "forward"}, "actions must be an array"),
    ],
)
def test_bad_values_are_refused_with_the_documented_message(
    cls: type[Message], fields: dict, message: str
) -> None:
    with pytest.raises(codec.CodecError) as err:
        cls.from_wire(fields)
    assert str(err.value).startswith(message), str(err.value)


def test_an_integral_float_is_an_int_and_a_missing_field_is_named() -> None:
    assert AdaptRequest.from_wire({"domain": "nav", "images": IMAGES, "steps": 3.0}).steps == 3
    with pytest.raises(codec.CodecError, match="missing field 'images'"):
        ScoreRequest.from_wire({"goal_id": "g"})
