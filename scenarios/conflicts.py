"""Which lanes reach the ego's path: the one home of the map searches every method and data builder asks.

Three questions, each one search here:

- *Where do lanes enter the path's corridor?* (``corridor_entries``; SRQ-P's phantom lanes and wc-phantom's
  conflicts.) A lane *enters the corridor* of half-width ``reach_m`` around a path at each point where it comes
  within ``reach_m`` of the path after a point that did not (lane points are in driving order). Each entry
  carries the lane's arc length and signed offset along the path at every point near the path's bounding box,
  and the cosine between the lane's direction there and the path's, from which a method keeps the lanes that
  cross or merge and drops those that run alongside or head-on.
- *How far along the lane graph is the first conflict?* (``lane_conflicts`` and ``distance_to_conflict``; the
  blind-zone sampler of hidden agents, ``scenarios.hidden``.) A lane point *conflicts* with the path when it
  lies within ``conflict_distance_m`` of a path point and its direction differs from the path's there by at
  least ``min_conflict_heading_rad`` (crossing or merging, not following); the distance to conflict is the
  shortest arc length along the lane and its successor chains (``exit_lanes``) to such a point ahead.
- *Which lane points lead into the path?* (``upstream_region``; OPBP's anchors, ``risk.occlusion_data``.) Every
  lane that comes within a corridor of the path, resampled, from a distance before its first point there on,
  and back through its predecessors.

They answer different questions on different samplings of the map (raw lane points against a projection, a
heading gap against path points, resampled lanes against a KD-tree), and the numbers of the methods and the
data (OPBP's checkpoint was trained on the region) rest on each as it is, so they stay three searches.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from scenarios.geometry import (
    arc_length_m,
    forward_headings_rad,
    gradient_headings_rad,
    resample_every,
    wrap_angle_rad,
)
from scenarios.model import Lane, RoadMap

_MAX_CHAIN_LANES = 32  # lanes a successor search may walk through (guards against lane-graph cycles)


class PathLike(Protocol):
    """What the search needs of a path: its points and a projection (``sim.planning.path.ReferencePath``)."""

    xy_m: np.ndarray  # (M, 2) [m]

    def project(self, points_xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...  # (N,) s [m], lateral [m]

    def pose_at(self, s_m: float) -> tuple[np.ndarray, float]: ...  # (2,) [m], yaw [rad]


@dataclass(frozen=True)
class CorridorEntry:
    """One place where a lane enters a path's corridor.

    Attributes:
        lane: the lane.
        xy_m: (P, 2) float64 [m], the lane's points.
        index: the entering point's index in ``xy_m``.
        near: (P,) bool, the points within the corridor.
        s_m: (P,) float64 [m], each point's arc length along the path (NaN outside the path's bounding box
            grown by the reach).
        lateral_m: (P,) float64 [m], its signed offset from the path, left positive (inf there).
        cos: cosine between the lane's direction at the entry and the path's there [-] (1 along, -1 head-on).
    """

    lane: Lane
    xy_m: np.ndarray
    index: int
    near: np.ndarray
    s_m: np.ndarray
    lateral_m: np.ndarray
    cos: float


def _project_in_box(path: PathLike, xy_m: np.ndarray, reach_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N,) each: whether a point of ``xy_m`` (N, 2) is in the path's bounding box grown by ``reach_m`` (the cheap
    test first), and its arc length and signed offset along the path (NaN and inf outside the box)."""
    low, high = path.xy_m.min(axis=0) - reach_m, path.xy_m.max(axis=0) + reach_m
    inside = np.all((xy_m >= low) & (xy_m <= high), axis=1)
    s, lateral = np.full(xy_m.shape[0], np.nan), np.full(xy_m.shape[0], np.inf)
    if inside.any():
        s[inside], lateral[inside] = path.project(xy_m[inside])
    return inside, s, lateral


def corridor_mask(path: PathLike, xy_m: np.ndarray, reach_m: float) -> np.ndarray:
    """(N,) bool: the points of ``xy_m`` (N, 2) within ``reach_m`` of ``path`` (a box test first)."""
    return np.abs(_project_in_box(path, xy_m, reach_m)[2]) <= reach_m


def corridor_entries(path: PathLike, road_map: RoadMap, reach_m: float) -> Iterator[CorridorEntry]:
    """Every entry of every lane of ``road_map`` into the corridor of half-width ``reach_m`` around ``path``."""
    for lane in road_map.lanes:
        xy = lane.xy_m[:, :2]
        if xy.shape[0] < 2:
            continue
        inside, s, lateral = _project_in_box(path, xy, reach_m)
        if not inside.any():
            continue
        near = np.abs(lateral) <= reach_m  # (P,)
        for index in np.flatnonzero(near & ~np.concatenate([[False], near[:-1]])):
            step = xy[min(index + 1, xy.shape[0] - 1)] - xy[max(index - 1, 0)]
            _, path_yaw = path.pose_at(s[index])
            cos = float(np.dot(step, [np.cos(path_yaw), np.sin(path_yaw)]) / max(np.hypot(*step), 1e-9))
            yield CorridorEntry(lane, xy, int(index), near, s, lateral, cos)


def _path_headings(xy: np.ndarray) -> np.ndarray:
    """(N,) [rad] direction of travel along a (N, 2) path, holding the last one over stops."""
    if xy.shape[0] < 2:
        return np.zeros(xy.shape[0])
    delta = np.diff(xy, axis=0)
    moving = np.hypot(delta[:, 0], delta[:, 1]) > 1e-3
    heading = np.arctan2(delta[:, 1], delta[:, 0])
    if not moving.any():
        return np.zeros(xy.shape[0])
    index = np.where(moving, np.arange(moving.size), -1)
    index = np.maximum.accumulate(index)
    index = np.where(index < 0, int(np.argmax(moving)), index)
    heading = heading[index]
    return np.concatenate([heading, heading[-1:]])


@dataclass(frozen=True)
class LaneConflicts:
    """Per lane: sorted arc lengths of its own conflict points, and the shortest distance from its end on."""

    own_s_m: dict[int, np.ndarray]
    downstream: dict[int, tuple[float, int]]  # lane id -> (distance from the lane's end [m], conflict lane id)


def lane_conflicts(road_map: RoadMap, path_xy: np.ndarray, conflict_distance_m: float,
                   min_conflict_heading_rad: float, reach_m: float) -> LaneConflicts:
    """Where each lane conflicts with the path ``path_xy`` (N, 2) [m] (module docstring): its own conflict points,
    and over its exits, within ``reach_m`` of its end, the nearest conflict downstream."""
    path_heading = _path_headings(path_xy)  # (N,)
    lo, hi = path_xy.min(axis=0) - conflict_distance_m, path_xy.max(axis=0) + conflict_distance_m
    own: dict[int, np.ndarray] = {}
    for lane in road_map.lanes:
        xy = lane.xy_m
        near = np.all((xy >= lo) & (xy <= hi), axis=1)
        if not near.any():
            own[lane.id] = np.zeros(0)
            continue
        s = arc_length_m(xy)
        heading = forward_headings_rad(xy)
        points = np.flatnonzero(near)
        distance = np.linalg.norm(xy[points, None, :] - path_xy[None, :, :], axis=-1)  # (n, N)
        gap = np.abs(wrap_angle_rad(heading[points, None] - path_heading[None, :]))  # (n, N)
        hit = ((distance <= conflict_distance_m) & (gap >= min_conflict_heading_rad)).any(axis=1)
        own[lane.id] = s[points[hit]]
    by_id = road_map.lane_by_id
    memo: dict[int, tuple[float, int]] = {}

    def downstream(lane_id: int, budget_m: float, depth: int) -> tuple[float, int]:
        """Shortest distance from the end of ``lane_id`` to a conflict over its exits, within budget."""
        if lane_id in memo:
            return memo[lane_id]
        best = (math.inf, -1)
        lane = by_id[lane_id]
        if depth < _MAX_CHAIN_LANES and budget_m > 0:
            for exit_id in (int(i) for i in lane.exit_lanes):
                if exit_id not in by_id:
                    continue
                conflicts = own[exit_id]
                if conflicts.size:
                    candidate = (float(conflicts[0]), exit_id)
                else:
                    rest, where = downstream(exit_id, budget_m - by_id[exit_id].length_m, depth + 1)
                    candidate = (by_id[exit_id].length_m + rest, where)
                if candidate[0] < best[0]:
                    best = candidate
        memo[lane_id] = best
        return best

    result = {lane.id: downstream(lane.id, reach_m, 0) for lane in road_map.lanes}
    return LaneConflicts(own_s_m=own, downstream=result)


def distance_to_conflict(conflicts: LaneConflicts, lane_id: int, lane_length_m: float,
                         s_m: float) -> tuple[float, int]:
    """Arc length from ``s_m`` on a lane to the first conflict ahead, and the lane holding it."""
    own = conflicts.own_s_m[lane_id]
    ahead = own[own >= s_m]
    if ahead.size:
        return float(ahead[0] - s_m), lane_id
    rest, where = conflicts.downstream[lane_id]
    return lane_length_m - s_m + rest, where


@dataclass(frozen=True, eq=False)
class Region:
    """The lane points that may lead into a path (``upstream_region``), world frame.

    Attributes:
        xy_m: (Q, 2) float64 [m] points.
        heading_rad: (Q,) float64 [rad] lane heading at each point.
    """

    xy_m: np.ndarray
    heading_rad: np.ndarray


def upstream_region(path_xy_m: np.ndarray, road_map: RoadMap, spacing_m: float, corridor_m: float,
                    upstream_m: float) -> Region:
    """The lane points that may lead into the path ``path_xy_m`` (N, 2) [m]: every ``spacing_m`` along each lane
    that comes within ``corridor_m`` of the path (resampled every ``spacing_m / 2``), from ``upstream_m`` before
    its first point there on, and back through its predecessors (``entry_lanes``) while the walk is shorter."""
    from scipy.spatial import cKDTree

    path = np.asarray(path_xy_m, np.float64)[:, :2]
    if path.shape[0] < 2:
        raise ValueError(f"upstream_region: the path needs >= 2 points, got {path.shape[0]}")
    dense = resample_every(path, spacing_m / 2)
    tree = cKDTree(dense)
    resampled = {}
    for lane in road_map.lanes:
        if lane.xy_m.shape[0] >= 2:
            xy = resample_every(lane.xy_m[:, :2], spacing_m)
            resampled[lane.id] = (xy, arc_length_m(xy), gradient_headings_rad(xy))
    points, headings = [], []
    done: set[tuple[int, int]] = set()
    for lane_id, (xy, arc, heading) in resampled.items():
        near = tree.query(xy, distance_upper_bound=corridor_m)[0] <= corridor_m  # (Q_l,)
        if not near.any():
            continue
        first = int(np.argmax(near))
        keep = arc >= arc[first] - upstream_m
        points.append(xy[keep])
        headings.append(heading[keep])
        # Predecessors, while the walk back is shorter than upstream_m.
        stack = [(lane_id, upstream_m - arc[first])]
        while stack:
            current, left = stack.pop()
            if left <= 0:
                continue
            for entry_id in road_map.lane_by_id[current].entry_lanes:
                entry = resampled.get(int(entry_id))
                if entry is None or (int(entry_id), lane_id) in done:
                    continue
                done.add((int(entry_id), lane_id))
                e_xy, e_arc, e_heading = entry
                keep = e_arc >= e_arc[-1] - left
                points.append(e_xy[keep])
                headings.append(e_heading[keep])
                stack.append((int(entry_id), left - e_arc[-1]))
    if not points:
        return Region(np.zeros((0, 2)), np.zeros(0))
    return Region(np.concatenate(points), np.concatenate(headings))
