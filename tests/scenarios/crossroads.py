"""A hand-built crossroads with a blind corner, for the hidden-agent and generator tests.

Ego (track 1) drives east along y = 0 at 8 m/s from x = -20. A northbound lane crosses at x = 20;
a building at the south-west corner hides its southern part. A logged car (track 2) comes north on it
at 10 m/s from y = -45, hidden behind the building, and crosses the ego's path. A westbound lane at
y = 40 crosses the northbound lane but never the ego's path. 91 steps at 10 Hz.
"""

from __future__ import annotations

import numpy as np

from scenarios.model import Lane, ObjectType, Occluder, RoadEdge, RoadMap, Scenario, Tracks, TrafficSignals

NUM_STEPS = 91
DT_S = 0.1
EGO_LANE, CROSS_LANE, FAR_LANE = 100, 200, 300


def _lane(lane_id: int, start: tuple[float, float], end: tuple[float, float]) -> Lane:
    n = round(float(np.hypot(end[0] - start[0], end[1] - start[1])) / 0.5) + 1
    xy = np.column_stack([np.linspace(start[0], end[0], n), np.linspace(start[1], end[1], n), np.zeros(n)])
    return Lane(lane_id, xy, speed_limit_mph=25.0)


def _edge(edge_id: int, start: tuple[float, float], end: tuple[float, float]) -> RoadEdge:
    return RoadEdge(edge_id, np.array([[start[0], start[1], 0.0], [end[0], end[1], 0.0]]), edge_type=1)


def crossroads_scenario(with_hidden_car: bool = True) -> Scenario:
    t = np.arange(NUM_STEPS) * DT_S
    ego = np.column_stack([-20.0 + 8.0 * t, np.zeros(NUM_STEPS)])
    rows = [(ego, 0.0, 8.0)]
    if with_hidden_car:
        rows.append((np.column_stack([np.full(NUM_STEPS, 20.0), -45.0 + 10.0 * t]), np.pi / 2, 10.0))
    a = len(rows)
    xy = np.stack([r[0] for r in rows])  # (A, T, 2)
    yaw = np.stack([np.full(NUM_STEPS, r[1]) for r in rows])
    vel = np.stack([np.column_stack([np.full(NUM_STEPS, r[2] * np.cos(r[1])),
                                     np.full(NUM_STEPS, r[2] * np.sin(r[1]))]) for r in rows])
    tracks = Tracks(ids=np.arange(1, a + 1), object_type=np.full(a, ObjectType.VEHICLE), xy_m=xy,
                    z_m=np.zeros((a, NUM_STEPS)), yaw_rad=yaw, vel_mps=vel, length_m=np.full((a, NUM_STEPS), 4.5),
                    width_m=np.full((a, NUM_STEPS), 2.0), height_m=np.full((a, NUM_STEPS), 1.5),
                    valid=np.ones((a, NUM_STEPS), bool))
    building = Occluder(id=900, polygon_m=np.array([[-10.0, -60.0], [16.0, -60.0], [16.0, -4.0], [-10.0, -4.0]]),
                        height_m=10.0, kind="building")
    road_map = RoadMap(
        lanes=(_lane(EGO_LANE, (-40.0, 0.0), (80.0, 0.0)), _lane(CROSS_LANE, (20.0, -60.0), (20.0, 60.0)),
               _lane(FAR_LANE, (80.0, 40.0), (-40.0, 40.0))),
        road_edges=(_edge(901, (-40.0, -2.0), (18.0, -2.0)), _edge(902, (-40.0, 2.0), (18.0, 2.0)),
                    _edge(903, (18.0, -60.0), (18.0, -2.0)), _edge(904, (22.0, -60.0), (22.0, -2.0))),
        occluders=(building,))
    return Scenario(scenario_id="crossroads", timestamps_s=t, current_index=10, tracks=tracks, sdc_index=0,
                    road_map=road_map, signals=TrafficSignals.empty(NUM_STEPS))
