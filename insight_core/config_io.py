"""Frozen dataclasses to and from plain JSON dicts, strictly (no unknown or missing keys)."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, TypeVar

from insight_core.errors import InsightError

T = TypeVar("T")


def to_dict(obj: Any) -> dict[str, Any]:
    """A JSON-ready dict of a dataclass (tuples become lists)."""
    return dataclasses.asdict(obj)


def from_dict(cls: type[T], data: Any, where: str) -> T:
    """Build dataclass `cls` from `data`, naming `where` (e.g. "checkpoint.contract") on error.

    Unknown keys are refused, missing keys take the field's default, lists become tuples where
    the field is a tuple. Value checks are the dataclass's own `__post_init__`.
    """
    if not isinstance(data, dict):
        raise InsightError(where, "an object", type(data).__name__)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise InsightError(where, f"only the keys {sorted(fields)}", f"unknown keys {unknown}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        origin = typing.get_origin(hints[name])
        if origin is tuple and isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except InsightError as e:
        raise InsightError(f"{where}.{e.field}", e.expected, e.got) from None
    except (TypeError, ValueError) as e:
        raise InsightError(where, f"valid {cls.__name__} fields", str(e)) from None


def config_changes(stored: dict, current: dict, prefix: str = "") -> list[str]:
    """'key: stored -> current' for every (dotted) config field that differs."""
    out = []
    for key in sorted(set(stored) | set(current)):
        a, b = stored.get(key, "(absent)"), current.get(key, "(absent)")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_changes(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a} -> {b}")
    return out
