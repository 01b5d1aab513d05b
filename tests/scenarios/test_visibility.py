"""The ego's field of view on hand-built scenes with known answers, and on the real WOMD scene."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scenarios.model import Lane, ObjectType, Occluder, RoadMap, Scenario, Tracks, TrafficSignals
from scenarios.visibility import (
    NO_HIT,
    POINT_OCCLUDED,
    POINT_OUT_OF_VIEW,
    POINT_VISIBLE,
    FovConfig,
    OccludedSegment,
    agent_boxes,
    box_corners,
    box_sample_points,
    cast_rays,
    lane_point_visibility,
    occluded_lane_segments,
    pack_polygons,
    point_visibility,
    visibility_at_step,
    visibility_from_pose,
    visibility_over_steps,
)

ORIGIN = np.zeros(2)
TRUCK = [10.0, 0.0, 0.0, 4.0, 3.0]  # faces at x = 8 and 12, y = +-1.5


def square(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def pose_visibility(boxes, occluders=(), config=None, valid=None):
    """Visibility from the origin facing +x, the ego being agent 0 (a car at the origin)."""
    boxes = np.array([[0.0, 0.0, 0.0, 4.5, 2.0], *boxes])
    valid = np.ones(len(boxes), bool) if valid is None else np.asarray(valid)
    return visibility_from_pose(ORIGIN, 0.0, boxes, valid, occluders, config, ego_index=0)


# --------------------------------------------------------------------------------------------
# Config and helpers
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("changes", [{"num_rays": 0}, {"num_rays": 2.0}, {"num_rays": True},
                                     {"range_m": 0.0}, {"range_m": math.inf}, {"fov_rad": 0.0},
                                     {"fov_rad": 7.0}, {"min_occluder_height_m": -1.0}])
def test_config_rejects_bad_values(changes):
    name = next(iter(changes))
    with pytest.raises(ValueError, match=name):
        FovConfig(**changes)


def test_ray_offsets_are_bin_centres_of_the_sector():
    config = FovConfig(num_rays=4, fov_rad=math.pi)
    np.testing.assert_allclose(config.ray_offsets_rad(), [-3 * math.pi / 8, -math.pi / 8, math.pi / 8,
                                                          3 * math.pi / 8])


def test_box_corners_of_a_rotated_box():
    corners = box_corners(np.array([[1.0, 2.0, math.pi / 2, 4.0, 2.0]]))
    # heading +y: front-left is 2 m ahead (+y) and 1 m to the left (-x)
    np.testing.assert_allclose(corners[0], [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)
    points = box_sample_points(np.array([[1.0, 2.0, math.pi / 2, 4.0, 2.0]]))
    assert points.shape == (1, 9, 2)
    np.testing.assert_allclose(points[0, 0], [1.0, 2.0])
    np.testing.assert_allclose(points[0, 1:5], corners[0], atol=1e-12)


def test_bad_inputs_name_the_element():
    with pytest.raises(ValueError, match=r"boxes\[1\]"):
        cast_rays(ORIGIN, 0.0, np.array([TRUCK, [0.0, 0.0, 0.0, -1.0, 1.0]]))
    with pytest.raises(ValueError, match="boxes"):
        cast_rays(ORIGIN, 0.0, np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"polygons\[0\]"):
        cast_rays(ORIGIN, 0.0, np.zeros((0, 5)), [np.zeros((1, 2))])
    with pytest.raises(ValueError, match="origin_xy_m"):
        cast_rays(np.array([0.0, np.nan]), 0.0, np.zeros((0, 5)))


# --------------------------------------------------------------------------------------------
# Rays
# --------------------------------------------------------------------------------------------


def test_ray_distances_equal_the_analytic_distance_to_the_front_face():
    config = FovConfig(num_rays=720)
    rays = cast_rays(ORIGIN, 0.0, np.array([TRUCK]), (), config)
    offsets = rays.angles_rad  # heading 0: absolute = offset
    face = np.abs(8.0 * np.tan(offsets)) < 1.5
    face &= np.abs(offsets) < math.pi / 2
    assert face.sum() >= 40
    np.testing.assert_allclose(rays.distance_m[face], 8.0 / np.cos(offsets[face]), rtol=1e-12)
    assert np.all(rays.hit[face] == 0)
    # rays clear of the truck's angular extent (corners at atan2(1.5, 8)) see nothing up to range
    clear = np.abs(offsets) > math.atan2(1.5, 8.0) + 1e-9
    np.testing.assert_allclose(rays.distance_m[clear], config.range_m)
    assert np.all(rays.hit[clear] == NO_HIT)


def test_ray_distances_to_a_rotated_box_match_its_polygon():
    rng = np.random.default_rng(3)
    boxes = np.column_stack([rng.uniform(-30, 30, (20, 2)), rng.uniform(-math.pi, math.pi, 20),
                             rng.uniform(3.0, 6.0, 20), rng.uniform(1.5, 2.5, 20)])
    boxes = boxes[np.hypot(boxes[:, 0], boxes[:, 1]) > 4.0]
    by_slab = cast_rays(ORIGIN, 0.4, boxes)
    by_edges = cast_rays(ORIGIN, 0.4, np.zeros((0, 5)), list(box_corners(boxes)))
    np.testing.assert_allclose(by_slab.distance_m, by_edges.distance_m, rtol=1e-9)
    hit = by_slab.hit >= 0
    assert hit.sum() > 30
    np.testing.assert_array_equal(by_edges.hit, by_slab.hit)  # no boxes given: polygon j is hit code j


def test_packed_polygons_give_the_same_rays_and_occluder_hit_codes():
    wall = square(20.0, 21.0, -10.0, 10.0)
    boxes = np.array([TRUCK])
    rays = cast_rays(ORIGIN, 0.0, boxes, [wall])
    packed = cast_rays(ORIGIN, 0.0, boxes, pack_polygons([wall]))
    np.testing.assert_array_equal(rays.distance_m, packed.distance_m)
    ahead = np.abs(rays.angles_rad) < math.atan2(10.0, 20.0) - 1e-6
    truck = ahead & (rays.hit == 0)
    on_wall = ahead & (rays.hit == 1)
    assert truck.any() and on_wall.any() and not (ahead & (rays.hit == NO_HIT)).any()
    np.testing.assert_allclose(rays.distance_m[on_wall], 20.0 / np.cos(rays.angles_rad[on_wall]))


def test_a_box_containing_the_origin_does_not_block_rays():
    own = [0.0, 0.0, 0.3, 4.5, 2.0]
    with_own = cast_rays(ORIGIN, 0.0, np.array([own, TRUCK]))
    without = cast_rays(ORIGIN, 0.0, np.array([TRUCK]))
    np.testing.assert_array_equal(with_own.distance_m, without.distance_m)


def test_fov_sector_restricts_the_rays():
    config = FovConfig(num_rays=90, fov_rad=math.pi / 2)
    rays = cast_rays(ORIGIN, math.pi, np.array([TRUCK]), (), config)
    assert rays.angles_rad.min() > 3 * math.pi / 4 and rays.angles_rad.max() < 5 * math.pi / 4
    np.testing.assert_allclose(rays.distance_m, config.range_m)  # the truck is behind


# --------------------------------------------------------------------------------------------
# Agent visibility from a pose
# --------------------------------------------------------------------------------------------


def test_a_box_hides_what_is_behind_it_and_not_what_is_beside_it():
    vis = pose_visibility([TRUCK, [20.0, 0.0, 0.0, 4.0, 2.0], [20.0, 6.0, 0.0, 4.0, 2.0]])
    np.testing.assert_array_equal(vis.visible, [False, True, False, True])
    np.testing.assert_array_equal(vis.in_view, [False, True, True, True])
    np.testing.assert_array_equal(vis.occluded, [False, False, True, False])


def test_nothing_is_seen_past_range():
    config = FovConfig(range_m=50.0)
    vis = pose_visibility([[49.0, 0.0, 0.0, 4.0, 2.0], [60.0, 0.0, 0.0, 4.0, 2.0]], config=config)
    np.testing.assert_array_equal(vis.visible, [False, True, False])
    np.testing.assert_array_equal(vis.in_view, [False, True, False])


def test_an_occluder_blocks_and_a_short_one_does_not():
    target = [[20.0, 0.0, 0.0, 4.0, 2.0]]
    hedge = square(8.0, 12.0, -2.0, 2.0)
    tall = pose_visibility(target, (Occluder(5, hedge, height_m=3.0),))
    short = pose_visibility(target, (Occluder(5, hedge, height_m=0.5),))
    assert not tall.visible[1] and tall.in_view[1]
    assert short.visible[1]
    ahead = np.abs(tall.angles_rad) < math.atan2(2.0, 8.0) - 1e-6
    assert np.all(tall.ray_hit[ahead] == 2)  # A + index of the occluder in the list given
    np.testing.assert_allclose(tall.ray_distance_m[ahead], 8.0 / np.cos(tall.angles_rad[ahead]))
    at_target = np.abs(tall.angles_rad) < math.atan2(1.0, 19.0) - 1e-6
    assert at_target.sum() >= 4
    assert np.all(short.ray_hit[at_target] == 1)  # the short hedge is seen over: the target is hit


def test_fov_sector_restricts_visibility():
    config = FovConfig(fov_rad=math.pi / 2)
    vis = pose_visibility([[20.0, 0.0, 0.0, 4.0, 2.0], [-20.0, 0.0, 0.0, 4.0, 2.0],
                           [10.0, 14.0, 0.0, 4.0, 2.0]], config=config)
    # ahead: visible; behind: out of the sector; to the left, nearest corner (12, 13) at 47.3 deg: out
    np.testing.assert_array_equal(vis.in_view, [False, True, False, False])
    np.testing.assert_array_equal(vis.visible, [False, True, False, False])
    wide = pose_visibility([[10.0, 14.0, 0.0, 4.0, 2.0]], config=FovConfig(fov_rad=math.radians(96)))
    assert wide.visible[1]  # that corner is inside a +-48 deg sector


def test_an_agents_own_box_does_not_hide_its_sample_points():
    # Posts half way to each of the 5 sample points on the target's near faces (x = 18, y = 4); the
    # lines to its centre and far points cross only its own box, which does not count as a blocker.
    posts = [[x, y, 0.0, 0.1, 0.1] for x, y in [(9.0, 2.0), (9.0, 3.0), (11.0, 2.0), (10.0, 2.0), (9.0, 2.5)]]
    target = [20.0, 5.0, 0.0, 4.0, 2.0]
    vis = pose_visibility([target, *posts])
    assert vis.visible[1]
    # more posts half way to the centre and the 3 far points hide it
    hidden = pose_visibility([target, *posts, [10.0, 2.5, 0.0, 0.1, 0.1], [11.0, 3.0, 0.0, 0.1, 0.1],
                              [11.0, 2.5, 0.0, 0.1, 0.1], [10.0, 3.0, 0.0, 0.1, 0.1]])
    assert not hidden.visible[1]


def test_ego_and_invalid_agents_are_never_visible_and_invalid_ones_do_not_block():
    vis = pose_visibility([TRUCK, [20.0, 0.0, 0.0, 4.0, 2.0]], valid=[True, False, True])
    np.testing.assert_array_equal(vis.visible, [False, False, True])
    assert not vis.in_view[1]
    garbage = pose_visibility([[np.nan, 0.0, 0.0, -1.0, -1.0], [20.0, 0.0, 0.0, 4.0, 2.0]],
                              valid=[True, False, True])  # an invalid row is not read
    np.testing.assert_array_equal(garbage.visible, [False, False, True])
    with pytest.raises(ValueError, match=r"agent_boxes\[1\]"):
        pose_visibility([[np.nan, 0.0, 0.0, -1.0, -1.0]])
    with pytest.raises(ValueError, match="validity mask"):
        pose_visibility([TRUCK], valid=[True, True, True])


def test_exact_line_of_sight_agrees_with_the_rays():
    rng = np.random.default_rng(11)
    blockers = np.column_stack([rng.uniform(-35, 35, (40, 2)), rng.uniform(-math.pi, math.pi, 40),
                                rng.uniform(3.0, 6.0, 40), rng.uniform(1.5, 2.5, 40)])
    blockers = blockers[np.hypot(blockers[:, 0], blockers[:, 1]) > 5.0]
    walls = (Occluder(1, square(-45.0, -40.0, -5.0, 5.0)),)
    config = FovConfig()
    rays = cast_rays(ORIGIN, 0.0, blockers, [walls[0].polygon_m], config)
    hit = (rays.hit >= 0) & (rays.distance_m < config.range_m - 0.1)
    assert hit.sum() > 50
    direction = np.column_stack([np.cos(rays.angles_rad[hit]), np.sin(rays.angles_rad[hit])])
    before = direction * (rays.distance_m[hit] - 0.05)[:, None]
    after = direction * (rays.distance_m[hit] + 0.05)[:, None]
    no_hit = rays.hit == NO_HIT
    assert no_hit.sum() > 20
    free = np.column_stack([np.cos(rays.angles_rad[no_hit]), np.sin(rays.angles_rad[no_hit])]) * 49.9
    codes = point_visibility(ORIGIN, 0.0, np.concatenate([before, after, free]), blockers, walls, config)
    n = len(before)
    assert np.all(codes[:n] == POINT_VISIBLE)
    assert np.all(codes[n:2 * n] == POINT_OCCLUDED)
    assert np.all(codes[2 * n:] == POINT_VISIBLE)


# --------------------------------------------------------------------------------------------
# Scenario steps
# --------------------------------------------------------------------------------------------


def crossing_scenario() -> Scenario:
    """Ego at the origin facing +x, a truck ahead, a car crossing behind it (hidden at step 2)."""
    num_steps = 5
    xy = np.zeros((4, num_steps, 2))
    xy[1] = [10.0, 0.0]
    xy[2, :, 0] = 20.0
    xy[2, :, 1] = [10.0, 5.0, 0.0, -5.0, -10.0]
    xy[3] = [0.0, 15.0]  # in plain view, but invalid at steps 1 and 3
    yaw = np.zeros((4, num_steps))
    yaw[2] = math.pi / 2
    valid = np.ones((4, num_steps), bool)
    valid[3, [1, 3]] = False
    length = np.array([4.5, 4.0, 4.0, 4.0])[:, None].repeat(num_steps, 1)
    width = np.array([2.0, 3.0, 2.0, 2.0])[:, None].repeat(num_steps, 1)
    tracks = Tracks(ids=np.array([1, 2, 3, 4]), object_type=np.full(4, ObjectType.VEHICLE),
                    xy_m=xy, z_m=np.zeros((4, num_steps)), yaw_rad=yaw, vel_mps=np.zeros((4, num_steps, 2)),
                    length_m=length, width_m=width, height_m=np.full((4, num_steps), 1.6), valid=valid)
    return Scenario(scenario_id="crossing", timestamps_s=np.arange(num_steps) * 0.1, current_index=0,
                    tracks=tracks, sdc_index=0, road_map=RoadMap(), signals=TrafficSignals.empty(num_steps))


def test_agent_boxes_use_the_step_sizes():
    scenario = crossing_scenario()
    boxes = agent_boxes(scenario, 2)
    np.testing.assert_allclose(boxes[2], [20.0, 0.0, math.pi / 2, 4.0, 2.0])
    with pytest.raises(ValueError, match="step 5"):
        agent_boxes(scenario, 5)


def test_visibility_over_steps_tracks_the_crossing_car():
    scenario = crossing_scenario()
    distances, visible = visibility_over_steps(scenario, 0, range(5))
    assert distances.shape == (5, 360) and visible.shape == (5, 4)
    np.testing.assert_array_equal(visible[:, 2], [True, True, False, True, True])
    np.testing.assert_array_equal(visible[:, 3], [True, False, True, False, True])
    assert visible[:, 1].all() and not visible[:, 0].any()
    step_2 = visibility_at_step(scenario, 0, 2)
    np.testing.assert_array_equal(step_2.ray_distance_m, distances[2])
    assert step_2.occluded[2]


def test_visibility_at_step_rejects_an_invalid_ego():
    with pytest.raises(ValueError, match="invalid at step 1"):
        visibility_at_step(crossing_scenario(), 3, 1)
    with pytest.raises(ValueError, match="ego_index 9"):
        visibility_at_step(crossing_scenario(), 9, 1)


def test_visibility_from_a_replanned_pose_ignores_the_logged_ego_box():
    scenario = crossing_scenario()
    boxes = agent_boxes(scenario, 2)
    # The ego has been replanned 12 m back; its logged box (at the origin) must not block anything.
    vis = visibility_from_pose(np.array([-12.0, 0.0]), 0.0, boxes, scenario.tracks.valid[:, 2],
                               ego_index=0)
    logged = visibility_from_pose(np.array([-12.0, 0.0]), 0.0, boxes, scenario.tracks.valid[:, 2])
    assert vis.ray_hit[180] == 1 and logged.ray_hit[180] == 0
    np.testing.assert_allclose(vis.ray_distance_m[np.abs(vis.angles_rad) < 0.05].min(), 20.0, rtol=1e-3)


# --------------------------------------------------------------------------------------------
# Lane points and occluded lane segments
# --------------------------------------------------------------------------------------------


def straight_lane(lane_id: int, x0: float, x1: float, y: float) -> Lane:
    n = round((x1 - x0) / 0.5) + 1
    return Lane(lane_id, np.column_stack([np.linspace(x0, x1, n), np.full(n, y), np.zeros(n)]))


def test_occluded_segment_of_a_straight_lane_behind_a_box():
    road_map = RoadMap(lanes=(straight_lane(100, -10.0, 70.0, 0.0), straight_lane(101, -10.0, 70.0, 10.0)))
    blockers = np.array([[10.0, 0.0, 0.0, 4.0, 2.0]])  # faces at x = 8 and 12
    codes = lane_point_visibility(road_map, ORIGIN, 0.0, blockers)
    x = road_map.lane_by_id[100].xy_m[:, 0]
    expected = np.where(x <= 8.0, POINT_VISIBLE, np.where(x <= 50.0, POINT_OCCLUDED, POINT_OUT_OF_VIEW))
    np.testing.assert_array_equal(codes[100], expected)
    x_side = road_map.lane_by_id[101].xy_m[:, 0]
    in_range = np.hypot(x_side, 10.0) <= 50.0
    np.testing.assert_array_equal(codes[101], np.where(in_range, POINT_VISIBLE, POINT_OUT_OF_VIEW))
    segments = occluded_lane_segments(road_map, ORIGIN, 0.0, blockers)
    assert len(segments) == 1
    segment = segments[0]
    assert (segment.lane_id, segment.start_index, segment.end_index) == (100, 37, 120)
    np.testing.assert_allclose([segment.start_s_m, segment.end_s_m, segment.length_m], [18.5, 60.0, 41.5])


def test_occluded_segments_break_at_lane_ends_and_behind_an_occluder():
    lanes = (straight_lane(1, 14.0, 16.0, 0.0), straight_lane(2, 16.0, 18.0, 0.0),
             straight_lane(3, -30.0, 0.0, 20.0))
    wall = Occluder(9, square(-20.0, -18.0, 5.0, 14.5), height_m=2.0)  # hides x <= -24.83 at y = 20
    road_map = RoadMap(lanes=lanes, occluders=(wall,))
    segments = occluded_lane_segments(road_map, ORIGIN, 0.0, np.array([TRUCK]))
    assert segments == [OccludedSegment(1, 0, 4, 0.0, 2.0), OccludedSegment(2, 0, 4, 0.0, 2.0),
                        OccludedSegment(3, 0, 10, 0.0, 5.0)]
    codes = lane_point_visibility(road_map, ORIGIN, 0.0, np.zeros((0, 5)))
    assert np.all(codes[1] == POINT_VISIBLE)
    np.testing.assert_array_equal(np.flatnonzero(codes[3] == POINT_OCCLUDED), np.arange(11))


# --------------------------------------------------------------------------------------------
# The real WOMD scene
# --------------------------------------------------------------------------------------------


@pytest.mark.shared
def test_womd_scene_has_visible_and_hidden_agents(womd_scenario):
    tracks = womd_scenario.tracks
    step = 10
    full = tracks.valid.all(axis=1) & (tracks.object_type == ObjectType.VEHICLE)
    displacement = np.where(full, np.hypot(*(tracks.xy_m[:, -1] - tracks.xy_m[:, 0]).T), -1.0)
    ego = int(np.argmax(displacement))
    assert displacement[ego] > 20.0
    vis = visibility_at_step(womd_scenario, ego, step)
    assert not vis.visible[ego]
    assert vis.visible.sum() >= 3
    assert vis.occluded.sum() >= 3
    assert not vis.visible[~tracks.valid[:, step]].any()
    assert np.all(vis.ray_hit[vis.ray_distance_m < 50.0] >= 0)
    assert 0 < np.count_nonzero(vis.ray_hit >= 0) < 360

    boxes = agent_boxes(womd_scenario, step)
    others = tracks.valid[:, step] & (np.arange(tracks.num_agents) != ego)
    origin, heading = boxes[ego, :2], float(boxes[ego, 2])
    codes = lane_point_visibility(womd_scenario.road_map, origin, heading, boxes[others])
    segments = occluded_lane_segments(womd_scenario.road_map, origin, heading, boxes[others])
    assert segments
    for segment in segments:
        run = codes[segment.lane_id][segment.start_index:segment.end_index + 1]
        assert np.all(run == POINT_OCCLUDED)
        assert segment.end_s_m >= segment.start_s_m
    assert sum(int(np.sum(c == POINT_OCCLUDED)) for c in codes.values()) == sum(
        s.end_index - s.start_index + 1 for s in segments)


def test_full_circle_rays_meet_the_same_first_edges_as_every_ray_against_every_edge():
    # Edges of every kind around the origin: far, near, through it, pointing at it, degenerate, and
    # a polygon the origin stands in; the arc-restricted search must give the dense search's numbers.
    from scenarios.visibility import _edge_crossing, _edge_frames, _first_edge_crossings, pack_polygons

    rng = np.random.default_rng(7)
    polygons = [rng.uniform(-40.0, 40.0, (1, 2)) + rng.uniform(-3.0, 3.0, (4, 2)) for _ in range(60)]
    polygons += [np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]),  # holds the origin
                 np.array([[0.0, 5.0], [0.0, 20.0], [0.0, 20.0]]),  # points at it, a zero-length edge
                 np.array([[-10.0, 0.0], [10.0, 0.0], [10.0, 1e-9]])]  # through it
    segments = pack_polygons(polygons)
    kinds = set()
    for num_rays, heading in ((360, 0.3), (7, -2.0), (1000, 3.1)):
        config = FovConfig(num_rays=num_rays)
        angles = heading + config.ray_offsets_rad()
        for origin in (np.zeros(2), np.array([3.0, -2.5]), rng.uniform(-30.0, 30.0, 2)):
            frames = _edge_frames(origin, segments)
            dense = _edge_crossing(frames, np.cos(angles), np.sin(angles))  # (R, M)
            first = np.argmin(dense, axis=1)
            expected = dense[np.arange(num_rays), first]
            distance, edge = _first_edge_crossings(frames, angles, np.cos(angles), np.sin(angles))
            kinds |= {bool(np.isfinite(e)) for e in expected}
            np.testing.assert_array_equal(distance, expected)
            np.testing.assert_array_equal(edge[np.isfinite(expected)], first[np.isfinite(expected)])
            assert np.all(edge[np.isinf(expected)] == -1)
    assert kinds == {True, False}  # rays that cross an edge and rays that cross none
