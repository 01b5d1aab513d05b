"""Reference implementations for tests and benchmarks: slow, explicit, obviously right.

``naive_unified_risk_field`` computes the unified risk field (``risk.field.unified_risk_field``) by
explicit loops over every point, collision check and footprint cell; ``make_problem`` builds the
seeded random multimodal scene both are run on.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import gaussian_filter

from risk.field import GAUSSIAN_TRUNCATE_SIGMAS, GridSpec, RiskFieldConfig, time_bins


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
                    mx, my = ((0.5 * (x + ego_xy_m[k, 0]), 0.5 * (y + ego_xy_m[k, 1]))
                              if config.collision_point == "midpoint" else (x, y))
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
