"""The stated range of every number of a config dataclass, declared once beside its field.

``bounded`` makes a dataclass field whose metadata holds its ``Bound``: the closed or open interval it
must lie in and why (physics, memory, a solver's limits). ``check_bounds``, called first in each config's
``__post_init__``, refuses a value outside it naming the field, the value and the range, and stores an
integer given for a float field as a float, so ``w_risk = 2`` and ``w_risk = 2.0`` are one config (and
one config hash). ``riskmap config show`` prints the ranges (``field_bound``).

A tuple of numbers (``tuple[float, ...]``, ``tuple[float, float]``) is checked element by element.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import types
import typing
from dataclasses import dataclass
from typing import Any

BOUND_KEY = "bounds"


@dataclass(frozen=True)
class Bound:
    """The interval a number must lie in.

    Attributes:
        low, high: the ends (finite).
        why: the reason for the range, stated where it is shown.
        low_open, high_open: the end itself is excluded.
    """

    low: float
    high: float
    why: str
    low_open: bool = False
    high_open: bool = False

    def contains(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return above and below

    def text(self) -> str:
        """``[1, 400]``, ``(0, 70]``: the range as an interval."""
        return (f"{'(' if self.low_open else '['}{_number(self.low)}, {_number(self.high)}"
                f"{')' if self.high_open else ']'}")


def _number(value: float) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def bounded(default: Any = dataclasses.MISSING, *, low: float, high: float, why: str, low_open: bool = False,
            high_open: bool = False, default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field with a stated range (``Bound``) in its metadata."""
    bound = Bound(low, high, why, low_open, high_open)
    if not low < high:
        raise ValueError(f"bounded: empty range {bound.text()}")
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata={BOUND_KEY: bound})
    return dataclasses.field(default=default, metadata={BOUND_KEY: bound})


def field_bound(spec: dataclasses.Field[Any]) -> Bound | None:
    """The ``Bound`` of a dataclass field (None: not a bounded number)."""
    return spec.metadata.get(BOUND_KEY)


@functools.cache
def _bounded_fields(cls: type) -> tuple[tuple[str, Bound, Any], ...]:
    """(name, bound, number type) of each bounded field of ``cls``: the type is int or float."""
    hints = typing.get_type_hints(cls)
    out = []
    for spec in dataclasses.fields(cls):
        bound = field_bound(spec)
        if bound is not None:
            out.append((spec.name, bound, _number_type(hints[spec.name])))
    return tuple(out)


def _number_type(hint: Any) -> Any:
    """int or float: the number a hint names, directly, as ``X | None`` or as the items of a tuple."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        members = [m for m in typing.get_args(hint) if m is not type(None)]
        return _number_type(members[0])
    if origin is tuple:
        return _number_type(typing.get_args(hint)[0])
    if hint in (int, float):
        return hint
    raise TypeError(f"bounded: a bounded field must hold numbers, not {hint}")


def _checked(value: Any, kind: Any, where: str, bound: Bound) -> Any:
    """``value`` as ``kind`` (an int of a float field becomes a float), or ValueError naming the range."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{where}: expected a number in {bound.text()}, got {type(value).__name__} {value!r}")
    if kind is int:
        if not isinstance(value, numbers.Integral):
            raise ValueError(f"{where}: expected an integer in {bound.text()}, got {value!r}")
        value = int(value)
    else:
        value = float(value)
    if not bound.contains(value):
        raise ValueError(f"{where} = {value!r} is outside its range {bound.text()} ({bound.why})")
    return value


def check_bounds(config: Any) -> None:
    """Refuse a bounded field of ``config`` outside its range (ValueError naming field, value and range), and
    store each as its declared number type (``2`` of a float field as ``2.0``)."""
    cls = type(config)
    for name, bound, kind in _bounded_fields(cls):
        value = getattr(config, name)
        where = f"{cls.__name__}.{name}"
        if value is None:
            continue  # an optional number left unset (``X | None``)
        if isinstance(value, tuple | list):
            checked: Any = tuple(_checked(v, kind, f"{where}[{i}]", bound) for i, v in enumerate(value))
        else:
            checked = _checked(value, kind, where, bound)
        object.__setattr__(config, name, checked)
