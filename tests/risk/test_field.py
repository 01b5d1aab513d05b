"""Tests of the unified risk field (paper, "Occlusion Risk Modeling"): R_flow, C_collision,
R_collision, R_total, Gaussian filtering and normalisation, on small hand-built scenes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from risk.field import (
    GridSpec,
    RiskField,
    RiskFieldConfig,
    risk_along_path,
    splat_points,
    unified_risk_field,
)
from risk.reference import make_problem, naive_unified_risk_field

DT_S = 0.1  # [s] 10 Hz, as WOMD


def _grid(height: int = 40, width: int = 60) -> GridSpec:
    return GridSpec(origin_xy_m=np.zeros(2), height=height, width=width, resolution_m=0.5)


def _line(start_xy: tuple[float, float], velocity_mps: tuple[float, float], num_steps: int) -> np.ndarray:
    """(K, 2) [m] constant-velocity positions at 10 Hz."""
    t_s = DT_S * np.arange(num_steps)[:, None]
    return np.asarray(start_xy) + t_s * np.asarray(velocity_mps)


def _scene(trajectories: list[np.ndarray], ego_xy_m: np.ndarray | None = None) -> dict:
    """One mode per agent, all steps valid; no ego given = an ego far outside the grid (no events)."""
    xy = np.stack(trajectories)[:, None]  # (A, 1, K, 2)
    num_steps = xy.shape[2]
    ego_xy_m = np.full((num_steps, 2), -100.0) if ego_xy_m is None else ego_xy_m
    return {"agent_xy_m": xy, "agent_valid": np.ones(xy.shape[:3], bool),
            "times_s": DT_S * np.arange(num_steps), "ego_xy_m": ego_xy_m}


RAW = RiskFieldConfig(gaussian_sigma_m=0.0)  # no filtering: the raw exp(-lambda D) sums, normalised


# --------------------------------------------------------------------------------------------
# GridSpec
# --------------------------------------------------------------------------------------------


def test_grid_world_to_cell_of_cell_centres_round_trips():
    grid = GridSpec(origin_xy_m=np.array([-12.25, 7.5]), height=7, width=11, resolution_m=0.5)
    centres = grid.cell_centres_xy()
    assert centres.shape == (7, 11, 2)
    rows, cols = np.mgrid[0:7, 0:11]
    np.testing.assert_array_equal(grid.world_to_cell(centres), np.stack([rows, cols], axis=-1))
    assert grid.contains(centres).all()
    np.testing.assert_allclose(centres[0, 0], [-12.0, 7.75])
    np.testing.assert_allclose(centres[6, 10], [-12.25 + 10.5 * 0.5, 7.5 + 6.5 * 0.5])


def test_grid_contains_edges_and_outside():
    grid = _grid(4, 6)  # x in [0, 3), y in [0, 2)
    xy = np.array([[0.0, 0.0], [2.999, 1.999], [3.0, 1.0], [-0.001, 1.0], [1.0, 2.0], [np.nan, 1.0]])
    np.testing.assert_array_equal(grid.contains(xy), [True, True, False, False, False, False])
    np.testing.assert_array_equal(grid.world_to_cell(xy[:2]), [[0, 0], [3, 5]])


def test_grid_around_covers_points_with_margin():
    points = np.array([[3.3, -2.1], [10.05, 4.0], [0.7, 1.2]])
    grid = GridSpec.around(points, margin_m=2.0, resolution_m=0.5)
    assert grid.contains(points).all()
    corners = np.array([[0.7 - 2.0, -2.1 - 2.0], [10.05 + 2.0, 4.0 + 2.0]])
    assert grid.contains(corners).all()
    np.testing.assert_allclose(grid.origin_xy_m / 0.5, np.round(grid.origin_xy_m / 0.5))  # snapped
    assert grid.width * 0.5 < 10.05 - 0.7 + 4.0 + 2 * 0.5  # no more than a cell of slack per side


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"origin_xy_m": np.zeros(2), "height": 0, "width": 3}, "height"),
    ({"origin_xy_m": np.zeros(2), "height": 3, "width": 2.5}, "width"),
    ({"origin_xy_m": np.zeros(3), "height": 3, "width": 3}, "origin_xy_m"),
    ({"origin_xy_m": np.zeros(2), "height": 3, "width": 3, "resolution_m": 0.0}, "resolution_m"),
])
def test_grid_rejects_bad_fields(kwargs, name):
    with pytest.raises(ValueError, match=name):
        GridSpec(**kwargs)


# --------------------------------------------------------------------------------------------
# Flow risk
# --------------------------------------------------------------------------------------------


def test_flow_risk_is_exp_minus_lambda_d_on_hand_computed_cells():
    # Two points 6 m apart (their footprints do not overlap), so speed 60 m/s: active.
    p0, p1 = (2.3, 2.1), (8.3, 2.1)
    scene = _scene([np.array([p0, p1])])
    grid = _grid(10, 40)
    for decay in (1.0, 2.5):
        config = RiskFieldConfig(decay_per_m=decay, splat_radius_m=1.5, gaussian_sigma_m=0.0)
        values = unified_risk_field(grid=grid, config=config, **scene).values
        # Home cell of p0: (row 4, col 4), centre (2.25, 2.25); p1 sits at the same spot in its cell,
        # so both home cells hold the maximum.
        d_home = math.hypot(2.3 - 2.25, 2.1 - 2.25)
        d_col6 = math.hypot(2.3 - 3.25, 2.1 - 2.25)  # 0.962 m, inside the 1.5 m disc
        d_col7 = math.hypot(2.3 - 3.75, 2.1 - 2.25)  # 1.458 m, inside
        d_row1 = math.hypot(2.3 - 2.25, 2.1 - 0.75)  # 1.351 m, inside
        np.testing.assert_allclose(values[4, 4], 1.0)
        np.testing.assert_allclose(values[4, 16], 1.0)
        np.testing.assert_allclose(values[4, 6], math.exp(-decay * (d_col6 - d_home)), rtol=1e-6)
        np.testing.assert_allclose(values[4, 7], math.exp(-decay * (d_col7 - d_home)), rtol=1e-6)
        np.testing.assert_allclose(values[1, 4], math.exp(-decay * (d_row1 - d_home)), rtol=1e-6)
        assert values[4, 8] == 0.0  # centre (4.25, 2.25) is 1.956 m away: outside the disc
        assert values[0, 4] == 0.0  # centre (2.25, 0.25) is 1.851 m away


def test_zero_radius_is_the_papers_indicator():
    scene = _scene([np.array([(2.3, 2.1), (8.3, 2.1)])])
    config = RiskFieldConfig(splat_radius_m=0.0, gaussian_sigma_m=0.0)
    values = unified_risk_field(grid=_grid(10, 40), config=config, **scene).values
    assert np.count_nonzero(values) == 2
    assert values[4, 4] == 1.0 and values[4, 16] == 1.0


def test_flow_risk_peaks_on_path_and_decays_with_distance():
    # An agent driving along y = 10.1 m at 8 m/s across a 30 m x 20 m grid.
    scene = _scene([_line((1.0, 10.1), (8.0, 0.0), 40)])
    field = unified_risk_field(grid=_grid(40, 60), **scene)
    column = field.values[:, 30]  # x = 15.25 m, mid-path
    path_row = 20  # y in [10, 10.5)
    assert column.argmax() == path_row
    above, below = column[path_row:], column[:path_row + 1][::-1]
    assert np.all(np.diff(above) <= 1e-12) and np.all(np.diff(below) <= 1e-12)
    assert column[path_row] > 0.5
    reach_rows = math.ceil((1.5 + 3 * 1.0) / 0.5) + 1  # footprint + 3 sigma of the filter
    assert column[path_row + reach_rows] == 0.0 and column[path_row - reach_rows] == 0.0


def test_stationary_agents_are_filtered():
    rng = np.random.default_rng(3)
    parked = np.full((40, 2), (5.2, 5.2)) + rng.normal(0.0, 0.01, (40, 2))  # jitter ~0.2 m/s
    moving = _line((1.0, 15.1), (6.0, 0.0), 40)
    scene = _scene([parked, moving])
    field = unified_risk_field(grid=_grid(), config=RAW, **scene)
    assert field.values[10, 10] == 0.0  # the parked agent's cell
    assert field.values[30, 20] > 0.0  # on the moving agent's path
    kept = unified_risk_field(grid=_grid(), config=RiskFieldConfig(v_min_mps=0.0, gaussian_sigma_m=0.0),
                              **scene)
    assert kept.values[10, 10] == 1.0  # 40 points in one spot dominate once the filter is off


def test_stationary_filter_is_per_mode():
    moving = _line((1.0, 5.1), (6.0, 0.0), 40)
    parked = np.full((40, 2), (20.0, 15.0))
    xy = np.stack([moving, parked])[None]  # (1, 2, K, 2): one agent, a moving and a waiting mode
    valid = np.ones((1, 2, 40), bool)
    field = unified_risk_field(xy, valid, DT_S * np.arange(40), np.full((40, 2), -100.0), _grid(), RAW)
    assert field.values[30, 40] == 0.0 and field.values[10, 20] > 0.0


# --------------------------------------------------------------------------------------------
# Collision risk and fusion
# --------------------------------------------------------------------------------------------


COLLISION_ONLY = RiskFieldConfig(alpha=0.0, beta=1.0, gaussian_sigma_m=0.0, collision_distance_m=3.0)


def test_collision_risk_needs_same_place_at_same_time():
    ego = _line((2.0, 10.1), (5.0, 0.0), 40)  # along y = 10.1, reaches x = 12 at t = 2 s
    meet = _line((12.1, 0.1), (0.0, 5.0), 40)  # crosses x = 12.1, at (12.1, 10.1) at t = 2 s
    late = _line((12.1, -9.9), (0.0, 5.0), 40)  # same crossing point, at t = 4 s: ego long gone
    grid = _grid()
    met = unified_risk_field(grid=grid, config=COLLISION_ONLY, **_scene([meet], ego))
    missed = unified_risk_field(grid=grid, config=COLLISION_ONLY, **_scene([late], ego))
    assert not missed.values.any()
    # Hotspot at the agent's points of the close pairs, around the crossing (12.1, 10.1)
    row, col = np.unravel_index(met.values.argmax(), met.values.shape)
    assert abs(col - 24) <= 1 and abs(row - 20) <= 5  # on the agent's line x = 12.1, in its close stretch
    # Only steps with ||ego - agent|| < 3 m count: the hotspot spans at most the 3 m around it.
    centres = grid.cell_centres_xy()[met.values > 0]
    assert np.max(np.hypot(centres[:, 0] - 12.1, centres[:, 1] - 10.1)) < 3.0 / math.sqrt(2) + 1.5 + 0.5
    # With flow risk on, both agents paint their paths; only the meeting one adds a collision term.
    both = unified_risk_field(grid=grid, config=RiskFieldConfig(gaussian_sigma_m=0.0),
                              **_scene([meet, late], ego))
    peak_row, peak_col = np.unravel_index(both.values.argmax(), both.values.shape)
    assert abs(peak_col - 24) <= 1 and abs(peak_row - 20) <= 5  # the collision term tops the flow there


def test_collision_threshold_delta():
    ego = _line((2.0, 10.0), (5.0, 0.0), 40)
    grid = _grid()
    for offset_m, expect in ((2.9, True), (3.1, False)):
        beside = _line((2.0, 10.0 + offset_m), (5.0, 0.0), 40)  # alongside, offset_m to the left
        field = unified_risk_field(grid=grid, config=COLLISION_ONLY, **_scene([beside], ego))
        assert field.values.any() == expect


def test_collision_points_are_the_agents_points_or_the_midpoints():
    # One close pair at step 1 only: agent at (10.2, 13.3), ego at (10.2, 11.3): midpoint (10.2, 12.3).
    agent = np.array([[10.2, 25.0], [10.2, 13.3], [10.2, 1.0]])
    ego = np.array([[1.0, 11.3], [10.2, 11.3], [19.0, 11.3]])
    config = RiskFieldConfig(alpha=0.0, beta=1.0, splat_radius_m=0.0, gaussian_sigma_m=0.0)
    field = unified_risk_field(grid=_grid(), config=config, **_scene([agent], ego))
    assert np.count_nonzero(field.values) == 1
    assert field.values[26, 20] == 1.0  # the paper's event point: the agent's, cell of (10.2, 13.3)
    midpoint = unified_risk_field(grid=_grid(), config=dataclasses.replace(config, collision_point="midpoint"),
                                  **_scene([agent], ego))
    assert np.count_nonzero(midpoint.values) == 1
    assert midpoint.values[24, 20] == 1.0  # cell of (10.2, 12.3)
    with pytest.raises(ValueError, match="collision_point"):
        RiskFieldConfig(collision_point="ego")


def test_fusion_weights_alpha_beta():
    ego = _line((2.0, 10.1), (5.0, 0.0), 40)
    meet = _line((12.1, 0.1), (0.0, 5.0), 40)
    scene = _scene([meet], ego)
    grid = _grid()
    # Raw components from the same splatting, built by hand from the scene.
    flow = splat_points(meet, np.ones(40), grid, 1.0, 1.5)[0]
    close = np.hypot(*(meet - ego).T) < 3.0
    collision = splat_points(meet[close], np.ones(close.sum()), grid, 1.0, 1.5)[0]
    assert collision.any()
    for alpha, beta in ((1.0, 0.0), (0.0, 1.0), (1.0, 2.0), (0.5, 4.0)):
        config = RiskFieldConfig(alpha=alpha, beta=beta, gaussian_sigma_m=0.0)
        values = unified_risk_field(grid=grid, config=config, **scene).values
        expected = alpha * flow + beta * collision
        np.testing.assert_allclose(values, expected / expected.max(), rtol=1e-5, atol=1e-7)
    # Only the ratio alpha / beta matters after normalisation.
    a = unified_risk_field(grid=grid, config=RiskFieldConfig(alpha=1.0, beta=2.0), **scene).values
    b = unified_risk_field(grid=grid, config=RiskFieldConfig(alpha=3.0, beta=6.0), **scene).values
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)


def test_mode_weights_scale_contributions():
    left = _line((1.0, 5.1), (6.0, 0.0), 40)
    right = _line((1.0, 15.1), (6.0, 0.0), 40)
    xy = np.stack([left, right])[None]  # (1, 2, K, 2)
    valid = np.ones((1, 2, 40), bool)
    times = DT_S * np.arange(40)
    ego = np.full((40, 2), -100.0)
    field = unified_risk_field(xy, valid, times, ego, _grid(), RAW, mode_weights=np.array([[0.8, 0.2]]))
    np.testing.assert_allclose(field.values[30, 20] / field.values[10, 20], 0.25, rtol=1e-6)
    none = unified_risk_field(xy, valid, times, ego, _grid(), RAW, mode_weights=np.array([[0.0, 1.0]]))
    assert none.values[10, 20] == 0.0


# --------------------------------------------------------------------------------------------
# Range, empty inputs, per-time slices
# --------------------------------------------------------------------------------------------


def test_values_lie_in_unit_interval():
    problem = make_problem(seed=1, num_agents=6, num_modes=3, num_steps=30, size_cells=80)
    for per_time in (False, True):
        field = unified_risk_field(**problem, per_time=per_time)
        assert field.values.dtype == np.float64
        assert field.values.min() >= 0.0
        np.testing.assert_allclose(field.values.max(), 1.0)


def test_empty_inputs_give_a_zero_field():
    grid = _grid()
    times = DT_S * np.arange(10)
    ego = _line((0.0, 0.0), (5.0, 0.0), 10)
    no_agents = unified_risk_field(np.zeros((0, 6, 10, 2)), np.zeros((0, 6, 10), bool), times, ego, grid)
    assert no_agents.values.shape == grid.shape and not no_agents.values.any()
    all_invalid = unified_risk_field(np.full((2, 3, 10, 2), np.nan), np.zeros((2, 3, 10), bool), times,
                                     ego, grid, per_time=True)
    assert all_invalid.values.shape == (8, *grid.shape) and not all_invalid.values.any()
    outside = unified_risk_field(np.full((1, 1, 10, 2), 500.0) + np.arange(10)[:, None], np.ones(
        (1, 1, 10), bool), times, ego, grid)
    assert not outside.values.any()


def test_per_time_slices_localise_risk_in_time():
    # An agent driving +x at 5 m/s for 8 s: 40 m, 1 s slices each cover 5 m.
    scene = _scene([_line((2.0, 10.1), (5.0, 0.0), 80)])
    grid = _grid(40, 100)
    field = unified_risk_field(grid=grid, per_time=True, **scene)
    assert field.values.shape == (8, 40, 100)
    np.testing.assert_allclose(field.times_s, 0.45 + np.arange(8))  # mean time of each 10-step bin
    peak_cols = [np.unravel_index(s.argmax(), s.shape)[1] for s in field.values]
    mid_x_m = 2.0 + 5.0 * field.times_s  # where the agent is mid-slice
    np.testing.assert_allclose((np.array(peak_cols) + 0.5) * 0.5, mid_x_m, atol=1.0)
    assert field.values[0, 20, 80] == 0.0 and field.values[7, 20, 80] > 0.5  # x = 40.25 m: late only
    np.testing.assert_allclose(field.values.max(), 1.0)  # one normalisation for every slice
    # Slices add up to the static field (both normalised by their own max).
    static = unified_risk_field(grid=grid, **scene).values
    summed = field.values.sum(axis=0)
    np.testing.assert_allclose(summed / summed.max(), static, rtol=1e-6, atol=1e-9)
    # sample_at_time picks the slice nearest in time
    xy = np.array([[40.25, 10.25]])
    assert field.sample_at_time(xy, 0.2)[0] == 0.0
    np.testing.assert_allclose(field.sample_at_time(xy, 7.9), field.values[7, 20, 80])
    np.testing.assert_allclose(risk_along_path(field, np.repeat(xy, 2, 0), np.array([0.0, 9.0])),
                               [0.0, field.values[7, 20, 80]])


def test_per_time_bins_are_clipped_to_the_steps():
    scene = _scene([_line((2.0, 10.1), (5.0, 0.0), 3)])
    field = unified_risk_field(grid=_grid(), per_time=True, **scene)
    assert field.values.shape[0] == 3


# --------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------


def test_sample_is_bilinear_between_cell_centres_and_zero_outside():
    grid = _grid(3, 4)
    values = np.arange(12, dtype=float).reshape(3, 4) / 11.0
    field = RiskField(grid=grid, values=values)
    centres = grid.cell_centres_xy().reshape(-1, 2)
    np.testing.assert_allclose(field.sample(centres), values.ravel())
    between = np.array([[0.5, 0.25], [0.5, 0.5], [0.1, 0.1], [-0.1, 0.5], [1.0, 1.6]])
    expected = [0.5 * (values[0, 0] + values[0, 1]), values[0:2, 0:2].mean(), values[0, 0], 0.0, 0.0]
    np.testing.assert_allclose(field.sample(between), expected)
    np.testing.assert_allclose(risk_along_path(field, centres[:3]), values.ravel()[:3])
    with pytest.raises(ValueError, match="sample_at_time"):
        field.sample_at_time(centres, 0.0)


def test_risk_field_validates_values():
    grid = _grid(3, 4)
    with pytest.raises(ValueError, match="values"):
        RiskField(grid=grid, values=np.full((3, 4), 1.5))
    with pytest.raises(ValueError, match="values"):
        RiskField(grid=grid, values=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="times_s"):
        RiskField(grid=grid, values=np.zeros((2, 3, 4)), times_s=np.array([1.0, 0.5]))
    per_time = RiskField(grid=grid, values=np.zeros((2, 3, 4)), times_s=np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="sample_at_time"):
        per_time.sample(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="times_s"):
        risk_along_path(per_time, np.zeros((1, 2)))


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def _good_inputs() -> dict:
    return {"agent_xy_m": np.zeros((2, 3, 5, 2)), "agent_valid": np.ones((2, 3, 5), bool),
            "times_s": DT_S * np.arange(5), "ego_xy_m": np.zeros((5, 2)), "grid": _grid()}


@pytest.mark.parametrize(("change", "name"), [
    ({"agent_xy_m": np.zeros((2, 3, 4, 2))}, "agent_xy_m"),
    ({"agent_valid": np.ones((2, 3, 5), int)}, "agent_valid"),
    ({"agent_valid": np.ones((2, 3, 4), bool)}, "agent_valid"),
    ({"times_s": np.array([0.0, 0.1, 0.1, 0.2, 0.3])}, "times_s"),
    ({"times_s": np.zeros(0)}, "times_s"),
    ({"ego_xy_m": np.zeros((4, 2))}, "ego_xy_m"),
    ({"ego_xy_m": np.full((5, 2), np.inf)}, "ego_xy_m"),
    ({"mode_weights": -np.ones((2, 3))}, "mode_weights"),
    ({"mode_weights": np.ones((3, 2))}, "mode_weights"),
    ({"grid": "not a grid"}, "grid"),
    ({"config": {"alpha": 1.0}}, "config"),
])
def test_unified_risk_field_rejects_bad_inputs(change, name):
    inputs = _good_inputs() | change
    with pytest.raises(ValueError, match=name):
        unified_risk_field(**inputs)


def test_nan_at_a_valid_step_is_rejected():
    inputs = _good_inputs()
    inputs["agent_xy_m"][1, 2, 3, 0] = np.nan
    with pytest.raises(ValueError, match="agent_xy_m"):
        unified_risk_field(**inputs)
    inputs["agent_valid"][1, 2, 3] = False  # the same NaN at an invalid step is ignored
    unified_risk_field(**inputs)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"v_min_mps": -0.1}, "v_min_mps"),
    ({"decay_per_m": -1.0}, "decay_per_m"),
    ({"decay_per_m": 1e-9}, "decay_per_m"),
    ({"splat_radius_m": float("nan")}, "splat_radius_m"),
    ({"collision_distance_m": 0.0}, "collision_distance_m"),
    ({"alpha": 0.0, "beta": 0.0}, "alpha"),
    ({"beta": -1.0}, "beta"),
    ({"gaussian_sigma_m": -1.0}, "gaussian_sigma_m"),
    ({"per_time_bins": 0}, "per_time_bins"),
    ({"per_time_bins": 2.0}, "per_time_bins"),
])
def test_config_rejects_bad_values(kwargs, name):
    with pytest.raises(ValueError, match=name):
        RiskFieldConfig(**kwargs)


# --------------------------------------------------------------------------------------------
# Vectorised vs naive reference
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("config", [
    RiskFieldConfig(),
    RiskFieldConfig(splat_radius_m=0.0, gaussian_sigma_m=0.0),
    RiskFieldConfig(decay_per_m=0.0, splat_radius_m=2.2, beta=5.0),
    RiskFieldConfig(decay_per_m=3.0, splat_radius_m=0.7, collision_distance_m=6.0, gaussian_sigma_m=0.4,
                    per_time_bins=3),
], ids=["default", "indicator", "flat-disc", "narrow"])
def test_vectorised_matches_naive_reference(config):
    problem = make_problem(seed=7, num_agents=8, num_modes=3, num_steps=25, size_cells=60)
    # Send the ego through the agents so collision events exist, and weigh the modes unevenly.
    problem["ego_xy_m"] = problem["agent_xy_m"][5, 0][::-1].copy()
    problem["ego_xy_m"][~problem["agent_valid"][5, 0][::-1]] = 15.0
    weights = np.random.default_rng(0).uniform(0.0, 1.0, (8, 3))
    for per_time in (False, True):
        fast = unified_risk_field(config=config, mode_weights=weights, per_time=per_time, **problem)
        slow = naive_unified_risk_field(config=config, mode_weights=weights, per_time=per_time, **problem)
        assert fast.values.shape == slow.shape
        np.testing.assert_allclose(fast.values, slow, rtol=1e-5, atol=1e-6)
        assert np.count_nonzero(slow) > 100


def test_time_sigma_spreads_an_agent_over_neighbouring_slices_only_when_asked():
    # An agent driving +x at 5 m/s, one slice per 0.1 s step: without the time filter, the slice at
    # step 40 (x = 22 m) holds nothing 10 m behind the agent; with sigma = 0.5 s it holds a trace there.
    scene = _scene([_line((2.0, 10.1), (5.0, 0.0), 80)])
    grid = _grid(40, 100)
    sharp = unified_risk_field(grid=grid, per_time=True, config=RiskFieldConfig(per_time_bins=80), **scene)
    smooth = unified_risk_field(grid=grid, per_time=True,
                                config=RiskFieldConfig(per_time_bins=80, time_sigma_s=0.5), **scene)
    behind = np.array([[17.25, 10.25]])  # where the agent was 1 s before step 40
    assert sharp.sample_at_time(behind, 4.0)[0] == 0.0
    assert smooth.sample_at_time(behind, 4.0)[0] > 0.01
    assert smooth.values.max() == pytest.approx(1.0) and smooth.values.min() >= 0.0
    # A static field ignores it.
    np.testing.assert_array_equal(unified_risk_field(grid=grid, config=RiskFieldConfig(time_sigma_s=0.5),
                                                     **scene).values, unified_risk_field(grid=grid, **scene).values)
    with pytest.raises(ValueError, match="time_sigma_s"):
        RiskFieldConfig(time_sigma_s=-1.0)
