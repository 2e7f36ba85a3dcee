from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common import codec

DTYPES = ["|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8", "|b1", ">f4", ">i8"]


@settings(max_examples=200, deadline=None)
@given(
    hnp.arrays(
        dtype=st.sampled_from(DTYPES).map(np.dtype),
        shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=6),
    )
)
def test_array_round_trip(array: np.ndarray) -> None:
    out = codec.decode(codec.encode({"x": array, "nested": [{"y": array}]}))
    for got in (out["x"], out["nested"][0]["y"]):
        assert got.dtype == array.dtype and got.shape == array.shape
        np.testing.assert_array_equal(got, array)


@given(
    st.dictionaries(
        st.text(max_size=8),
        st.one_of(
            st.integers(-(2**63), 2**63 - 1),
            st.text(),
            st.binary(),
            st.floats(allow_nan=False),
            st.none(),
            st.booleans(),
        ),
    )
)
def test_plain_values_round_trip(message: dict) -> None:
    message.pop("v", None)
    assert codec.decode(codec.encode(message)) == message


def test_array_is_a_plain_map_any_client_can_build() -> None:
    image = np.arange(12, dtype=np.uint8).reshape(2, 2, 3)
    raw = msgpack.packb({"v": 1, "img": {"dtype": "|u1", "shape": [2, 2, 3], "data": image.tobytes()}})
    np.testing.assert_array_equal(codec.decode(raw)["img"], image)
    wire = msgpack.unpackb(codec.encode({"img": image}))
    assert set(wire["img"]) == {"dtype", "shape", "data"} and wire["v"] == codec.PROTOCOL_VERSION


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=256))
def test_garbage_bytes_raise_codec_error_only(payload: bytes) -> None:
    try:
        result = codec.decode(payload)
    except codec.CodecError:
        return
    assert isinstance(result, dict)  # rare: random bytes that are a valid v=1 map


@pytest.mark.parametrize(
    "payload, fragment",
    [
        (b"", "not a msgpack"),
        (b"\xc1", "not a msgpack"),
        (msgpack.packb([1, 2]), "is a map"),
        (msgpack.packb({"a": 1}), "protocol version"),
        (msgpack.packb({"v": 99}), "protocol version"),
        (msgpack.packb({"v": 1, 3: 1}), "not a msgpack"),
        (msgpack.packb({"v": 1}) + b"tail", "a complete message, then 4 more bytes"),
        (msgpack.packb({"v": 1, "a": {"dtype": "|O", "shape": [1], "data": b"x" * 8}}), "not allowed"),
        (msgpack.packb({"v": 1, "a": {"dtype": "nope", "shape": [1], "data": b"x"}}), "dtype"),
        (msgpack.packb({"v": 1, "a": {"dtype": "<f4", "shape": [3], "data": b"x" * 8}}), "needs 12"),
        (msgpack.packb({"v": 1, "a": {"dtype": "<f4", "shape": [-1], "data": b""}}), "shape"),
        (msgpack.packb({"v": 1, "a": {"dtype": "<f4", "shape": "3", "data": b""}}), "shape"),
        (msgpack.packb({"v": 1, "a": {"dtype": "<f4", "shape": [2**40, 2**40], "data": b""}}), "exceeds"),
        (msgpack.packb({"v": 1, "a": {"dtype": "<U3", "shape": [1], "data": b"x" * 12}}), "not allowed"),
        (msgpack.packb({"v": 1, "a": {"dtype": "<f4,<i4", "shape": [1], "data": b"x" * 8}}), "not allowed"),
    ],
)
def test_malformed_messages(payload: bytes, fragment: str) -> None:
    with pytest.raises(codec.CodecError, match=fragment):
        codec.decode(payload)


def test_size_limit() -> None:
    big = codec.encode({"blob": b"x" * 2048})
    with pytest.raises(codec.CodecError, match="exceeds the limit"):
        codec.decode(big, max_bytes=1024)


def test_deep_nesting_is_refused() -> None:
    nested: object = 1
    for _ in range(100):
        nested = [nested]
    with pytest.raises(codec.CodecError):
        codec.decode(msgpack.packb({"v": 1, "x": nested}))


def test_unencodable_values() -> None:
    with pytest.raises(codec.CodecError):
        codec.encode({"x": object()})
    with pytest.raises(codec.CodecError):
        codec.encode({"x": np.array(["a"], dtype=object)})
