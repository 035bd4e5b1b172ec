"""openpi's wire format: msgpack frames with numpy arrays as tagged maps (REFERENCE.md section 3).

Arrays travel as `{"__ndarray__": True, "data": bytes, "dtype": str, "shape": [...]}` and numpy
scalars as `{"__npgeneric__": True, "data": value, "dtype": str}`; the real `openpi-client`
writes these keys as bytes, so both spellings are read. Only bool, integer, float and string
dtypes are accepted; object, void and complex are refused both ways (never pickle), and a frame's
byte count is checked against its dtype and shape before `np.frombuffer`. A frame that does not
decode raises `InsightError` (a `ValueError`, one line) naming the field, the map key the bad
array or scalar sits under (`state.data`, `frame` for the frame itself), whatever broke: bad
msgpack, a dtype string numpy does not parse, a shape that is not non-negative integers, a
scalar that does not fit its dtype (an integer out of range: never an `OverflowError`). msgpack
is imported when called (`pip install msgpack`).
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from insight_core.errors import InsightError

ALLOWED_KINDS = "biufSU"  # bool, int, uint, float, bytes, str
# A plain dtype string ('<f4', 'int64', '?'): no commas or parentheses (structured or subarray
# dtypes, which numpy parses with Python's own parser), bounded length.
_DTYPE = re.compile(r"[<>=|]?[A-Za-z?][A-Za-z0-9]{0,15}")
MAX_DIMS = 32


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


def _show(v: object) -> str:
    """A value from the frame as one short line."""
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def _name(key: object) -> str:
    """A map key as a field name (one short line)."""
    s = key.decode("utf-8", "replace") if isinstance(key, bytes) else str(key)
    return s if s.isprintable() and 0 < len(s) <= 64 else _show(s[:64])


def _get(obj: dict, key: str) -> object:
    return obj[key.encode()] if key.encode() in obj else obj.get(key)


def _tagged(obj: object) -> bool:
    return isinstance(obj, dict) and bool(_get(obj, "__ndarray__") or _get(obj, "__npgeneric__"))


def _dtype(obj: dict, field: str) -> np.dtype:
    raw = _get(obj, "dtype")
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else raw
    dtype = None
    if isinstance(text, str) and _DTYPE.fullmatch(text):
        try:
            dtype = np.dtype(text)
        except Exception:  # numpy's TypeError for a name it does not know
            dtype = None
    if dtype is None:
        raise InsightError(field, "a numpy dtype string such as '<f4'", _show(raw))
    _check_dtype(dtype, field)
    if dtype.itemsize == 0:
        raise InsightError(field, "a dtype of at least one byte per item", f"dtype {dtype.str}")
    return dtype


def _array(obj: dict, path: str) -> np.ndarray:
    dtype = _dtype(obj, f"{path}.dtype")
    raw = _get(obj, "shape")
    shape = () if raw is None else raw
    if (not isinstance(shape, (list, tuple)) or len(shape) > MAX_DIMS
            or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)):
        raise InsightError(f"{path}.shape", f"a list of at most {MAX_DIMS} integers >= 0", _show(raw))
    data = _get(obj, "data")
    size = math.prod(shape) * dtype.itemsize
    if not isinstance(data, bytes) or len(data) != size:
        raise InsightError(f"{path}.data", f"{size} bytes (shape {list(shape)} of {dtype.str})",
                           f"{len(data) if isinstance(data, bytes) else type(data).__name__} bytes")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


# The Python type a scalar's data must have, by dtype kind (openpi-client sends `.item()`).
_SCALAR_TYPES = {"b": (bool,), "i": (int,), "u": (int,), "f": (int, float), "S": (bytes,), "U": (str,)}


def _scalar(obj: dict, path: str) -> np.generic:
    dtype = _dtype(obj, f"{path}.dtype")
    data = _get(obj, "data")
    types = _SCALAR_TYPES[dtype.kind]
    if not isinstance(data, types) or (isinstance(data, bool) and bool not in types):
        raise InsightError(f"{path}.data", f"{' or '.join(t.__name__ for t in types)} data for dtype "
                           f"{dtype.str}", _show(data))
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        if not info.min <= data <= info.max:
            raise InsightError(f"{path}.data", f"an integer in [{info.min}, {info.max}] ({dtype.str})",
                               _show(data))
    try:
        with np.errstate(over="ignore"):  # a float out of a narrow dtype's range is inf, as numpy has it
            return dtype.type(data)
    except (OverflowError, ValueError, TypeError) as e:  # an int too large for a float
        raise InsightError(f"{path}.data", f"a value of dtype {dtype.str}", f"{_show(data)} ({e})") from None


def _decode(obj: dict, path: str) -> object:
    if _get(obj, "__ndarray__"):
        return _array(obj, path)
    return _scalar(obj, path)


def _map_hook(obj: dict) -> dict:
    """Decode the tagged maps among a map's values (msgpack calls this innermost first, so a
    tagged map stays raw until its parent names it)."""
    for key, value in obj.items():
        if _tagged(value):
            obj[key] = _decode(value, _name(key))
    return obj


def _list_hook(items: list) -> list:
    return [_decode(v, f"[{i}]") if _tagged(v) else v for i, v in enumerate(items)]


def packb(obj: object) -> bytes:
    return _msgpack().packb(obj, default=_pack)


def unpackb(data: bytes) -> Any:
    """Decode one frame; `InsightError` (one line, naming the field) for anything that does not."""
    try:
        out = _msgpack().unpackb(data, object_hook=_map_hook, list_hook=_list_hook)
        return _decode(out, "frame") if _tagged(out) else out
    except InsightError:
        raise
    except Exception as e:  # msgpack's own errors (truncated, too nested, unhashable keys, ...)
        text = " ".join(f"{type(e).__name__}: {e}".split()).removesuffix(":")
        raise InsightError("frame", "a msgpack-numpy message", text[:200]) from None
