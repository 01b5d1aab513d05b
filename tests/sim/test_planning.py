"""Planner interface: the along-path occupancy that feeds the collision term, and the registry."""

from __future__ import annotations

import numpy as np
import pytest

from sim.methods import PLANNERS, PredictedAgents, make_planner, path_occupancy_s
from sim.path import ReferencePath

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


def test_registry_refuses_unknown_names() -> None:
    assert "noap" in PLANNERS and make_planner("NOAP").name == "noap"
    with pytest.raises(KeyError, match="known: noap"):
        make_planner("bogus")
