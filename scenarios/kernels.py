"""Compiled (numba) kernels for the per-step geometry: the rays and sight lines of ``scenarios.visibility``, the
polyline projection of ``scenarios.geometry``, the learned risk model's inputs and decoding (``risk.features``: map
chunks and anchors in the ego frame; ``risk.learned``: interpolation weights and the Gaussian filters), and the speed
QP's reading of a time-indexed risk (``sim.planning.optimizer.SpeedProblem.risk_at``).

The numpy code in those modules is the reference: these loops do its arithmetic, operation for operation in
the same order, without fastmath (no reassociation, no fused multiply-adds), so their outputs are bitwise
equal to it (tests/scenarios/test_kernels.py, tests/risk/test_kernels.py). What they save is numpy's per-call
overhead (a step makes hundreds of small array calls) and its (lines x blockers) buffers, not flops.
Transcendental functions (cos, sin, arctan2, hypot) stay in numpy, in the callers: numba's libm calls could
round differently (sqrt is correctly rounded everywhere).

numpy semantics kept on purpose:

* ``np.minimum``/``np.maximum`` propagate NaN and return the second operand on ties (``_min``, ``_max``);
* ``np.argmin`` returns the first minimum, and the first NaN if there is one;
* ``np.sign(-0.0)`` is +0.0; a float division by zero gives inf or NaN (``error_model="numpy"``);
* ``np.interp``, ``np.searchsorted`` and ``np.clip`` as numpy's C loops do them (its search from the previous
  index, NaN last in the sort order, the bound on a tie), scipy.ndimage's ``correlate1d`` loop for symmetric
  weights (the widest pair of taps first).

This module imports numba; ``scenarios.geometry.compiled_kernels`` imports it lazily (or not at all under
``RISKMAP_KERNELS=numpy``, or where numba is missing). ``cache=True`` keeps the machine code under
``__pycache__``: the first process compiles (a few seconds), later ones load it; ``warm_up`` compiles or loads
every kernel once (a forkserver that runs it hands its workers the loaded code).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = {"cache": True, "error_model": "numpy", "nogil": True}


@numba.njit(inline="always")
def _min(a: float, b: float) -> float:
    """``np.minimum``: NaN if either is NaN, else the smaller, the second on a tie."""
    return a if (a < b or a != a) else b


@numba.njit(inline="always")
def _max(a: float, b: float) -> float:
    """``np.maximum``: NaN if either is NaN, else the larger, the second on a tie."""
    return a if (a > b or a != a) else b


@numba.njit(inline="always")
def _box_entry(dir_x: float, dir_y: float, cos: float, sin: float, origin_x: float, origin_y: float,
               half_length: float, half_width: float) -> float:
    """``visibility._box_entry`` of one (line, box) pair: the t at which ``o + t d`` enters the box, inf if none."""
    # 1. d' = R(yaw)^T d.
    local_x = dir_x * cos + dir_y * sin
    local_y = dir_y * cos - dir_x * sin
    # 2. Slab bounds along x, 3. along y, then the intersection of the two intervals.
    inv_x = 1.0 / local_x
    inv_y = 1.0 / local_y
    low = (-half_length - origin_x) * inv_x
    high = (half_length - origin_x) * inv_x
    t_near = _min(low, high)
    t_far = _max(low, high)
    low = (-half_width - origin_y) * inv_y
    high = (half_width - origin_y) * inv_y
    t_near = _max(t_near, _min(low, high))
    t_far = _min(t_far, _max(low, high))
    # 4. A hit enters at t >= 0 and leaves after entering.
    if t_near >= 0.0 and t_near <= t_far:
        return t_near
    return math.inf


@numba.njit(inline="always")
def _edge_crossing(dir_x: float, dir_y: float, edge_x: float, edge_y: float, w_x: float, w_y: float,
                   w_cross_e: float) -> float:
    """``visibility._edge_crossing`` of one (line, edge) pair: t = (w x e) / (d x e) where u in [0, 1], else inf."""
    denom = dir_x * edge_y - dir_y * edge_x
    t = w_cross_e / denom
    u = (dir_y * w_x - dir_x * w_y) / denom
    if t >= 0.0 and u >= 0.0 and u <= 1.0:
        return t
    return math.inf


# Relative slack of the pre-tests: 1e-9 of the numbers' magnitudes, millions of times the rounding of the exact
# tests (~1e-16 relative), so a pair the pre-test skips is one the exact test would find no hit in.
_SLACK = 1e-9


@numba.njit(inline="always")
def _box_out_of_reach(dir_x: float, dir_y: float, centre_x: float, centre_y: float, reach: float) -> bool:
    """The line ``o + t d`` (t >= 0) passes farther than ``reach`` (>= the box's half diagonal, with slack) from
    the centre: it cannot enter the box. |d x c| > reach |d|_1, or c behind the origin by more than that."""
    norm = abs(dir_x) + abs(dir_y)
    return (abs(dir_x * centre_y - dir_y * centre_x) > reach * norm
            or dir_x * centre_x + dir_y * centre_y < -reach * norm)


@numba.njit(inline="always")
def _edge_on_one_side(dir_x: float, dir_y: float, w_x: float, w_y: float, end_x: float, end_y: float,
                      scale: float) -> bool:
    """Both ends of the edge (w and w + e from the origin) lie clearly on one side of the line along d: u is
    outside [0, 1] by far more than rounding (u = a / (a - b) for a = d x w, b = d x (w + e))."""
    a = dir_x * w_y - dir_y * w_x
    b = dir_x * end_y - dir_y * end_x
    margin = scale * (abs(dir_x) + abs(dir_y))
    return (a > margin and b > margin) or (a < -margin and b < -margin)


@numba.njit(**_JIT)
def rays_and_sight(origin: np.ndarray, ray_cos: np.ndarray, ray_sin: np.ndarray, boxes: np.ndarray,
                   box_cos: np.ndarray, box_sin: np.ndarray, box_index: np.ndarray, edge_start: np.ndarray,
                   edge: np.ndarray, edge_code: np.ndarray, targets: np.ndarray, target_owner: np.ndarray,
                   num_boxes: int, range_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``visibility._rays_and_sight``'s numbers: (R,) first-hit distance [m] and hit code per ray, (S,) blocked.

    Args:
        origin: (2,) sensor origin [m]; ``ray_cos``, ``ray_sin`` (R,) unit ray directions.
        boxes: (N', 5) the blocker boxes (already picked by ``box_index`` (N',), their agent indices),
            ``box_cos``, ``box_sin`` (N',) their yaw's cosine and sine (numpy's).
        edge_start, edge: (M', 2) the blocking edges' start points and vectors [m]; ``edge_code`` (M',) the hit
            code of each (``num_boxes`` + its polygon).
        targets: (S, 2) sight-line targets [m]; ``target_owner`` (S,) the box each belongs to (not a blocker of it).
        range_m: [m] distances beyond it become ``range_m``, with no hit.
    """
    r, n, m, s = ray_cos.shape[0], boxes.shape[0], edge.shape[0], targets.shape[0]
    ox, oy = origin[0], origin[1]
    # Box frames: R(yaw)^T (origin - centre), half extents (as visibility._box_frames); and for the cheap
    # pre-test below, the centre from the origin and a radius holding the box.
    frame_x = np.empty(n)
    frame_y = np.empty(n)
    half_length = np.empty(n)
    half_width = np.empty(n)
    centre_x = np.empty(n)
    centre_y = np.empty(n)
    reach = np.empty(n)
    for j in range(n):
        rel_x, rel_y = ox - boxes[j, 0], oy - boxes[j, 1]
        frame_x[j] = rel_x * box_cos[j] + rel_y * box_sin[j]
        frame_y[j] = -rel_x * box_sin[j] + rel_y * box_cos[j]
        half_length[j] = 0.5 * boxes[j, 3]
        half_width[j] = 0.5 * boxes[j, 4]
        centre_x[j], centre_y[j] = -rel_x, -rel_y
        reach[j] = (half_length[j] + half_width[j]) * (1.0 + _SLACK) + _SLACK * (abs(rel_x) + abs(rel_y))
    # Edge frames: w = start - origin and w x e (as visibility._edge_frames); the end from the origin.
    w_x = np.empty(m)
    w_y = np.empty(m)
    w_cross_e = np.empty(m)
    end_x = np.empty(m)
    end_y = np.empty(m)
    scale = np.empty(m)
    for j in range(m):
        w_x[j], w_y[j] = edge_start[j, 0] - ox, edge_start[j, 1] - oy
        w_cross_e[j] = w_x[j] * edge[j, 1] - w_y[j] * edge[j, 0]
        end_x[j], end_y[j] = w_x[j] + edge[j, 0], w_y[j] + edge[j, 1]
        scale[j] = _SLACK * (abs(w_x[j]) + abs(w_y[j]) + abs(end_x[j]) + abs(end_y[j]))
    distance = np.full(r, math.inf)
    hit = np.full(r, -1, np.int64)
    # 1. Rays: the first box entered (first in order on a tie), then a nearer edge crossing replaces it.
    for i in range(r):
        dx, dy = ray_cos[i], ray_sin[i]
        if n:
            best, first = math.inf, 0
            for j in range(n):
                if _box_out_of_reach(dx, dy, centre_x[j], centre_y[j], reach[j]):
                    continue
                t = _box_entry(dx, dy, box_cos[j], box_sin[j], frame_x[j], frame_y[j], half_length[j],
                               half_width[j])
                if t < best:
                    best, first = t, j
            distance[i] = best
            if math.isfinite(best):
                hit[i] = box_index[first]
        if m:
            best, first = math.inf, 0
            for j in range(m):
                if _edge_on_one_side(dx, dy, w_x[j], w_y[j], end_x[j], end_y[j], scale[j]):
                    continue
                t = _edge_crossing(dx, dy, edge[j, 0], edge[j, 1], w_x[j], w_y[j], w_cross_e[j])
                if t < best:
                    best, first = t, j
            if best < distance[i]:
                distance[i] = best
                hit[i] = edge_code[first]
        if distance[i] > range_m:
            distance[i] = range_m
            hit[i] = -1
    # 2. Sight lines (not normalised: t = 1 at the target): blocked by a box (not its own) or an edge before it.
    blocked = np.zeros(s, np.bool_)
    for i in range(s):
        dx, dy = targets[i, 0] - ox, targets[i, 1] - oy
        for j in range(n):
            if target_owner[i] != box_index[j] and not _box_out_of_reach(
                    dx, dy, centre_x[j], centre_y[j], reach[j]) and _box_entry(
                    dx, dy, box_cos[j], box_sin[j], frame_x[j], frame_y[j], half_length[j], half_width[j]) < 1.0:
                blocked[i] = True
                break
        if blocked[i]:
            continue
        for j in range(m):
            if not _edge_on_one_side(dx, dy, w_x[j], w_y[j], end_x[j], end_y[j], scale[j]) and _edge_crossing(
                    dx, dy, edge[j, 0], edge[j, 1], w_x[j], w_y[j], w_cross_e[j]) < 1.0:
                blocked[i] = True
                break
    return distance, hit, blocked


_SAMPLE_LOCAL = np.array([[0.0, 0.0], [0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5],
                          [0.5, 0.0], [0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]])  # visibility._SAMPLE_LOCAL


@numba.njit(**_JIT)
def visibility_full_circle(origin: np.ndarray, ray_cos: np.ndarray, ray_sin: np.ndarray, boxes: np.ndarray,
                           box_cos: np.ndarray, box_sin: np.ndarray, valid: np.ndarray, edge_start: np.ndarray,
                           edge: np.ndarray, length2: np.ndarray, edge_code: np.ndarray, range_m: float
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``visibility.visibility_from_pose``'s numbers for a full-circle sensor, from the checked inputs.

    Args:
        origin: (2,) sensor origin [m]; ``ray_cos``, ``ray_sin`` (R,) unit ray directions.
        boxes: (A, 5) agent boxes (invalid rows zeroed), ``box_cos``, ``box_sin`` (A,) their yaw's cosine and
            sine (numpy's); ``valid`` (A,) the agents that block and may be seen (the ego left out).
        edge_start, edge: (M, 2) every blocking occluder edge's start and vector [m], ``length2`` (M,) its
            squared length, ``edge_code`` (M,) its ray-hit code (A + the occluder's index).
        range_m: [m] sensor range.

    Returns:
        (R,) ray distance [m], (R,) ray hit code, (A,) in view, (A,) visible.
    """
    ox, oy = origin[0], origin[1]
    a = boxes.shape[0]
    # 1. Edges within range (visibility._segments_within), in order.
    near = np.empty(edge.shape[0], np.int64)
    m = 0
    for j in range(edge.shape[0]):
        to_x, to_y = ox - edge_start[j, 0], oy - edge_start[j, 1]
        u = (to_x * edge[j, 0] + to_y * edge[j, 1]) / _max(length2[j], 1e-300)
        u = _min(_max(u, 0.0), 1.0)
        closest_x, closest_y = edge_start[j, 0] + u * edge[j, 0], edge_start[j, 1] + u * edge[j, 1]
        if math.hypot(closest_x - ox, closest_y - oy) <= range_m:
            near[m] = j
            m += 1
    near = near[:m]
    # 2. Blockers: valid boxes whose circumscribed circle reaches within range (visibility._boxes_within).
    blocker = np.empty(a, np.int64)
    n = 0
    for j in range(a):
        if valid[j] and (math.hypot(boxes[j, 0] - ox, boxes[j, 1] - oy)
                         - 0.5 * math.hypot(boxes[j, 3], boxes[j, 4]) <= range_m):
            blocker[n] = j
            n += 1
    blocker = blocker[:n]
    # 3. Sample points of the valid agents (visibility._box_points) within range: the sight-line targets.
    targets = np.empty((a * 9, 2))
    owner = np.empty(a * 9, np.int64)
    s = 0
    in_view = np.zeros(a, np.bool_)
    for j in range(a):
        if not valid[j]:
            continue
        for q in range(9):
            along, across = _SAMPLE_LOCAL[q, 0] * boxes[j, 3], _SAMPLE_LOCAL[q, 1] * boxes[j, 4]
            x = boxes[j, 0] + along * box_cos[j] - across * box_sin[j]
            y = boxes[j, 1] + along * box_sin[j] + across * box_cos[j]
            if math.hypot(x - ox, y - oy) <= range_m:
                targets[s, 0], targets[s, 1], owner[s] = x, y, j
                s += 1
                in_view[j] = True
    # 4. The rays and sight lines against those blockers.
    distance, hit, blocked = rays_and_sight(
        origin, ray_cos, ray_sin, boxes[blocker], box_cos[blocker], box_sin[blocker], blocker, edge_start[near],
        edge[near], edge_code[near], targets[:s], owner[:s], a, range_m)
    visible = np.zeros(a, np.bool_)
    for i in range(s):
        if not blocked[i]:
            visible[owner[i]] = True
    return distance, hit, in_view, visible


@numba.njit(**_JIT)
def project_on_vertex_segments(points: np.ndarray, s_m: np.ndarray, start_x: np.ndarray, start_y: np.ndarray,
                               delta_x: np.ndarray, delta_y: np.ndarray, length2: np.ndarray, vertex: np.ndarray,
                               window_low: float, window_high: float, windowed: bool
                               ) -> tuple[np.ndarray, np.ndarray]:
    """``geometry.project_on_vertex_segments``'s numbers: (N,) arc length and signed lateral offset [m].

    Candidates per point, in the reference's order: the segment starting at each vertex of ``vertex`` (N, k),
    then the one ending there; a vertex outside ``[window_low, window_high]`` (when ``windowed``) gives none.
    """
    n, k = vertex.shape
    last_segment = s_m.shape[0] - 2
    s_out = np.empty(n)
    lateral_out = np.empty(n)
    for i in range(n):
        px, py = points[i, 0], points[i, 1]
        fallback = windowed
        best_d2, best_seg, best_t = math.inf, -1, 0.0
        best_dx = best_dy = best_rx = best_ry = best_l2 = 0.0
        found_nan = False
        for c in range(2 * k):
            v = vertex[i, c % k]
            if windowed and not (s_m[v] >= window_low and s_m[v] <= window_high):
                v = -1
            elif windowed:
                fallback = False
            seg = v if c < k else v - 1
            usable = seg >= 0 and seg <= last_segment
            if not usable:
                seg = 0
            dx, dy, l2 = delta_x[seg], delta_y[seg], length2[seg]
            rx, ry = px - start_x[seg], py - start_y[seg]
            t = _min(_max((rx * dx + ry * dy) / l2, 0.0), 1.0)
            off_x, off_y = rx - t * dx, ry - t * dy
            d2 = off_x * off_x + off_y * off_y if usable else math.inf
            # np.argmin: the first minimum, or the first NaN.
            if not found_nan and (c == 0 or d2 < best_d2 or d2 != d2):
                best_d2, best_seg, best_t = d2, seg, t
                best_dx, best_dy, best_rx, best_ry, best_l2 = dx, dy, rx, ry, l2
                found_nan = d2 != d2
        if fallback:
            s_out[i], lateral_out[i] = math.nan, math.inf
            continue
        s_out[i] = s_m[best_seg] + best_t * math.sqrt(best_l2)
        cross = best_dx * best_ry - best_dy * best_rx
        sign = 1.0 if cross > 0.0 else (-1.0 if cross < 0.0 else (0.0 if cross == 0.0 else cross))
        lateral_out[i] = sign * math.sqrt(best_d2)
    return s_out, lateral_out


@numba.njit(**_JIT)
def nearest_vertices(points: np.ndarray, vertices: np.ndarray, order: np.ndarray, k: int
                     ) -> tuple[np.ndarray, bool]:
    """The ``k`` vertices (V, 2) nearest to each of ``points`` (N, 2), nearest first: (N, k) int64, and whether
    every answer is unique.

    ``order`` (V,) sorts the vertices by their first coordinate (an x sweep): from a point's place in it the
    search walks outwards and stops on each side at the first vertex whose x gap alone exceeds the (k + 1)-th
    distance so far, so it reads the vertices near the point, not all. Squared distances as scipy's cKDTree
    computes them: where no two of a point's k + 1 nearest vertices are at exactly the same distance, its exact
    query gives these same indices in this same order; where two are (a tie, whose order the tree's traversal
    decides), the caller asks the tree instead.
    """
    n, v = points.shape[0], vertices.shape[0]
    keep = min(k + 1, v)  # one more than asked: a tie at the k-th place changes the set
    out = np.empty((n, k), np.int64)
    best_d = np.empty(keep)
    best_i = np.empty(keep, np.int64)
    for i in range(n):
        px, py = points[i, 0], points[i, 1]
        # First vertex (in x order) at or right of the point.
        lo, hi = 0, v
        while lo < hi:
            mid = (lo + hi) // 2
            if vertices[order[mid], 0] < px:
                lo = mid + 1
            else:
                hi = mid
        left, right = lo - 1, lo
        filled = 0
        while left >= 0 or right < v:
            # The side whose next vertex is nearer in x.
            gap_left = px - vertices[order[left], 0] if left >= 0 else math.inf
            gap_right = vertices[order[right], 0] - px if right < v else math.inf
            if gap_left <= gap_right:
                j, gap = order[left], gap_left
                left -= 1
            else:
                j, gap = order[right], gap_right
                right += 1
            if filled == keep and gap * gap > best_d[keep - 1]:
                break  # every vertex left on either side is farther in x alone: not among the k + 1 nearest
            dx, dy = px - vertices[j, 0], py - vertices[j, 1]
            d = dx * dx + dy * dy
            if filled == keep and not d <= best_d[keep - 1]:
                continue
            # Insert after every entry <= d. The sorted values are the k + 1 smallest distances whichever of two
            # equal ones is kept, so the check below sees every tie that matters.
            slot = filled if filled < keep else keep - 1
            while slot > 0 and best_d[slot - 1] > d:
                best_d[slot], best_i[slot] = best_d[slot - 1], best_i[slot - 1]
                slot -= 1
            best_d[slot], best_i[slot] = d, j
            if filled < keep:
                filled += 1
        for q in range(keep - 1):
            if best_d[q] == best_d[q + 1]:
                return out, False
        for q in range(k):
            out[i, q] = best_i[q]
    return out, True


_CORNER_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # geometry._BOX_SIGNS


@numba.njit(**_JIT)
def occupancy_candidates(xy: np.ndarray, yaw: np.ndarray, yaw_cos: np.ndarray, yaw_sin: np.ndarray,
                         length: np.ndarray, width: np.ndarray, follower: np.ndarray, reach: float, s_m: np.ndarray,
                         segment_low: np.ndarray, segment_high: np.ndarray, window_low: float, window_high: float,
                         run: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Steps 1-2 of ``sim.planning.methods.base.path_occupancy_s`` up to the KD-tree query: which predicted boxes
    are projected, and the points to project.

    Args:
        xy: (O, K, 2) predicted centres [m]; ``yaw``, ``yaw_cos``, ``yaw_sin`` (O, K) their yaw and its cosine,
            sine (numpy's); ``length``, ``width`` (O,) [m]; ``follower`` (O,) agents not yielded to.
        reach: [m] half the ego's width plus the margin.
        s_m: (P,) the path's arc length; ``segment_low``, ``segment_high`` (P - 1, 2) its segments' bounding boxes.
        window_low, window_high: [m] the arc-length window; ``run``: segments per bounding box of the pruning.

    Returns:
        (C,) flat (O, K) indices of the boxes kept (``_may_reach_path``), (5 C, 2) their centres then their
        corners (``box_corners`` order), (C,) each one's centre reach [m], and (O,) stationary agents.
    """
    o, k = yaw.shape
    stationary = np.zeros(o, np.bool_)
    for i in range(o):
        same = True
        for j in range(k):
            if xy[i, j, 0] != xy[i, 0, 0] or xy[i, j, 1] != xy[i, 0, 1] or yaw[i, j] != yaw[i, 0]:
                same = False
                break
        stationary[i] = same
    # The window's segments (those that start or end at a vertex inside it), as runs of ``run`` bounding boxes.
    inside_first, inside_last = -1, -1
    for v in range(s_m.shape[0]):
        if s_m[v] >= window_low and s_m[v] <= window_high:
            if inside_first < 0:
                inside_first = v
            inside_last = v
    rows = np.empty(o * k, np.int64)
    centre_reach = np.empty(o * k)
    c = 0
    if inside_first >= 0:
        first, last = max(inside_first - 1, 0), min(inside_last, s_m.shape[0] - 2)
        num_runs = (last - first) // run + 1
        low = np.empty((num_runs, 2))
        high = np.empty((num_runs, 2))
        for b in range(num_runs):
            lo, hi = first + b * run, min(first + (b + 1) * run, last + 1)
            for d in range(2):
                low[b, d], high[b, d] = segment_low[lo, d], segment_high[lo, d]
                for q in range(lo + 1, hi):
                    low[b, d] = _min(low[b, d], segment_low[q, d])
                    high[b, d] = _max(high[b, d], segment_high[q, d])
        for i in range(o):
            if follower[i]:
                continue
            own_reach = reach + math.hypot(length[i] / 2, width[i] / 2)
            for j in range(1 if stationary[i] else k):
                px, py = xy[i, j, 0], xy[i, j, 1]
                nearest2 = math.inf
                for b in range(num_runs):
                    gx = _max(_max(low[b, 0] - px, px - high[b, 0]), 0.0)
                    gy = _max(_max(low[b, 1] - py, py - high[b, 1]), 0.0)
                    nearest2 = _min(nearest2, gx * gx + gy * gy)
                if math.sqrt(nearest2) <= own_reach + 1e-6:
                    rows[c], centre_reach[c] = i * k + j, own_reach
                    c += 1
    points = np.empty((5 * c, 2))
    for q in range(c):
        i, j = rows[q] // k, rows[q] % k
        cx, cy, cos, sin = xy[i, j, 0], xy[i, j, 1], yaw_cos[i, j], yaw_sin[i, j]
        half_length, half_width = length[i] / 2, width[i] / 2
        points[q, 0], points[q, 1] = cx, cy
        for corner in range(4):
            local_x, local_y = _CORNER_SIGNS[corner, 0] * half_length, _CORNER_SIGNS[corner, 1] * half_width
            points[c + 4 * q + corner, 0] = cx + cos * local_x - sin * local_y
            points[c + 4 * q + corner, 1] = cy + sin * local_x + cos * local_y
    return rows[:c], points, centre_reach[:c], stationary


@numba.njit(**_JIT)
def occupancy_from_projection(points: np.ndarray, vertex: np.ndarray, s_m: np.ndarray, start_x: np.ndarray,
                              start_y: np.ndarray, delta_x: np.ndarray, delta_y: np.ndarray, length2: np.ndarray,
                              window_low: float, window_high: float, rows: np.ndarray, centre_reach: np.ndarray,
                              stationary: np.ndarray, length: np.ndarray, width: np.ndarray, k: int, reach: float,
                              s_now_m: float, ego_length_m: float) -> np.ndarray:
    """Steps 3-4 of ``path_occupancy_s`` from the candidates of ``occupancy_candidates`` and the KD-tree's
    ``vertex`` (5 C, neighbours): the (O, K) occupancy [m], NaN where none."""
    o, c = stationary.shape[0], rows.shape[0]
    s_all, lateral_all = project_on_vertex_segments(points, s_m, start_x, start_y, delta_x, delta_y, length2,
                                                    vertex, window_low, window_high, True)
    max_half = -math.inf
    for i in range(o):
        max_half = _max(_max(max_half, length[i] / 2), width[i] / 2)
    bumper = s_now_m + ego_length_m / 2
    occupancy = np.full(o * k, math.nan)
    for q in range(c):
        if not abs(lateral_all[q]) <= centre_reach[q]:
            continue  # the centre does not pass within reach of the path
        lateral = lateral_all[c + 4 * q:c + 4 * q + 4]
        s = s_all[c + 4 * q:c + 4 * q + 4]
        # 3. Occupied where a corner comes within reach or the corners straddle the path.
        high, low, closest = lateral[0], lateral[0], abs(lateral[0])
        for corner in range(1, 4):
            high, low = _max(high, lateral[corner]), _min(low, lateral[corner])
            closest = _min(closest, abs(lateral[corner]))
        straddles = high > 0 and low < 0 and closest <= reach + max_half
        occupied = straddles
        nearest, farthest = math.inf, -math.inf
        for corner in range(4):
            near = abs(lateral[corner]) <= reach
            occupied = occupied or near
            if near or straddles:
                nearest = _min(nearest, s[corner])
                if math.isfinite(s[corner]):
                    farthest = _max(farthest, s[corner])
        # 4. Only what reaches beyond the ego's front bumper is yielded to.
        if occupied and math.isfinite(nearest) and farthest > bumper:
            occupancy[rows[q]] = _max(nearest - ego_length_m / 2, s_now_m)
    occupancy = occupancy.reshape((o, k))
    for i in range(o):
        if stationary[i]:
            occupancy[i, 1:] = occupancy[i, 0]
    return occupancy


@numba.njit(inline="always")
def _interp_search(key: float, arr: np.ndarray, guess: int) -> int:
    """numpy's ``binary_search_with_guess`` (numpy/_core/src/multiarray/compiled_base.c), branch for branch: the
    i with arr[i] <= key < arr[i + 1] (-1 below, len above, len - 1 at the last value), starting near ``guess``."""
    length = arr.shape[0]
    imin, imax = 0, length
    if key > arr[length - 1]:
        return length
    if key < arr[0]:
        return -1
    if length <= 4:
        i = 1
        while i < length and key >= arr[i]:
            i += 1
        return i - 1
    guess = min(guess, length - 3)
    guess = max(guess, 1)
    if key < arr[guess]:
        if key < arr[guess - 1]:
            imax = guess - 1
            if guess > 8 and key >= arr[guess - 8]:
                imin = guess - 8
        else:
            return guess - 1
    else:
        if key < arr[guess + 1]:
            return guess
        if key < arr[guess + 2]:
            return guess + 1
        imin = guess + 2
        if guess < length - 8 - 1 and key < arr[guess + 8]:
            imax = guess + 8
    while imin < imax:
        mid = imin + ((imax - imin) >> 1)
        if key >= arr[mid]:
            imin = mid + 1
        else:
            imax = mid
    return imin - 1


@numba.njit(inline="always")
def _interp(x: np.ndarray, xp: np.ndarray, fp: np.ndarray, out: np.ndarray) -> None:
    """``out[:] = np.interp(x, xp, fp)`` (numpy's ``arr_interp``: ends held, NaN kept, the other side's formula
    where one gives NaN); ``xp`` non-decreasing, at least one point."""
    n, length = x.shape[0], xp.shape[0]
    left, right = fp[0], fp[length - 1]
    if length == 1:
        for i in range(n):
            out[i] = left if x[i] < xp[0] else (right if x[i] > xp[0] else fp[0])
        return
    j = 0
    for i in range(n):
        key = x[i]
        if key != key:
            out[i] = key
            continue
        j = _interp_search(key, xp, j)
        if j == -1:
            out[i] = left
        elif j == length:
            out[i] = right
        elif j == length - 1 or xp[j] == key:
            out[i] = fp[j]
        else:
            slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
            out[i] = slope * (key - xp[j]) + fp[j]
            if out[i] != out[i]:
                out[i] = slope * (key - xp[j + 1]) + fp[j + 1]
                if out[i] != out[i] and fp[j] == fp[j + 1]:
                    out[i] = fp[j]


@numba.njit(inline="always")
def _less(a: float, b: float) -> bool:
    """numpy's sort order for floats (NaN last): ``a < b or (b is NaN and a is not)``."""
    return a < b or (b != b and a == a)


@numba.njit(inline="always")
def _search_right(arr: np.ndarray, key: float) -> int:
    """``np.searchsorted(arr, key, side="right")`` on a sorted ``arr``: the first i with key < arr[i] in numpy's
    order."""
    low, high = 0, arr.shape[0]
    while low < high:
        mid = low + ((high - low) >> 1)
        if not _less(key, arr[mid]):
            low = mid + 1
        else:
            high = mid
    return low


@numba.njit(inline="always")
def _clip(x: float, low: float, high: float) -> float:
    """``np.clip`` of one float: ``min(max(x, low), high)``, NaN kept, the bound on a tie."""
    if x == x:
        x = x if x > low else low
    if x == x:
        x = x if x < high else high
    return x


@numba.njit(**_JIT)
def polyline_features(xy: np.ndarray, kind: np.ndarray, origin_x: float, origin_y: float, cos: float, sin: float,
                      radius: float, length: int, scale: float, direction_scale: float, steps: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``risk.features.polyline_features``'s numbers: the ``length`` chunks (C, P, 2) nearest the origin within
    ``radius``, in its frame (``cos``, ``sin`` of the heading, Python's), divided by ``scale``; the point steps
    times ``direction_scale`` then ``steps``. Returns (L, P, 4) float32, (L,) int64, (L,) bool."""
    c, p = xy.shape[0], xy.shape[1]
    # 1. Each chunk's nearest point (np.linalg.norm: sqrt(dx^2 + dy^2); np.min over the points).
    gap = np.empty(c)
    for i in range(c):
        for j in range(p):
            dx, dy = xy[i, j, 0] - origin_x, xy[i, j, 1] - origin_y
            d = math.sqrt(dx * dx + dy * dy)
            gap[i] = d if j == 0 else _min(gap[i], d)
    # 2. Those within the radius, nearest first (a stable sort: ties keep the chunks' order), at most ``length``.
    near = np.empty(c, np.int64)
    n = 0
    for i in range(c):
        if gap[i] <= radius:
            near[n] = i
            n += 1
    near = near[:n][np.argsort(gap[near[:n]], kind="mergesort")][:length]
    # 3. Ego frame (geometry.to_frame), then each point's step to the next (the last repeats the one before).
    polylines = np.zeros((length, p, 4), np.float32)
    kinds = np.zeros(length, np.int64)
    mask = np.zeros(length, np.bool_)
    local = np.empty((p, 2))
    for q in range(near.shape[0]):
        i = near[q]
        for j in range(p):
            rx, ry = xy[i, j, 0] - origin_x, xy[i, j, 1] - origin_y
            local[j, 0] = (cos * rx + sin * ry) / scale
            local[j, 1] = (-sin * rx + cos * ry) / scale
        for j in range(p):
            for d in range(2):
                if j < p - 1:
                    step = local[j + 1, d] - local[j, d]
                else:
                    step = (local[j, d] + (local[j, d] - local[j - 1, d])) - local[j, d]
                polylines[q, j, d] = local[j, d]
                polylines[q, j, 2 + d] = step * direction_scale * steps
        kinds[q] = kind[i]
        mask[q] = True
    return polylines, kinds, mask


@numba.njit(**_JIT)
def anchor_points(path_xy: np.ndarray, path_s: np.ndarray, s_now: float, ahead: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``risk.features.anchor_features`` up to the path's heading: (N,) arc lengths ``s_now + ahead`` clipped to the
    path, (N, 2) their points (np.interp along ``path_s``) and (N, 2) the vector of the segment each lies on."""
    n, last = ahead.shape[0], path_s.shape[0] - 1
    s = np.empty(n)
    for i in range(n):
        s[i] = _clip(s_now + ahead[i], 0.0, path_s[last])
    x = np.empty(n)
    y = np.empty(n)
    _interp(s, path_s, np.ascontiguousarray(path_xy[:, 0]), x)
    _interp(s, path_s, np.ascontiguousarray(path_xy[:, 1]), y)
    xy = np.empty((n, 2))
    delta = np.empty((n, 2))
    for i in range(n):
        xy[i, 0], xy[i, 1] = x[i], y[i]
        segment = min(max(_search_right(path_s, s[i]) - 1, 0), last - 1)
        delta[i, 0] = path_xy[segment + 1, 0] - path_xy[segment, 0]
        delta[i, 1] = path_xy[segment + 1, 1] - path_xy[segment, 1]
    return s, xy, delta


@numba.njit(**_JIT)
def anchor_rows(xy: np.ndarray, s: np.ndarray, s_now: float, cos_relative: np.ndarray, sin_relative: np.ndarray,
                origin_x: float, origin_y: float, cos: float, sin: float, scale: float, speed: float) -> np.ndarray:
    """``risk.features.anchor_features``'s (N, 6) float32 rows: the points in the ego frame over ``scale``, the
    path's relative heading (its cosine and sine, numpy's), the arc length ahead over ``scale``, ``speed``."""
    n = s.shape[0]
    anchors = np.empty((n, 6), np.float32)
    for i in range(n):
        rx, ry = xy[i, 0] - origin_x, xy[i, 1] - origin_y
        anchors[i, 0] = (cos * rx + sin * ry) / scale
        anchors[i, 1] = (-sin * rx + cos * ry) / scale
        anchors[i, 2] = cos_relative[i]
        anchors[i, 3] = sin_relative[i]
        anchors[i, 4] = (s[i] - s_now) / scale
        anchors[i, 5] = speed
    return anchors


@numba.njit(**_JIT)
def interp_weights(x: np.ndarray, x_new: np.ndarray) -> np.ndarray:
    """``risk.learned._interp_matrix``: (Q, X) weights W with ``W @ y == np.interp(x_new, x, y)``, x increasing."""
    q, size = x_new.shape[0], x.shape[0]
    weights = np.zeros((q, size))
    if size == 1:
        weights[:, 0] = 1.0
        return weights
    for i in range(q):
        clipped = _clip(x_new[i], x[0], x[size - 1])
        right = min(max(_search_right(x, clipped), 1), size - 1)
        left = right - 1
        u = (clipped - x[left]) / (x[right] - x[left])
        weights[i, left] = 1.0 - u
        weights[i, right] += u
    return weights


@numba.njit(**_JIT)
def gaussian_nearest(values: np.ndarray, half_s: np.ndarray, half_t: np.ndarray, along_s: bool,
                     along_t: bool) -> np.ndarray:
    """``risk.learned.anchors_to_path_risk``'s filters: (K, M) ``values`` correlated along M (``along_s``), then
    along K (``along_t``), as scipy.ndimage's ``correlate1d`` does for ``gaussian_filter1d``, mode "nearest".

    ``half_*`` (r + 1,): the symmetric weights by distance from the centre. scipy's loop for symmetric weights, per
    output: x[l] half[0], then += (x[l - d] + x[l + d]) half[d] for d from r down to 1, x extended by its first and
    last values. The same operations here, in the same order per output, with the loop over outputs innermost:
    each output's sum is a chain of dependent adds, and neighbouring chains run side by side.
    """
    k, m = values.shape
    out = values.copy()
    if along_s:
        size = half_s.shape[0] - 1
        line = np.empty(m + 2 * size)  # one row, extended
        row = np.empty(m)
        for i in range(k):
            for j in range(m + 2 * size):
                line[j] = out[i, min(max(j - size, 0), m - 1)]
            for j in range(m):
                row[j] = line[size + j] * half_s[0]
            for d in range(size, 0, -1):
                weight, low, high = half_s[d], line[size - d:size - d + m], line[size + d:size + d + m]
                for j in range(m):
                    row[j] += (low[j] + high[j]) * weight
            out[i] = row
    if along_t:
        size = half_t.shape[0] - 1
        source = out.copy()
        for i in range(k):
            row = out[i]
            centre = source[i]
            for j in range(m):
                row[j] = centre[j] * half_t[0]
            for d in range(size, 0, -1):
                weight, low, high = half_t[d], source[max(i - d, 0)], source[min(i + d, k - 1)]
                for j in range(m):
                    row[j] += (low[j] + high[j]) * weight
    return out


@numba.njit(**_JIT)
def risk_rows(values: np.ndarray, grid: np.ndarray, s_m: np.ndarray) -> np.ndarray:
    """``sim.planning.optimizer.SpeedProblem.risk_at`` for time-indexed risk (K, M) on ``grid`` (M,), M >= 2: row k
    read at ``s_m[k]``, linear between the grid's nodes (the weight clipped to [0, 1]), held outside; (K,)."""
    k, last = values.shape[0], grid.shape[0] - 2
    out = np.empty(k)
    for i in range(k):
        j = min(max(_search_right(grid, s_m[i]) - 1, 0), last)
        x_left = grid[j]
        w = _clip((s_m[i] - x_left) / (grid[j + 1] - x_left), 0.0, 1.0)
        left = values[i, j]
        out[i] = left + w * (values[i, j + 1] - left)
    return out


@numba.njit(**_JIT)
def speed_parameters(buf: np.ndarray, k: int, v0: float, s0: float, limit: np.ndarray, v_max: float,
                     comfort_ramp: np.ndarray, free_m: float, stop: np.ndarray, v_des: float, s_desired: np.ndarray,
                     no_risk: bool, obstacles: np.ndarray, margin_s: float, scale: float, far: float) -> bool:
    """``sim.planning.optimizer.SpeedOptimizer._prepare``'s numbers, written into its parameter buffer ``buf``
    ([v0, v_des, explicit, s0, s_des, risk, risk_slope, s_bar, obstacle, v_up, s_up], K each after the first
    four); returns whether a collision term is active.

    ``limit`` (1,) or (K,) the speed limit; ``free_m`` the path's end from s0 (path length - s0); ``stop`` (K,) the
    stop lines (NaN none) or (0,); ``s_desired`` (K,) the explicit reach target or (0,) (then ``v_des`` counts);
    ``no_risk``: zero R and dR/ds; ``obstacles`` (O, K) (O = 0: no collision term); ``margin_s`` = s0 + margin.
    """
    buf[0], buf[3] = v0, s0
    v_up, s_up, obstacle = 4 + 5 * k, 4 + 6 * k, 4 + 4 * k
    for i in range(k):
        cap = limit[0] if limit.shape[0] == 1 else limit[i]
        cap = _min(cap, v_max) if limit.shape[0] > 1 else (v_max if v_max < cap else cap)  # np.minimum / min()
        buf[v_up + i] = _max(cap, v0 + comfort_ramp[i])
        buf[s_up + i] = free_m
        if stop.shape[0]:
            line = stop[i] - s0
            buf[s_up + i] = line if buf[s_up + i] != buf[s_up + i] else (
                buf[s_up + i] if line != line else _min(buf[s_up + i], line))  # np.fmin: NaN skipped
    if s_desired.shape[0]:
        buf[2] = 1.0
        for i in range(k):
            buf[4 + i] = s_desired[i] - s0
    else:
        buf[2], buf[1] = 0.0, v_des
    if no_risk:
        buf[4 + k:4 + 3 * k] = 0.0
    collision = False
    if obstacles.shape[0]:
        # Per step the nearest obstacle at or ahead of s0 (np.min with initial=far, where=obstacles >= s0).
        nearest = np.full(k, far)
        for j in range(k):
            for o in range(obstacles.shape[0]):
                if obstacles[o, j] >= s0:
                    nearest[j] = _min(nearest[j], obstacles[o, j])
            collision = collision or nearest[j] < far
        if collision:
            for j in range(k):
                buf[obstacle + j] = (nearest[j] - margin_s) / scale
    if not collision:
        buf[obstacle:obstacle + k] = far
    return collision


def warm_up() -> None:
    """Compile (or load from the cache) every kernel for the argument types the callers pass."""
    origin = np.zeros(2)
    ray = np.ones(1)
    boxes = np.zeros((1, 5))
    index = np.zeros(1, np.int64)
    rays_and_sight(origin, ray, ray, boxes, ray, ray, index, np.zeros((1, 2)), np.ones((1, 2)), index,
                   np.ones((1, 2)), index, 1, 1.0)
    visibility_full_circle(origin, ray, ray, boxes, ray, ray, np.ones(1, np.bool_), np.zeros((1, 2)),
                           np.ones((1, 2)), np.ones(1), index, 1.0)
    s_m, one, zero = np.array([0.0, 1.0]), np.ones(1), np.zeros(1)
    project_on_vertex_segments(np.zeros((1, 2)), s_m, zero, zero, one, zero, one, np.zeros((1, 1), np.int64),
                               0.0, 1.0, True)
    rows, points, centre_reach, stationary = occupancy_candidates(
        np.zeros((1, 1, 2)), np.zeros((1, 1)), np.ones((1, 1)), np.zeros((1, 1)), one, one,
        np.zeros(1, np.bool_), 1.0, s_m, np.zeros((1, 2)), np.ones((1, 2)), 0.0, 1.0, 8)
    nearest_vertices(np.zeros((1, 2)), np.zeros((2, 2)), np.arange(2), 1)
    occupancy_from_projection(points, np.zeros((points.shape[0], 1), np.int64), s_m, zero, zero, one, zero, one,
                              0.0, 1.0, rows, centre_reach, stationary, one, one, 1, 1.0, 0.0, 1.0)
    # The risk model's and the speed QP's kernels, with the arrays read-only where their callers' are (a read-only
    # array is another argument type: numba would compile or load that version at the first step otherwise).
    ahead = _read_only(s_m)
    polyline_features(np.zeros((2, 2, 2)), np.zeros(2, np.int64), 0.0, 0.0, 1.0, 0.0, 1.0, 2, 1.0, 1.0, 1.0)
    path = np.zeros((2, 2))
    s, xy, _ = anchor_points(path, s_m, 0.0, ahead)
    anchor_rows(xy, s, 0.0, s_m, s_m, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0)
    interp_weights(s_m, s_m)
    gaussian_nearest(np.zeros((2, 2)), ahead, ahead, True, True)
    risk_rows(_read_only(np.zeros((2, 2))), ahead, s_m)
    speed_parameters(np.zeros(4 + 7 * 2), 2, 0.0, 0.0, _read_only(one), 1.0, s_m, 1.0, _read_only(zero[:0]), 1.0,
                     _read_only(zero[:0]), True, _read_only(np.zeros((0, 2))), 0.0, 1.0, 1.0)


def _read_only(array: np.ndarray) -> np.ndarray:
    array = array.copy()
    array.flags.writeable = False
    return array
