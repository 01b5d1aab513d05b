"""Where lanes enter the ego path's corridor: the one search SRQ-P's phantom lanes and wc-phantom's conflicts share.

A lane *enters the corridor* of half-width ``reach_m`` around a path at each point where it comes within
``reach_m`` of the path after a point that did not (lane points are in driving order). Each entry carries
the lane's arc length and signed offset along the path at every point near the path's bounding box, and
the cosine between the lane's direction there and the path's, from which a method keeps the lanes that
cross or merge and drops those that run alongside or head-on. Hidden-agent sampling
(``scenarios.hidden._lane_conflicts``: distance to path points with a heading gap, then the distance along
the lane graph to the first conflict) and OPBP's region (``risk.occlusion_data.find_region``: resampled lanes
against a KD-tree of the path, with their upstream predecessors) ask other questions of the map and keep
their own searches.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from scenarios.model import Lane, RoadMap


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
