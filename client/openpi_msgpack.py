"""openpi's wire format: msgpack frames with numpy arrays as tagged maps (REFERENCE.md section 3).

Arrays travel as `{"__ndarray__": True, "data": bytes, "dtype": str, "shape": [...]}` and numpy
scalars as `{"__npgeneric__": True, "data": value, "dtype": str}`; the real `openpi-client`
writes these keys as bytes, so both spellings are read. Only bool, integer, float and string
dtypes are accepted; object, void and complex are refused both ways (never pickle), and a frame's
byte count is checked against its dtype and shape before `np.frombuffer`. msgpack is imported when
called (`pip install msgpack`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from insight_core.errors import InsightError

ALLOWED_KINDS = "biufSU"  # bool, int, uint, float, bytes, str


def _msgpack() -> Any:
    try:
        import msgpack
    except ImportError:
        raise ImportError("the openpi wire format needs msgpack: pip install msgpack") from None
    return msgpack


def _check_dtype(dtype: np.dtype, field: str) -> np.dtype:
    if dtype.kind not in ALLOWED_KINDS or dtype.hasobject:
        raise InsightError(field, f"a numpy dtype of kind {list(ALLOWED_KINDS)}", f"dtype {dtype.str}")
    return dtype


def _pack(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "array")
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(),
                b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "scalar")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send {type(obj).__name__} over the openpi protocol")


def _get(obj: dict, key: str) -> object:
    return obj[key.encode()] if key.encode() in obj else obj.get(key)


def _unpack(obj: dict) -> object:
    if _get(obj, "__ndarray__"):
        dtype = _check_dtype(np.dtype(_as_str(_get(obj, "dtype"))), "__ndarray__.dtype")
        shape = tuple(int(d) for d in _get(obj, "shape") or ())
        data = _get(obj, "data")
        if not isinstance(data, bytes) or len(data) != int(np.prod(shape)) * dtype.itemsize:
            raise InsightError("__ndarray__.data", f"{int(np.prod(shape)) * dtype.itemsize} bytes "
                               f"(shape {list(shape)} of {dtype.str})",
                               f"{len(data) if isinstance(data, bytes) else type(data).__name__} bytes")
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if _get(obj, "__npgeneric__"):
        dtype = _check_dtype(np.dtype(_as_str(_get(obj, "dtype"))), "__npgeneric__.dtype")
        return dtype.type(_get(obj, "data"))
    return obj


def _as_str(v: object) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def packb(obj: object) -> bytes:
    return _msgpack().packb(obj, default=_pack)


def unpackb(data: bytes) -> Any:
    try:
        return _msgpack().unpackb(data, object_hook=_unpack)
    except (ValueError, TypeError) as e:
        if isinstance(e, InsightError):
            raise
        raise InsightError("frame", "a msgpack-numpy message", f"{type(e).__name__}: {e}") from None
