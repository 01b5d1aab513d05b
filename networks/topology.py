"""WOMD lanes -> a SUMO network plan: nodes, multi-lane edges, connections, signal programs.

The steps (each numbered below in ``plan_network``):

1. Keep the lanes SUMO can use (>= 2 distinct points, some length); list the others with a reason.
   Keep the successor links whose endpoints meet (WOMD links are point-exact), and join the lanes
   before and after dropped lanes (up to three in a row) whose ends meet.
2. Find the crossings of lanes; lanes that cross at different heights (overpasses) are kept
   apart and listed.
3. Connector lanes (the lanes inside an intersection): siblings at a split or merge
   (exits of a lane with several exits, entries of a lane with several entries), signal-controlled
   lanes, and lanes that cross another lane at the same height; a connector needs a predecessor
   and a successor, others stay ordinary lanes.
4. Nodes: lane endpoints joined by links, the two ends of every connector and the starts of
   connectors that cross each other form one node; a node holding connectors is a SUMO junction
   (its connectors become the junction's internal lanes). Ends of neighbouring lanes that lie side
   by side (a stop line, a cross-section where a lane is added) share one node, so the lanes can
   form one multi-lane edge. A lane whose two ends fall in the same junction becomes a connector.
5. Edges: the ordinary lanes between the same two nodes whose starts and ends are staggered by at
   most ``side_by_side_longitudinal_m`` (equal runs) form one edge;
   lane index 0 is the rightmost. Every lane keeps its WOMD centre line as its SUMO shape.
6. Connections: each WOMD link between ordinary lanes, and each chain
   ordinary lane -> connector(s) -> ordinary lane, whose concatenated centre lines give the
   internal lane's shape.
7. Junction control: signal-controlled connectors make a traffic light whose program follows the
   logged states (``networks.signals``); stop signs make ``allway_stop`` (every approach stops) or
   ``priority_stop`` junctions.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from scenarios import geometry
from scenarios.geometry import TURN_STRAIGHT, classify_turn
from scenarios.model import BoundarySegment, Lane, LaneNeighbor, LaneType, Scenario

DEFAULT_SPEED_MPS = {  # [m/s] where WOMD gives no speed limit
    int(LaneType.UNDEFINED): 11.176,  # 25 mph
    int(LaneType.SURFACE_STREET): 11.176,
    int(LaneType.FREEWAY): 29.057,  # 65 mph
    int(LaneType.BIKE_LANE): 5.0,
}


@dataclass(frozen=True)
class PlanOptions:
    """Geometry tolerances of the plan.

    Attributes:
        min_lane_length_m: [m] shorter lanes are dropped.
        link_tolerance_m: [m] a successor link whose endpoints are further apart is not kept.
        grade_separation_m: [m] lanes crossing with a larger height difference do not meet.
        side_by_side_lateral_m: [m] most lateral distance of two lane ends sharing a node.
        side_by_side_longitudinal_m: [m] most longitudinal stagger of such ends.
        max_split_connector_length_m: [m] a split/merge sibling longer than this stays an ordinary
            lane (a long ramp is a road, not a junction).
        default_lane_width_m: [m] when neither neighbours nor road edges give one.
        min_lane_width_m: [m] clip of estimated widths (motor vehicle lanes).
        max_lane_width_m: [m].
        max_path_connectors: longest chain of connectors one connection may follow.
    """

    min_lane_length_m: float = 0.1
    link_tolerance_m: float = 1.0
    grade_separation_m: float = 2.5
    side_by_side_lateral_m: float = 6.0
    side_by_side_longitudinal_m: float = 4.0
    max_split_connector_length_m: float = 80.0
    default_lane_width_m: float = 3.5
    min_lane_width_m: float = 2.5
    max_lane_width_m: float = 5.0
    max_path_connectors: int = 6

    def __post_init__(self) -> None:
        for name in ("min_lane_length_m", "link_tolerance_m", "grade_separation_m", "side_by_side_lateral_m",
                     "side_by_side_longitudinal_m", "max_split_connector_length_m",
                     "default_lane_width_m", "min_lane_width_m", "max_lane_width_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"PlanOptions.{name} must be finite and > 0, got {value}")
        if self.min_lane_width_m > self.max_lane_width_m:
            raise ValueError("PlanOptions: min_lane_width_m exceeds max_lane_width_m")
        if self.max_path_connectors < 1:
            raise ValueError("PlanOptions.max_path_connectors must be >= 1")


@dataclass(frozen=True, eq=False)
class PlannedLane:
    """One SUMO lane made from one WOMD lane. ``xy_m``: (P, 2) float64 [m] WOMD frame."""

    womd_id: int
    xy_m: np.ndarray
    width_m: float
    speed_mps: float
    bicycle_only: bool


@dataclass(frozen=True, eq=False)
class PlannedEdge:
    """A SUMO edge; ``lanes[0]`` is the rightmost lane."""

    edge_id: str
    from_node: str
    to_node: str
    lanes: tuple[PlannedLane, ...]
    priority: int


@dataclass(frozen=True, eq=False)
class PlannedNode:
    """A SUMO node. ``xy_m`` (2,) [m]; ``shape_m`` (K, 2) [m] custom junction outline or (0, 2)."""

    node_id: str
    xy_m: np.ndarray
    node_type: str  # "" lets netconvert choose (plain nodes)
    shape_m: np.ndarray
    connector_ids: tuple[int, ...] = ()


@dataclass(frozen=True, eq=False)
class PlannedConnection:
    """A lane-to-lane connection; ``path`` is the WOMD lane chain (from lane, connectors..., to lane).

    ``shape_m``: (K, 2) [m] internal lane shape (concatenated connector centre lines) or (0, 2).
    """

    from_edge: str
    from_lane: int
    to_edge: str
    to_lane: int
    path: tuple[int, ...]
    node_id: str
    shape_m: np.ndarray
    speed_mps: float  # 0 = let netconvert choose
    turn: str  # "s" straight, "l" left, "r" right (from the connector geometry)
    link_index: int = -1  # position in the junction's traffic-light state; -1 = not signalled


@dataclass(frozen=True)
class LaneDrop:
    lane_id: int
    reason: str


@dataclass(frozen=True, eq=False)
class NetworkPlan:
    """Everything the plain-XML writer needs, plus what the fidelity report compares against.

    Attributes:
        links: every WOMD successor link (from id, to id) between lanes present in the map.
        link_losses: (from id, to id, reason) of links the plan knows it cannot keep (endpoints
            apart, a second chain between the same two SUMO lanes); links into dropped lanes are
            not repeated here.
        bridges: WOMD paths (a, dropped lanes..., b) that the plan joins directly a -> b.
        lane_to_edge: WOMD id of every ordinary lane -> (edge id, lane index).
        connector_ids: WOMD ids of the lanes that became internal lanes.
    """

    nodes: tuple[PlannedNode, ...]
    edges: tuple[PlannedEdge, ...]
    connections: tuple[PlannedConnection, ...]
    links: tuple[tuple[int, int], ...]
    lane_to_edge: dict[int, tuple[str, int]]
    connector_ids: frozenset[int]
    dropped: tuple[LaneDrop, ...]
    warnings: tuple[str, ...]
    stop_controlled_edges: frozenset[str] = field(default_factory=frozenset)
    link_losses: tuple[tuple[int, int, str], ...] = ()
    bridges: tuple[tuple[int, ...], ...] = ()


class _UnionFind:
    def __init__(self) -> None:
        self.parent: dict[object, object] = {}

    def find(self, item: object) -> object:
        self.parent.setdefault(item, item)
        root = item
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[item] != root:
            self.parent[item], item = root, self.parent[item]
        return root

    def union(self, a: object, b: object) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[rb] = ra


def _clean_lanes(lanes: tuple[Lane, ...], opts: PlanOptions, dropped: list[LaneDrop]) -> dict[int, Lane]:
    kept: dict[int, Lane] = {}
    for lane in lanes:
        kept_index = geometry.dedupe_indices(lane.xyz_m)
        xyz = lane.xyz_m[kept_index]
        if len(xyz) < 2:
            reason = "single_point" if len(lane.xyz_m) == 1 else "degenerate_polyline (all points coincide)"
            dropped.append(LaneDrop(lane.id, reason))
            continue
        if geometry.polyline_length_m(xyz) < opts.min_lane_length_m:
            dropped.append(LaneDrop(lane.id, f"too_short (< {opts.min_lane_length_m} m)"))
            continue
        kept[lane.id] = lane if len(xyz) == len(lane.xyz_m) else _reindexed(lane, kept_index)
    return kept


def _reindexed(lane: Lane, kept_index: np.ndarray) -> Lane:
    """``lane`` with only the points ``kept_index`` and its neighbour/boundary indices moved to match."""

    def remap(index: int) -> int:
        return int(np.clip(np.searchsorted(kept_index, index, side="right") - 1, 0, len(kept_index) - 1))

    def segment(b: BoundarySegment) -> BoundarySegment:
        return dataclasses.replace(b, lane_start_index=remap(b.lane_start_index),
                                   lane_end_index=remap(b.lane_end_index))

    def neighbor(n: LaneNeighbor) -> LaneNeighbor:
        return dataclasses.replace(n, self_start_index=remap(n.self_start_index),
                                   self_end_index=remap(n.self_end_index))

    return dataclasses.replace(
        lane, xyz_m=lane.xyz_m[kept_index],
        left_neighbors=tuple(neighbor(n) for n in lane.left_neighbors),
        right_neighbors=tuple(neighbor(n) for n in lane.right_neighbors),
        left_boundaries=tuple(segment(b) for b in lane.left_boundaries),
        right_boundaries=tuple(segment(b) for b in lane.right_boundaries))


def _bridge_dropped(kept: dict[int, Lane], links: list[tuple[int, int]], succ: dict[int, list[int]],
                    pred: dict[int, list[int]], opts: PlanOptions) -> tuple[tuple[int, ...], ...]:
    """Links across dropped lanes (single points, degenerate or too short ones, up to three in a row):
    a kept lane a whose successor chain through dropped lanes reaches a kept lane b whose start meets
    a's end gets the successor b. Returns each bridge as its WOMD path (a, dropped..., b)."""
    out_of: dict[int, list[int]] = {}
    for a, b in links:
        out_of.setdefault(a, []).append(b)
    bridges = []
    for a in kept:
        frontier = [(a, x) for x in out_of.get(a, []) if x not in kept]
        for _ in range(3):
            nxt = []
            for path in frontier:
                for b in out_of.get(path[-1], []):
                    if b in path:
                        continue
                    if b not in kept:
                        nxt.append((*path, b))
                    elif float(np.linalg.norm(kept[a].xyz_m[-1, :2] - kept[b].xyz_m[0, :2])) <= opts.link_tolerance_m:
                        bridges.append((*path, b))
                        if b not in succ[a]:
                            succ[a].append(b)
                            pred[b].append(a)
            frontier = nxt
    return tuple(sorted(set(bridges)))


def all_links(scenario: Scenario) -> list[tuple[int, int]]:
    """Every WOMD successor link between lanes present in the map (exit and entry lists merged)."""
    by_id = scenario.road_map.lane_by_id
    pairs: set[tuple[int, int]] = set()
    for lane in scenario.road_map.lanes:
        pairs.update((lane.id, int(b)) for b in lane.exit_lanes if int(b) in by_id and int(b) != lane.id)
        pairs.update((int(a), lane.id) for a in lane.entry_lanes if int(a) in by_id and int(a) != lane.id)
    return sorted(pairs)


def _lane_width(lane: Lane, kept: dict[int, Lane], edge_tree: object, opts: PlanOptions) -> float:
    """[m] from the spacing to neighbouring lanes, else from the distance to the road edge."""
    xy = lane.xyz_m[:, :2]
    spacings = []
    for neighbor in (*lane.left_neighbors, *lane.right_neighbors):
        other = kept.get(neighbor.feature_id)
        if other is None:
            continue
        lo, hi = sorted((neighbor.self_start_index, neighbor.self_end_index))
        hi = min(hi, len(xy) - 1)
        lo = min(lo, hi)
        d = geometry.project(xy[lo:hi + 1:4], other.xyz_m[:, :2])[0]  # every 2 m is enough for a median
        if len(d):
            spacings.append(float(np.median(d)))
    bike = int(lane.lane_type) == int(LaneType.BIKE_LANE)
    lo_w, hi_w = (1.0, 3.0) if bike else (opts.min_lane_width_m, opts.max_lane_width_m)
    spacings = [s for s in spacings if 0.5 * lo_w <= s <= 2.0 * hi_w]
    if spacings:
        return float(np.clip(min(spacings), lo_w, hi_w))
    if edge_tree is not None:
        d, _ = edge_tree.query(xy[:: max(1, len(xy) // 10)])
        d = float(np.median(d))
        if 0.5 * lo_w <= d <= hi_w:
            return float(np.clip(2.0 * d, lo_w, min(hi_w, 4.0)))
    return 1.5 if bike else opts.default_lane_width_m


def _road_edge_tree(scenario: Scenario) -> object:
    from scipy.spatial import cKDTree

    points = [geometry.resample(e.xyz_m[:, :2], 0.5) for e in scenario.road_map.road_edges if len(e.xyz_m) > 1]
    return cKDTree(np.concatenate(points)) if points else None


def _lane_speed(lane: Lane) -> tuple[float, bool]:
    if lane.speed_limit_mps > 0:
        return lane.speed_limit_mps, False
    return DEFAULT_SPEED_MPS.get(int(lane.lane_type), 11.176), True


def _find_crossings(kept: dict[int, Lane], opts: PlanOptions
                    ) -> tuple[list[tuple[int, int]], list[tuple[int, int, float]]]:
    """Same-level crossing pairs and grade-separated pairs (with their height difference [m])."""
    ids = sorted(kept)
    coarse = {}
    for i in ids:
        xyz = kept[i].xyz_m
        pts, index = geometry.decimate(xyz[:, :2], 1.0)
        coarse[i] = (pts, xyz[index, 2])
    boxes = np.array([[*coarse[i][0].min(axis=0), *coarse[i][0].max(axis=0)] for i in ids])  # (L, 4)
    same_level, separated = [], []
    for a_pos, a in enumerate(ids):
        overlap = ((boxes[a_pos + 1:, 0] <= boxes[a_pos, 2]) & (boxes[a_pos + 1:, 2] >= boxes[a_pos, 0])
                   & (boxes[a_pos + 1:, 1] <= boxes[a_pos, 3]) & (boxes[a_pos + 1:, 3] >= boxes[a_pos, 1]))
        for b_pos in np.flatnonzero(overlap) + a_pos + 1:
            b = ids[b_pos]
            pa, za = coarse[a]
            pb, zb = coarse[b]
            ends = np.array([pa[0], pa[-1], pb[0], pb[-1]])
            for point, ia, ib in geometry.crossings(pa, pb):
                if np.min(np.linalg.norm(ends - point, axis=1)) < 0.75:
                    continue  # lanes that meet at an end (splits, merges) do not cross
                dz = abs(np.interp(ia, np.arange(len(za)), za) - np.interp(ib, np.arange(len(zb)), zb))
                if dz > opts.grade_separation_m:
                    separated.append((a, b, float(dz)))
                else:
                    same_level.append((a, b))
                break
    return same_level, separated


def _connector_candidates(kept: dict[int, Lane], succ: dict[int, list[int]], pred: dict[int, list[int]],
                          signal_lanes: set[int], crossing: list[tuple[int, int]], opts: PlanOptions) -> set[int]:
    split_merge: set[int] = set()
    for lane_id in kept:
        if len(succ[lane_id]) >= 2:
            split_merge.update(succ[lane_id])
        if len(pred[lane_id]) >= 2:
            split_merge.update(pred[lane_id])
    split_merge = {i for i in split_merge if kept[i].length_m <= opts.max_split_connector_length_m}
    candidates = split_merge | (signal_lanes & set(kept))
    for a, b in crossing:
        candidates.update((a, b))
    return {c for c in candidates if pred[c] and succ[c]}


def _side_by_side_pairs(lanes: list[Lane], opts: PlanOptions) -> list[tuple[int, int, int]]:
    """(lane a, lane b, end) for lane starts (end 0) or ends (end 1) that lie side by side.

    Side by side: heading within 20 degrees, lateral gap 0.5 m .. ``side_by_side_lateral_m``,
    longitudinal stagger at most ``side_by_side_longitudinal_m`` and a quarter of the shorter lane
    (so the converging stubs of a cropped junction are not mistaken for a cross-section).
    """
    pairs = []
    for end in (0, 1):
        points = np.array([lane.xyz_m[-1 if end else 0, :2] for lane in lanes])  # (L, 2)
        tangents = np.array([(lane.xyz_m[-1, :2] - lane.xyz_m[-2, :2]) if end
                             else (lane.xyz_m[1, :2] - lane.xyz_m[0, :2]) for lane in lanes])  # (L, 2)
        tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-9)
        lengths = np.array([lane.length_m for lane in lanes])
        gap = points[None, :, :] - points[:, None, :]  # (L, L, 2), b - a
        longitudinal = np.abs(np.einsum("abk,ak->ab", gap, tangents))  # (L, L)
        lateral = np.abs(tangents[:, None, 0] * gap[..., 1] - tangents[:, None, 1] * gap[..., 0])  # (L, L)
        aligned = tangents @ tangents.T > np.cos(np.radians(20.0))  # (L, L)
        stagger = np.minimum(opts.side_by_side_longitudinal_m, 0.25 * np.minimum.outer(lengths, lengths))
        ok = aligned & (longitudinal <= stagger) & (lateral >= 0.5) & (lateral <= opts.side_by_side_lateral_m)
        pairs += [(lanes[i].id, lanes[j].id, end) for i, j in np.argwhere(np.triu(ok, 1))]
    return pairs


def _stagger_m(a: Lane, b: Lane, end: int) -> float:
    """[m] longitudinal distance between the starts (end 0) or ends (end 1) of two lanes, along ``a``."""
    index = -1 if end else 0
    xy = a.xyz_m[:, :2]
    tangent = (xy[-1] - xy[-2]) if end else (xy[1] - xy[0])
    tangent = tangent / max(float(np.linalg.norm(tangent)), 1e-9)
    return abs(float((b.xyz_m[index, :2] - xy[index]) @ tangent))


def _lateral_order(lanes: list[Lane]) -> list[Lane]:
    """Right-to-left order of lanes of one edge (by the offset of their mid points from the longest)."""
    if len(lanes) == 1:
        return lanes
    reference = max(lanes, key=lambda lane: lane.length_m).xyz_m[:, :2]
    offsets = []
    for lane in lanes:
        mid = geometry.point_at(lane.xyz_m[:, :2], 0.5 * lane.length_m)
        offsets.append(float(geometry.project(mid[None], reference)[2][0]))
    return [lane for _, lane in sorted(zip(offsets, lanes, strict=True), key=lambda pair: pair[0])]


def _turn(shape: np.ndarray) -> str:
    """``l``, ``r`` or ``s`` with the project's one turn threshold (``scenarios.geometry.classify_turn``);
    a U-turn counts as its side."""
    coarse, _ = geometry.decimate(shape, 2.0)
    change = geometry.polyline_turn_rad(coarse)
    if classify_turn(change) == TURN_STRAIGHT:
        return "s"
    return "l" if change > 0 else "r"


def plan_network(scenario: Scenario, opts: PlanOptions = PlanOptions()) -> NetworkPlan:
    """Plan the SUMO network of a scenario's map (see the module docstring for the steps)."""
    road_map = scenario.road_map
    dropped: list[LaneDrop] = []
    warnings: list[str] = []
    link_losses: list[tuple[int, int, str]] = []

    # 1. Usable lanes and links.
    kept = _clean_lanes(road_map.lanes, opts, dropped)
    links = all_links(scenario)
    succ: dict[int, list[int]] = {i: [] for i in kept}
    pred: dict[int, list[int]] = {i: [] for i in kept}
    for a, b in links:
        if a not in kept or b not in kept:
            continue
        gap = float(np.linalg.norm(kept[a].xyz_m[-1, :2] - kept[b].xyz_m[0, :2]))
        if gap > opts.link_tolerance_m:
            warnings.append(f"link {a}->{b}: endpoints {gap:.2f} m apart, link not kept")
            link_losses.append((a, b, f"endpoints {gap:.2f} m apart (> link_tolerance_m {opts.link_tolerance_m})"))
            continue
        succ[a].append(b)
        pred[b].append(a)
    bridges = _bridge_dropped(kept, links, succ, pred, opts)

    # 2. Crossings.
    crossing, separated = _find_crossings(kept, opts)
    for a, b, dz in separated:
        warnings.append(f"lanes {a} and {b} cross at different heights (dz = {dz:.1f} m): "
                        "kept as a grade-separated crossing without a junction")
    signal_lanes = {int(i) for i in scenario.signals.lane_ids}

    # 3. Connectors; 4. nodes (repeat while a lane has both ends in one junction).
    connectors = _connector_candidates(kept, succ, pred, signal_lanes, crossing, opts)
    self_loops: set[int] = set()
    for _ in range(len(kept) + 1):  # each round turns at least one lane into a connector
        uf = _UnionFind()
        for lane_id in kept:
            if lane_id in self_loops:
                continue
            uf.find((lane_id, 0))
            uf.find((lane_id, 1))
        for a in kept:
            for b in succ[a]:
                if a not in self_loops and b not in self_loops:
                    uf.union((a, 1), (b, 0))
        for c in connectors:
            uf.union((c, 0), (c, 1))
        for a, b in crossing:
            if a in connectors and b in connectors:
                uf.union((a, 0), (b, 0))
        junction_roots = {uf.find((c, 0)) for c in connectors}
        ordinary = [i for i in kept if i not in connectors and i not in self_loops]
        lanes_at: dict[object, set[int]] = defaultdict(set)
        for i in ordinary:
            lanes_at[uf.find((i, 0))].add(i)
            lanes_at[uf.find((i, 1))].add(i)
        for a, b, end in _side_by_side_pairs([kept[i] for i in ordinary], opts) if ordinary else []:
            ra, rb = uf.find((a, end)), uf.find((b, end))
            if (ra == rb or ra in junction_roots or rb in junction_roots
                    or lanes_at[ra] & lanes_at[rb]):  # a merge must not put both ends of a lane in one node
                continue
            uf.union(ra, rb)
            lanes_at[uf.find(ra)] = lanes_at.pop(ra) | lanes_at.pop(rb)
        loops = [i for i in ordinary if uf.find((i, 0)) == uf.find((i, 1))]
        if not loops:
            break
        for i in loops:
            if pred[i] and succ[i]:
                connectors.add(i)
            else:
                self_loops.add(i)
    else:
        raise RuntimeError("node clustering did not settle")  # cannot happen: each round shrinks 'ordinary'
    for i in sorted(self_loops):
        dropped.append(LaneDrop(i, "both ends in one junction and no through link (cannot be a SUMO edge)"))

    ordinary = [i for i in kept if i not in connectors and i not in self_loops]
    for a, b in crossing:
        if a in ordinary and b in ordinary:
            warnings.append(f"lanes {a} and {b} cross at the same height outside any junction "
                            "(no predecessor or successor to form one): SUMO will not see the conflict")

    # Node ids: junctions J<k>, plain nodes n<k>, in order of first lane id.
    root_slots: dict[object, list[tuple[int, int]]] = defaultdict(list)
    for lane_id in [*ordinary, *sorted(connectors)]:
        for end in (0, 1):
            root_slots[uf.find((lane_id, end))].append((lane_id, end))
    node_of_root: dict[object, str] = {}
    junction_count = plain_count = 0
    for root in sorted(root_slots, key=lambda r: min(root_slots[r])):
        if root in junction_roots:
            node_of_root[root] = f"J{junction_count}"
            junction_count += 1
        else:
            node_of_root[root] = f"n{plain_count}"
            plain_count += 1

    def node_of(lane_id: int, end: int) -> str:
        return node_of_root[uf.find((lane_id, end))]

    # 5. Edges.
    edge_tree = _road_edge_tree(scenario)
    by_pair: dict[tuple[str, str], list[Lane]] = defaultdict(list)
    for i in ordinary:
        by_pair[(node_of(i, 0), node_of(i, 1))].append(kept[i])
    defaults_used = 0
    edges: list[PlannedEdge] = []
    lane_to_edge: dict[int, tuple[str, int]] = {}
    for (from_node, to_node), group in sorted(by_pair.items(), key=lambda item: min(x.id for x in item[1])):
        clusters: list[list[Lane]] = []
        for lane in sorted(group, key=lambda x: -x.length_m):
            for cluster in clusters:
                if all(_stagger_m(cluster[0], lane, end) <= opts.side_by_side_longitudinal_m for end in (0, 1)):
                    cluster.append(lane)
                    break
            else:
                clusters.append([lane])
        for cluster in clusters:
            ordered = _lateral_order(cluster)
            planned = []
            for lane in ordered:
                speed, defaulted = _lane_speed(lane)
                defaults_used += defaulted
                planned.append(PlannedLane(
                    womd_id=lane.id, xy_m=lane.xyz_m[:, :2].copy(),
                    width_m=_lane_width(lane, kept, edge_tree, opts), speed_mps=speed,
                    bicycle_only=int(lane.lane_type) == int(LaneType.BIKE_LANE)))
            edge_id = f"e{ordered[0].id}"
            for index, lane in enumerate(ordered):
                lane_to_edge[lane.id] = (edge_id, index)
            edges.append(PlannedEdge(edge_id, from_node, to_node, tuple(planned), priority=2))
    if defaults_used:
        warnings.append(f"{defaults_used} lane(s) without a speed limit: type default used")

    # 6. Connections.
    connections: list[PlannedConnection] = []
    seen_pairs: set[tuple[str, int, str, int]] = set()
    unreached = set(connectors)

    def walk(path: list[int]) -> list[list[int]]:
        last = path[-1]
        if last not in connectors or last in self_loops:
            return [path]
        if len(path) - 1 > opts.max_path_connectors:
            return []
        out = []
        for nxt in succ[last]:
            if nxt not in path and nxt not in self_loops:
                out += walk([*path, nxt])
        return out

    for a in sorted(ordinary):
        for b in succ[a]:
            if b in self_loops:
                continue
            for path in walk([a, b]):
                end = path[-1]
                if end not in lane_to_edge:
                    continue
                from_edge, from_lane = lane_to_edge[a]
                to_edge, to_lane = lane_to_edge[end]
                key = (from_edge, from_lane, to_edge, to_lane)
                if key in seen_pairs:
                    warnings.append(f"link chain {path}: SUMO keeps one connection per lane pair, "
                                    "an earlier chain already joins these lanes")
                    link_losses += [(x, y, f"on chain {list(path)}: SUMO keeps one connection per lane pair "
                                     "and an earlier chain joins the same two lanes")
                                    for x, y in itertools.pairwise(path)]
                    continue
                seen_pairs.add(key)
                inner = path[1:-1]
                unreached.difference_update(inner)
                if inner:
                    shape = np.concatenate([kept[c].xyz_m[:, :2] for c in inner])
                    shape = geometry.dedupe_points(shape, 0.05)
                    limits = [kept[c].speed_limit_mps for c in inner if kept[c].speed_limit_mps > 0]
                    speed = min(limits) if limits else 0.0
                else:
                    shape, speed = np.zeros((0, 2)), 0.0
                connections.append(PlannedConnection(
                    from_edge=from_edge, from_lane=from_lane, to_edge=to_edge, to_lane=to_lane,
                    path=tuple(path), node_id=node_of(a, 1), shape_m=shape, speed_mps=speed,
                    turn=_turn(shape) if len(shape) else "s"))
    for c in sorted(unreached):
        dropped.append(LaneDrop(c, "connector on no chain from an ordinary lane to an ordinary lane"))

    # 7. Nodes with their control type (signals are added by networks.signals).
    stop_lanes = {int(i) for sign in road_map.stop_signs for i in sign.lanes}
    incoming: dict[str, set[str]] = defaultdict(set)
    for edge in edges:
        incoming[edge.to_node].add(edge.edge_id)
    stop_edges_at: dict[str, set[str]] = defaultdict(set)
    for edge in edges:
        if any(lane.womd_id in stop_lanes for lane in edge.lanes):
            stop_edges_at[edge.to_node].add(edge.edge_id)
    for conn in connections:
        if any(i in stop_lanes for i in conn.path[1:-1]):
            stop_edges_at[conn.node_id].add(conn.from_edge)
    signal_nodes = {conn.node_id for conn in connections if any(i in signal_lanes for i in conn.path)}
    nodes: list[PlannedNode] = []
    for root, node_id in node_of_root.items():
        slots = root_slots[root]
        points = np.array([kept[i].xyz_m[-1 if end else 0, :2] for i, end in slots])
        members = tuple(sorted({i for i, _ in slots if i in connectors}))
        shape = np.zeros((0, 2))
        if members:
            hull = geometry.convex_hull_mm(np.concatenate([points, *[kept[c].xyz_m[:, :2] for c in members]]))
            if len(hull) >= 3:
                shape = hull
        if node_id in signal_nodes:
            node_type = "traffic_light"
        elif stop_edges_at[node_id]:
            every = stop_edges_at[node_id] >= incoming[node_id] and len(incoming[node_id]) >= 2
            node_type = "allway_stop" if every else "priority_stop"
        elif members:
            node_type = "priority"
        else:
            node_type = ""
        nodes.append(PlannedNode(node_id, points.mean(axis=0), node_type, shape, members))
    stop_controlled = frozenset(e for node_id, es in stop_edges_at.items() for e in es
                                if node_id not in signal_nodes)
    edges = [PlannedEdge(e.edge_id, e.from_node, e.to_node, e.lanes, 1 if e.edge_id in stop_controlled else 2)
             for e in edges]
    nodes.sort(key=lambda n: (n.node_id[0], int(n.node_id[1:])))
    return NetworkPlan(
        nodes=tuple(nodes), edges=tuple(edges), connections=tuple(connections), links=tuple(links),
        lane_to_edge=lane_to_edge, connector_ids=frozenset(c for c in connectors if c not in unreached),
        dropped=tuple(sorted(dropped, key=lambda d: d.lane_id)), warnings=tuple(warnings),
        stop_controlled_edges=stop_controlled, link_losses=tuple(link_losses), bridges=bridges)
