"""The ego's field of view: ray casting, exact line-of-sight visibility and occluded lane segments.

The risk predictor's input is the FOV "represented as a set of rays (angle and distance)" (paper,
Occlusion Risk Prediction); hidden agents are sampled "within occluded lane segments" (paper, Initial
State Generation). Both come from here, in pure vectorised numpy.

Geometry, fixed once for the whole module:

* Agent boxes are ``(N, 5)`` float64 rows ``[cx_m, cy_m, yaw_rad, length_m, width_m]`` (WOMD box
  centre, yaw CCW from +x). Occluder polygons are ``(P, 2)`` footprints, closure implied.
* Rays: ``R = config.num_rays`` rays at the centres of R equal angular bins spanning the FOV sector
  ``[heading - fov/2, heading + fov/2]``: ``angle_i = heading - fov/2 + fov (i + 1/2) / R``. A ray's
  distance is that of its first hit, or ``range_m`` where it hits nothing within range.
* A blocker that contains the sensor origin never blocks (it is the ego's own body, or a labelling
  overlap): rays and lines of sight only count boxes they *enter* at a distance >= 0. A sensor origin
  inside an occluder polygon sees nothing past the polygon's walls.
* A point is *in view* when it lies within ``range_m`` of the origin and inside the FOV sector (bounds
  included). It is *visible* when it is in view and the segment from the origin to it meets no blocker
  before reaching it: no box entered at ``t`` in ``[0, 1)`` and no occluder edge crossed at ``t`` in
  ``[0, 1)`` (``t`` the fraction of the way to the point). A point inside a blocker box is occluded.
  This is an exact test, not the discrete ray grid.
* An agent is *visible* when at least one of its ``SAMPLE_POINTS_PER_BOX`` sample points (box centre,
  4 corners, 4 edge midpoints) is visible with its own box left out of the blockers; the ego and
  agents invalid at the step are never visible and never block.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import NamedTuple

import numpy as np

from scenarios import geometry
from scenarios.bounds import bounded, check_bounds
from scenarios.geometry import arc_length_m, wrap_angle_rad
from scenarios.model import Occluder, RoadMap, Scenario

SAMPLE_POINTS_PER_BOX = 9  # centre, 4 corners, 4 edge midpoints

POINT_VISIBLE = 0
POINT_OCCLUDED = 1
POINT_OUT_OF_VIEW = 2  # beyond range_m or outside the FOV sector

NO_HIT = -1

_CHUNK_ELEMENTS = 1 << 16  # (lines x blockers) elements per kernel call, bounds the buffers
_ANGLE_TOL_RAD = 1e-12


@dataclass(frozen=True)
class FovConfig:
    """The sensor model.

    Attributes:
        num_rays: R, rays over the FOV sector (>= 1).
        range_m: [m], sensing range (> 0).
        fov_rad: [rad], sector width centred on the heading, in (0, 2 pi].
        min_occluder_height_m: [m], map occluders shorter than this do not block (>= 0).
    """

    num_rays: int = bounded(360, low=1, high=7200, why="0.05 deg apart over 360 deg; each step casts rays x "
                            "occluder edges")
    range_m: float = bounded(50.0, low=0.0, high=500.0, low_open=True, why="beyond any automotive sensor "
                             "(lidar 200-300 m); the visible polygon grows with it")
    fov_rad: float = bounded(2.0 * math.pi, low=0.0, high=2.0 * math.pi + 1e-9, low_open=True,
                             why="a sector of at most the full circle")
    min_occluder_height_m: float = bounded(1.0, low=0.0, high=100.0, why="a height; 100 m is above any building "
                                           "a sensor sees past")

    def __post_init__(self) -> None:
        check_bounds(self)

    @property
    def full_circle(self) -> bool:
        return self.fov_rad >= 2.0 * math.pi - 1e-9

    def ray_offsets_rad(self) -> np.ndarray:
        """(R,) float64 [rad], ray angles relative to the heading (bin centres), increasing."""
        return -0.5 * self.fov_rad + self.fov_rad * (np.arange(self.num_rays) + 0.5) / self.num_rays


# --------------------------------------------------------------------------------------------
# Result types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PackedSegments:
    """Closed polygons as one array of edges, for vectorised intersection.

    Attributes:
        start_m: (M, 2) float64 [m], edge start points.
        end_m: (M, 2) float64 [m], edge end points.
        owner: (M,) int64, index of the polygon each edge belongs to.
        num_polygons: number of polygons packed (some may have been degenerate and own no edge).
    """

    start_m: np.ndarray
    end_m: np.ndarray
    owner: np.ndarray
    num_polygons: int

    @property
    def num_segments(self) -> int:
        return int(self.start_m.shape[0])

    @cached_property
    def edge_m(self) -> np.ndarray:
        """(M, 2) float64 [m], edge vectors ``end_m - start_m`` (a map's packing is cached: once per map)."""
        return self.end_m - self.start_m

    @cached_property
    def length2_m2(self) -> np.ndarray:
        """(M,) float64 [m^2], squared edge lengths."""
        return np.einsum("md,md->m", self.edge_m, self.edge_m)


@dataclass(frozen=True, eq=False)
class RayCast:
    """The rays of one sensor pose.

    Attributes:
        origin_xy_m: (2,) float64 [m], sensor origin.
        heading_rad: [rad], sensor heading, CCW from +x.
        angles_rad: (R,) float64 [rad], absolute ray angles CCW from +x (heading + offset; increasing,
            not wrapped to a fixed interval).
        distance_m: (R,) float64 [m], distance to the first hit, ``range_m`` where nothing is hit.
        hit: (R,) int64, ``NO_HIT`` (-1), a box index 0..N-1, or N + j for polygon j.
    """

    origin_xy_m: np.ndarray
    heading_rad: float
    angles_rad: np.ndarray
    distance_m: np.ndarray
    hit: np.ndarray


@dataclass(frozen=True, eq=False)
class Visibility:
    """What the ego perceives at one pose (see the module docstring for the definitions).

    Attributes:
        origin_xy_m: (2,) float64 [m], sensor origin (the ego's box centre).
        heading_rad: [rad], the ego's heading.
        angles_rad: (R,) float64 [rad], absolute ray angles.
        ray_distance_m: (R,) float64 [m], first-hit distance per ray, ``range_m`` where none.
        ray_hit: (R,) int64, -1 none, agent index 0..A-1, or A + j for ``occluders[j]`` as given.
        in_view: (A,) bool, some sample point within range and inside the FOV sector.
        visible: (A,) bool, some sample point in view and in line of sight (ego and invalid: False).
    """

    origin_xy_m: np.ndarray
    heading_rad: float
    angles_rad: np.ndarray
    ray_distance_m: np.ndarray
    ray_hit: np.ndarray
    in_view: np.ndarray
    visible: np.ndarray

    @property
    def occluded(self) -> np.ndarray:
        """(A,) bool, in view but hidden behind blockers."""
        return self.in_view & ~self.visible


@dataclass(frozen=True)
class OccludedSegment:
    """A maximal run of lane points within range and the FOV sector but out of line of sight.

    Attributes:
        lane_id: WOMD lane id.
        start_index: first occluded polyline point index.
        end_index: last occluded polyline point index (inclusive).
        start_s_m: [m], arc length along the lane at ``start_index``.
        end_s_m: [m], arc length along the lane at ``end_index``.
    """

    lane_id: int
    start_index: int
    end_index: int
    start_s_m: float
    end_s_m: float

    @property
    def length_m(self) -> float:
        return self.end_s_m - self.start_s_m


# --------------------------------------------------------------------------------------------
# Input checks and box helpers
# --------------------------------------------------------------------------------------------


def _check_origin(origin_xy_m: np.ndarray, heading_rad: float) -> tuple[np.ndarray, float]:
    origin = np.asarray(origin_xy_m, dtype=np.float64)
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin_xy_m: expected 2 finite values, got {origin_xy_m!r}")
    heading = float(heading_rad)
    if not math.isfinite(heading):
        raise ValueError(f"heading_rad: must be finite, got {heading_rad!r}")
    return origin, heading


def _check_boxes(boxes: np.ndarray, where: str = "boxes", rows: np.ndarray | None = None) -> np.ndarray:
    """Boxes as (N, 5) float64; with ``rows`` (N,) bool only those are checked, the others zeroed."""
    array = np.asarray(boxes, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 5:
        raise ValueError(f"{where}: expected shape (N, 5) [cx, cy, yaw, length, width], got {array.shape}")
    if rows is not None:
        if rows.shape != (array.shape[0],):
            raise ValueError(f"{where}: validity mask of shape {rows.shape} for {array.shape[0]} boxes")
        array = np.where(rows[:, None], array, 0.0)
    if np.isfinite(array).all() and not (array[:, 3:] < 0).any():  # the usual case: two reductions
        return array
    bad = ~np.all(np.isfinite(array), axis=1) | np.any(array[:, 3:] < 0, axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{where}[{i}]: needs finite values and length, width >= 0, got {array[i].tolist()}")
    return array


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners of oriented boxes.

    Args:
        boxes: (N, 5) float64 [cx_m, cy_m, yaw_rad, length_m, width_m].

    Returns:
        (N, 4, 2) float64 [m], counter-clockwise from the front-left corner: front-left, rear-left,
        rear-right, front-right.
    """
    boxes = _check_boxes(boxes)
    return geometry.box_corners(boxes[:, :2], boxes[:, 2], boxes[:, 3], boxes[:, 4])


def box_sample_points(boxes: np.ndarray) -> np.ndarray:
    """The points whose line of sight decides an agent's visibility.

    Args:
        boxes: (N, 5) float64 [cx_m, cy_m, yaw_rad, length_m, width_m].

    Returns:
        (N, 9, 2) float64 [m]: centre, the 4 corners (as ``box_corners``), then the midpoints of the
        front, left, rear and right edges.
    """
    return _box_points(_check_boxes(boxes), _SAMPLE_LOCAL)


_SAMPLE_LOCAL = np.array([[0.0, 0.0], [0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5],
                          [0.5, 0.0], [0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]])  # (9, 2) of (l, w): box_sample_points
_SAMPLE_LOCAL.setflags(write=False)


def _box_points(boxes: np.ndarray, local: np.ndarray) -> np.ndarray:
    along = local[None, :, 0] * boxes[:, None, 3]  # (N, K) [m] along the heading
    across = local[None, :, 1] * boxes[:, None, 4]  # (N, K) [m] to the left
    cos, sin = np.cos(boxes[:, 2:3]), np.sin(boxes[:, 2:3])  # (N, 1)
    x = boxes[:, 0:1] + along * cos - across * sin  # (N, K)
    y = boxes[:, 1:2] + along * sin + across * cos  # (N, K)
    return np.stack([x, y], axis=-1)  # (N, K, 2)


def agent_boxes(scenario: Scenario, step: int) -> np.ndarray:
    """(A, 5) float64 [cx_m, cy_m, yaw_rad, length_m, width_m] of every agent at ``step``.

    Sizes come from ``Tracks.box_size_m`` (the agent's first valid size where the step is invalid);
    rows of agents invalid at the step hold whatever the log stores and must be masked by the caller.
    """
    tracks = scenario.tracks
    if isinstance(step, bool) or not isinstance(step, int | np.integer) or not 0 <= step < tracks.num_steps:
        raise ValueError(f"scenario {scenario.scenario_id!r}: step {step!r} outside "
                         f"0..{tracks.num_steps - 1}")
    size = tracks.box_size_m(int(step))  # (A, 2)
    return np.column_stack([tracks.xy_m[:, step], tracks.yaw_rad[:, step], size])


def pack_polygons(polygons: Sequence[np.ndarray]) -> PackedSegments:
    """Closed polygons ((P, 2) arrays, P >= 2, closure implied) -> their edges as ``PackedSegments``."""
    starts, ends, owners = [], [], []
    for j, polygon in enumerate(polygons):
        points = np.asarray(polygon, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] < 2:
            raise ValueError(f"polygons[{j}]: expected shape (P, 2) with P >= 2, got {points.shape}")
        if not np.all(np.isfinite(points)):
            raise ValueError(f"polygons[{j}]: holds NaN or infinite values")
        following = np.roll(points, -1, axis=0)
        keep = np.any(points != following, axis=1)  # drop zero-length edges (repeated closing point)
        starts.append(points[keep])
        ends.append(following[keep])
        owners.append(np.full(int(keep.sum()), j, np.int64))
    if not starts:
        return PackedSegments(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64), 0)
    return PackedSegments(np.concatenate(starts), np.concatenate(ends), np.concatenate(owners), len(starts))


def _as_segments(polygons: Sequence[np.ndarray] | PackedSegments | None) -> PackedSegments:
    if polygons is None:
        return pack_polygons(())
    if isinstance(polygons, PackedSegments):
        return polygons
    return pack_polygons(polygons)


def _blocking_occluders(occluders: Sequence[Occluder],
                        config: FovConfig) -> tuple[PackedSegments, np.ndarray]:
    """Occluders at least ``min_occluder_height_m`` tall, packed, and their indices into ``occluders``.

    A map's occluders are a tuple of frozen objects, the same at every step of an episode: their packing
    is cached (about 0.4 ms for 22 parked cars, on every visibility call otherwise).
    """
    if isinstance(occluders, tuple):
        return _packed_occluders(occluders, config.min_occluder_height_m)
    return _pack_occluders(occluders, config.min_occluder_height_m)


@lru_cache(maxsize=16)
def _packed_occluders(occluders: tuple[Occluder, ...], min_height_m: float) -> tuple[PackedSegments, np.ndarray]:
    return _pack_occluders(occluders, min_height_m)


def _pack_occluders(occluders: Sequence[Occluder], min_height_m: float) -> tuple[PackedSegments, np.ndarray]:
    keep = [j for j, occluder in enumerate(occluders) if occluder.height_m >= min_height_m]
    packed = pack_polygons([occluders[j].polygon_m for j in keep])
    index = np.asarray(keep, dtype=np.int64)
    index.setflags(write=False)
    return packed, index


@lru_cache(maxsize=16)
def _ray_offsets_rad(num_rays: int, fov_rad: float) -> np.ndarray:
    """``FovConfig.ray_offsets_rad`` once per sensor (read-only): every step of an episode casts the same fan."""
    offsets = FovConfig(num_rays=num_rays, fov_rad=fov_rad).ray_offsets_rad()
    offsets.setflags(write=False)
    return offsets


# --------------------------------------------------------------------------------------------
# Intersection kernels
# --------------------------------------------------------------------------------------------


class _BoxFrames(NamedTuple):
    """Per blocker box (N,): yaw cosine and sine, the sensor origin in the box frame, half extents."""

    cos: np.ndarray
    sin: np.ndarray
    origin_x: np.ndarray
    origin_y: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray


def _box_frames(origin: np.ndarray, boxes: np.ndarray) -> _BoxFrames:
    cos, sin = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    rel_x, rel_y = origin[0] - boxes[:, 0], origin[1] - boxes[:, 1]
    return _BoxFrames(cos=cos, sin=sin,
                      origin_x=rel_x * cos + rel_y * sin,  # R(yaw)^T (origin - centre)
                      origin_y=-rel_x * sin + rel_y * cos,
                      half_length=0.5 * boxes[:, 3], half_width=0.5 * boxes[:, 4])


def _box_entry(frames: _BoxFrames, dir_x: np.ndarray, dir_y: np.ndarray) -> np.ndarray:
    """Slab test: (S, N) float64 parameter t at which each line ``o + t d`` enters each box.

    ``d`` is (dir_x, dir_y) (S,) in world axes. Entries are inf where the line misses the box or
    where the origin is inside it (entry at t < 0). A direction component of exactly 0 in a box frame
    gives +-inf slab bounds, or NaN when the origin lies on that slab's plane: a grazing line, no hit.
    The arithmetic runs in place on few (S, N) buffers: it is the hot loop of ``cast_rays``.
    """
    # 1. Directions in each box frame: d' = R(yaw)^T d.
    local_x = np.multiply.outer(dir_x, frames.cos)  # (S, N)
    scratch = np.multiply.outer(dir_y, frames.sin)  # (S, N)
    local_x += scratch
    local_y = np.multiply.outer(dir_y, frames.cos)  # (S, N)
    np.multiply.outer(dir_x, frames.sin, out=scratch)
    local_y -= scratch
    with np.errstate(divide="ignore", invalid="ignore"):
        # 2. Slab bounds along x: t = (+-half_length - o'_x) / d'_x.
        np.divide(1.0, local_x, out=local_x)
        np.divide(1.0, local_y, out=local_y)
        low = np.multiply(-frames.half_length - frames.origin_x, local_x)  # (S, N)
        np.multiply(frames.half_length - frames.origin_x, local_x, out=local_x)
        t_near = np.minimum(low, local_x)
        t_far = np.maximum(low, local_x, out=low)
        # 3. Slab bounds along y, then intersect the two slabs' intervals.
        np.multiply(-frames.half_width - frames.origin_y, local_y, out=scratch)
        np.multiply(frames.half_width - frames.origin_y, local_y, out=local_y)
        np.maximum(t_near, np.minimum(scratch, local_y, out=local_x), out=t_near)
        np.minimum(t_far, np.maximum(scratch, local_y, out=local_x), out=t_far)
    # 4. A hit enters at t >= 0 and leaves after entering.
    entered = t_near >= 0.0
    entered &= t_near <= t_far
    np.copyto(t_near, np.inf, where=~entered)
    return t_near


class _EdgeFrames(NamedTuple):
    """Per polygon edge (M,): edge vector e, w = start - origin, and w x e."""

    edge_x: np.ndarray
    edge_y: np.ndarray
    w_x: np.ndarray
    w_y: np.ndarray
    w_cross_e: np.ndarray


def _edge_frames(origin: np.ndarray, segments: PackedSegments, index: np.ndarray | None = None) -> _EdgeFrames:
    """The frames of every edge of ``segments``, or of the edges ``index`` (M',) picks."""
    edge = segments.edge_m if index is None else segments.edge_m[index]  # (M, 2)
    w = (segments.start_m if index is None else segments.start_m[index]) - origin  # (M, 2)
    return _EdgeFrames(edge_x=edge[:, 0], edge_y=edge[:, 1], w_x=w[:, 0], w_y=w[:, 1],
                       w_cross_e=w[:, 0] * edge[:, 1] - w[:, 1] * edge[:, 0])


def _edge_crossing(frames: _EdgeFrames, dir_x: np.ndarray, dir_y: np.ndarray) -> np.ndarray:
    """(S, M) float64 parameter t at which each line ``o + t d`` crosses each edge, inf where none.

    o + t d = p + u e  ->  t = (w x e) / (d x e),  u = (w x d) / (d x e),  w = p - o; a crossing has
    t >= 0 and u in [0, 1]. Parallel lines (d x e = 0) never cross.
    """
    denom = np.multiply.outer(dir_x, frames.edge_y)  # (S, M), d x e
    scratch = np.multiply.outer(dir_y, frames.edge_x)
    denom -= scratch
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.divide(frames.w_cross_e, denom)  # (S, M)
        u = np.multiply.outer(dir_y, frames.w_x)  # (S, M), w x d
        np.multiply.outer(dir_x, frames.w_y, out=scratch)
        u -= scratch
        u /= denom
    crossed = t >= 0.0
    crossed &= u >= 0.0
    crossed &= u <= 1.0
    np.copyto(t, np.inf, where=~crossed)
    return t


def _first_edge_crossings(frames: _EdgeFrames, angles: np.ndarray, dir_x: np.ndarray,
                          dir_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First edge each ray of a full circle crosses: (R,) float64 t [m] (inf: none) and (R,) int64 edge (-1).

    The same numbers as ``_edge_crossing`` over all (ray, edge) pairs followed by an argmin over the
    edges (the first edge in order among equal t), computed only for the pairs that can cross:

    1. the arc an edge covers as seen from the origin (endpoint directions, width below pi), widened
       by one ray spacing on each side (rounding), or every ray for an edge passing close by;
    2. the rays in that arc (the R rays are equally spaced around the circle, ``angles`` increasing);
    3. ``_edge_crossing``'s arithmetic on those pairs; 4. per ray the smallest t, then the first edge.
    """
    r, m = dir_x.shape[0], frames.edge_x.shape[0]
    spacing = 2.0 * math.pi / r
    # 1. Arc [low, low + width] between the endpoint directions (w and w + e from the origin).
    start = np.arctan2(frames.w_y, frames.w_x)  # (M,)
    end = np.arctan2(frames.w_y + frames.edge_y, frames.w_x + frames.edge_x)
    sweep = np.mod(end - start + math.pi, 2.0 * math.pi) - math.pi  # (M,) in [-pi, pi)
    low, width = start + np.minimum(sweep, 0.0), np.abs(sweep)
    # 2. Ray index range (modulo R) from one spacing before the arc to one after it.
    position = np.mod(low - angles[0], 2.0 * math.pi) / spacing  # (M,) in ray spacings past ray 0
    first = np.floor(position).astype(np.int64) - 1
    count = np.ceil(position + width / spacing).astype(np.int64) + 1 - first + 1
    wide = width > math.pi - 0.05  # the origin lies close to the edge's line: every ray
    first[wide], count[wide] = 0, r
    count = np.minimum(count, r)
    edge = np.repeat(np.arange(m), count)  # (P,)
    within = np.arange(edge.shape[0]) - np.repeat(np.cumsum(count) - count, count)
    ray = np.mod(np.repeat(first, count) + within, r)  # (P,)
    # 3. As ``_edge_crossing``: t = (w x e) / (d x e), u = (w x d) / (d x e), t >= 0, u in [0, 1].
    d_x, d_y = dir_x[ray], dir_y[ray]
    denom = d_x * frames.edge_y[edge]
    denom -= d_y * frames.edge_x[edge]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.divide(frames.w_cross_e[edge], denom)
        u = d_y * frames.w_x[edge]
        u -= d_x * frames.w_y[edge]
        u /= denom
    crossed = (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
    # 4. Per ray: smallest t, ties to the first edge (two scatters of the crossing pairs, no sort of them all).
    ray, t, edge = ray[crossed], t[crossed], edge[crossed]
    distance = np.full(r, np.inf)
    np.minimum.at(distance, ray, t)
    first = t == distance[ray]  # (P',) the pairs that reach their ray's smallest t
    first_edge = np.full(r, m, np.int64)
    np.minimum.at(first_edge, ray[first], edge[first])
    first_edge[first_edge == m] = -1
    return distance, first_edge


def _boxes_within(origin: np.ndarray, boxes: np.ndarray, range_m: float) -> np.ndarray:
    """(N,) bool, boxes whose circumscribed circle reaches within ``range_m`` of the origin."""
    centre_dist = np.hypot(boxes[:, 0] - origin[0], boxes[:, 1] - origin[1])
    return centre_dist - 0.5 * np.hypot(boxes[:, 3], boxes[:, 4]) <= range_m


def _segments_within(origin: np.ndarray, segments: PackedSegments, range_m: float) -> np.ndarray:
    """(M,) bool, edges whose closest point lies within ``range_m`` of the origin."""
    edge, length2 = segments.edge_m, segments.length2_m2  # (M, 2), (M,)
    to_origin = origin - segments.start_m  # (M, 2)
    u = np.clip(np.einsum("md,md->m", to_origin, edge) / np.maximum(length2, 1e-300), 0.0, 1.0)
    closest = segments.start_m + u[:, None] * edge  # (M, 2)
    return np.hypot(closest[:, 0] - origin[0], closest[:, 1] - origin[1]) <= range_m


def _chunk_rows(num_blockers: int) -> int:
    return max(1, _CHUNK_ELEMENTS // max(num_blockers, 1))


def _subset(segments: PackedSegments, keep: np.ndarray) -> PackedSegments:
    return PackedSegments(segments.start_m[keep], segments.end_m[keep], segments.owner[keep],
                          segments.num_polygons)


def _near_segments(origin: np.ndarray, segments: PackedSegments, range_m: float) -> PackedSegments:
    """The edges of ``segments`` that reach within ``range_m`` of the origin."""
    if not segments.num_segments:
        return segments
    return _subset(segments, _segments_within(origin, segments, range_m))


def cast_rays(origin_xy_m: np.ndarray, heading_rad: float, boxes: np.ndarray,
              polygons: Sequence[np.ndarray] | PackedSegments | None = (),
              config: FovConfig | None = None, *, box_valid: np.ndarray | None = None) -> RayCast:
    """Cast the FOV rays against oriented boxes and polygons.

    Boxes are hit by a slab test in each box's frame, polygon edges by ray/segment intersection,
    both vectorised over (rays x blockers). Boxes containing the origin are ignored (module docstring).

    Args:
        origin_xy_m: (2,) float64 [m], sensor origin.
        heading_rad: [rad], sensor heading CCW from +x (centre of the FOV sector).
        boxes: (N, 5) float64 [cx_m, cy_m, yaw_rad, length_m, width_m].
        polygons: closed (P, 2) polygons, or ``pack_polygons`` output for repeated calls.
        config: sensor model; default ``FovConfig()``.
        box_valid: (N,) bool, boxes that may block (default all); the others are not checked.

    Returns:
        ``RayCast`` with R = ``config.num_rays`` rays.
    """
    config = FovConfig() if config is None else config
    origin, heading = _check_origin(origin_xy_m, heading_rad)
    valid = None if box_valid is None else np.asarray(box_valid, dtype=bool)
    boxes = _check_boxes(boxes, rows=valid)
    segments = _as_segments(polygons)
    return _cast_rays(origin, heading, boxes, segments, config, valid, _near_edges(origin, segments, config.range_m))


def _near_edges(origin: np.ndarray, segments: PackedSegments, range_m: float) -> np.ndarray:
    """(M',) int64 indices of the edges of ``segments`` that reach within ``range_m`` of the origin."""
    if not segments.num_segments:
        return np.zeros(0, np.int64)
    return np.flatnonzero(_segments_within(origin, segments, range_m))


def _cast_rays(origin: np.ndarray, heading: float, boxes: np.ndarray, segments: PackedSegments, config: FovConfig,
               valid: np.ndarray | None, near_edges: np.ndarray) -> RayCast:
    """``cast_rays`` on checked inputs, with the edges within range (``_near_edges``) given."""
    usable = _boxes_within(origin, boxes, config.range_m)
    if valid is not None:
        usable &= valid
    return _rays_and_sight(origin, heading, boxes, np.flatnonzero(usable), segments, near_edges, config)[0]


_NO_TARGETS = np.zeros((0, 2))


def _rays_and_sight(origin: np.ndarray, heading: float, boxes: np.ndarray, box_index: np.ndarray,
                    segments: PackedSegments, near_edges: np.ndarray, config: FovConfig,
                    targets: np.ndarray | None = None,
                    target_owner: np.ndarray | None = None) -> tuple[RayCast, np.ndarray]:
    """The rays of ``cast_rays`` against the boxes ``box_index`` (N',) and the edges ``near_edges`` (M',), and
    ``_line_of_sight_blocked`` of ``targets`` (S, 2) against the same blockers (a target's own box, by
    ``target_owner`` (S,), left out): (RayCast, (S,) bool blocked).

    One pass over the blockers for both: the box slab test runs on the ray directions and the sight lines
    together, each blocker's frame is built once. Every (line, blocker) number is the one the separate calls
    compute (the same elementwise arithmetic), so the answers are theirs.
    """
    num_boxes, r = boxes.shape[0], config.num_rays
    s = 0 if targets is None else targets.shape[0]
    angles = heading + _ray_offsets_rad(r, config.fov_rad)  # (R,)
    ray_cos, ray_sin = np.cos(angles), np.sin(angles)  # (R,)
    kernels = geometry.compiled_kernels()
    if kernels is not None:  # the same numbers from compiled loops (scenarios.kernels), the cosines numpy's
        picked = boxes[box_index]  # (N', 5)
        distance, hit, blocked = kernels.rays_and_sight(
            origin, ray_cos, ray_sin, picked, np.cos(picked[:, 2]), np.sin(picked[:, 2]), box_index,
            segments.start_m[near_edges], segments.edge_m[near_edges], num_boxes + segments.owner[near_edges],
            _NO_TARGETS if targets is None else np.ascontiguousarray(targets),
            np.full(s, NO_HIT, np.int64) if target_owner is None else target_owner.astype(np.int64, copy=False),
            num_boxes, float(config.range_m))
        return RayCast(origin_xy_m=origin, heading_rad=heading, angles_rad=angles, distance_m=distance,
                       hit=hit), blocked
    distance = np.full(r, np.inf)
    hit = np.full(r, NO_HIT, np.int64)
    blocked = np.zeros(s, bool)

    # Blockers within range only: boxes by a slab test in each box frame (unit ray directions, so t is
    # in metres; sight lines not normalised, t = 1 at the target), polygon edges by ray/segment
    # intersection; the nearer first hit wins per ray.
    if box_index.size:
        frames = _box_frames(origin, boxes[box_index])
        if s:
            dir_x = np.concatenate([ray_cos, targets[:, 0] - origin[0]])  # (R + S,)
            dir_y = np.concatenate([ray_sin, targets[:, 1] - origin[1]])
        else:
            dir_x, dir_y = ray_cos, ray_sin
        rows = _chunk_rows(box_index.size)
        for lo in range(0, r + s, rows):
            hi = min(lo + rows, r + s)
            t = _box_entry(frames, dir_x[lo:hi], dir_y[lo:hi])  # (L', N')
            if lo < r:  # rays lo .. min(hi, r)
                ray_t = t[:min(hi, r) - lo]
                first = np.argmin(ray_t, axis=1)  # (R',)
                distance[lo:lo + first.shape[0]] = ray_t[np.arange(first.shape[0]), first]
                hit[lo:lo + first.shape[0]] = np.where(np.isfinite(distance[lo:lo + first.shape[0]]),
                                                       box_index[first], NO_HIT)
            if hi > r:  # sight lines max(lo, r) - r .. hi - r
                own = max(lo, r)
                hits = t[own - lo:] < 1.0  # (S', N')
                if target_owner is not None:
                    hits &= target_owner[own - r:hi - r, None] != box_index[None, :]
                blocked[own - r:hi - r] |= hits.any(axis=1)
    if near_edges.size:
        edge_frames = _edge_frames(origin, segments, near_edges)
        if config.full_circle:
            edge_distance, first = _first_edge_crossings(edge_frames, angles, ray_cos, ray_sin)  # (R,) each
            closer = edge_distance < distance
            distance = np.where(closer, edge_distance, distance)
            hit = np.where(closer, num_boxes + segments.owner[near_edges[np.maximum(first, 0)]], hit)
        else:
            rows = _chunk_rows(near_edges.size)
            for lo in range(0, r, rows):
                part = slice(lo, lo + rows)
                t = _edge_crossing(edge_frames, ray_cos[part], ray_sin[part])  # (R', M')
                first = np.argmin(t, axis=1)  # (R',)
                edge_distance = t[np.arange(first.shape[0]), first]
                closer = edge_distance < distance[part]
                distance[part] = np.where(closer, edge_distance, distance[part])
                hit[part] = np.where(closer, num_boxes + segments.owner[near_edges[first]], hit[part])
        if s:
            rows = _chunk_rows(near_edges.size)
            for lo in range(0, s, rows):
                d = targets[lo:lo + rows] - origin  # (S', 2)
                blocked[lo:lo + rows] |= (_edge_crossing(edge_frames, d[:, 0], d[:, 1]) < 1.0).any(axis=1)

    beyond = distance > config.range_m
    distance[beyond] = config.range_m
    hit[beyond] = NO_HIT
    return RayCast(origin_xy_m=origin, heading_rad=heading, angles_rad=angles, distance_m=distance, hit=hit), blocked


def _in_view(origin: np.ndarray, heading: float, points: np.ndarray, config: FovConfig) -> np.ndarray:
    """(P,) bool, points within range and inside the FOV sector (bounds included)."""
    rel = points - origin  # (P, 2)
    in_range = np.hypot(rel[:, 0], rel[:, 1]) <= config.range_m
    if config.full_circle:
        return in_range
    offset = wrap_angle_rad(np.arctan2(rel[:, 1], rel[:, 0]) - heading)
    return in_range & (np.abs(offset) <= 0.5 * config.fov_rad + _ANGLE_TOL_RAD)


def _line_of_sight_blocked(origin: np.ndarray, targets: np.ndarray, boxes: np.ndarray,
                           segments: PackedSegments, target_owner: np.ndarray | None = None,
                           box_ids: np.ndarray | None = None) -> np.ndarray:
    """(S,) bool, whether the segment origin -> target meets a blocker before the target.

    A box blocks when the segment enters it at t in [0, 1); an edge blocks when crossed at t in [0, 1).
    Where ``target_owner`` (S,) and ``box_ids`` (N,) are given, a target's own box does not block it.
    """
    num_targets = targets.shape[0]
    blocked = np.zeros(num_targets, bool)
    if num_targets == 0 or (boxes.shape[0] == 0 and segments.num_segments == 0):
        return blocked
    box_frames = _box_frames(origin, boxes) if boxes.shape[0] else None
    edge_frames = _edge_frames(origin, segments) if segments.num_segments else None
    rows = _chunk_rows(max(boxes.shape[0], segments.num_segments))
    for lo in range(0, num_targets, rows):
        part = slice(lo, lo + rows)
        d = targets[part] - origin  # (S', 2), not normalised: t = 1 at the target
        if box_frames is not None:
            hits = _box_entry(box_frames, d[:, 0], d[:, 1]) < 1.0  # (S', N)
            if target_owner is not None and box_ids is not None:
                hits &= target_owner[part, None] != box_ids[None, :]
            blocked[part] |= hits.any(axis=1)
        if edge_frames is not None:
            blocked[part] |= (_edge_crossing(edge_frames, d[:, 0], d[:, 1]) < 1.0).any(axis=1)
    return blocked


# --------------------------------------------------------------------------------------------
# Visibility of agents and points
# --------------------------------------------------------------------------------------------


def _ray_bins(points_xy_m: np.ndarray, origin_xy_m: np.ndarray, heading_rad: float, num_rays: int,
              fov_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P,) distance [m], angle into the sector [rad] and the index of the ray whose angular bin holds each
    point (``cast_rays`` casts R rays at bin centres over the sector)."""
    rel = np.asarray(points_xy_m, np.float64).reshape(-1, 2) - np.asarray(origin_xy_m, np.float64)  # (P, 2)
    dist = np.hypot(rel[:, 0], rel[:, 1])  # (P,)
    phi = np.mod(np.arctan2(rel[:, 1], rel[:, 0]) - heading_rad + 0.5 * fov_rad, 2.0 * math.pi)  # (P,)
    index = np.clip(np.floor(phi / fov_rad * num_rays).astype(np.int64), 0, num_rays - 1)  # (P,) ray bin
    return dist, phi, index


def rays_see(points_xy_m: np.ndarray, origin_xy_m: np.ndarray, heading_rad: float, angles_rad: np.ndarray,
             distance_m: np.ndarray, range_m: float, fov_rad: float) -> np.ndarray:
    """(P,) bool: which points the field-of-view rays reach (the rest is unseen, beyond range included).

    A point is seen when it lies within range and the sector, and no nearer than the first hit of the
    ray whose angular bin holds it: the ray fan's answer, which a planner can read from its FOV alone
    (``point_visibility`` is the exact line of sight).

    Args:
        points_xy_m: (P, 2) float64 [m].
        origin_xy_m: (2,) float64 [m] sensor origin; ``heading_rad`` its heading [rad].
        angles_rad: (R,) float64 [rad] absolute ray angles (bin centres, increasing).
        distance_m: (R,) float64 [m] first-hit distance per ray.
        range_m: [m] sensor range; ``fov_rad`` [rad] sector width.
    """
    dist, phi, index = _ray_bins(points_xy_m, origin_xy_m, heading_rad, angles_rad.shape[0], fov_rad)
    return (phi < fov_rad) & (dist < range_m) & (dist <= distance_m[index])


def in_shadow(points_xy_m: np.ndarray, origin_xy_m: np.ndarray, heading_rad: float, angles_rad: np.ndarray,
              distance_m: np.ndarray, fov: FovConfig, margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(P,) bool in a shadow (more than ``margin_m`` behind the first hit of its ray, within range and the
    sector) and (P,) float64 [m] its depth behind that hit (0 outside a shadow); the ray fan's test, as
    ``rays_see``."""
    dist, phi, index = _ray_bins(points_xy_m, origin_xy_m, heading_rad, angles_rad.shape[0], fov.fov_rad)
    depth = dist - distance_m[index]  # (P,)
    shadow = (phi < fov.fov_rad) & (dist < fov.range_m) & (depth > margin_m)
    return shadow, np.where(shadow, depth, 0.0)


def point_visibility(origin_xy_m: np.ndarray, heading_rad: float, points_xy_m: np.ndarray,
                     blockers: np.ndarray, occluders: Sequence[Occluder] = (),
                     config: FovConfig | None = None) -> np.ndarray:
    """Classify points as visible, occluded or out of view by exact line of sight.

    Args:
        origin_xy_m: (2,) float64 [m], sensor origin.
        heading_rad: [rad], sensor heading.
        points_xy_m: (P, 2) float64 [m].
        blockers: (N, 5) float64 boxes [cx_m, cy_m, yaw_rad, length_m, width_m] that block (the ego's
            own box may be included: it contains the origin and so never blocks).
        occluders: map occluders; those below ``config.min_occluder_height_m`` do not block.
        config: sensor model; default ``FovConfig()``.

    Returns:
        (P,) int8: ``POINT_VISIBLE``, ``POINT_OCCLUDED`` or ``POINT_OUT_OF_VIEW``.
    """
    config = FovConfig() if config is None else config
    origin, heading = _check_origin(origin_xy_m, heading_rad)
    points = np.asarray(points_xy_m, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or not np.all(np.isfinite(points)):
        raise ValueError(f"points_xy_m: expected finite (P, 2) values, got shape {points.shape}")
    blockers = _check_boxes(blockers, "blockers")
    segments, _ = _blocking_occluders(occluders, config)
    return _classify_points(origin, heading, points, blockers, segments, config)


def _classify_points(origin: np.ndarray, heading: float, points: np.ndarray, blockers: np.ndarray,
                     segments: PackedSegments, config: FovConfig) -> np.ndarray:
    codes = np.full(points.shape[0], POINT_OUT_OF_VIEW, np.int8)
    candidates = np.flatnonzero(_in_view(origin, heading, points, config))
    near_boxes = blockers[_boxes_within(origin, blockers, config.range_m)]
    blocked = _line_of_sight_blocked(origin, points[candidates], near_boxes,
                                     _near_segments(origin, segments, config.range_m))
    codes[candidates] = np.where(blocked, POINT_OCCLUDED, POINT_VISIBLE)
    return codes


def visibility_from_pose(origin_xy_m: np.ndarray, heading_rad: float, agent_boxes: np.ndarray,
                         agent_valid: np.ndarray, occluders: Sequence[Occluder] = (),
                         config: FovConfig | None = None, *, ego_index: int | None = None) -> Visibility:
    """Rays and agent visibility from an explicit sensor pose (e.g. the ego's replanned one).

    Args:
        origin_xy_m: (2,) float64 [m], sensor origin.
        heading_rad: [rad], sensor heading.
        agent_boxes: (A, 5) float64 [cx_m, cy_m, yaw_rad, length_m, width_m].
        agent_valid: (A,) bool; invalid agents neither block nor are visible.
        occluders: map occluders; those below ``config.min_occluder_height_m`` do not block.
        config: sensor model; default ``FovConfig()``.
        ego_index: the agent that carries the sensor (left out entirely: its logged box may be
            elsewhere than the pose given), or None.

    Returns:
        ``Visibility``; ``ray_hit`` codes occluders by their index in ``occluders`` plus A.
    """
    config = FovConfig() if config is None else config
    origin, heading = _check_origin(origin_xy_m, heading_rad)
    valid = np.array(agent_valid, dtype=bool)
    boxes = _check_boxes(agent_boxes, "agent_boxes", rows=valid)  # invalid rows are not checked
    num_agents = boxes.shape[0]
    if ego_index is not None:
        if not 0 <= ego_index < num_agents:
            raise ValueError(f"ego_index {ego_index} outside the {num_agents} agents")
        valid[ego_index] = False
    segments, occluder_index = _blocking_occluders(occluders, config)
    kernels = geometry.compiled_kernels()
    if kernels is not None and config.full_circle:  # the same numbers from compiled loops (scenarios.kernels)
        angles = heading + _ray_offsets_rad(config.num_rays, config.fov_rad)  # (R,)
        distance, ray_hit, in_view, visible = kernels.visibility_full_circle(
            origin, np.cos(angles), np.sin(angles), boxes, np.cos(boxes[:, 2]), np.sin(boxes[:, 2]), valid,
            segments.start_m, segments.edge_m, segments.length2_m2, num_agents + occluder_index[segments.owner],
            float(config.range_m))
        return Visibility(origin_xy_m=origin, heading_rad=heading, angles_rad=angles, ray_distance_m=distance,
                          ray_hit=ray_hit, in_view=in_view, visible=visible)

    near_edges = _near_edges(origin, segments, config.range_m)  # (M',) edges within range
    blocker_ids = np.flatnonzero(valid & _boxes_within(origin, boxes, config.range_m))  # (N,) boxes within range

    # Sample points of the valid agents in view; the rays and one exact line-of-sight test for all of them,
    # against the same blockers (those within range).
    points = _box_points(boxes, _SAMPLE_LOCAL).reshape(-1, 2)  # (A * 9, 2), box_sample_points of the checked boxes
    point_in_view = _in_view(origin, heading, points, config) & np.repeat(valid, SAMPLE_POINTS_PER_BOX)
    candidates = np.flatnonzero(point_in_view)  # (S,)
    rays, blocked = _rays_and_sight(origin, heading, boxes, blocker_ids, segments, near_edges, config,
                                    points[candidates], candidates // SAMPLE_POINTS_PER_BOX)
    ray_hit = rays.hit.copy()
    on_occluder = ray_hit >= num_agents
    ray_hit[on_occluder] = num_agents + occluder_index[ray_hit[on_occluder] - num_agents]
    point_visible = np.zeros(points.shape[0], bool)
    point_visible[candidates] = ~blocked
    return Visibility(
        origin_xy_m=origin, heading_rad=heading, angles_rad=rays.angles_rad,
        ray_distance_m=rays.distance_m, ray_hit=ray_hit,
        in_view=point_in_view.reshape(num_agents, SAMPLE_POINTS_PER_BOX).any(axis=1),
        visible=point_visible.reshape(num_agents, SAMPLE_POINTS_PER_BOX).any(axis=1),
    )


def _check_ego(scenario: Scenario, ego_index: int, step: int) -> None:
    tracks = scenario.tracks
    if not 0 <= ego_index < tracks.num_agents:
        raise ValueError(f"scenario {scenario.scenario_id!r}: ego_index {ego_index} outside the "
                         f"{tracks.num_agents} tracks")
    if not tracks.valid[ego_index, step]:
        raise ValueError(f"scenario {scenario.scenario_id!r}: ego track {int(tracks.ids[ego_index])} "
                         f"is invalid at step {step}")


def visibility_at_step(scenario: Scenario, ego_index: int, step: int,
                       config: FovConfig | None = None) -> Visibility:
    """What agent ``ego_index`` perceives at ``step`` of the log, from its logged box centre and yaw."""
    boxes = agent_boxes(scenario, step)
    _check_ego(scenario, ego_index, step)
    return visibility_from_pose(boxes[ego_index, :2], float(boxes[ego_index, 2]), boxes,
                                scenario.tracks.valid[:, step], scenario.road_map.occluders, config,
                                ego_index=ego_index)


def visibility_over_steps(scenario: Scenario, ego_index: int, steps: Sequence[int],
                          config: FovConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ray distances and agent visibility of the logged ego over ``steps``.

    Returns:
        ``(ray_distance_m, visible)``: (T, R) float64 [m] and (T, A) bool, one row per step given.
    """
    config = FovConfig() if config is None else config
    per_step = [visibility_at_step(scenario, ego_index, step, config) for step in steps]
    if not per_step:
        return np.zeros((0, config.num_rays)), np.zeros((0, scenario.tracks.num_agents), bool)
    return (np.stack([v.ray_distance_m for v in per_step]),  # (T, R)
            np.stack([v.visible for v in per_step]))  # (T, A)


# --------------------------------------------------------------------------------------------
# Lane points and occluded lane segments
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _PackedLanes:
    """Every lane point of a map: ``xy_m`` (P, 2), ``s_m`` (P,) arc length, ``offsets`` (L + 1,)."""

    lane_ids: np.ndarray
    xy_m: np.ndarray
    s_m: np.ndarray
    offsets: np.ndarray


_PACKED_LANES: weakref.WeakKeyDictionary[RoadMap, _PackedLanes] = weakref.WeakKeyDictionary()


def _packed_lanes(road_map: RoadMap) -> _PackedLanes:
    packed = _PACKED_LANES.get(road_map)
    if packed is None:
        xys = [lane.xy_m for lane in road_map.lanes]
        arcs = [arc_length_m(xy) for xy in xys]
        counts = [xy.shape[0] for xy in xys]
        packed = _PackedLanes(
            lane_ids=np.array([lane.id for lane in road_map.lanes], np.int64),
            xy_m=np.concatenate(xys) if xys else np.zeros((0, 2)),
            s_m=np.concatenate(arcs) if arcs else np.zeros(0),
            offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        )
        _PACKED_LANES[road_map] = packed
    return packed


def lane_point_visibility(road_map: RoadMap, origin_xy_m: np.ndarray, heading_rad: float,
                          blockers: np.ndarray, config: FovConfig | None = None) -> dict[int, np.ndarray]:
    """Classify every lane point of the map at once (``point_visibility`` over all lanes).

    Args:
        road_map: lanes to classify; its occluders (tall enough) block.
        origin_xy_m: (2,) float64 [m], sensor origin.
        heading_rad: [rad], sensor heading.
        blockers: (N, 5) float64 agent boxes that block (usually the valid agents but the ego).
        config: sensor model; default ``FovConfig()``.

    Returns:
        lane id -> (P,) int8 per polyline point: ``POINT_VISIBLE`` (0), ``POINT_OCCLUDED`` (1) or
        ``POINT_OUT_OF_VIEW`` (2).
    """
    config = FovConfig() if config is None else config
    origin, heading = _check_origin(origin_xy_m, heading_rad)
    blockers = _check_boxes(blockers, "blockers")
    lanes = _packed_lanes(road_map)
    segments, _ = _blocking_occluders(road_map.occluders, config)
    codes = _classify_points(origin, heading, lanes.xy_m, blockers, segments, config)  # (P_total,)
    return {int(lane_id): codes[lanes.offsets[i]:lanes.offsets[i + 1]]
            for i, lane_id in enumerate(lanes.lane_ids)}


def occluded_lane_segments(road_map: RoadMap, origin_xy_m: np.ndarray, heading_rad: float,
                           blockers: np.ndarray, config: FovConfig | None = None) -> list[OccludedSegment]:
    """Maximal runs of occluded lane points, where a hidden vehicle could be.

    The paper samples hidden agents "within occluded lane segments" (Initial State Generation).

    Arguments as ``lane_point_visibility``. Runs never span two lanes; a run may be one point long.

    Returns:
        ``OccludedSegment`` per run, in map lane order then along each lane.
    """
    config = FovConfig() if config is None else config
    origin, heading = _check_origin(origin_xy_m, heading_rad)
    blockers = _check_boxes(blockers, "blockers")
    lanes = _packed_lanes(road_map)
    segments, _ = _blocking_occluders(road_map.occluders, config)
    occluded = _classify_points(origin, heading, lanes.xy_m, blockers, segments, config) == POINT_OCCLUDED
    num_points = occluded.shape[0]
    lane_start = np.zeros(num_points, bool)  # every lane has >= 1 point, so offsets increase strictly
    lane_start[lanes.offsets[:-1]] = True
    lane_end = np.zeros(num_points, bool)
    lane_end[lanes.offsets[1:] - 1] = True
    previous = np.concatenate([[False], occluded[:-1]]) & ~lane_start  # (P_total,)
    following = np.concatenate([occluded[1:], [False]]) & ~lane_end
    run_starts = np.flatnonzero(occluded & ~previous)
    run_ends = np.flatnonzero(occluded & ~following)
    lane_of_run = np.searchsorted(lanes.offsets, run_starts, side="right") - 1
    return [
        OccludedSegment(lane_id=int(lanes.lane_ids[lane]), start_index=int(start - lanes.offsets[lane]),
                        end_index=int(end - lanes.offsets[lane]), start_s_m=float(lanes.s_m[start]),
                        end_s_m=float(lanes.s_m[end]))
        for start, end, lane in zip(run_starts, run_ends, lane_of_run, strict=True)
    ]
