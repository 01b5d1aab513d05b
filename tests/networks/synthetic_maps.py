"""Small hand-built WOMD-style maps for the converter tests (lanes every 0.5 m, z = 0)."""

from __future__ import annotations

import numpy as np

from scenarios.model import Lane, ObjectType, RoadMap, Scenario, Tracks, TrafficSignals

NUM_STEPS = 91
DT_S = 0.1  # [s]


def line(p0, p1, spacing_m: float = 0.5) -> np.ndarray:
    """(P, 3) points from p0 to p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    n = int(np.ceil(np.linalg.norm(p1 - p0) / spacing_m)) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    return np.hstack([p0 + t * (p1 - p0), np.zeros((n, 1))])


def arc(centre, radius_m: float, a0_rad: float, a1_rad: float, spacing_m: float = 0.5) -> np.ndarray:
    n = int(np.ceil(abs(a1_rad - a0_rad) * radius_m / spacing_m)) + 1
    a = np.linspace(a0_rad, a1_rad, n)
    return np.column_stack([centre[0] + radius_m * np.cos(a), centre[1] + radius_m * np.sin(a), np.zeros(n)])


def scene(lanes: tuple[Lane, ...], tracks: Tracks | None = None, scenario_id: str = "synthetic") -> Scenario:
    return Scenario(scenario_id=scenario_id, timestamps_s=np.arange(NUM_STEPS) * DT_S, current_index=10,
                    tracks=tracks if tracks is not None else Tracks.empty(NUM_STEPS), sdc_index=-1,
                    road_map=RoadMap(lanes=lanes), signals=TrafficSignals.empty(NUM_STEPS))


def u_turn_lanes() -> tuple[Lane, ...]:
    """A two-way road (eastbound y = -1.75, westbound y = +1.75) with a junction at x in [-10, 10]:
    eastbound through (2), and a U-turn (3) that drives 6 m into the junction, turns on a 1.75 m
    radius and comes back to the westbound lane start, whose end lies on netconvert's junction border."""
    u_turn = np.vstack([line((-10, -1.75), (-4, -1.75)), arc((-4, 0.0), 1.75, -np.pi / 2, np.pi / 2)[1:],
                        line((-4, 1.75), (-10, 1.75))[1:]])
    return (
        Lane(1, line((-60, -1.75), (-10, -1.75)), exit_lanes=np.array([2, 3])),
        Lane(2, line((-10, -1.75), (10, -1.75)), entry_lanes=np.array([1]), exit_lanes=np.array([4])),
        Lane(3, u_turn, entry_lanes=np.array([1]), exit_lanes=np.array([5])),
        Lane(4, line((10, -1.75), (60, -1.75)), entry_lanes=np.array([2])),
        Lane(5, line((-10, 1.75), (-60, 1.75)), entry_lanes=np.array([3, 7])),
        Lane(6, line((60, 1.75), (10, 1.75)), exit_lanes=np.array([7])),
        Lane(7, line((10, 1.75), (-10, 1.75)), entry_lanes=np.array([6]), exit_lanes=np.array([5])),
    )


def vehicle_tracks(paths: list[np.ndarray], speed_mps: float = 8.0, first_id: int = 100,
                   start_steps: list[int] | None = None) -> Tracks:
    """Vehicles driving along polylines at a constant speed (valid until each path ends)."""
    from scenarios import geometry

    a, t = len(paths), NUM_STEPS
    xy = np.zeros((a, t, 2))
    yaw = np.zeros((a, t))
    vel = np.zeros((a, t, 2))
    valid = np.zeros((a, t), bool)
    for k, path in enumerate(paths):
        path = np.asarray(path, float)[:, :2]
        start = (start_steps or [0] * a)[k]
        length = geometry.polyline_length_m(path)
        for step in range(start, t):
            s = (step - start) * DT_S * speed_mps
            if s > length:
                break
            p = geometry.point_at(path, s)
            q = geometry.point_at(path, min(s + 0.5, length))
            r = geometry.point_at(path, max(s - 0.5, 0.0))
            heading = np.arctan2(*(q - r)[::-1])
            xy[k, step], yaw[k, step], valid[k, step] = p, heading, True
            vel[k, step] = speed_mps * np.array([np.cos(heading), np.sin(heading)])
    ones = np.where(valid, 1.0, 0.0)
    return Tracks(ids=np.arange(first_id, first_id + a), object_type=np.full(a, int(ObjectType.VEHICLE), np.int8),
                  xy_m=xy, z_m=np.zeros((a, t)), yaw_rad=yaw, vel_mps=vel, length_m=4.5 * ones,
                  width_m=1.9 * ones, height_m=1.5 * ones, valid=valid)
