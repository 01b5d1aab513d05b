"""Benchmark of ``risk.field.unified_risk_field`` against a naive per-point loop (same process).

Problem: a 400 x 400 grid at 0.5 m (200 m x 200 m), 40 agents x 6 modes x 80 steps (8 s at 10 Hz)
of seeded random trajectories driving through the grid, and an ego crossing its centre.

Run: ``riskmap bench risk-field`` -> one JSON line with
``median_ms`` (vectorised, static field), ``baseline_median_ms`` (naive loop), ``ratio`` (baseline /
vectorised medians), the minima, the per-time field's median and the largest difference between the
two static fields.

The baseline is ``risk.reference.naive_unified_risk_field``, also the test suite's reference
implementation: it walks every point, every collision check and every footprint cell explicitly.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

from risk.field import RiskFieldConfig, unified_risk_field
from risk.reference import make_problem, naive_unified_risk_field


def _time_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median, min) wall time of ``fn`` over ``repeats`` calls after one warm-up call [ms]."""
    fn()  # warm-up (caches, page faults)
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return 1e3 * float(np.median(samples)), 1e3 * float(np.min(samples))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--baseline-repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="(the output is always one JSON object)")
    args = parser.parse_args(argv)
    problem = make_problem(args.seed)
    config = RiskFieldConfig()
    fast = unified_risk_field(config=config, **problem)
    slow = naive_unified_risk_field(config=config, **problem)
    fast_ms = _time_ms(lambda: unified_risk_field(config=config, **problem), args.repeats)
    slow_ms = _time_ms(lambda: naive_unified_risk_field(config=config, **problem), args.baseline_repeats)
    per_time_ms = _time_ms(lambda: unified_risk_field(config=config, per_time=True, **problem), args.repeats)
    result = {
        "median_ms": fast_ms[0],
        "baseline_median_ms": slow_ms[0],
        "min_ms": fast_ms[1],
        "baseline_min_ms": slow_ms[1],
        "per_time_median_ms": per_time_ms[0],
        "max_abs_diff_vs_baseline": float(np.max(np.abs(fast.values - slow))),
        "repeats": args.repeats,
        "baseline_repeats": args.baseline_repeats,
        "grid_hw": list(problem["grid"].shape),
        "agents_modes_steps": list(problem["agent_valid"].shape),
        "valid_points": int(problem["agent_valid"].sum()),
    }
    result["ratio"] = result["baseline_median_ms"] / result["median_ms"]
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
