"""Interaction types from hand-built paths, and the selection that keeps only conflicts."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from scenarios.model import Occluder, RoadMap, Scenario, Tracks, TrafficSignals
from scenarios.selection import (
    CONFLICT_TYPES,
    CROSSING,
    FOLLOWING,
    INTERACTION_TYPES,
    MERGING,
    ONCOMING_LEFT_TURN,
    PASSING,
    SelectionConfig,
    choose_ego,
    classify_interaction,
    occluded_interactions,
    path_conflicts,
    stored_choice,
)


def line(start: tuple[float, float], heading_deg: float, length_m: float, step_m: float = 1.0) -> tuple:
    """(P, 2) points and (P,) headings of a straight path."""
    heading = math.radians(heading_deg)
    s = np.arange(0.0, length_m + 1e-9, step_m)
    xy = np.asarray(start, float) + s[:, None] * np.array([math.cos(heading), math.sin(heading)])
    return xy, np.full(s.size, heading)


def arc(centre: tuple[float, float], radius_m: float, start_deg: float, end_deg: float, step_m: float = 1.0) -> tuple:
    """Points and headings of a circular arc from polar angle start to end (CCW if end > start)."""
    sweep = math.radians(end_deg - start_deg)
    n = max(2, round(abs(sweep) * radius_m / step_m) + 1)
    angle = math.radians(start_deg) + np.linspace(0.0, sweep, n)
    xy = np.asarray(centre, float) + radius_m * np.column_stack([np.cos(angle), np.sin(angle)])
    return xy, angle + math.copysign(math.pi / 2, sweep)


def join(*pieces: tuple) -> tuple:
    """Consecutive pieces as one path (the first point of each later piece dropped: it repeats)."""
    xy = np.concatenate([pieces[0][0]] + [p[0][1:] for p in pieces[1:]])
    yaw = np.concatenate([pieces[0][1]] + [p[1][1:] for p in pieces[1:]])
    return xy, np.angle(np.exp(1j * yaw))


def nearest(path: tuple, point: tuple[float, float]) -> int:
    return int(np.argmin(np.linalg.norm(path[0] - np.asarray(point), axis=1)))


def kind(ego: tuple, other: tuple, point: tuple[float, float], config: SelectionConfig | None = None) -> str:
    return classify_interaction(ego[0], ego[1], nearest(ego, point), other[0], other[1], nearest(other, point), config)


# Right-hand traffic at a junction at the origin: northbound lane at x = +1.75, southbound at x = -1.75,
# eastbound at y = -1.75, westbound at y = +1.75.
NORTHBOUND = line((1.75, -40.0), 90.0, 80.0)
SOUTHBOUND = line((-1.75, 40.0), -90.0, 80.0)
EASTBOUND = line((-40.0, -1.75), 0.0, 80.0)
# Northbound, then a left turn (radius 3.5 m about (-1.75, -1.75)) into the westbound lane.
LEFT_TURN = join(line((1.75, -40.0), 90.0, 38.25), arc((-1.75, -1.75), 3.5, 0.0, 90.0),
                 line((-1.75, 1.75), 180.0, 38.0))
# Northbound, then a right turn (radius 5 m about (6.75, -8.5)) into an eastbound lane at y = -3.5.
RIGHT_TURN_INTO_EAST = join(line((1.75, -40.0), 90.0, 31.5), arc((6.75, -8.5), 5.0, 180.0, 90.0),
                            line((6.75, -3.5), 0.0, 30.0))


def test_straight_paths_at_right_angles_cross() -> None:
    assert kind(NORTHBOUND, EASTBOUND, (1.75, -1.75)) == CROSSING
    assert kind(EASTBOUND, NORTHBOUND, (1.75, -1.75)) == CROSSING


def test_an_ego_turning_left_across_oncoming_traffic_is_an_oncoming_left_turn() -> None:
    crossing_point = (-1.75, 1.75)  # the turn enters the westbound lane across the southbound one
    assert kind(LEFT_TURN, SOUTHBOUND, crossing_point) == ONCOMING_LEFT_TURN
    # the same crossing seen from the oncoming car, which goes straight: a plain crossing
    assert kind(SOUTHBOUND, LEFT_TURN, crossing_point) == CROSSING
    # a left turn across traffic from the left is not oncoming
    assert kind(LEFT_TURN, EASTBOUND, (1.75, -1.75)) == CROSSING


def test_a_path_that_joins_the_other_lane_merges() -> None:
    main = line((-40.0, -3.5), 0.0, 80.0)  # eastbound lane the ego turns into
    join_point = (8.0, -3.5)
    assert kind(RIGHT_TURN_INTO_EAST, main, join_point) == MERGING
    assert kind(main, RIGHT_TURN_INTO_EAST, join_point) == MERGING


def test_one_lane_before_the_conflict_is_following_even_where_one_turns_off() -> None:
    behind = line((-40.0, -1.75), 0.0, 60.0)
    ahead = line((-20.0, -1.75), 0.0, 60.0)
    assert kind(behind, ahead, (0.0, -1.75)) == FOLLOWING
    # the leader turns right off the lane: the two still shared the lane up to the conflict
    turn_off = join(line((-30.0, -1.75), 0.0, 30.0), arc((0.0, -6.75), 5.0, 90.0, 0.0), line((5.0, -6.75), -90.0, 30.0))
    assert kind(behind, turn_off, (1.5, -2.0)) == FOLLOWING


def test_a_leader_recorded_from_the_conflict_on_is_still_following() -> None:
    behind = line((-40.0, -1.75), 0.0, 60.0)
    leader_from_here = line((0.0, -1.75), 0.0, 30.0)  # its track starts at the conflict point
    assert kind(behind, leader_from_here, (0.0, -1.75)) == FOLLOWING


def test_paths_in_adjacent_or_opposite_lanes_that_never_meet_are_passing() -> None:
    westbound = line((40.0, 1.75), 180.0, 80.0)
    assert kind(EASTBOUND, westbound, (0.0, 0.0)) == PASSING
    same_way_next_lane = line((-40.0, -5.25), 0.0, 80.0)
    assert kind(EASTBOUND, same_way_next_lane, (0.0, -3.5)) == PASSING


def test_the_same_path_distance_decides_between_passing_and_one_lane() -> None:
    close = line((-40.0, -1.0), 0.0, 80.0)  # 0.75 m beside the eastbound path, same way
    assert kind(EASTBOUND, close, (0.0, -1.4)) == FOLLOWING
    assert kind(EASTBOUND, close, (0.0, -1.4), SelectionConfig(same_path_distance_m=0.5)) == PASSING


def test_classify_interaction_rejects_bad_input_by_name() -> None:
    xy, yaw = EASTBOUND
    with pytest.raises(ValueError, match="ego path"):
        classify_interaction(xy[:, :1], yaw, 0, xy, yaw, 0)
    with pytest.raises(ValueError, match="other_point"):
        classify_interaction(xy, yaw, 0, xy, yaw, len(xy))
    with pytest.raises(ValueError, match="interaction_types"):
        SelectionConfig(interaction_types=("following", "tailgating"))
    with pytest.raises(ValueError, match="path_piece_m"):
        SelectionConfig(path_piece_m=(5.0, 2.0))


# ------------------------------------------------------------------------------------------
# A tiny scene: an eastbound ego, a car crossing from the south behind a building, a follower
# ------------------------------------------------------------------------------------------


def _scene() -> Scenario:
    steps = 81
    t = np.arange(steps) * 0.1
    xy = np.zeros((3, steps, 2))
    yaw = np.zeros((3, steps))
    xy[0, :, 0], xy[0, :, 1] = -30.0 + 8.0 * t, -1.75  # ego east at 8 m/s, at x = 0 after 3.75 s
    xy[1, :, 0], xy[1, :, 1] = 1.75, -33.0 + 8.0 * t  # crossing car north at 8 m/s, at y = -1.75 after 3.9 s
    yaw[1] = math.pi / 2
    xy[2, :, 0], xy[2, :, 1] = -42.0 + 8.0 * t, -1.75  # follower 12 m behind the ego
    vel = np.stack([8.0 * np.cos(yaw), 8.0 * np.sin(yaw)], axis=-1)
    ones = np.ones((3, steps))
    tracks = Tracks(ids=np.array([10, 11, 12]), object_type=np.ones(3, np.int8), xy_m=xy, z_m=0 * ones,
                    yaw_rad=yaw, vel_mps=vel, length_m=4.5 * ones, width_m=2.0 * ones, height_m=1.5 * ones,
                    valid=np.ones((3, steps), bool))
    building = Occluder(1, np.array([[-1.0, -5.0], [-40.0, -5.0], [-40.0, -40.0], [-1.0, -40.0]]))  # south-west
    return Scenario(scenario_id="tiny-crossing", timestamps_s=np.round(t, 1), current_index=10, tracks=tracks,
                    sdc_index=0, road_map=RoadMap(occluders=(building,)), signals=TrafficSignals.empty(steps))


def test_the_selection_keeps_the_hidden_crossing_and_types_every_conflict() -> None:
    scene = _scene()
    # a follower on a curve is what the heading threshold lets through; here it is off for the test
    config = SelectionConfig(min_heading_difference_rad=0.0)
    kinds = {c.other_index: c.interaction_type for c in path_conflicts(scene, 0, config)}
    assert kinds == {1: CROSSING, 2: FOLLOWING}
    found = occluded_interactions(scene, 0, config)
    assert [(i.other_id, i.interaction_type) for i in found] == [(11, CROSSING)]
    assert found[0].hidden_steps >= config.min_hidden_steps
    only_merging = dataclasses.replace(config, interaction_types=(MERGING,))
    assert occluded_interactions(scene, 0, only_merging) == []
    # the crossing car has two hidden crossings (both eastbound cars): it is the ego
    choice = choose_ego(scene, config, preferred_types=(ONCOMING_LEFT_TURN,))
    assert choice is not None and choice.ego_index == 1 and "2 occluded interaction(s) (crossing)" in choice.reason
    with pytest.raises(ValueError, match="preferred"):
        choose_ego(scene, config, preferred_types=("u_turn",))


def test_a_stored_choice_keeps_its_types_and_types_an_old_one_from_geometry() -> None:
    scene = _scene()
    item = {"other_id": 11, "ego_step": 37, "other_step": 39, "gap_m": 0.4, "time_gap_s": 0.2, "hidden_steps": 20,
            "first_visible_step": 30}
    for stored, expected in (({**item, "type": MERGING}, MERGING), (item, CROSSING)):
        metadata = {"selection": {"ego_id": 10, "reason": "test", "interactions": [stored]}}
        choice = stored_choice(scene.replace(metadata_json=json.dumps(metadata)))
        assert [i.interaction_type for i in choice.interactions] == [expected]
    metadata = {"selection": {"ego_id": 10, "interactions": [{**item, "type": "swerving"}]}}
    with pytest.raises(ValueError, match="swerving"):
        stored_choice(scene.replace(metadata_json=json.dumps(metadata)))


def test_the_default_selection_leaves_out_following_and_passing() -> None:
    assert set(CONFLICT_TYPES) == set(INTERACTION_TYPES) - {FOLLOWING, PASSING}
    assert SelectionConfig().interaction_types == CONFLICT_TYPES
