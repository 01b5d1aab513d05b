"""The reference path: poses along it and projections onto it."""

from __future__ import annotations

import numpy as np
import pytest

from sim.planning.path import ReferencePath


def _arc() -> ReferencePath:
    angle = np.linspace(0.0, np.pi / 2, 200)
    return ReferencePath.from_points(np.column_stack([20.0 * np.cos(angle), 20.0 * np.sin(angle)]))


def test_pose_at_follows_the_arc() -> None:
    path = _arc()
    np.testing.assert_allclose(path.length_m, 20.0 * np.pi / 2, rtol=1e-3)
    xy, yaw = path.pose_at(path.length_m / 2)
    np.testing.assert_allclose(np.hypot(*xy), 20.0, atol=0.01)
    np.testing.assert_allclose(yaw, np.pi / 4 + np.pi / 2, atol=0.02)


def test_project_gives_arc_length_and_signed_offset() -> None:
    path = _arc()
    angle = np.array([0.3, 0.8, 1.2])
    inside = np.column_stack([18.0 * np.cos(angle), 18.0 * np.sin(angle)])  # 2 m left of the CCW arc
    outside = np.column_stack([21.5 * np.cos(angle), 21.5 * np.sin(angle)])
    s_in, lateral_in = path.project(inside)
    s_out, lateral_out = path.project(outside)
    np.testing.assert_allclose(s_in, 20.0 * angle, atol=0.05)
    np.testing.assert_allclose(s_out, 20.0 * angle, atol=0.05)
    np.testing.assert_allclose(lateral_in, 2.0, atol=0.01)
    np.testing.assert_allclose(lateral_out, -1.5, atol=0.01)


def test_project_matches_a_brute_force_search() -> None:
    rng = np.random.default_rng(0)
    path = _arc()
    points = rng.uniform(-5.0, 25.0, (300, 2))
    s, lateral = path.project(points, neighbours=len(path.s_m))
    fine = np.linspace(0.0, path.length_m, 20001)
    xy, _ = path.pose_at(fine)
    nearest = np.argmin(np.linalg.norm(points[:, None] - xy[None], axis=-1), axis=1)
    brute = np.linalg.norm(points - xy[nearest], axis=1)
    np.testing.assert_allclose(np.abs(lateral), brute, atol=2e-3)
    fast_s, fast_lateral = path.project(points)
    near = np.abs(lateral) < 5.0  # near the path the KD-tree shortlist finds the same foot
    np.testing.assert_allclose(fast_s[near], s[near], atol=1e-6)
    np.testing.assert_allclose(fast_lateral[near], lateral[near], atol=1e-6)


def test_window_avoids_the_far_part_of_a_path_that_comes_back() -> None:
    out = np.column_stack([np.linspace(0.0, 50.0, 101), np.zeros(101)])
    back = np.column_stack([np.linspace(50.0, 0.0, 101), np.full(101, 4.0)])
    path = ReferencePath.from_points(np.vstack([out, back[1:]]))
    point = np.array([[10.0, 2.5]])
    s_any, _ = path.project(point)
    s_first, lateral = path.project(point, s_window_m=(0.0, 30.0))
    assert s_any[0] > 50.0
    np.testing.assert_allclose(s_first, 10.0, atol=1e-6)
    np.testing.assert_allclose(lateral, 2.5, atol=1e-6)
    s_far, lateral_far = path.project(np.array([[10.0, 30.0]]), s_window_m=(0.0, 5.0))
    assert np.isnan(s_far[0]) and np.isinf(lateral_far[0])


def test_degenerate_input_is_refused() -> None:
    with pytest.raises(ValueError, match="span less than"):
        ReferencePath.from_points(np.zeros((5, 2)))
