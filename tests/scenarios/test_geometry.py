"""The polyline and box kernel: the separating-axis overlap test the closed loop ends episodes with."""

from __future__ import annotations

import numpy as np

from results.metrics import ttc_oriented_boxes
from scenarios.geometry import boxes_overlap


def test_boxes_overlap_as_the_ttc_kernel_sees_them_at_time_zero() -> None:
    rng = np.random.default_rng(3)
    n = 2000
    d0 = rng.uniform(-8, 8, (n, 2))
    yaw_a, yaw_b = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    size_a, size_b = rng.uniform(1, 6, (n, 2)), rng.uniform(1, 6, (n, 2))
    overlap = boxes_overlap(d0, yaw_a, yaw_b, size_a, size_b)
    _, now = ttc_oriented_boxes(d0, np.zeros((n, 2)), yaw_a, yaw_b, size_a, size_b)
    np.testing.assert_array_equal(overlap, now)
    assert 0.1 < overlap.mean() < 0.9  # both outcomes are exercised


def test_boxes_touching_overlap_and_a_gap_does_not() -> None:
    size = np.array([4.0, 2.0])
    assert boxes_overlap(np.array([4.0, 0.0]), 0.0, 0.0, size, size)  # end to end: touching
    assert not boxes_overlap(np.array([4.01, 0.0]), 0.0, 0.0, size, size)
    # a box turned 90 degrees beside the first: its half length reaches 2 m across, the first's 1 m
    assert boxes_overlap(np.array([0.0, 3.0]), 0.0, np.pi / 2, size, size)
    assert not boxes_overlap(np.array([0.0, 3.01]), 0.0, np.pi / 2, size, size)
