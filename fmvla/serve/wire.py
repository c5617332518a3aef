"""The wire format of openpi's policy servers: msgpack, with numpy arrays and scalars as tagged maps.

An array travels as {b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape}, a
numpy scalar as {b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}; object and void dtypes are
refused (they would need pickle). `openpi_client.msgpack_numpy` reads and writes exactly this, so the
openpi client talks to fmvla's server unchanged.
"""

from __future__ import annotations

import msgpack
import numpy as np

_ARRAY, _SCALAR = b"__ndarray__", b"__npgeneric__"


def _encode(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in "OVc":
        raise ValueError(f"cannot send numpy dtype {obj.dtype} (object/void/complex)")
    if isinstance(obj, np.ndarray):
        return {_ARRAY: True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {_SCALAR: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _decode(obj: dict):
    if _ARRAY in obj:
        return np.frombuffer(obj[b"data"], dtype=np.dtype(obj[b"dtype"])).reshape(obj[b"shape"])
    if _SCALAR in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def pack(obj) -> bytes:
    return msgpack.packb(obj, default=_encode)


def unpack(data: bytes):
    return msgpack.unpackb(data, object_hook=_decode)
