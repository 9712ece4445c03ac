"""msgpack frames with numpy arrays, the convention robot-learning policy clients use.

An array travels as a map {"__ndarray__": true, "dtype": "<f4", "shape": [...], "data": bytes}, the
raw little-endian buffer. Only numeric and bool dtypes are accepted in either direction: an object
array would need pickle, which must never run on bytes from the network.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from deploy.errors import DeployError

_KINDS = set("biuf")  # bool, signed and unsigned integers, floats


class CodecError(DeployError, ValueError):
    """A frame that is not valid msgpack or holds a malformed array."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _KINDS:
            raise CodecError(f"cannot send arrays of dtype {obj.dtype}")
        a = np.ascontiguousarray(obj, dtype=obj.dtype.newbyteorder("<"))
        return {"__ndarray__": True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _decode(d: dict) -> Any:
    if d.get("__ndarray__") is not True:
        return d
    try:
        dtype, shape, data = np.dtype(d["dtype"]), tuple(int(n) for n in d["shape"]), d["data"]
    except (KeyError, TypeError, ValueError) as e:
        raise CodecError(f"malformed array: {e}") from None
    if dtype.kind not in _KINDS or not isinstance(data, bytes):
        raise CodecError(
            f"array dtype {dtype} is not accepted" if dtype.kind not in _KINDS else "array data is not bytes"
        )
    if any(n < 0 for n in shape) or int(np.prod(shape)) * dtype.itemsize != len(data):
        raise CodecError(f"array of shape {list(shape)} and dtype {dtype.str} does not match {len(data)} bytes")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def packb(obj: Any) -> bytes:
    """Serialise a structure of dicts, lists, scalars, strings and numpy arrays."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """The inverse of `packb`; raises CodecError on anything malformed."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=True)
    except CodecError:
        raise
    except Exception as e:  # msgpack raises several unrelated types for corrupt input
        raise CodecError(f"not a msgpack frame: {type(e).__name__}: {e}") from None
