"""Plane geometry shared by every package: arc length, angles, oriented boxes, polygons, segments, turns.

One implementation of each, so that a threshold or a convention (counter-clockwise radians from +x,
box centre + heading + length + width) means the same thing everywhere. Pure numpy; shapes use the
dimension letters of DESIGN.md (P polyline points, N points, B boxes).
"""

from __future__ import annotations

import math

import numpy as np

STRAIGHT_LIMIT_RAD = math.radians(40.0)  # [rad] |heading change| below this is a straight movement
TURN_STRAIGHT, TURN_LEFT, TURN_RIGHT, TURN_UTURN = "straight", "left", "right", "uturn"
UTURN_LIMIT_RAD = math.radians(150.0)  # [rad] |heading change| above this is a U-turn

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
