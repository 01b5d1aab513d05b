"""Benchmark of ``risk.field.unified_risk_field`` against a naive per-point loop (same process).

Problem: a 400 x 400 grid at 0.5 m (200 m x 200 m), 40 agents x 6 modes x 80 steps (8 s at 10 Hz)
of seeded random trajectories driving through the grid, and an ego crossing its centre.

Run: ``.venv/bin/python bench/bench_risk_field.py`` -> one JSON line with
``median_ms`` (vectorised, static field), ``baseline_median_ms`` (naive loop), ``ratio`` (baseline /
vectorised medians), the minima, the per-time field's median and the largest difference between the
two static fields.

``naive_unified_risk_field`` is also the test suite's reference implementation: it walks every point,
every collision check and every footprint cell explicitly.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable

import numpy as np
from scipy.ndimage import gaussian_filter

from risk.field import GAUSSIAN_TRUNCATE_SIGMAS, GridSpec, RiskFieldConfig, time_bins, unified_risk_field


def naive_unified_risk_field(agent_xy_m: np.ndarray, agent_valid: np.ndarray, times_s: np.ndarray,
                             ego_xy_m: np.ndarray, grid: GridSpec, config: RiskFieldConfig,
                             mode_weights: np.ndarray | None = None, per_time: bool = False) -> np.ndarray:
    """(H, W) or (K', H, W) float64, the unified risk field by explicit loops (reference, slow)."""
    num_agents, num_modes, num_steps = agent_valid.shape
    weights = np.ones((num_agents, num_modes)) if mode_weights is None else mode_weights
    step_bin, centres_s = time_bins(times_s, config.per_time_bins) if per_time else (
        np.zeros(num_steps, np.int64), np.zeros(1))
    res = grid.resolution_m
    sigma_cells = config.gaussian_sigma_m / res
    grow = math.ceil(GAUSSIAN_TRUNCATE_SIGMAS * sigma_cells) if sigma_cells > 0 else 0
    height, width = grid.height + 2 * grow, grid.width + 2 * grow
    x0, y0 = grid.origin_xy_m - grow * res
    reach = math.floor(config.splat_radius_m / res + 0.5)
    total = np.zeros((centres_s.shape[0], height, width))

    def splat(x: float, y: float, weight: float, slice_index: int) -> None:
        home_col, home_row = math.floor((x - x0) / res), math.floor((y - y0) / res)
        rows = np.arange(max(home_row - reach, 0), min(home_row + reach + 1, height))
        cols = np.arange(max(home_col - reach, 0), min(home_col + reach + 1, width))
        if rows.size == 0 or cols.size == 0:
            return
        cx = x0 + (cols[None, :] + 0.5) * res  # (r, c)
        cy = y0 + (rows[:, None] + 0.5) * res
        dist = np.sqrt((x - cx) ** 2 + (y - cy) ** 2)  # (r, c)
        home = (rows[:, None] == home_row) & (cols[None, :] == home_col)
        inside = (dist <= config.splat_radius_m) | home
        total[slice_index, rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] += (
            weight * np.exp(-config.decay_per_m * dist) * inside)

    for a in range(num_agents):
        for s in range(num_modes):
            length_m = duration_s = 0.0
            for k in range(num_steps - 1):
                if agent_valid[a, s, k] and agent_valid[a, s, k + 1]:
                    length_m += math.dist(agent_xy_m[a, s, k], agent_xy_m[a, s, k + 1])
                    duration_s += times_s[k + 1] - times_s[k]
            speed = length_m / duration_s if duration_s > 0 else 0.0
            if speed < config.v_min_mps or weights[a, s] <= 0:
                continue
            for k in range(num_steps):
                if not agent_valid[a, s, k]:
                    continue
                x, y = agent_xy_m[a, s, k]
                splat(x, y, config.alpha * weights[a, s], int(step_bin[k]))
                if math.dist((x, y), ego_xy_m[k]) < config.collision_distance_m:
                    mx, my = 0.5 * (x + ego_xy_m[k, 0]), 0.5 * (y + ego_xy_m[k, 1])
                    splat(mx, my, config.beta * weights[a, s], int(step_bin[k]))
    for k in range(total.shape[0]):
        if sigma_cells > 0:
            total[k] = gaussian_filter(total[k], sigma_cells, mode="constant",
                                       truncate=GAUSSIAN_TRUNCATE_SIGMAS)
    total = total[:, grow:grow + grid.height, grow:grow + grid.width]
    peak = total.max()
    values = total / peak if peak > 0 else total
    return values if per_time else values[0]


def make_problem(seed: int = 0, num_agents: int = 40, num_modes: int = 6, num_steps: int = 80,
                 size_cells: int = 400) -> dict:
    """Seeded random multimodal trajectories through a ``size_cells``-square 0.5 m grid."""
    rng = np.random.default_rng(seed)
    grid = GridSpec(origin_xy_m=np.zeros(2), height=size_cells, width=size_cells, resolution_m=0.5)
    side_m = size_cells * grid.resolution_m
    times_s = 0.1 * np.arange(num_steps)  # (K,) [s], 10 Hz
    start = rng.uniform(0.15 * side_m, 0.85 * side_m, (num_agents, 2))  # (A, 2) [m]
    heading = rng.uniform(-np.pi, np.pi, num_agents)  # (A,) [rad]
    speed = rng.uniform(2.0, 15.0, (num_agents, 1))  # (A, 1) [m/s], same for every mode
    yaw_rate = rng.uniform(-0.3, 0.3, (num_agents, num_modes))  # (A, S) [rad/s], one per mode
    yaw = heading[:, None, None] + yaw_rate[..., None] * times_s  # (A, S, K)
    step = speed[..., None, None] * 0.1 * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)  # (A, S, K, 2)
    xy = start[:, None, None, :] + np.cumsum(step, axis=2) - step[:, :, :1]  # (A, S, K, 2)
    valid = np.ones((num_agents, num_modes, num_steps), bool)
    valid[:, :, -5:] &= rng.random((num_agents, num_modes, 1)) > 0.2  # some modes end early
    xy[~valid] = np.nan
    speed[:4] = 0.0  # four parked agents, removed by the stationary filter
    xy[:4] = start[:4, None, None, :]
    ego = np.stack([0.1 * side_m + 10.0 * times_s, np.full(num_steps, 0.5 * side_m)], axis=-1)  # (K, 2)
    return {"agent_xy_m": xy, "agent_valid": valid, "times_s": times_s, "ego_xy_m": ego, "grid": grid}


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
