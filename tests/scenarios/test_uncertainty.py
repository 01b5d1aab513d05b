"""Perception uncertainty beyond the FOV: the training pool's scene test (paper, Experimental Setup)."""

from __future__ import annotations

import dataclasses

from scenarios.uncertainty import lanes_into_path, view_blocked_into_path
from tests.scenarios.crossroads import CROSS_LANE, EGO_LANE, FAR_LANE, crossroads_scenario


def test_the_crossing_lane_leads_into_the_path_and_the_building_hides_it():
    scene = crossroads_scenario(with_hidden_car=False)  # no logged interaction at all
    lanes = lanes_into_path(scene, 0)
    # The northbound lane crosses the ego's path; the ego's own lane is parallel; the far lane never meets it.
    assert CROSS_LANE in lanes and EGO_LANE not in lanes and FAR_LANE not in lanes
    blocked, evidence = view_blocked_into_path(scene, 0)
    assert blocked and evidence["steps_blocked"] >= 1 and evidence["longest_hidden_m"] >= 5.0


def test_without_the_building_nothing_on_the_crossing_lane_is_hidden():
    scene = crossroads_scenario(with_hidden_car=False)
    open_map = scene.replace(road_map=dataclasses.replace(scene.road_map, occluders=()))
    blocked, evidence = view_blocked_into_path(open_map, 0)
    assert not blocked and evidence["steps_blocked"] == 0
