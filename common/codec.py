"""The one wire codec of farside: msgpack, with numpy arrays carried as raw bytes.

An array travels as a msgpack extension (type 1) holding ``[dtype, shape, bytes]``; only
plain little-endian numeric and bool dtypes are allowed, so nothing can smuggle pickled
objects and decoding never executes anything. Images do not use this: they travel as
JPEG/PNG ``bytes`` fields (see ``common.image_codec``).
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from common.errors import WireError

_NDARRAY_EXT = 1
ALLOWED_DTYPES = frozenset({"|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f4", "<f8"})
MAX_ARRAY_DIMS = 4
DEFAULT_MAX_BYTES = 16 * 1024 * 1024


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        array = obj if obj.flags.c_contiguous else obj.copy(order="C")  # keeps 0-d arrays 0-d
        dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
        if dtype.str not in ALLOWED_DTYPES:
            raise TypeError(f"array dtype {array.dtype} cannot go on the wire")
        array = array.astype(dtype, copy=False)
        return msgpack.ExtType(_NDARRAY_EXT, msgpack.packb([dtype.str, list(array.shape), array.tobytes()]))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} cannot go on the wire")


def _ext_hook(code: int, data: bytes) -> Any:
    if code != _NDARRAY_EXT:
        raise WireError(f"unknown msgpack extension type {code}", cause="ext")
    try:
        dtype_str, shape, raw = msgpack.unpackb(data, use_list=True, raw=False)
    except Exception as exc:  # any parse failure of the extension body is one kind of error
        raise WireError(f"corrupt array extension: {exc}", cause="array") from None
    if not isinstance(dtype_str, str) or dtype_str not in ALLOWED_DTYPES:
        raise WireError(f"array dtype {dtype_str!r} is not allowed", cause="dtype")
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_ARRAY_DIMS
        or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n for n in shape)
    ):
        raise WireError(f"bad array shape {shape!r}", cause="shape")
    if not isinstance(raw, bytes):
        raise WireError("array data is not bytes", cause="array")
    dtype = np.dtype(dtype_str)
    if math.prod(shape) * dtype.itemsize != len(raw):  # Python ints: no overflow
        raise WireError(f"array of shape {shape} and dtype {dtype_str} does not match {len(raw)} bytes", cause="shape")
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


def pack(obj: Any) -> bytes:
    """Serialise plain data (dicts, lists, numbers, str, bytes, numpy arrays)."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data: bytes, *, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """Parse bytes from the wire; any malformation raises ``WireError``."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"payload is {type(data).__name__}, not bytes", cause="type")
    if len(data) > max_bytes:
        raise WireError(f"payload of {len(data)} bytes exceeds the limit of {max_bytes}", cause="size")
    try:
        obj = msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=True)
    except WireError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise WireError(f"not valid msgpack: {type(exc).__name__}: {exc}", cause="msgpack") from None
    _refuse_timestamps(obj)
    return obj


def _refuse_timestamps(obj: Any) -> None:
    """msgpack decodes its built-in Timestamp extension without asking ext_hook; refuse it
    like every other extension we do not define. Iterative: msgpack nests up to 1024 deep,
    beyond Python's recursion limit (a fuzzed 1000-deep list raised RecursionError)."""
    stack = [obj]
    while stack:
        item = stack.pop()
        if isinstance(item, msgpack.Timestamp):
            raise WireError("msgpack timestamp extension is not allowed", cause="ext")
        if isinstance(item, dict):
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
