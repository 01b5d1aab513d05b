"""Polyline helpers of the converter against brute force and hand-made cases."""

from __future__ import annotations

import numpy as np

from scenarios import geometry


def _brute(points: np.ndarray, lines: list[np.ndarray]) -> np.ndarray:
    return np.min([geometry.project(points, line)[0] for line in lines], axis=0)


def test_fast_distances_agree_with_projection():
    rng = np.random.default_rng(0)
    lines = [np.cumsum(rng.normal(0.0, 0.6, (int(rng.integers(2, 300)), 2)), axis=0) for _ in range(6)]
    lines.append(np.array([[3.0, 4.0]]))  # a single point
    lines.append(np.array([[0.0, 0.0], [40.0, 0.0]]))  # one long segment
    points = rng.uniform(-20.0, 20.0, (500, 2))
    np.testing.assert_allclose(geometry.distance_to_polylines(points, lines), _brute(points, lines), atol=1e-9)
    np.testing.assert_allclose(geometry.near_distance_to_polylines(points, lines), _brute(points, lines), atol=1e-9)
    assert np.all(np.isinf(geometry.distance_to_polylines(points[:3], [])))


def test_densified_keeps_the_curve():
    line = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 0.4]])
    dense = geometry.densified(line, 1.0)
    assert np.max(np.linalg.norm(np.diff(dense, axis=0), axis=1)) <= 1.0 + 1e-12
    np.testing.assert_allclose(geometry.polyline_length_m(dense), geometry.polyline_length_m(line))
    np.testing.assert_allclose(dense[[0, -1]], line[[0, -1]])


def test_dedupe_keeps_the_last_point():
    xy = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.001, 0.0]])
    np.testing.assert_array_equal(geometry.dedupe_indices(xy), [0, 3])
    np.testing.assert_array_equal(geometry.dedupe_indices(xy[[0, 2]]), [0, 1])


def test_clear_point_moves_off_a_line_and_its_prolongation():
    line = np.array([[-10.0, 0.0], [0.0, 0.0]])
    prolonged = geometry.extended(line, 100.0)
    assert prolonged.shape == (4, 2) and prolonged[-1, 0] == 100.0
    found = geometry.clear_point(np.array([5.0, 0.0]), [prolonged], 0.25)
    assert found is not None and geometry.distance_to_polylines(found[None], [prolonged])[0] >= 0.25
    assert np.linalg.norm(found - [5.0, 0.0]) <= 0.5 + 1e-9
    np.testing.assert_allclose(geometry.clear_point(np.array([5.0, 3.0]), [prolonged], 0.25), [5.0, 3.0])


def test_trimmed_part_of_a_polyline():
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    np.testing.assert_allclose(geometry.trimmed(line, 2.0, 5.0), [[2.0, 0.0], [5.0, 0.0]])
    assert geometry.trimmed(line, 6.0, 5.0).shape == (0, 2)


def test_turning_back_across_an_end():
    from tests.networks.synthetic_maps import arc, line, u_turn_lanes

    u_turn = u_turn_lanes()[2].xy_m
    assert geometry.turns_back_across_an_end(u_turn, 25.0)
    left_turn = arc((0.0, 10.0), 10.0, -np.pi / 2, 0.0)[:, :2]  # a quarter circle
    assert not geometry.turns_back_across_an_end(left_turn, 25.0)
    assert not geometry.turns_back_across_an_end(line((0, 0), (20, 0))[:, :2], 25.0)
    assert not geometry.turns_back_across_an_end(u_turn, 1.0)  # it comes back 3.5 m to the side
