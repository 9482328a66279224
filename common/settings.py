"""Typed configuration from the plain tables of deploy/*.toml: one strict conversion."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, TypeVar

C = TypeVar("C")


def from_settings(config_type: type[C], settings: dict[str, Any]) -> C:
    """Build a config dataclass from a settings table; unknown keys and wrong types are errors."""
    fields = {f.name: f for f in dataclasses.fields(config_type)}
    unknown = sorted(set(settings) - set(fields))
    if unknown:
        raise ValueError(f"{config_type.__name__}: unknown settings {unknown}; known: {sorted(fields)}")
    hints = typing.get_type_hints(config_type)
    values = {name: _coerce(config_type.__name__, name, hints[name], value) for name, value in settings.items()}
    return config_type(**values)


def _coerce(owner: str, name: str, hint: Any, value: Any) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ValueError(f"{owner}.{name}: expected a table, got {value!r}")
        return from_settings(hint, value)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{owner}.{name}: expected a list, got {value!r}")
        item = typing.get_args(hint)[0]
        return tuple(_coerce(owner, name, item, v) for v in value)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float, str, bool) and not (
        isinstance(value, hint) and not (hint is int and isinstance(value, bool))
    ):
        raise ValueError(f"{owner}.{name}: expected {hint.__name__}, got {value!r}")
    return value
