"""A scene's identity: a hash of a canonical encoding that float noise below WOMD's own precision does not change.

The same scene built on two machines differs in the last bits of its floats (numpy's SIMD ``sin``/``cos``
and BLAS kernels differ between CPUs), so a hash of its exact bytes forks a run that moves between
machines. ``scenario_hash`` hashes every field of the ``Scenario`` instead, each float quantised to a
step at or above what WOMD itself stores (``QUANTA_BY_UNIT``, powers of two):

- WOMD stores positions as float32 in a frame whose coordinates reach ~8 km (the three real scenes here:
  3.4-7.9 km), where float32 spacing is 2^-11 m (0.5 mm): ``*_m`` fields are quantised to 2^-10 m (0.98 mm);
- headings are float32 radians: 2^-13 rad (1.2e-4 rad, 6 mm at 50 m);
- velocities (``*_mps``) 2^-10 m/s, timestamps 2^-20 s (0.95 us), speed limits 2^-10 mph.

A value's code is ``floor(x / q - 1/3)``: the rounding boundaries sit at ``q (k + 1/3)``. float32 data
lie on a binary grid, and a decimal step (1e-3 m) or a half-step boundary (``round``) puts 1 in 256 of
WOMD's positions exactly on a boundary, where any noise flips the code; a boundary a third of a step off
a power-of-two grid lies at least a third of the grid's spacing from every float32 value (0.16 mm at 8 km,
4e-8 m at 1 m). Otherwise a perturbation ``e`` changes a code with probability ``|e| / q`` per value: for
ulp-level noise (~1e-13 m at 100 m) 1e-10, so below 1e-5 for a 50,000-value scene; for the 1e-9 m of the
identity test 1e-6. ``x / q`` is exact and the subtraction correctly rounded, so codes are the same on every
IEEE 754 machine.

Integers, booleans and strings are hashed exactly; ``metadata_json`` as its parsed JSON with sorted keys
and floats at 9 significant digits. A float field whose unit suffix is not in ``QUANTA_BY_UNIT`` is refused
(``TypeError``), so a new field cannot silently hash exactly.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

import numpy as np

from scenarios.model import Scenario

#: [unit of the field name's suffix] -> quantisation step in that unit.
QUANTA_BY_UNIT: dict[str, float] = {
    "m": 2.0**-10,  # [m] positions, box sizes, polygons, stop points (0.98 mm)
    "rad": 2.0**-13,  # [rad] headings (1.2e-4 rad)
    "mps": 2.0**-10,  # [m/s] velocities
    "s": 2.0**-20,  # [s] timestamps (0.95 us)
    "mph": 2.0**-10,  # [mph] speed limits
}
BOUNDARY_OFFSET = 1.0 / 3.0  # codes are floor(x / q - offset): boundaries a third of a step off the binary grid

HASH_VERSION = "scene-identity/1"  # bump when the canonical encoding changes (every hash changes)


def _quantum(name: str) -> float:
    unit = name.rsplit("_", 1)[-1] if "_" in name else ""
    if unit not in QUANTA_BY_UNIT:
        raise TypeError(f"scenario_hash: float field {name!r} has no unit suffix in QUANTA_BY_UNIT "
                        f"({', '.join(QUANTA_BY_UNIT)}); give it one")
    return QUANTA_BY_UNIT[unit]


def _codes(x: np.ndarray, q: float) -> np.ndarray:
    """floor(x / q - 1/3) as float64 (exact integers below 2^53)."""
    return np.floor(x / q - BOUNDARY_OFFSET)


def _canonical_json(text: str) -> str:
    def canon(value: Any) -> Any:
        if isinstance(value, float):
            return float(f"{value:.9g}")
        if isinstance(value, dict):
            return {k: canon(v) for k, v in value.items()}
        if isinstance(value, list):
            return [canon(v) for v in value]
        return value

    return json.dumps(canon(json.loads(text)), sort_keys=True, separators=(",", ":")) if text else ""


def _update(digest: Any, name: str, value: Any) -> None:
    """Feed ``value`` (a field called ``name``) into ``digest`` with its name, type and shape."""
    digest.update(name.encode() + b"\0")
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        digest.update(b"D" + type(value).__name__.encode() + b"\0")
        for f in dataclasses.fields(value):
            _update(digest, f.name, getattr(value, f.name))
    elif isinstance(value, tuple | list):
        digest.update(b"L%d\0" % len(value))
        for item in value:
            _update(digest, name, item)
    elif isinstance(value, np.ndarray):
        digest.update(b"A" + repr(value.shape).encode() + b"\0")
        if value.dtype.kind == "f":
            q = _quantum(name)
            codes = _codes(np.asarray(value, np.float64), q)
            if not np.isfinite(codes).all():
                raise ValueError(f"scenario_hash: field {name!r} holds a non-finite value")
            digest.update(codes.astype("<i8").tobytes())
        elif value.dtype.kind in "biu":
            digest.update(value.astype("<i8").tobytes())
        else:
            raise TypeError(f"scenario_hash: field {name!r} has unsupported dtype {value.dtype}")
    elif isinstance(value, bool | int | np.integer):
        digest.update(b"I%d\0" % int(value))
    elif isinstance(value, float | np.floating):
        if not np.isfinite(value):
            raise ValueError(f"scenario_hash: field {name!r} is not finite ({value})")
        digest.update(b"F%d\0" % int(_codes(np.float64(value), _quantum(name))))
    elif isinstance(value, str):
        text = _canonical_json(value) if name == "metadata_json" else value
        digest.update(b"S" + text.encode("utf-8") + b"\0")
    else:
        raise TypeError(f"scenario_hash: field {name!r} has unsupported type {type(value).__name__}")


def scenario_hash(scenario: Scenario) -> str:
    """sha256 (16 hex digits) of the scene's canonical encoding (quantised as the module docstring says)."""
    digest = hashlib.sha256(HASH_VERSION.encode() + b"\0")
    _update(digest, "scenario", scenario)
    return digest.hexdigest()[:16]
