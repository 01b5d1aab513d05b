"""Benchmarks, run as ``riskmap bench NAME``: medians and ratios against a baseline measured in the same process."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any


def print_report(report: Mapping[str, Any], as_json: bool, width: int = 40) -> None:
    """A benchmark's figures: one JSON object, or one aligned ``name value`` line each."""
    if as_json:
        print(json.dumps(dict(report)))
        return
    for key, value in report.items():
        print(f"{key:{width}s} {value:12.3f}" if isinstance(value, float) else f"{key:{width}s} {value!s:>12}")
