"""Plane geometry shared by every package, the one polyline and box kernel: arc length, angles, oriented
boxes and their overlap, polygons, segments, turns, and the converter's polylines (resampling,
projection, distances, crossings).

One implementation of each, so that a threshold or a convention (counter-clockwise radians from +x,
box centre + heading + length + width) means the same thing everywhere. Pure numpy; shapes use the
dimension letters of DESIGN.md (P polyline points, N points, B boxes).
"""

from __future__ import annotations

import math
import os
from types import ModuleType
from typing import Any

import numpy as np

STRAIGHT_LIMIT_RAD = math.radians(40.0)  # [rad] |heading change| below this is a straight movement
TURN_STRAIGHT, TURN_LEFT, TURN_RIGHT, TURN_UTURN = "straight", "left", "right", "uturn"
UTURN_LIMIT_RAD = math.radians(150.0)  # [rad] |heading change| above this is a U-turn

KERNELS_ENV = "RISKMAP_KERNELS"  # "numpy": the reference code only, never the compiled kernels
_KERNELS: dict[str, Any] = {}  # "module": scenarios.kernels, or None where numba is missing or not wanted


def compiled_kernels() -> ModuleType | None:
    """``scenarios.kernels`` (numba loops bitwise equal to the numpy code here and in ``scenarios.visibility``),
    imported on first use; None where numba is missing or ``RISKMAP_KERNELS=numpy`` (read once per process)."""
    try:
        return _KERNELS["module"]
    except KeyError:
        wanted = os.environ.get(KERNELS_ENV, "").strip().lower() != "numpy"
        _KERNELS["module"] = _import_kernels() if wanted else None
        return _KERNELS["module"]


def _import_kernels() -> ModuleType | None:
    try:
        from scenarios import kernels
    except ImportError:  # numba is optional (the sim extra): the numpy code is the reference
        return None
    kernels.warm_up()  # every kernel compiled or loaded from numba's cache now, not at some step's first call
    return kernels


def use_kernels(enabled: bool) -> ModuleType | None:
    """Switch the compiled kernels on (where numba imports) or off in this process, whatever ``RISKMAP_KERNELS``
    says (tests compare the two paths); returns the kernels module now in use, or None."""
    _KERNELS["module"] = _import_kernels() if enabled else None
    return _KERNELS["module"]


_BOX_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2) CCW from front-left


def arc_length_m(xy_m: np.ndarray) -> np.ndarray:
    """(P,) float64 [m]: cumulative distance along a (P, 2) polyline, starting at 0."""
    xy = np.asarray(xy_m, np.float64)
    if xy.shape[0] == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy[:, :2], axis=0), axis=1))])


def polyline_length_m(xy_m: np.ndarray) -> float:
    """[m] total length of a (P, 2) polyline (0 for fewer than two points)."""
    xy = np.asarray(xy_m, np.float64)
    return float(np.linalg.norm(np.diff(xy[:, :2], axis=0), axis=1).sum()) if xy.shape[0] > 1 else 0.0


def thin_polyline(points_xy_m: np.ndarray, min_spacing_m: float, extend_m: float = 0.0) -> np.ndarray:
    """(M, 2) float64 [m]: the points at least ``min_spacing_m`` from the last kept one, ending exactly on
    the last point, then extended ``extend_m`` straight on; fewer than 2 points if they span too little
    (the caller says what that means)."""
    points = np.asarray(points_xy_m, np.float64)
    if points.shape[0] == 0:
        return points.reshape(0, 2)
    kept = [points[0]]
    for p in points[1:]:
        if np.hypot(*(p - kept[-1])) >= min_spacing_m:
            kept.append(p)
    if len(kept) >= 2 and not np.array_equal(kept[-1], points[-1]):
        kept[-1] = points[-1]  # end exactly where the points end
    xy = np.array(kept)
    if len(kept) >= 2 and extend_m > 0:
        direction = xy[-1] - xy[-2]
        xy = np.vstack([xy, xy[-1] + direction / np.linalg.norm(direction) * extend_m])
    return xy


def wrap_angle_rad(angle_rad: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped to [-pi, pi) [rad]; a float stays a float."""
    wrapped = np.mod(np.asarray(angle_rad, np.float64) + math.pi, 2.0 * math.pi) - math.pi
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def box_corners(center_xy_m: np.ndarray, yaw_rad: np.ndarray, length_m: np.ndarray,
                width_m: np.ndarray) -> np.ndarray:
    """(..., 4, 2) float64 [m]: corners of oriented boxes, counter-clockwise from the front-left.

    Args:
        center_xy_m: (..., 2) box centres.
        yaw_rad: (...) headings.
        length_m, width_m: (...) extents along and across the heading.
    """
    center = np.asarray(center_xy_m, np.float64)
    yaw = np.asarray(yaw_rad, np.float64)
    half = np.stack(np.broadcast_arrays(np.asarray(length_m, np.float64) / 2,
                                        np.asarray(width_m, np.float64) / 2), axis=-1)  # (..., 2)
    local = _BOX_SIGNS * half[..., None, :]  # (..., 4, 2)
    cos, sin = np.cos(yaw)[..., None], np.sin(yaw)[..., None]  # (..., 1)
    return np.stack([center[..., None, 0] + cos * local[..., 0] - sin * local[..., 1],
                     center[..., None, 1] + sin * local[..., 0] + cos * local[..., 1]], axis=-1)


def box_axes(yaw_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heading and left-normal unit vectors, each (..., 2), of boxes with heading ``yaw_rad`` (...)."""
    cos, sin = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.stack([cos, sin], axis=-1), np.stack([-sin, cos], axis=-1)


def box_pair_axes(yaw_a_rad: np.ndarray, yaw_b_rad: np.ndarray, size_a_m: np.ndarray,
                  size_b_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The separating-axis test's 4 candidate axes of two oriented boxes, and both boxes' half extents on each.

    Two boxes overlap iff on every axis k (each box's heading and normal) |k . d| <= h_k, with d the
    centre of b minus the centre of a (separating axis theorem). Inputs broadcast.

    Returns:
        axes: (..., 4, 2) unit axes (a's heading, a's normal, b's heading, b's normal).
        half: (..., 4) [m] h_k, the sum of both boxes' half extents projected on each axis.
    """
    heading_a, normal_a = box_axes(np.asarray(yaw_a_rad, dtype=np.float64))
    heading_b, normal_b = box_axes(np.asarray(yaw_b_rad, dtype=np.float64))
    axes = np.stack(np.broadcast_arrays(heading_a, normal_a, heading_b, normal_b), axis=-2)  # (..., 4, 2)

    def projected_half_extent(heading: np.ndarray, normal: np.ndarray, size: np.ndarray) -> np.ndarray:
        along = np.abs(np.einsum("...kj,...j->...k", axes, heading))  # (..., 4)
        across = np.abs(np.einsum("...kj,...j->...k", axes, normal))  # (..., 4)
        return 0.5 * size[..., 0, None] * along + 0.5 * size[..., 1, None] * across

    size_a = np.asarray(size_a_m, dtype=np.float64)
    size_b = np.asarray(size_b_m, dtype=np.float64)
    return axes, projected_half_extent(heading_a, normal_a, size_a) + projected_half_extent(heading_b, normal_b, size_b)


def boxes_overlap(d0_m: np.ndarray, yaw_a_rad: np.ndarray, yaw_b_rad: np.ndarray, size_a_m: np.ndarray,
                  size_b_m: np.ndarray) -> np.ndarray:
    """(...) bool: oriented boxes a and b overlap or touch (``box_pair_axes``); ``d0_m`` (..., 2) [m] is b's
    centre minus a's, sizes (..., 2) [m] are (length, width)."""
    axes, half = box_pair_axes(yaw_a_rad, yaw_b_rad, size_a_m, size_b_m)
    p = np.einsum("...kj,...j->...k", axes, np.asarray(d0_m, dtype=np.float64))
    return (np.abs(p) <= half).all(axis=-1)


def to_frame(points_xy_m: np.ndarray, origin_xy_m: np.ndarray, heading_rad: float) -> np.ndarray:
    """(..., 2) points in the frame at ``origin_xy_m`` whose +x axis points along ``heading_rad``."""
    rel = np.asarray(points_xy_m, np.float64) - np.asarray(origin_xy_m, np.float64)
    cos, sin = math.cos(heading_rad), math.sin(heading_rad)
    return np.stack([cos * rel[..., 0] + sin * rel[..., 1], -sin * rel[..., 0] + cos * rel[..., 1]], axis=-1)


def points_in_polygon(points_xy_m: np.ndarray, polygon_m: np.ndarray) -> np.ndarray:
    """(N,) bool: whether each point lies inside a simple (P, 2) polygon (even-odd rule; edges count in)."""
    points = np.asarray(points_xy_m, np.float64).reshape(-1, 2)
    poly = np.asarray(polygon_m, np.float64)[:, :2]
    if poly.shape[0] < 3 or points.shape[0] == 0:
        return np.zeros(points.shape[0], bool)
    a, b = poly, np.roll(poly, -1, axis=0)  # (P, 2) edges a -> b
    px, py = points[:, None, 0], points[:, None, 1]  # (N, 1)
    crosses = (a[None, :, 1] > py) != (b[None, :, 1] > py)  # (N, P)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (b[None, :, 1] - a[None, :, 1])
    inside = (np.count_nonzero(crosses & (px < x_at), axis=1) % 2) == 1
    return inside | (point_segment_distance_m(points, a, b).min(axis=1) <= 1e-9)


def point_segment_distance_m(points_xy_m: np.ndarray, start_m: np.ndarray, end_m: np.ndarray) -> np.ndarray:
    """(N, M) float64 [m]: distance from each of N points to each of M segments ``start -> end``."""
    points = np.asarray(points_xy_m, np.float64).reshape(-1, 2)
    start, end = np.asarray(start_m, np.float64).reshape(-1, 2), np.asarray(end_m, np.float64).reshape(-1, 2)
    delta = end - start  # (M, 2)
    length2 = np.einsum("md,md->m", delta, delta)  # (M,)
    rel = points[:, None, :] - start[None, :, :]  # (N, M, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(length2 > 0, np.einsum("nmd,md->nm", rel, delta) / length2, 0.0)  # (N, M)
    t = np.clip(t, 0.0, 1.0)
    foot = rel - t[..., None] * delta  # (N, M, 2)
    return np.hypot(foot[..., 0], foot[..., 1])


def segment_distance_m(a0_m: np.ndarray, a1_m: np.ndarray, b0_m: np.ndarray, b1_m: np.ndarray) -> np.ndarray:
    """(...,) float64 [m]: distance between segments ``a0 -> a1`` and ``b0 -> b1`` (0 where they cross)."""
    a0, a1, b0, b1 = (np.asarray(v, np.float64) for v in (a0_m, a1_m, b0_m, b1_m))

    def cross(o: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        return (p[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - (p[..., 1] - o[..., 1]) * (q[..., 0] - o[..., 0])

    d1, d2, d3, d4 = cross(b0, b1, a0), cross(b0, b1, a1), cross(a0, a1, b0), cross(a0, a1, b1)
    proper = (d1 * d2 < 0) & (d3 * d4 < 0)

    def to_segment(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
        delta = s1 - s0
        length2 = np.sum(delta * delta, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(length2 > 0, np.sum((p - s0) * delta, axis=-1) / length2, 0.0)
        foot = s0 + np.clip(t, 0.0, 1.0)[..., None] * delta
        return np.linalg.norm(p - foot, axis=-1)

    ends = np.minimum(np.minimum(to_segment(a0, b0, b1), to_segment(a1, b0, b1)),
                      np.minimum(to_segment(b0, a0, a1), to_segment(b1, a0, a1)))
    return np.where(proper, 0.0, ends)


def convex_hull(points_m: np.ndarray) -> np.ndarray:
    """(H, 2) counter-clockwise convex hull of (N, 2) points (scipy's Qhull), starting at the
    lexicographically smallest vertex; fewer than 3 points if degenerate. Collinear points are left out."""
    from scipy.spatial import ConvexHull, QhullError

    points = np.unique(np.asarray(points_m, np.float64)[:, :2], axis=0)
    if points.shape[0] < 3:
        return points
    try:
        hull = ConvexHull(points)
    except QhullError:  # all points on a line
        order = np.lexsort((points[:, 1], points[:, 0]))
        return points[order[[0, -1]]]
    vertices = points[hull.vertices]  # counter-clockwise for 2-D input
    first = int(np.lexsort((vertices[:, 1], vertices[:, 0]))[0])
    return np.roll(vertices, -first, axis=0)


def heading_change_rad(start_heading_rad: float, end_heading_rad: float) -> float:
    """[rad] signed heading change from start to end, in [-pi, pi); positive is a left turn."""
    return float(wrap_angle_rad(end_heading_rad - start_heading_rad))


def classify_turn(heading_change: float) -> str:
    """One of ``straight``, ``left``, ``right``, ``uturn`` for a signed heading change [rad]."""
    change = abs(heading_change)
    if change < STRAIGHT_LIMIT_RAD:
        return TURN_STRAIGHT
    if change > UTURN_LIMIT_RAD:
        return TURN_UTURN
    return TURN_LEFT if heading_change > 0 else TURN_RIGHT


# --------------------------------------------------------------------------------------------
# Polylines: resampling, projection, distances, crossings (the converter's kernel, networks/)
# --------------------------------------------------------------------------------------------


def dedupe_points(xy_m: np.ndarray, min_step_m: float = 0.01) -> np.ndarray:
    """(P, D) -> (P', D) without consecutive points closer than ``min_step_m`` (last point kept)."""
    return xy_m[dedupe_indices(xy_m, min_step_m)]


def dedupe_indices(xy_m: np.ndarray, min_step_m: float = 0.01) -> np.ndarray:
    """(P', ) int64 indices of the points ``dedupe_points`` keeps, increasing.

    A point is kept when it lies at least ``min_step_m`` from the last kept point; the last point
    is always kept (in place of the last kept one when that lies too close).
    """
    if len(xy_m) < 2:
        return np.arange(len(xy_m))
    xy = np.asarray(xy_m, dtype=np.float64)[:, :2]
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)  # (P-1,)
    if steps.min() >= min_step_m:
        return np.arange(len(xy), dtype=np.int64)
    keep = [0]
    for i in range(1, len(xy)):
        if np.hypot(*(xy[i] - xy[keep[-1]])) >= min_step_m:
            keep.append(i)
    if keep[-1] != len(xy) - 1:
        keep[-1] = len(xy) - 1
    return np.asarray(keep, np.int64)






def point_at(xy_m: np.ndarray, s_m: float) -> np.ndarray:
    """(2,) the point at arc length ``s_m`` (clamped to the polyline)."""
    s = arc_length_m(xy_m)
    return np.array([np.interp(s_m, s, xy_m[:, 0]), np.interp(s_m, s, xy_m[:, 1])])


def resample(xy_m: np.ndarray, step_m: float) -> np.ndarray:
    """(P, 2) -> (Q, 2) points at most ``step_m`` apart along the polyline, ends kept."""
    s = arc_length_m(xy_m)
    if s[-1] <= 0:
        return xy_m[:1, :2].copy()
    num = max(2, int(np.ceil(s[-1] / step_m)) + 1)
    t = np.linspace(0.0, s[-1], num)
    return np.column_stack([np.interp(t, s, xy_m[:, 0]), np.interp(t, s, xy_m[:, 1])])


def project(points_m: np.ndarray, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest points of a polyline.

    Args:
        points_m: (N, 2) query points.
        xy_m: (P, 2) polyline, P >= 1.

    Returns:
        distance (N,) [m], arc length of the foot point (N,) [m], signed lateral offset (N,) [m]
        (positive left of the polyline direction).
    """
    pts = np.asarray(points_m, dtype=np.float64)[:, :2]
    line = np.asarray(xy_m, dtype=np.float64)[:, :2]
    if len(line) == 1:
        d = np.linalg.norm(pts - line[0], axis=1)
        return d, np.zeros(len(pts)), np.zeros(len(pts))
    a, b = line[:-1], line[1:]  # (S, 2)
    ab = b - a
    len2 = np.maximum((ab**2).sum(axis=1), 1e-12)  # (S,)
    ap = pts[:, None, :] - a[None, :, :]  # (N, S, 2)
    t = np.clip((ap * ab[None]).sum(axis=2) / len2[None], 0.0, 1.0)  # (N, S)
    foot = a[None] + t[..., None] * ab[None]  # (N, S, 2)
    dist = np.linalg.norm(pts[:, None, :] - foot, axis=2)  # (N, S)
    best = dist.argmin(axis=1)  # (N,)
    rows = np.arange(len(pts))
    seg_len = np.sqrt(len2)
    s0 = np.concatenate([[0.0], np.cumsum(seg_len)])[:-1]
    s_foot = s0[best] + t[rows, best] * seg_len[best]
    cross = ab[best, 0] * ap[rows, best, 1] - ab[best, 1] * ap[rows, best, 0]
    lateral = np.sign(cross) * dist[rows, best]
    return dist[rows, best], s_foot, lateral


def project_near_s(xy_m: np.ndarray, s_m: np.ndarray, point_m: np.ndarray, s_hint_m: float,
                   window_m: float = 20.0) -> float:
    """Arc length [m] of the polyline point nearest ``point_m`` (2,) among the vertices within ``window_m`` of
    ``s_hint_m`` (all of them when fewer than two are): follows a point moving along a path that loops back.

    Args:
        xy_m: (P, 2) polyline; s_m: (P,) its arc length (``arc_length_m``).
    """
    near = np.flatnonzero(np.abs(s_m - s_hint_m) <= window_m)
    if near.size < 2:
        near = np.arange(len(s_m))
    a = xy_m[near[:-1]]
    b = xy_m[near[1:]]
    delta = b - a  # (Q, 2)
    length2 = np.maximum((delta ** 2).sum(axis=1), 1e-12)
    u = np.clip(((point_m - a) * delta).sum(axis=1) / length2, 0.0, 1.0)
    gap = np.linalg.norm(a + u[:, None] * delta - point_m, axis=1)
    j = int(np.argmin(gap))
    return float(s_m[near[j]] + u[j] * (s_m[near[j] + 1] - s_m[near[j]]))


def polyline_segments(xy_m: np.ndarray) -> tuple[np.ndarray, ...]:
    """(P - 1,) float64 each: segment start x, y [m], its delta x, y [m] and squared length [m^2] of a (P, 2)
    polyline (what ``project_on_vertex_segments`` reads; cache it per polyline)."""
    start = xy_m[:-1]
    delta = xy_m[1:] - start
    return (np.ascontiguousarray(start[:, 0]), np.ascontiguousarray(start[:, 1]),
            np.ascontiguousarray(delta[:, 0]), np.ascontiguousarray(delta[:, 1]),
            delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1])


def project_on_vertex_segments(points_xy_m: np.ndarray, s_m: np.ndarray, segments: tuple[np.ndarray, ...],
                               vertex: np.ndarray, s_window_m: tuple[float, float] | None = None
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Arc length (N,) [m] and signed lateral offset (N,) [m, left positive] of each point, projected onto the
    segments that start or end at its candidate vertices and keeping the closest foot.

    Args:
        points_xy_m: (N, 2) points.
        s_m: (P,) the polyline's arc length; ``segments`` its ``polyline_segments``.
        vertex: (N, k) int candidate vertex indices per point (its nearest ones, say from a KD-tree).
        s_window_m: keep only candidate vertices in this arc-length window (a polyline that loops back is
            not matched on its far part); a point with no candidate in it gets s NaN, lateral inf.
    """
    points = points_xy_m
    kernels = compiled_kernels()
    if kernels is not None:
        window = (0.0, 0.0) if s_window_m is None else s_window_m
        return kernels.project_on_vertex_segments(
            np.ascontiguousarray(points, np.float64), s_m, *segments, np.ascontiguousarray(vertex, np.int64),
            float(window[0]), float(window[1]), s_window_m is not None)
    fallback = None
    if s_window_m is not None:
        s_vertex = s_m[vertex]
        inside = (s_vertex >= s_window_m[0]) & (s_vertex <= s_window_m[1])  # (N, k)
        fallback = ~inside.any(axis=1)
        vertex = np.where(inside, vertex, -1)
    # Candidate segments: the one starting and the one ending at each vertex (a vertex out of the
    # window is -1: neither of its segments is usable).
    seg = np.concatenate([vertex, vertex - 1], axis=1)  # (N, 2k)
    usable = (seg >= 0) & (seg <= len(s_m) - 2)
    seg = np.where(usable, seg, 0)
    # Foot of each point on each candidate segment, x and y apart (gathers from (P - 1,) arrays).
    start_x, start_y, delta_x, delta_y, length2_all = segments
    delta_x, delta_y, length2 = delta_x[seg], delta_y[seg], length2_all[seg]  # (N, 2k)
    rel_x, rel_y = points[:, :1] - start_x[seg], points[:, 1:] - start_y[seg]  # (N, 2k) start -> point
    t = np.minimum(np.maximum((rel_x * delta_x + rel_y * delta_y) / length2, 0.0), 1.0)  # (N, 2k) clipped
    offset_x, offset_y = rel_x - t * delta_x, rel_y - t * delta_y  # (N, 2k) foot -> point
    distance2 = np.where(usable, offset_x * offset_x + offset_y * offset_y, np.inf)  # (N, 2k)
    best = np.argmin(distance2, axis=1) + np.arange(0, distance2.size, distance2.shape[1])  # (N,) flat
    t, delta_x, delta_y, rel_x, rel_y = (a.ravel()[best] for a in (t, delta_x, delta_y, rel_x, rel_y))
    s = s_m[seg.ravel()[best]] + t * np.sqrt(length2.ravel()[best])
    cross = delta_x * rel_y - delta_y * rel_x
    with np.errstate(invalid="ignore"):  # rows with no vertex in the window are set below
        lateral = np.sign(cross) * np.sqrt(distance2.ravel()[best])
    if fallback is not None:
        s[fallback], lateral[fallback] = np.nan, np.inf
    return s, lateral


def distance_to_polylines(points_m: np.ndarray, polylines: list[np.ndarray]) -> np.ndarray:
    """(N,) [m] distance of each point to the nearest of several polylines (inf when none)."""
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    starts, ends = [], []
    for line in polylines:
        line = np.asarray(line, dtype=np.float64)
        if len(line) == 1:
            starts.append(line[:, :2])
            ends.append(line[:, :2])
        elif len(line):
            starts.append(line[:-1, :2])
            ends.append(line[1:, :2])
    if not starts:
        return np.full(len(pts), np.inf)
    if len(pts) * sum(len(x) for x in starts) > 40_000:
        return near_distance_to_polylines(pts, polylines)
    a = np.concatenate(starts)  # (S, 2)
    ab = np.concatenate(ends) - a  # (S, 2)
    len2 = np.maximum((ab**2).sum(axis=1), 1e-12)  # (S,)
    best = np.empty(len(pts))
    chunk = max(1, 2_000_000 // len(a))
    for lo in range(0, len(pts), chunk):
        ap = pts[lo:lo + chunk, None, :] - a[None]  # (n, S, 2)
        t = np.clip((ap * ab[None]).sum(axis=2) / len2[None], 0.0, 1.0)  # (n, S)
        gap = ap - t[..., None] * ab[None]  # (n, S, 2)
        best[lo:lo + chunk] = np.sqrt((gap**2).sum(axis=2).min(axis=1))
    return best


def densified(xy_m: np.ndarray, max_step_m: float) -> np.ndarray:
    """(P, 2) -> (Q, 2) the same curve with points inserted so that no segment exceeds ``max_step_m``."""
    line = np.asarray(xy_m, dtype=np.float64)[:, :2]
    if len(line) < 2:
        return line.copy()
    steps = np.linalg.norm(np.diff(line, axis=0), axis=1)  # (P-1,)
    pieces = np.maximum(1, np.ceil(steps / max_step_m).astype(np.int64))  # (P-1,)
    if pieces.max() == 1:
        return line.copy()
    t = np.concatenate([np.arange(n) / n for n in pieces])  # (Q-1,)
    seg = np.repeat(np.arange(len(steps)), pieces)  # (Q-1,)
    inner = line[seg] + t[:, None] * (line[seg + 1] - line[seg])
    return np.vstack([inner, line[-1:]])


def near_distance_to_polylines(points_m: np.ndarray, polylines: list[np.ndarray], k: int = 8) -> np.ndarray:
    """(N,) [m] like ``distance_to_polylines``, checking only the segments at the ``k`` vertices nearest
    to each point (after densifying to 1 m segments): exact wherever the nearest point of the
    polylines lies within reach of those vertices, which holds for the lane-sized curves here, and
    much faster than the all-pairs distances for long polylines."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    lines = [densified(line, 1.0) for line in polylines if len(line)]
    if not lines:
        return np.full(len(pts), np.inf)
    vertices = np.concatenate(lines)  # (V, 2)
    first = np.concatenate([[0], np.cumsum([len(line) for line in lines])[:-1]])  # (Lines,)
    owner_first = np.repeat(first, [len(line) for line in lines])  # (V,) first vertex of the owner
    owner_last = owner_first + np.repeat([len(line) - 1 for line in lines], [len(line) for line in lines])
    k = min(k, len(vertices))
    _, near = cKDTree(vertices).query(pts, k=k)  # (N, k)
    near = near.reshape(len(pts), k)
    a = np.concatenate([np.maximum(near - 1, owner_first[near]), near], axis=1)  # (N, 2k) segment starts
    b = np.concatenate([near, np.minimum(near + 1, owner_last[near])], axis=1)  # (N, 2k) segment ends
    pa, pb = vertices[a], vertices[b]  # (N, 2k, 2)
    ab = pb - pa
    len2 = np.maximum((ab**2).sum(axis=2), 1e-12)  # (N, 2k)
    ap = pts[:, None, :] - pa
    t = np.clip((ap * ab).sum(axis=2) / len2, 0.0, 1.0)  # (N, 2k)
    gap = ap - t[..., None] * ab
    return np.sqrt((gap**2).sum(axis=2).min(axis=1))


def decimate(xy_m: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep points about ``step_m`` apart (ends kept). Returns the points and their indices."""
    s = arc_length_m(xy_m)
    keep = [0]
    for i in range(1, len(xy_m) - 1):
        if s[i] - s[keep[-1]] >= step_m:
            keep.append(i)
    if len(xy_m) > 1:
        keep.append(len(xy_m) - 1)
    index = np.asarray(keep)
    return xy_m[index], index


def crossings(a_m: np.ndarray, b_m: np.ndarray) -> list[tuple[np.ndarray, float, float]]:
    """Proper crossings of two polylines.

    Args:
        a_m: (P, 2) polyline.
        b_m: (Q, 2) polyline.

    Returns:
        (point (2,), fractional segment index along a, fractional segment index along b) per crossing.
    """
    if len(a_m) < 2 or len(b_m) < 2:
        return []
    p, r = a_m[:-1, None, :2], (a_m[1:] - a_m[:-1])[:, None, :2]  # (Sa, 1, 2)
    q, s = b_m[None, :-1, :2], (b_m[1:] - b_m[:-1])[None, :, :2]  # (1, Sb, 2)
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]  # (Sa, Sb)
    qp = q - p  # (Sa, Sb, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / denom
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / denom
    hit = (np.abs(denom) > 1e-12) & (t >= 0) & (t < 1) & (u >= 0) & (u < 1)
    out = []
    for i, j in np.argwhere(hit):
        point = a_m[i, :2] + t[i, j] * (a_m[i + 1, :2] - a_m[i, :2])
        out.append((point, float(i + t[i, j]), float(j + u[i, j])))
    return out


def convex_hull_mm(points_m: np.ndarray) -> np.ndarray:
    """(N, 2) -> (H, 2) counter-clockwise hull of the points rounded to 1 mm; may have < 3 points."""
    return convex_hull(np.round(np.asarray(points_m, dtype=np.float64)[:, :2], 3))


def polyline_turn_rad(xy_m: np.ndarray) -> float:
    """Signed change of direction from the first to the last segment, in (-pi, pi] (left positive)."""
    if len(xy_m) < 3:
        return 0.0
    d0 = xy_m[1, :2] - xy_m[0, :2]
    d1 = xy_m[-1, :2] - xy_m[-2, :2]
    return float(np.arctan2(d0[0] * d1[1] - d0[1] * d1[0], d0 @ d1))


def extended(xy_m: np.ndarray, extension_m: float) -> np.ndarray:
    """(P, 2) -> (P + 2, 2): the polyline with its first and last segments prolonged by ``extension_m``."""
    line = np.asarray(xy_m, dtype=np.float64)[:, :2]
    if len(line) < 2:
        return line.copy()
    head = line[0] - line[1]
    tail = line[-1] - line[-2]
    head = head / max(float(np.linalg.norm(head)), 1e-9)
    tail = tail / max(float(np.linalg.norm(tail)), 1e-9)
    return np.vstack([line[0] + extension_m * head, line, line[-1] + extension_m * tail])



def clear_point(preferred_m: np.ndarray, polylines: list[np.ndarray], clearance_m: float,
                search_radius_m: float = 12.0) -> np.ndarray | None:
    """(2,) ``preferred_m`` if it lies ``clearance_m`` from every polyline, else the nearest such point
    on rings of candidates around it; None when the search finds none."""
    base = np.asarray(preferred_m, dtype=np.float64)[:2]
    lines = [line for line in polylines if len(line)]
    if not lines or distance_to_polylines(base[None], lines)[0] >= clearance_m:
        return base.copy()
    radii = np.arange(0.5, search_radius_m + 1e-9, 0.5)  # [m]
    angles = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    ring = np.column_stack([np.cos(angles), np.sin(angles)])  # (16, 2)
    points = (base[None, None, :] + radii[:, None, None] * ring[None]).reshape(-1, 2)  # (R * 16, 2)
    ok = distance_to_polylines(points, lines) >= clearance_m  # (R * 16,)
    return points[int(np.argmax(ok))].copy() if ok.any() else None


def trimmed(xy_m: np.ndarray, start_m: float, stop_m: float) -> np.ndarray:
    """(Q, 2) the part of a polyline between arc lengths ``start_m`` and ``stop_m`` ((0, 2) if empty)."""
    line = np.asarray(xy_m, dtype=np.float64)[:, :2]
    s = arc_length_m(line)
    start, stop = max(start_m, 0.0), min(stop_m, float(s[-1]))
    if stop <= start:
        return np.zeros((0, 2))
    inner = line[(s > start) & (s < stop)]
    return np.vstack([point_at(line, start), inner, point_at(line, stop)])


def turns_back_across_an_end(xy_m: np.ndarray, reach_m: float, margin_m: float = 0.5,
                             skip_m: float = 2.0) -> bool:
    """Whether a polyline comes back to the cross-section line at its start or at its end.

    The cross-section at the start is the line through the first point, normal to the first
    segment; the polyline comes back to it when a point more than ``skip_m`` along the polyline
    lies less than ``margin_m`` ahead of that line (or behind it), within ``reach_m`` of the first
    point sideways. The same, mirrored, at the end. U-turns and loops do this; a junction border
    drawn along that line would cut them.
    """
    line = np.asarray(xy_m, dtype=np.float64)[:, :2]
    if len(line) < 3:
        return False
    s = arc_length_m(line)
    ends = ((line[0], line[1] - line[0], s > skip_m), (line[-1], line[-2] - line[-1], s < s[-1] - skip_m))
    for origin, ahead, far in ends:
        norm = float(np.linalg.norm(ahead))
        if norm < 1e-9 or not far.any():
            continue
        tangent = ahead / norm  # into the polyline, at either end
        rel = line[far] - origin  # (Q, 2)
        along = rel @ tangent  # (Q,) [m] how far inside the polyline's side of the cross-section
        side = np.abs(rel[:, 0] * tangent[1] - rel[:, 1] * tangent[0])  # (Q,) [m]
        if np.any((along < margin_m) & (side <= reach_m)):
            return True
    return False


def resample_every(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """(Q, 2) points every ``spacing_m`` along a polyline from its start, its end added (``resample`` spreads
    them evenly instead)."""
    arc = arc_length_m(xy)
    if arc[-1] <= 0:
        return xy[:1].copy()
    s = np.append(np.arange(0.0, arc[-1], spacing_m), arc[-1])
    return np.column_stack([np.interp(s, arc, xy[:, 0]), np.interp(s, arc, xy[:, 1])])


def gradient_headings_rad(xy: np.ndarray) -> np.ndarray:
    """(Q,) float64 [rad] direction of travel at each point of a polyline (central differences;
    ``forward_headings_rad``: forward ones)."""
    if xy.shape[0] < 2:
        return np.zeros(xy.shape[0])
    d = np.gradient(xy, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def forward_headings_rad(xy: np.ndarray) -> np.ndarray:
    """(P,) [rad] direction of a (P, 2) polyline at each point (forward differences, the last
    repeated; ``gradient_headings_rad``: central ones)."""
    if xy.shape[0] < 2:
        return np.zeros(xy.shape[0])
    delta = np.diff(xy, axis=0)  # (P-1, 2)
    heading = np.arctan2(delta[:, 1], delta[:, 0])
    return np.concatenate([heading, heading[-1:]])
