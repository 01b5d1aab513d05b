"""Polyline geometry for the converter (pure numpy): lengths, projection, distances, crossings."""

from __future__ import annotations

import numpy as np

from scenarios import geometry as shared_geometry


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


def arc_length(xy_m: np.ndarray) -> np.ndarray:
    """(P, 2) -> (P,) [m] cumulative arc length, starting at 0."""
    steps = np.linalg.norm(np.diff(xy_m[:, :2], axis=0), axis=1)  # (P-1,)
    return np.concatenate([[0.0], np.cumsum(steps)])


def polyline_length(xy_m: np.ndarray) -> float:
    return float(arc_length(xy_m)[-1]) if len(xy_m) > 1 else 0.0


def point_at(xy_m: np.ndarray, s_m: float) -> np.ndarray:
    """(2,) the point at arc length ``s_m`` (clamped to the polyline)."""
    s = arc_length(xy_m)
    return np.array([np.interp(s_m, s, xy_m[:, 0]), np.interp(s_m, s, xy_m[:, 1])])


def resample(xy_m: np.ndarray, step_m: float) -> np.ndarray:
    """(P, 2) -> (Q, 2) points at most ``step_m`` apart along the polyline, ends kept."""
    s = arc_length(xy_m)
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
    s = arc_length(xy_m)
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


def convex_hull(points_m: np.ndarray) -> np.ndarray:
    """(N, 2) -> (H, 2) counter-clockwise hull of the points rounded to 1 mm; may have < 3 points."""
    return shared_geometry.convex_hull(np.round(np.asarray(points_m, dtype=np.float64)[:, :2], 3))


def heading_change_rad(xy_m: np.ndarray) -> float:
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
    s = arc_length(line)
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
    s = arc_length(line)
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
