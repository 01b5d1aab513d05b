"""Synthetic WOMD-style maps: topology, geometry, occluders, signals, determinism, WOMD round trip."""

from __future__ import annotations

import json
import math
from functools import cache

import numpy as np
import pytest

from scenarios.model import SignalState
from scenarios.synthetic import (
    FAMILIES,
    GENERATOR,
    SignalProgram,
    build_map,
    build_maps,
    junction_lane_ids,
)
from scenarios.womd import decode_scenario, encode_scenario

SEEDS = (0, 1, 7, 2024)
CASES = [(family, seed) for family in FAMILIES for seed in SEEDS]


@cache
def scene(family: str, seed: int, index: int = 0):
    return build_map(family, seed, index)


def _segments(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return xy[:-1], xy[1:]


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    oa, ob = a - o, b - o
    return oa[..., 0] * ob[..., 1] - oa[..., 1] * ob[..., 0]


def _proper_crossings(xy1: np.ndarray, xy2: np.ndarray, eps: float = 1e-9) -> int:
    """Number of segment pairs of two polylines that cross strictly (touching end points do not count)."""
    a0, a1 = (p[:, None, :] for p in _segments(xy1))  # (N1, 1, 2)
    b0, b1 = (p[None, :, :] for p in _segments(xy2))  # (1, N2, 2)
    d1, d2 = _cross(b0, b1, a0), _cross(b0, b1, a1)
    d3, d4 = _cross(a0, a1, b0), _cross(a0, a1, b1)
    return int(np.count_nonzero((d1 * d2 < -eps) & (d3 * d4 < -eps)))


def _point_segment_distance(points: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """(N, M) distances from N points to M segments."""
    seg = s1 - s0  # (M, 2)
    rel = points[:, None, :] - s0[None, :, :]  # (N, M, 2)
    t = np.clip(np.einsum("nmk,mk->nm", rel, seg) / np.maximum((seg**2).sum(axis=1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * seg[None], axis=2)


def _inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(N,) bool, even-odd rule."""
    x, y = points[:, 0:1], points[:, 1:2]
    px, py = polygon[:, 0], polygon[:, 1]
    qx, qy = np.roll(px, -1), np.roll(py, -1)
    straddles = (py > y) != (qy > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = px + (y - py) * (qx - px) / (qy - py)
    return (np.count_nonzero(straddles & (x < x_cross), axis=1) % 2) == 1


def _bbox_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    return bool(np.all(a.min(0) - margin <= b.max(0)) and np.all(b.min(0) - margin <= a.max(0)))


def _heading(a: np.ndarray, b: np.ndarray) -> float:
    return math.atan2(b[1] - a[1], b[0] - a[0])


def _turn_rad(xy: np.ndarray) -> float:
    return math.remainder(_heading(xy[-2], xy[-1]) - _heading(xy[0], xy[1]), 2 * math.pi)


# --------------------------------------------------------------------------------------------
# Topology and geometry
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("family", "seed"), CASES)
def test_links_are_symmetric_and_point_exact(family, seed):
    road_map = scene(family, seed).road_map
    lanes = road_map.lane_by_id
    assert road_map.dangling_links() == []
    for lane in road_map.lanes:
        for exit_id in lane.exit_lanes.tolist():
            successor = lanes[exit_id]
            assert lane.id in successor.entry_lanes.tolist()
            assert np.array_equal(lane.xyz_m[-1], successor.xyz_m[0]), (lane.id, exit_id)
            # tangent-continuous join
            turn = math.remainder(_heading(*successor.xy_m[:2]) - _heading(*lane.xy_m[-2:]), 2 * math.pi)
            assert abs(turn) < math.radians(3.0), (lane.id, exit_id, math.degrees(turn))
        for entry_id in lane.entry_lanes.tolist():
            assert lane.id in lanes[entry_id].exit_lanes.tolist()
        for side, other_side in (("left_neighbors", "right_neighbors"),
                                 ("right_neighbors", "left_neighbors")):
            for neighbor in getattr(lane, side):
                back = [n.feature_id for n in getattr(lanes[neighbor.feature_id], other_side)]
                assert lane.id in back
    lines_and_edges = {f.id for f in road_map.road_lines + road_map.road_edges}
    for lane in road_map.lanes:
        segments = list(lane.left_boundaries + lane.right_boundaries)
        segments += [b for n in lane.left_neighbors + lane.right_neighbors for b in n.boundaries]
        for segment in segments:
            assert segment.boundary_feature_id in lines_and_edges
            assert 0 <= segment.lane_start_index <= segment.lane_end_index < len(lane.xyz_m)
    connectors = junction_lane_ids(scene(family, seed))
    assert connectors
    for lane_id in connectors:
        lane = lanes[lane_id]
        assert len(lane.entry_lanes) == 1 and len(lane.exit_lanes) == 1
        assert not set(lane.entry_lanes.tolist()) & connectors
        assert not set(lane.exit_lanes.tolist()) & connectors


@pytest.mark.parametrize(("family", "seed"), CASES)
def test_point_spacing_is_womd_like(family, seed):
    road_map = scene(family, seed).road_map
    polylines = [lane.xy_m for lane in road_map.lanes] + [line.xyz_m[:, :2] for line in road_map.road_lines]
    polylines += [edge.xyz_m[:, :2] for edge in road_map.road_edges]
    for xy in polylines:
        assert len(xy) >= 2
        steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        assert np.all(steps[:-1] >= 0.3) and np.all(steps[:-1] <= 0.7), (steps.min(), steps.max())
        assert 0.05 <= steps[-1] <= 0.7
    for lane in road_map.lanes:
        np.testing.assert_array_equal(lane.xyz_m[:, 2], 0.0)


@pytest.mark.parametrize(("family", "seed"), CASES)
def test_lanes_and_kerbs_do_not_cross_outside_junctions(family, seed):
    s = scene(family, seed)
    connectors = junction_lane_ids(s)
    lanes = s.road_map.lanes
    for i, a in enumerate(lanes):
        for b in lanes[i + 1:]:
            if a.id in connectors and b.id in connectors:
                continue
            if _bbox_overlap(a.xy_m, b.xy_m) and _proper_crossings(a.xy_m, b.xy_m):
                pytest.fail(f"lanes {a.id} and {b.id} cross")
        for edge in s.road_map.road_edges:
            edge_xy = edge.xyz_m[:, :2]
            if _bbox_overlap(a.xy_m, edge_xy) and _proper_crossings(a.xy_m, edge_xy):
                pytest.fail(f"lane {a.id} crosses road edge {edge.id}")


@pytest.mark.parametrize(("family", "seed"), CASES)
def test_occluders_are_ccw_and_off_the_driving_lanes(family, seed):
    s = scene(family, seed)
    params = s.metadata["params"]
    clearance = 0.5 * params["lane_width_m"]
    occluders = s.road_map.occluders
    for occluder in occluders:
        polygon = occluder.polygon_m
        x, y = polygon[:, 0], polygon[:, 1]
        assert float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) > 0.0, occluder.id
        assert occluder.kind in {"building", "parked_vehicle"}
        edges = (polygon, np.roll(polygon, -1, axis=0))
        for lane in s.road_map.lanes:
            xy = lane.xy_m
            if not _bbox_overlap(xy, polygon, margin=clearance + 1.0):
                continue
            assert not _inside(xy, polygon).any(), (occluder.id, lane.id)
            near = min(_point_segment_distance(xy, *edges).min(),
                       _point_segment_distance(polygon, *_segments(xy)).min() if len(xy) > 1 else np.inf)
            assert near >= clearance, (occluder.id, occluder.kind, lane.id, near)


def test_families_have_their_occluders_and_features():
    for seed in SEEDS:
        t = scene("t_junction", seed)
        variant = t.metadata["params"]["occlusion_variant"]
        kinds = {o.kind for o in t.road_map.occluders}
        assert ("parked_vehicle" in kinds) == ("parked_cars" in variant)
        assert ("building" in kinds) == ("buildings" in variant)
        assert len(t.road_map.stop_signs) == 1
        narrow = scene("narrow_road", seed)
        assert {o.kind for o in narrow.road_map.occluders} == {"building", "parked_vehicle"}
        assert narrow.road_map.driveways
        assert len(narrow.road_map.stop_signs) == len(narrow.metadata["params"]["side_road_angles_deg"])
        assert narrow.metadata["params"]["lane_width_m"] <= 3.1
        left = scene("left_turn", seed)
        assert len(left.road_map.crosswalks) == 4
        layout = left.metadata["layout"]
        if "queue" in left.metadata["params"]["occlusion_variant"]:
            assert len(layout["queue_lane_ids"]) == 1
        approach, turn, exit_lane = layout["ego_route_lane_ids"]
        lanes = left.road_map.lane_by_id
        assert lanes[approach].exit_lanes.tolist().count(turn) == 1
        assert lanes[turn].exit_lanes.tolist() == [exit_lane]
        assert _turn_rad(lanes[turn].xy_m) > math.radians(45.0)


@pytest.mark.parametrize(("family", "seed"), CASES)
def test_stop_signs_sit_at_the_end_of_their_approach_lanes(family, seed):
    s = scene(family, seed)
    lanes = s.road_map.lane_by_id
    connectors = junction_lane_ids(s)
    for sign in s.road_map.stop_signs:
        assert sign.lanes.size
        for lane_id in sign.lanes.tolist():
            lane = lanes[lane_id]
            assert lane_id not in connectors and set(lane.exit_lanes.tolist()) <= connectors
            distance = float(np.linalg.norm(lane.xyz_m[-1, :2] - sign.position_m[:2]))
            assert distance < 4 * s.metadata["params"]["lane_width_m"], (sign.id, lane_id, distance)


def test_consecutive_spacing_matches_the_junction_centres():
    for seed in SEEDS:
        s = scene("consecutive", seed)
        spacing = s.metadata["params"]["junction_spacing_m"]
        assert 40.0 <= spacing <= 120.0
        a, b = (np.asarray(j["centre_m"]) for j in s.metadata["layout"]["junctions"])
        np.testing.assert_allclose(np.linalg.norm(b - a), spacing, rtol=1e-12)


def test_junction_lane_ids_from_topology_agree_with_metadata():
    for family, seed in CASES:
        s = scene(family, seed)
        stripped = s.replace(metadata_json="")
        assert junction_lane_ids(stripped) == junction_lane_ids(s), (family, seed)


@pytest.mark.shared
def test_junction_lane_ids_on_a_real_womd_scene(womd_scenario):
    found = junction_lane_ids(womd_scenario)
    lanes = womd_scenario.road_map.lane_by_id
    assert set(womd_scenario.signals.lane_ids.tolist()) <= found
    assert 0 < len(found) < len(lanes)
    # connectors are the short pieces between approach and exit lanes
    inside = np.median([lanes[i].length_m for i in found])
    outside = np.median([lane.length_m for lane in womd_scenario.road_map.lanes if lane.id not in found])
    assert inside < outside


# --------------------------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------------------------


def _signalised_cases():
    return [(family, seed) for family, seed in CASES
            if any(j["signalised"] for j in scene(family, seed).metadata["layout"]["junctions"])]


def test_signals_cover_every_step_of_the_signalised_connectors():
    cases = _signalised_cases()
    assert {family for family, _ in cases} >= {"left_turn"}
    saw_left_go = False
    for family, seed in cases:
        s = scene(family, seed)
        signals = s.signals
        controlled = {i for j in s.metadata["layout"]["junctions"] if j["signalised"] for i in j["lane_ids"]}
        assert set(signals.lane_ids.tolist()) == controlled
        assert signals.state.shape == (91, len(controlled)) and signals.reported.all()
        allowed = {SignalState.GO, SignalState.CAUTION, SignalState.STOP}
        assert set(np.unique(signals.state).tolist()) <= allowed
        lanes = s.road_map.lane_by_id
        by_approach: dict[int, list[int]] = {}
        for column, lane_id in enumerate(signals.lane_ids.tolist()):
            lane = lanes[lane_id]
            np.testing.assert_array_equal(signals.stop_point_m[column], lane.xyz_m[0])
            by_approach.setdefault(int(lane.entry_lanes[0]), []).append(column)
            if _turn_rad(lane.xy_m) > math.radians(45.0):
                saw_left_go |= bool((signals.state[:, column] == SignalState.GO).any())
        columns = [c for cs in by_approach.values() for c in cs]
        assert sorted(columns) == list(range(len(controlled)))
        for cs in by_approach.values():  # permissive lefts: same state as the approach's other movements
            np.testing.assert_array_equal(signals.state[:, cs], signals.state[:, cs[:1]].repeat(len(cs), 1))
    assert saw_left_go


def test_signal_program_never_gives_both_groups_green():
    program = SignalProgram(green_s=(20.0, 15.0), yellow_s=3.0, all_red_s=1.5, offset_s=7.0)
    cycle_s = 20.0 + 15.0 + 2 * (3.0 + 1.5)
    t_s = np.arange(0.0, 3 * cycle_s, 0.05)
    a, b = program.states(0, t_s), program.states(1, t_s)
    assert not np.any((a != SignalState.STOP) & (b != SignalState.STOP))
    np.testing.assert_allclose((a == SignalState.GO).mean(), 20.0 / cycle_s, atol=0.01)
    np.testing.assert_allclose((b == SignalState.CAUTION).mean(), 3.0 / cycle_s, atol=0.01)
    np.testing.assert_allclose((a == SignalState.STOP).mean(), 1 - 23.0 / cycle_s, atol=0.01)
    # the offset shifts the cycle: at t = 12.9 s the cycle time is 19.9 s (A green), at 13.1 s A is yellow
    assert program.states(0, np.array([12.9]))[0] == SignalState.GO
    assert program.states(0, np.array([13.1]))[0] == SignalState.CAUTION
    assert program.states(1, np.array([13.1 + 3.0 + 1.5]))[0] == SignalState.GO


# --------------------------------------------------------------------------------------------
# Identity, determinism, WOMD round trip, errors
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("family", FAMILIES)
def test_scenario_fields_and_metadata(family):
    s = build_map(family, 5, 12)
    assert s.scenario_id == f"{family}-s5-00012"
    np.testing.assert_allclose(s.timestamps_s, np.linspace(0.0, 9.0, 91), atol=1e-12)
    assert s.current_index == 10 and s.sdc_index == -1 and s.tracks.num_agents == 0
    metadata = json.loads(s.metadata_json)
    assert s.metadata_json == json.dumps(metadata, sort_keys=True, separators=(",", ":"))
    assert {"family", "seed", "index", "generator", "params"} <= set(metadata)
    assert (metadata["family"], metadata["seed"], metadata["index"]) == (family, 5, 12)
    assert metadata["generator"] == GENERATOR
    assert {"lane_width_m", "map_rotation_deg", "curvature_per_m", "speed_limit_mph",
            "occluder_setback_m"} <= set(metadata["params"])
    speeds = {lane.speed_limit_mph for lane in s.road_map.lanes}
    assert speeds <= set(np.ravel(metadata["params"]["speed_limit_mph"]).tolist())


@pytest.mark.parametrize("family", FAMILIES)
def test_same_seed_gives_identical_bytes_and_other_seeds_differ(family):
    first = encode_scenario(build_map(family, 3, 1))
    assert encode_scenario(build_map(family, 3, 1)) == first
    batch = list(build_maps(family, 3, 3))
    assert [s.scenario_id for s in batch] == [f"{family}-s3-0000{i}" for i in range(3)]
    assert encode_scenario(batch[1]) == first
    params = {json.dumps(build_map(family, seed, 1).metadata["params"], sort_keys=True) for seed in range(4)}
    assert len(params) == 4
    assert build_map(family, 3, 2).metadata["params"] != batch[1].metadata["params"]


@pytest.mark.parametrize(("family", "seed"), CASES)
def test_womd_round_trip(family, seed):
    s = scene(family, seed)
    decoded = decode_scenario(encode_scenario(s))
    assert decoded.equals(s)
    assert junction_lane_ids(decoded) == junction_lane_ids(s)


def test_bad_arguments_raise_value_error_naming_them():
    with pytest.raises(ValueError, match="roundabout") as error:
        build_map("roundabout", 0)
    for family in FAMILIES:
        assert family in str(error.value)
    with pytest.raises(ValueError, match="roundabout"):
        next(build_maps("roundabout", 2, 0))
    with pytest.raises(ValueError, match="seed"):
        build_map("left_turn", -1)
    with pytest.raises(ValueError, match="index"):
        build_map("left_turn", 0, 1.5)
    assert list(build_maps("t_junction", 0, 0)) == []
