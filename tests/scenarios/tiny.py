"""A tiny hand-built scenario with every map feature type, for round-trip and reader tests."""

from __future__ import annotations

import numpy as np

from scenarios.model import (
    BoundarySegment,
    Crosswalk,
    Driveway,
    Lane,
    LaneNeighbor,
    Occluder,
    RoadEdge,
    RoadLine,
    RoadMap,
    Scenario,
    SpeedBump,
    StopSign,
    Tracks,
    TrafficSignals,
)


def straight(x0: float, x1: float, y: float, spacing_m: float = 0.5) -> np.ndarray:
    n = round(abs(x1 - x0) / spacing_m) + 1
    return np.column_stack([np.linspace(x0, x1, n), np.full(n, y), np.zeros(n)])


def tiny_scenario(scenario_id: str = "tiny-0", num_steps: int = 11) -> Scenario:
    """Two parallel eastbound lanes, a successor lane, lines, edges, and one of every other feature."""
    lane_a = straight(0.0, 20.0, 0.0)
    lane_b = straight(0.0, 20.0, 3.5)
    lane_c = straight(20.0, 30.0, 0.0)
    lane_c[0] = lane_a[-1]
    lanes = (
        Lane(1, lane_a, speed_limit_mph=25.0, exit_lanes=np.array([3]),
             left_neighbors=(LaneNeighbor(2, 0, 40, 0, 40, (BoundarySegment(0, 40, 10, 1),)),),
             right_boundaries=(BoundarySegment(0, 40, 11, 0),)),
        Lane(2, lane_b, speed_limit_mph=25.0,
             right_neighbors=(LaneNeighbor(1, 0, 40, 0, 40, (BoundarySegment(0, 40, 10, 1),)),)),
        Lane(3, lane_c, lane_type=3, speed_limit_mph=15.5, interpolating=True,
             entry_lanes=np.array([1])),
    )
    steps = np.arange(num_steps)
    xy = np.zeros((2, num_steps, 2))
    xy[0, :, 0] = 2.0 + 1.0 * steps
    xy[1, :, 0] = 18.0
    xy[1, :, 1] = 3.5
    valid = np.ones((2, num_steps), bool)
    valid[1, :3] = False
    vel = np.zeros((2, num_steps, 2))
    vel[0, :, 0] = 10.0
    sizes = np.full((2, num_steps), 4.5)
    tracks = Tracks(ids=np.array([7, 8]), object_type=np.array([1, 2]),
                    xy_m=np.where(valid[..., None], xy, 0.0),
                    z_m=np.full((2, num_steps), 0.25), yaw_rad=np.zeros((2, num_steps)), vel_mps=vel,
                    length_m=np.where(valid, sizes, 0.0), width_m=np.where(valid, 2.0, 0.0),
                    height_m=np.where(valid, 1.5, 0.0), valid=valid)
    signal_state = np.zeros((num_steps, 1), np.int8)
    signal_state[:5] = 6
    signal_state[5:] = 4
    reported = np.ones((num_steps, 1), bool)
    reported[0] = False
    signal_state[0] = 0
    square = np.array([[24.0, 4.0, 0.0], [26.0, 4.0, 0.0], [26.0, 6.0, 0.0], [24.0, 6.0, 0.0]])
    road_map = RoadMap(
        lanes=lanes,
        road_lines=(RoadLine(10, straight(0.0, 20.0, 1.75), line_type=1),),
        road_edges=(RoadEdge(11, straight(0.0, 30.0, -1.75), edge_type=1),
                    RoadEdge(12, straight(0.0, 20.0, 5.25), edge_type=1)),
        stop_signs=(StopSign(20, np.array([1, 2]), np.array([19.5, -2.0, 0.0])),),
        crosswalks=(Crosswalk(21, square),),
        speed_bumps=(SpeedBump(22, square + [-10.0, -8.0, 0.0]),),
        driveways=(Driveway(23, square + [-20.0, 4.0, 0.0]),),
        occluders=(Occluder(24, np.array([[5.0, 8.0], [15.0, 8.0], [15.0, 14.0], [5.0, 14.0]]), 12.0,
                            "building"),),
    )
    signals = TrafficSignals(lane_ids=np.array([3]), state=signal_state, reported=reported,
                             stop_point_m=lane_c[:1])
    return Scenario(scenario_id=scenario_id, timestamps_s=np.arange(num_steps) * 0.1, current_index=3,
                    tracks=tracks, sdc_index=0, road_map=road_map, signals=signals,
                    tracks_to_predict=np.array([1]), prediction_difficulty=np.array([2]),
                    objects_of_interest=np.array([7, 8]), metadata_json='{"family": "tiny"}')
