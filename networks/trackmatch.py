"""Logged vehicle tracks -> SUMO routes (map matching), for the fidelity report and the replay check.

For each moving vehicle track (``match_tracks``):

1. Positions on the WOMD lane map: a WOMD lane point within ``match_radius_m`` whose direction
   agrees with the vehicle's heading (``match_heading_tol_deg``). A track with too few such
   positions (parking lots, driveways, unmapped roads: the map has no lane it drives on) is
   "off the lane map": listed with its reason, not counted against the conversion.
2. Candidates per position: the SUMO lanes (cars allowed) within ``match_radius_m`` whose
   direction agrees, as route states: a normal edge, or a connection ``(from edge, to edge)``
   for an internal lane.
3. Viterbi over the positions: the state sequence of least cost (distance to the lane, plus one
   per connection hop between states) in which every step is a SUMO route step (same state, into
   or out of a connection, or at most ``max_route_gap_edges`` unobserved edges in between). A
   position may stay unexplained at the cost of ``match_radius_m`` (its state carries over).
4. The track matches when a route exists and explains at least ``match_min_frac`` of its
   on-map positions; the route (normal edges, gaps filled by the shortest SUMO path) is returned
   for the replay check. Otherwise the reason names the edges that no connection joins, or the
   share of positions no SUMO lane explained and the WOMD lanes they lie on.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from scenarios import geometry
from scenarios.model import ObjectType, Scenario

State = str | tuple[str, str]  # a normal edge id, or (from edge, to edge) for an internal lane
_BEAM = 12  # states kept per position


@dataclass(frozen=True)
class TrackMatch:
    """How one moving vehicle track matched.

    Attributes:
        track_id: WOMD track id.
        track_index: index into ``scenario.tracks``.
        status: ``matched``, ``unmatched`` or ``off_map`` (the WOMD lanes do not cover its path).
        reason: why it did not match ('' when matched).
        route: SUMO normal edges of the matched route, in order (empty unless matched).
        num_positions: valid positions of the track.
        num_on_map: positions on a WOMD lane in the vehicle's heading.
        num_explained: on-map positions the route explains.
        first_step: log step of the first position the route explains (-1 unless matched).
        last_step: log step of the last one (-1 unless matched).
    """

    track_id: int
    track_index: int
    status: str
    reason: str
    route: tuple[str, ...]
    num_positions: int
    num_on_map: int
    num_explained: int
    first_step: int = -1
    last_step: int = -1

    def to_dict(self) -> dict[str, Any]:
        return {"track_id": self.track_id, "status": self.status, "reason": self.reason,
                "route": list(self.route), "num_positions": self.num_positions,
                "num_on_map": self.num_on_map, "num_explained": self.num_explained,
                "first_step": self.first_step, "last_step": self.last_step}


class _Hops:
    """Shortest hop counts between normal edges (breadth first, memoised, bounded)."""

    def __init__(self, successors: Mapping[str, set[str]], max_hops: int) -> None:
        self.successors = successors
        self.max_hops = max_hops
        self._from: dict[str, dict[str, int]] = {}

    def table(self, edge: str) -> dict[str, int]:
        if edge not in self._from:
            dist = {edge: 0}
            frontier = [edge]
            for hop in range(1, self.max_hops + 1):
                frontier = [n for e in frontier for n in sorted(self.successors.get(e, ())) if n not in dist]
                for n in frontier:
                    dist.setdefault(n, hop)
            self._from[edge] = dist
        return self._from[edge]

    def path(self, a: str, b: str) -> list[str]:
        """Edges from ``a`` to ``b`` inclusive on a shortest path ([a] if equal, [] if none within bounds)."""
        if a == b:
            return [a]
        parent: dict[str, str] = {a: a}
        queue = deque([(a, 0)])
        while queue:
            edge, depth = queue.popleft()
            if depth >= self.max_hops:
                continue
            for n in sorted(self.successors.get(edge, ())):
                if n in parent:
                    continue
                parent[n] = edge
                if n == b:
                    out = [b]
                    while out[-1] != a:
                        out.append(parent[out[-1]])
                    return out[::-1]
                queue.append((n, depth + 1))
        return []


def _step_cost(a: State, b: State, hops: _Hops, max_gap: int) -> float:
    """Connection hops of a route step from state ``a`` to ``b`` (inf when SUMO has no such route)."""
    if a == b:
        return 0.0
    out_edge = a[1] if isinstance(a, tuple) else a  # where a vehicle in ``a`` goes next
    in_edge = b[0] if isinstance(b, tuple) else b  # where it must be before ``b``
    if isinstance(a, tuple) and isinstance(b, tuple) and a[0] == b[0]:
        return math.inf  # two connections from one edge: a vehicle takes one
    dist = hops.table(out_edge).get(in_edge)
    if dist is None or dist > max_gap + 1:
        return math.inf
    return float(dist) + (0.5 if isinstance(a, tuple) else 0.0) + (0.5 if isinstance(b, tuple) else 0.0)


class _LaneIndex:
    """Points every 0.5 m along polylines with their headings, in a KD-tree."""

    def __init__(self, shapes: list[np.ndarray]) -> None:
        from scipy.spatial import cKDTree

        points, headings, owners = [], [], []
        for k, shape in enumerate(shapes):
            if len(shape) < 2:
                continue
            dense = geometry.resample(shape, 0.5)
            if len(dense) < 2:
                continue
            tangent = np.gradient(dense, axis=0)  # (Q, 2)
            points.append(dense)
            headings.append(np.arctan2(tangent[:, 1], tangent[:, 0]))
            owners.append(np.full(len(dense), k))
        self.empty = not points
        if not self.empty:
            self.tree = cKDTree(np.concatenate(points))
            self.heading = np.concatenate(headings)
            self.owner = np.concatenate(owners)

    def query(self, xy_m: np.ndarray, yaw_rad: np.ndarray, radius_m: float, cos_tol: float,
              k: int = 32) -> list[dict[int, float]]:
        """Per position: owner index -> distance [m] of the agreeing points within ``radius_m``."""
        if self.empty:
            return [{} for _ in range(len(xy_m))]
        k = min(k, len(self.owner))
        dist, idx = self.tree.query(xy_m, k=k, distance_upper_bound=radius_m)  # (N, k)
        dist, idx = dist.reshape(len(xy_m), -1), idx.reshape(len(xy_m), -1)
        found_any = np.isfinite(dist)  # (N, k)
        safe = np.where(found_any, idx, 0)
        agree = found_any & (np.cos(self.heading[safe] - np.asarray(yaw_rad)[:, None]) >= cos_tol)  # (N, k)
        owners = self.owner[safe]  # (N, k)
        out: list[dict[int, float]] = []
        for row in range(len(xy_m)):
            found: dict[int, float] = {}
            ok = agree[row]
            if ok.any():
                # nearest first: the first distance seen for an owner is its smallest
                for owner, value in zip(owners[row][ok].tolist(), dist[row][ok].tolist(), strict=True):
                    found.setdefault(owner, value)
            out.append(found)
        return out

    def any_agreeing(self, xy_m: np.ndarray, yaw_rad: np.ndarray, radius_m: float, cos_tol: float,
                     k: int = 16) -> np.ndarray:
        """(N,) bool: some point within ``radius_m`` agrees with the heading."""
        if self.empty:
            return np.zeros(len(xy_m), bool)
        k = min(k, len(self.owner))
        dist, idx = self.tree.query(xy_m, k=k, distance_upper_bound=radius_m)
        dist, idx = dist.reshape(len(xy_m), -1), idx.reshape(len(xy_m), -1)
        found = np.isfinite(dist)
        safe = np.where(found, idx, 0)
        return (found & (np.cos(self.heading[safe] - np.asarray(yaw_rad)[:, None]) >= cos_tol)).any(axis=1)


def _viterbi(candidates: list[dict[State, float]], hops: _Hops, max_gap: int,
             skip_cost: float) -> tuple[list[State | None], list[bool], float]:
    """Least-cost route states per position; which positions the route explains; the cost."""
    layers: list[dict[State, tuple[float, State | None, bool]]] = []  # state -> (cost, previous, explained)
    for t, cand in enumerate(candidates):
        layer: dict[State, tuple[float, State | None, bool]] = {}
        if t == 0:
            layer = {s: (d, None, True) for s, d in cand.items()}
        else:
            prev = layers[-1]
            for s in set(cand) | set(prev):
                emission, explained = (cand[s], True) if s in cand else (skip_cost, False)
                best = (math.inf, None, explained)
                for p, (cost, _, _) in prev.items():
                    total = cost + _step_cost(p, s, hops, max_gap) + emission
                    if total < best[0]:
                        best = (total, p, explained)
                if math.isfinite(best[0]):
                    layer[s] = best
        if not layer:
            return [], [], math.inf
        if len(layer) > _BEAM:
            layer = dict(sorted(layer.items(), key=lambda item: item[1][0])[:_BEAM])
        layers.append(layer)
    state = min(layers[-1], key=lambda s: layers[-1][s][0])
    cost = layers[-1][state][0]
    states: list[State | None] = []
    explained: list[bool] = []
    for layer in reversed(layers):
        _, previous, was_explained = layer[state]
        states.append(state)
        explained.append(was_explained)
        state = previous  # type: ignore[assignment]
    return states[::-1], explained[::-1], cost


def _route(states: list[State | None], hops: _Hops) -> list[str]:
    edges: list[str] = []
    distinct = [s for k, s in enumerate(states) if s is not None and (k == 0 or s != states[k - 1])]
    for s in distinct:
        for edge in (s if isinstance(s, tuple) else (s,)):
            if not edges or edges[-1] != edge:
                edges.append(edge)
    full: list[str] = edges[:1]
    for a, b in itertools.pairwise(edges):
        full += hops.path(a, b)[1:] or [b]
    return full


def _name(s: State) -> str:
    return f"junction link {s[0]}->{s[1]}" if isinstance(s, tuple) else f"edge {s}"


def _unexplained_run(candidates: list[dict[State, float]], states: list[State | None], explained: list[bool],
                     max_gap: int) -> str:
    """Where the best route stops explaining the track: its state there and the lanes the track is on."""
    runs, start = [], None
    for k, ok in enumerate([*explained, True]):
        if not ok and start is None:
            start = k
        elif ok and start is not None:
            runs.append((start, k))
            start = None
    if not runs:
        return "no SUMO route explains its positions"
    lo, hi = max(runs, key=lambda run: run[1] - run[0])
    on = sorted({_name(s) for c in candidates[lo:hi] for s in c}, key=str)
    held = states[lo - 1] if lo > 0 else states[hi] if hi < len(states) else None
    where = f"after {_name(held)}" if held is not None and lo > 0 else f"before {_name(held)}" if held else ""
    return (f"{where} {hi - lo} positions lie on {', '.join(on[:4])}, which no SUMO route from there reaches "
            f"within {max_gap} unobserved edges (a lane change between lanes SUMO keeps on different edges, or a "
            "movement the map does not link)").strip()


def _broken_step(candidates: list[dict[State, float]], hops: _Hops, max_gap: int) -> str:
    """A readable account of the first place where the nearest states do not form a route."""
    nearest = [min(c, key=c.get) for c in candidates if c]  # type: ignore[arg-type]
    runs = [s for k, s in enumerate(nearest) if k == 0 or s != nearest[k - 1]]
    for a, b in itertools.pairwise(runs):
        if math.isinf(_step_cost(a, b, hops, max_gap)):
            return f"no SUMO route from {_name(a)} to {_name(b)} within {max_gap} unobserved edges"
    return "no SUMO route explains its positions"


def match_tracks(scenario: Scenario, lane_shapes: Mapping[str, np.ndarray], lane_allows_cars: Mapping[str, bool],
                 internal_pair: Mapping[str, tuple[str, str]], successors: Mapping[str, set[str]],
                 thresholds: Any) -> list[TrackMatch]:
    """Match every moving vehicle track to a SUMO route (see the module docstring).

    Args:
        scenario: the scene (its tracks and WOMD lanes).
        lane_shapes: SUMO lane id -> (P, 2) [m] WOMD frame.
        lane_allows_cars: SUMO lane id -> whether passenger cars may use it.
        internal_pair: internal lane id -> (from edge, to edge) of its connection.
        successors: normal edge id -> normal edges one connection away.
        thresholds: a ``FidelityThresholds`` (match radius, heading tolerance, fractions, gap).
    """
    t = thresholds
    cos_tol = math.cos(math.radians(t.match_heading_tol_deg))
    womd = _LaneIndex([lane.xy_m for lane in scenario.road_map.lanes])
    sumo_ids = [i for i in lane_shapes if lane_allows_cars[i]]
    sumo = _LaneIndex([lane_shapes[i] for i in sumo_ids])
    womd_ids = [lane.id for lane in scenario.road_map.lanes]
    states_of: list[State] = []
    for lane_id in sumo_ids:
        pair = internal_pair.get(lane_id)
        states_of.append(pair if pair else lane_id.rsplit("_", 1)[0])
    hops = _Hops(successors, t.max_route_gap_edges + 1)
    tracks = scenario.tracks
    out: list[TrackMatch] = []
    for a in range(tracks.num_agents):
        if int(tracks.object_type[a]) != int(ObjectType.VEHICLE):
            continue
        valid = tracks.valid[a]
        xy = tracks.xy_m[a][valid]
        if len(xy) < 2 or np.linalg.norm(xy - xy[0], axis=1).max() < t.moving_min_displacement_m:
            continue
        yaw = tracks.yaw_rad[a][valid]
        track_id = int(tracks.ids[a])
        on_map = womd.any_agreeing(xy, yaw, t.match_radius_m, cos_tol)
        xy_on, yaw_on = xy[on_map], yaw[on_map]
        if len(xy_on) < 2 or np.linalg.norm(xy_on - xy_on[0], axis=1).max() < t.moving_min_displacement_m:
            out.append(TrackMatch(track_id, a, "off_map",
                                  f"{int(on_map.sum())} of {len(xy)} positions on a WOMD lane in its heading: "
                                  "it drives where the map has no lane (parking lot, driveway, unmapped road)",
                                  (), len(xy), int(on_map.sum()), 0))
            continue
        steps_on = np.flatnonzero(valid)[on_map]  # (N_on,) log steps of the on-map positions
        candidates: list[dict[State, float]] = []
        for found in sumo.query(xy_on, yaw_on, t.match_radius_m, cos_tol):
            by_state: dict[State, float] = {}
            for owner, d in found.items():
                s = states_of[owner]
                by_state[s] = min(d, by_state.get(s, math.inf))
            candidates.append(by_state)
        observed = [c for c in candidates if c]
        observed_steps = steps_on[[k for k, c in enumerate(candidates) if c]]
        states, explained, cost = _viterbi(observed, hops, t.max_route_gap_edges, t.match_radius_m)
        num_explained = int(sum(explained))
        needed = t.match_min_frac * len(xy_on)
        if math.isfinite(cost) and num_explained >= needed:
            explained_steps = observed_steps[np.asarray(explained, dtype=bool)]
            out.append(TrackMatch(track_id, a, "matched", "", tuple(_route(states, hops)), len(xy),
                                  len(xy_on), num_explained, int(explained_steps[0]), int(explained_steps[-1])))
            continue
        if len(observed) < needed:
            missing = [k for k, c in enumerate(candidates) if not c]
            near = womd.query(xy_on[missing], yaw_on[missing], t.match_radius_m, cos_tol)
            lanes = sorted({womd_ids[o] for found in near for o in found})
            reason = (f"{len(observed)} of {len(xy_on)} on-map positions near a SUMO lane in its heading "
                      f"(< {t.match_min_frac:.0%}); the others lie on WOMD lanes {lanes[:8]}")
        elif not math.isfinite(cost):
            reason = _broken_step(observed, hops, t.max_route_gap_edges)
        else:
            where = _unexplained_run(observed, states, explained, t.max_route_gap_edges)
            reason = (f"the best SUMO route explains {num_explained} of {len(xy_on)} on-map positions "
                      f"(< {t.match_min_frac:.0%}); {where}")
        out.append(TrackMatch(track_id, a, "unmatched", reason, (), len(xy), len(xy_on), num_explained))
    return out
