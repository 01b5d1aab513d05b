"""Model constructors copy the caller's arrays (and freeze their own), never freeze the caller's."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios.model import Lane


def test_a_lane_copies_a_writeable_array_and_leaves_it_writeable() -> None:
    points = np.zeros((3, 3))
    points[:, 0] = [0.0, 1.0, 2.0]
    lane = Lane(1, points)
    assert points.flags.writeable
    points[0, 0] = 99.0  # the caller may go on using its array
    assert lane.xyz_m[0, 0] == 0.0
    with pytest.raises(ValueError):
        lane.xyz_m[0, 0] = 5.0  # the model's own copy is read-only


def test_read_only_arrays_are_shared_not_copied() -> None:
    lane = Lane(1, np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    again = Lane(2, lane.xyz_m)
    assert again.xyz_m is lane.xyz_m
