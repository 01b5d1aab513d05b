"""Config files (TOML) -> frozen config dataclasses, rejecting unknown keys (read only by the CLI)."""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def from_dict(cls: type[T], data: dict[str, Any], where: str) -> T:
    """Build dataclass ``cls`` from ``data``; nested dataclasses from nested tables.

    Raises:
        ValueError: an unknown key (with the known ones), or a value the dataclass refuses.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(fields)}")
    values: dict[str, Any] = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            values[name] = from_dict(hint, value, f"{where}.{name}")  # type: ignore[arg-type]
        else:
            values[name] = _coerce(value, hint, f"{where}.{name}")
    try:
        return cls(**values)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{where}: {error}") from None


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """``value`` as the type ``hint`` names (float, int, bool, str, tuple[X, ...]); refuses others.

    TOML integers become floats where a float is meant, so ``100`` and ``100.0`` give one config (and
    one config hash).
    """
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        args = typing.get_args(hint)
        item = args[0] if args else Any
        return tuple(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
        return float(value)
    for kind in (bool, int, str):
        if hint is kind:
            if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
                raise ValueError(f"{where}: expected {kind.__name__}, got {type(value).__name__} {value!r}")
            return value
    return value


def load_config(cls: type[T], path: str | Path) -> T:
    """Read a TOML file into ``cls`` (see ``from_dict``)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise ValueError(f"{path}: cannot read config: {error}") from None
    return from_dict(cls, data, str(path))
