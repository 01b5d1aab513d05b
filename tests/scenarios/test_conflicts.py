"""The corridor-entry search SRQ-P and wc-phantom share, on hand-built lanes around a straight path."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios.conflicts import corridor_entries, corridor_mask
from scenarios.model import Lane, RoadMap
from sim.planning.path import ReferencePath

PATH = ReferencePath.from_points(np.column_stack([np.arange(0.0, 80.5, 0.5), np.zeros(161)]))  # east along y = 0


def _lane(lane_id: int, start: tuple[float, float], end: tuple[float, float]) -> Lane:
    t = np.linspace(0.0, 1.0, 121)[:, None]
    xy = np.asarray(start) + t * (np.asarray(end) - np.asarray(start))
    return Lane(lane_id, np.column_stack([xy, np.zeros(len(xy))]))


def test_a_crossing_lane_enters_once_at_its_crossing_with_the_cosine_of_a_right_angle() -> None:
    entries = list(corridor_entries(PATH, RoadMap(lanes=(_lane(1, (40.0, -30.0), (40.0, 30.0)),)), 3.0))
    assert len(entries) == 1
    entry = entries[0]
    assert entry.s_m[entry.index] == pytest.approx(40.0, abs=0.6)
    assert abs(entry.lateral_m[entry.index]) <= 3.0 and abs(entry.cos) < 0.05
    assert entry.near.sum() == pytest.approx(6.0 / 0.5, abs=2)  # about 6 m of the lane inside a 3 m corridor


@pytest.mark.parametrize(("start", "end", "cos"), [((10.0, 2.0), (70.0, 2.0), 1.0), ((70.0, -2.0), (10.0, -2.0), -1.0)])
def test_lanes_alongside_the_path_enter_with_the_cosine_of_their_direction(start, end, cos) -> None:
    (entry,) = corridor_entries(PATH, RoadMap(lanes=(_lane(1, start, end),)), 3.0)
    assert entry.index == 0 and entry.cos == pytest.approx(cos, abs=1e-6)


def test_a_lane_outside_the_corridor_or_too_short_does_not_enter() -> None:
    far = _lane(1, (0.0, 10.0), (80.0, 10.0))
    single = Lane(2, np.array([[40.0, 0.0, 0.0]]))
    assert list(corridor_entries(PATH, RoadMap(lanes=(far, single)), 3.0)) == []
    mask = corridor_mask(PATH, np.array([[40.0, 2.9], [40.0, 3.1], [200.0, 0.0]]), 3.0)
    assert mask.tolist() == [True, False, False]
