"""Scene knobs: a family's parameters, declared once with their domain beside the code that reads them.

A scene family draws its parameters per scene from a seeded generator; a *knob* is one of them that a study
may fix instead (a sweep's ``corpus.knobs.NAME``, a frontier's benign twins, a falsification search space).
Each is declared once (``Knob``: name, type, bounds or choices, unit, meaning, how it is drawn when left
unset), as Scenic and VerifAI declare a feature's domain; sweeps, frontiers and ``riskmap falsify`` read the
same declaration and refuse an unknown name or a value outside the domain by name.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

KNOB_KINDS = ("float", "choice")


@dataclass(frozen=True)
class Knob:
    """One scene parameter a study may set.

    Attributes:
        name: snake_case with its unit suffix (``interactor_delay_s``).
        kind: ``float`` (bounded by ``low``/``high``) or ``choice`` (one of ``choices``).
        unit: the unit (``s``, ``m``, ``-`` for ratios, ``""`` for choices).
        meaning: one line: what it moves in the scene.
        drawn: how the family draws it when it is left unset (its default distribution).
        low: the smallest value the family can build (``float``).
        high: the largest value the family can build (``float``).
        choices: the values of a ``choice`` knob; the first is what the family builds when unset.
        families: the families that read it (empty: every family of the declaration).
    """

    name: str
    kind: str
    unit: str
    meaning: str
    drawn: str
    low: float = -math.inf
    high: float = math.inf
    choices: tuple[str, ...] = ()
    families: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in KNOB_KINDS:
            raise ValueError(f"knob {self.name!r}: kind {self.kind!r} is not one of {', '.join(KNOB_KINDS)}")
        if self.kind == "float" and not (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
            raise ValueError(f"knob {self.name!r}: a float knob needs finite low < high, got [{self.low}, {self.high}]")
        if self.kind == "choice" and not self.choices:
            raise ValueError(f"knob {self.name!r}: a choice knob needs choices")

    def check(self, value: Any, where: str = "") -> float | str:
        """``value`` as the knob's type, or ``ValueError`` naming the knob, the value and the domain."""
        label = f"{where}{self.name}"
        if self.kind == "choice":
            if value not in self.choices:
                raise ValueError(f"{label} = {value!r} is not one of {', '.join(map(repr, self.choices))}")
            return str(value)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{label} = {value!r}: expected a number in [{self.low:g}, {self.high:g}] {self.unit}")
        number = float(value)
        if not (math.isfinite(number) and self.low <= number <= self.high):
            raise ValueError(f"{label} = {value!r} is outside [{self.low:g}, {self.high:g}] {self.unit}")
        return number

    def describe(self) -> str:
        domain = (f"[{self.low:g}, {self.high:g}] {self.unit}".rstrip() if self.kind == "float"
                  else "{" + ", ".join(self.choices) + "}")
        return f"{self.name}: {domain}; {self.meaning} (unset: {self.drawn})"


def check_knobs(values: Mapping[str, Any], declared: Mapping[str, Knob], where: str = "") -> dict[str, float | str]:
    """Checked knob values; an unknown name is refused with the known ones and a "did you mean" hint."""
    out: dict[str, float | str] = {}
    for name, value in values.items():
        if name not in declared:
            hint = difflib.get_close_matches(name, list(declared), n=1)
            maybe = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise ValueError(f"unknown scene knob {where}{name!r}{maybe}; known: {', '.join(declared)}")
        out[name] = declared[name].check(value, where)
    return out
