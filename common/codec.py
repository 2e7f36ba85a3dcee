"""The wire encoding: msgpack maps with numpy arrays as plain maps. Never pickle.

A message is a msgpack map with string keys and a protocol version field ``v``. A numpy array anywhere in it
is a map with exactly the keys ``dtype`` (a numpy dtype string such as ``"|u1"`` or ``"<f4"``), ``shape``
(a list of ints) and ``data`` (the C-order bytes), so any msgpack client, in any language, can build one.

Decoding untrusted bytes raises :class:`CodecError` and nothing else.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_ARRAY_ELEMENTS = 1 << 26
MAX_CONTAINER_ITEMS = 1 << 20
ARRAY_KEYS = frozenset({"dtype", "shape", "data"})
# Fixed-size numeric dtypes only: anything else (object, strings, structured) has no portable byte layout.
ALLOWED_KINDS = frozenset("biuf")


class CodecError(ValueError):
    """Bytes that are not a valid flo message, or a value that cannot be encoded."""


def encode(message: dict[str, Any]) -> bytes:
    """Encode a message map (adds ``v``). Arrays and numpy scalars are converted; other types are refused."""
    if not isinstance(message, dict):
        raise CodecError(f"a message is a map, got {type(message).__name__}")
    try:
        return msgpack.packb({"v": PROTOCOL_VERSION, **message}, default=_encode_extra, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise CodecError(f"cannot encode message: {exc}") from exc


def decode(payload: bytes | bytearray | memoryview, max_bytes: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """Decode a message map; arrays come back as read-only numpy arrays. Raises :class:`CodecError`."""
    if len(payload) > max_bytes:
        raise CodecError(f"message of {len(payload)} bytes exceeds the limit of {max_bytes}")
    try:
        message = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_bin_len=max_bytes,
            max_str_len=max_bytes,
            max_array_len=MAX_CONTAINER_ITEMS,
            max_map_len=MAX_CONTAINER_ITEMS,
            max_ext_len=0,
        )
    except msgpack.ExtraData as exc:  # a whole message and then more: say how much, to tell a mix-up apart
        raise CodecError(
            f"not a msgpack message: ExtraData: a complete message, then {len(exc.extra)} more bytes "
            f"({len(payload)} in all)"
        ) from exc
    except Exception as exc:  # msgpack raises many types (StackError, UnicodeDecodeError, ...)
        raise CodecError(f"not a msgpack message: {type(exc).__name__}: {exc}") from exc
    if not isinstance(message, dict):
        raise CodecError(f"a message is a map, got {type(message).__name__}")
    version = message.pop("v", None)
    if version != PROTOCOL_VERSION:
        raise CodecError(f"unsupported protocol version {version!r}; this side speaks v={PROTOCOL_VERSION}")
    result = _decode_value(message, depth=0)
    assert isinstance(result, dict)
    return result


def array_to_wire(array: np.ndarray) -> dict[str, Any]:
    if array.dtype.kind not in ALLOWED_KINDS:
        raise CodecError(f"arrays of dtype {array.dtype} cannot be sent; use a numeric dtype")
    return {
        "dtype": array.dtype.str,
        "shape": list(array.shape),
        # a byte view, not tobytes(): msgpack copies it once into the message
        "data": np.ascontiguousarray(array).reshape(-1).view(np.uint8).data,
    }


def array_from_wire(value: dict[str, Any]) -> np.ndarray:
    dtype_str, shape, data = value["dtype"], value["shape"], value["data"]
    if not isinstance(dtype_str, str) or not isinstance(data, bytes):
        raise CodecError("array map needs dtype (str) and data (bytes)")
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) for d in shape):
        raise CodecError("array shape must be a list of ints")
    if any(d < 0 for d in shape) or len(shape) > 32:
        raise CodecError(f"invalid array shape {shape}")
    try:
        dtype = np.dtype(dtype_str)
    except TypeError as exc:
        raise CodecError(f"unknown dtype {dtype_str!r}") from exc
    if dtype.kind not in ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise CodecError(f"dtype {dtype_str!r} is not allowed; use a fixed-size numeric dtype")
    count = math.prod(shape)
    if count > MAX_ARRAY_ELEMENTS:
        raise CodecError(f"array of {count} elements exceeds the limit of {MAX_ARRAY_ELEMENTS}")
    if len(data) != count * dtype.itemsize:
        raise CodecError(
            f"array data is {len(data)} bytes, shape {shape} of {dtype_str} needs {count * dtype.itemsize}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _encode_extra(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return array_to_wire(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, set, frozenset)):
        return list(value)
    raise TypeError(f"cannot encode {type(value).__name__}")


def _decode_value(value: Any, depth: int) -> Any:
    if depth > 64:
        raise CodecError("message nested too deeply")
    if isinstance(value, dict):
        if value.keys() == ARRAY_KEYS:
            return array_from_wire(value)
        return {k: _decode_value(v, depth + 1) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode_value(v, depth + 1) for v in value]
    return value
