"""Planner interface: the along-path occupancy that feeds the collision term, and the registry."""

from __future__ import annotations

import numpy as np
import pytest

from sim.planning.methods import PLANNERS, PredictedAgents, make_planner, path_occupancy_s
from sim.planning.path import ReferencePath

EGO_LENGTH, EGO_WIDTH = 4.5, 2.0


def _path() -> ReferencePath:
    return ReferencePath.from_points(np.column_stack([np.linspace(0.0, 100.0, 201), np.zeros(201)]))


def _agent(x: float, y: float, vx: float, vy: float, k: int = 40) -> PredictedAgents:
    return PredictedAgents.constant_velocity(np.array([1]), np.array([[x, y]]), np.array([np.arctan2(vy, vx)]),
                                             np.array([[vx, vy]]), np.array([4.5]), np.array([2.0]), k, 0.1)


def test_a_stopped_car_ahead_occupies_the_path_from_its_rear() -> None:
    occ = path_occupancy_s(_path(), _agent(40.0, 0.0, 0.0, 0.0), 10.0, EGO_LENGTH, EGO_WIDTH)
    # its rear corners lie at 37.75 m; the ego's centre must stay half an ego length behind that.
    np.testing.assert_allclose(occ, 37.75 - EGO_LENGTH / 2, atol=1e-9)


def test_a_crossing_car_occupies_the_path_only_while_it_crosses() -> None:
    occ = path_occupancy_s(_path(), _agent(50.0, -20.0, 0.0, 10.0), 10.0, EGO_LENGTH, EGO_WIDTH)[0]
    t = 0.1 * np.arange(1, 41)
    crossing = np.abs(-20.0 + 10.0 * t) <= 4.5 / 2 + EGO_WIDTH / 2 + 0.3 + 1e-9
    assert np.isfinite(occ[crossing]).all() and np.isnan(occ[~crossing]).all()
    np.testing.assert_allclose(occ[crossing], 50.0 - 1.0 - EGO_LENGTH / 2, atol=0.05)


def test_a_follower_predicted_to_drive_through_the_ego_is_not_yielded_to() -> None:
    occ = path_occupancy_s(_path(), _agent(2.0, 0.0, 15.0, 0.0), 10.0, EGO_LENGTH, EGO_WIDTH)
    assert np.isnan(occ).all()


def test_a_car_crossing_the_ego_s_own_body_is_not_an_obstacle_ahead() -> None:
    occ = path_occupancy_s(_path(), _agent(10.5, -8.0, 0.0, 8.0), 10.0, EGO_LENGTH, EGO_WIDTH)
    assert np.isnan(occ).all()


def test_a_car_crossing_just_in_front_of_the_ego_s_nose_blocks_it_where_it_stands() -> None:
    # Northbound at x = 12.5: its box spans 11.5-13.5 m along the path, across the front bumper (12.25 m).
    occ = path_occupancy_s(_path(), _agent(12.5, -8.0, 0.0, 8.0), 10.0, EGO_LENGTH, EGO_WIDTH)[0]
    crossing = np.isfinite(occ)
    assert crossing.any()
    np.testing.assert_allclose(occ[crossing], 10.0)  # the ego's own arc length: it may not move on
    # Once the car is past, nothing is left.
    assert not crossing[-1]


def test_registry_refuses_unknown_names() -> None:
    assert "noap" in PLANNERS and make_planner("NOAP").name == "noap"
    with pytest.raises(KeyError, match="known: full-obs, noap"):
        make_planner("bogus")


def _occupancy_reference(path: ReferencePath, agents: PredictedAgents, s_now_m: float) -> np.ndarray:
    """``path_occupancy_s`` without its shortcuts: every box projected, no pruning, no stationary reuse."""
    from scenarios.geometry import box_corners

    o, k = agents.xy_m.shape[:2]
    half = np.stack([agents.length_m, agents.width_m], axis=1) / 2
    window = (s_now_m - EGO_LENGTH, s_now_m + 80.0)
    _, centre_lateral = path.project(agents.xy_m.reshape(-1, 2), window)
    near_path = np.abs(centre_lateral.reshape(o, k)) <= EGO_WIDTH / 2 + 0.3 + np.hypot(*half.T)[:, None]
    corners = box_corners(agents.xy_m, agents.yaw_rad, agents.length_m[:, None], agents.width_m[:, None])
    s, lateral = (a.reshape(o, k, 4) for a in path.project(corners.reshape(-1, 2), window))
    s, lateral = np.where(near_path[..., None], s, np.nan), np.where(near_path[..., None], lateral, np.inf)
    reach = EGO_WIDTH / 2 + 0.3
    near = np.abs(lateral) <= reach
    straddles = (lateral.max(-1) > 0) & (lateral.min(-1) < 0) & (np.abs(lateral).min(-1) <= reach + np.max(half))
    nearest = np.min(np.where(near | straddles[..., None], s, np.inf), axis=-1)
    farthest = np.max(np.where((near | straddles[..., None]) & np.isfinite(s), s, -np.inf), axis=-1)
    ahead = (near.any(-1) | straddles) & (farthest > s_now_m + EGO_LENGTH / 2) & np.isfinite(nearest)
    ego_xy, ego_yaw = path.pose_at(s_now_m)
    behind = (agents.xy_m[:, 0] - ego_xy) @ np.array([np.cos(ego_yaw), np.sin(ego_yaw)]) < 0
    aligned = np.cos(agents.yaw_rad[:, 0] - ego_yaw) > np.cos(np.pi / 3)
    ahead &= ~(behind & aligned)[:, None]
    return np.where(ahead, np.maximum(nearest - EGO_LENGTH / 2, s_now_m), np.nan)


def test_occupancy_shortcuts_change_nothing() -> None:
    # A bent path, many cars near and far, some parked (projected once for the whole horizon).
    angle = np.linspace(0.0, np.pi / 2, 60)
    bend = np.column_stack([60.0 + 25.0 * np.sin(angle), 25.0 - 25.0 * np.cos(angle)])
    path = ReferencePath.from_points(np.vstack([np.column_stack([np.linspace(0.0, 59.0, 60), np.zeros(60)]), bend,
                                                np.column_stack([np.full(40, 85.0), np.linspace(26.0, 65.0, 40)])]))
    rng = np.random.default_rng(3)
    n = 60
    xy = rng.uniform([-10.0, -30.0], [110.0, 70.0], (n, 2))
    vel = rng.uniform(-12.0, 12.0, (n, 2)) * (rng.uniform(size=(n, 1)) > 0.3)  # 30% parked
    agents = PredictedAgents.constant_velocity(np.arange(n), xy, rng.uniform(-np.pi, np.pi, n), vel,
                                               rng.uniform(3.5, 12.0, n), rng.uniform(1.6, 2.6, n), 40, 0.1)
    for s_now in (0.0, 30.0, 70.0, 110.0):
        expected = _occupancy_reference(path, agents, s_now)
        assert np.isfinite(expected).any()
        np.testing.assert_array_equal(path_occupancy_s(path, agents, s_now, EGO_LENGTH, EGO_WIDTH), expected)
