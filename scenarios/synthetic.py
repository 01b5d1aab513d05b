"""Synthetic WOMD-style maps of the paper's four scene families, as ``Scenario`` objects.

The scenes of the paper's figures (unprotected left turn at an occluded signalised intersection,
occluded T-junction, narrow road with parked cars, consecutive intersections) are built in the same
form as real WOMD maps (../shared/womd/SCHEMA.md, "Wire-level facts"), so the WOMD writer, the SUMO
converter and the visibility code treat them like real data:

- lane centre lines about 0.5 m apart; every movement through a junction is its own connector lane
  (cubic Hermite, tangent-continuous) whose end points are the very same floats as the last point
  of its entry lane and the first point of its exit lane; approach lanes end at the stop line;
- parallel lanes with neighbour index ranges and the road lines between them, kerbs (road edges)
  along both sides of every road and around every corner, crosswalks at signalised approaches,
  stop signs on stop-controlled approaches;
- fixed-time traffic signals on the connector lanes (permissive left turns: GO), seeded offset;
- static occluders (corner buildings, parked vehicles) off the driving lanes; no agents
  (``Tracks.empty``): traffic comes from SUMO later.

Every road is an arc that starts at a junction centre (``_Road``); a junction (``_Junction``) lists
the road ends that meet there (``_ArmSpec``). Geometry in an arm's own frame is (s, lat): s metres
out from the junction centre along the road, lat metres to the left of the outward direction.
Right-hand traffic: approach lanes lie at lat > 0, exit lanes at lat < 0; lane k = 0 is next to the
centre line. Parameters come from ``np.random.default_rng([seed, index, family_code])``, so scene i
does not depend on how many scenes are made, and they are stored in ``Scenario.metadata_json``
(compact, sorted keys) together with a ``layout`` of derived lane ids (junction connector lanes,
the left-turn family's ego route and queue lane).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from scenarios import geometry
from scenarios.geometry import arc_length_m, wrap_angle_rad
from scenarios.model import (
    BoundarySegment,
    Crosswalk,
    Driveway,
    Lane,
    LaneNeighbor,
    LaneType,
    Occluder,
    RoadEdge,
    RoadEdgeType,
    RoadLine,
    RoadLineType,
    RoadMap,
    Scenario,
    SignalState,
    StopSign,
    Tracks,
    TrafficSignals,
)

FAMILIES: tuple[str, ...] = ("left_turn", "t_junction", "narrow_road", "consecutive")
GENERATOR = "riskmap.synthetic/1"
NUM_STEPS = 91  # WOMD motion set: 11 past + 80 future steps
CURRENT_INDEX = 10
DT_S = 0.1  # [s]
POINT_SPACING_M = 0.5  # [m], WOMD polyline sampling
STRAIGHT_LIMIT_RAD = geometry.STRAIGHT_LIMIT_RAD  # |turn angle| below this is a straight movement
OPEN_SECTOR_RAD = math.radians(150.0)  # sectors wider than this get a straight kerb, no corner
PARKED_GAP_M = 0.4  # [m], parked car to the outer lane edge


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------


def _timestamps_s() -> np.ndarray:
    """(T,) float64 [s], 0.0 .. 9.0 at 10 Hz (each the double nearest to k / 10)."""
    return np.arange(NUM_STEPS) / round(1.0 / DT_S)


def _samples(s0: float, s1: float, spacing_m: float = POINT_SPACING_M) -> np.ndarray:
    """(N,) float64, s0..s1 (both included) in equal steps of at most ``spacing_m``."""
    n = max(1, math.ceil(abs(s1 - s0) / spacing_m - 1e-9))
    return np.linspace(s0, s1, n + 1)


def _unit(angle_rad: float) -> np.ndarray:
    return np.array([math.cos(angle_rad), math.sin(angle_rad)])


def _wrap(angle_rad: float) -> float:
    """Angle in [-pi, pi)."""
    return float(wrap_angle_rad(angle_rad))


def _xyz(xy: np.ndarray) -> np.ndarray:
    """(P, 2) -> (P, 3) float64 with z = 0."""
    return np.column_stack([xy, np.zeros(len(xy))])


def _curve(p0: np.ndarray, t0: np.ndarray, p1: np.ndarray, t1: np.ndarray, corner: bool = True,
           max_tangent_m: float = math.inf, spacing_m: float = POINT_SPACING_M) -> np.ndarray:
    """(P, 2) float64: tangent-continuous curve p0 -> p1 with unit end tangents, resampled by arc length.

    A ``corner`` turn by alpha whose tangent lines meet at X, u metres ahead of p0 and v metres
    behind p1, runs straight towards X, then along a cubic Hermite arc with tangent points
    t = min(u, v, ``max_tangent_m``) from X (end tangents 4 tan(alpha/4) / tan(alpha/2) * t: the
    Bezier handles of a circular arc), then straight to p1; so it stays inside the corner and a
    small ``max_tangent_m`` hugs it. Other curves (straight movements, which may bend a little)
    are one Hermite with chord-long tangents (a straight line for alpha = 0). The first and last
    points are ``p0`` and ``p1`` themselves (bit-exact), so links stay point-exact.
    """
    alpha = abs(_wrap(math.atan2(t1[1], t1[0]) - math.atan2(t0[1], t0[0])))
    q0, q1 = p0, p1
    scale = float(np.linalg.norm(p1 - p0))
    if corner and alpha > math.radians(10.0):
        u, v = np.linalg.solve(np.column_stack([t0, t1]), p1 - p0)  # p0 + u t0 = X = p1 - v t1
        if u > 0 and v > 0:
            t = min(float(u), float(v), max_tangent_m)
            q0, q1 = p0 + (u - t) * t0, p1 - (v - t) * t1
            scale = 4.0 * math.tan(alpha / 4.0) / math.tan(alpha / 2.0) * t
    u = np.linspace(0.0, 1.0, 1025)[:, None]
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    arc = h00 * q0 + h10 * scale * t0 + h01 * q1 + h11 * scale * t1  # (1025, 2)
    dense = np.concatenate([p0[None], arc, p1[None]])
    length = arc_length_m(dense)
    n = max(1, round(length[-1] / spacing_m))
    target = np.linspace(0.0, length[-1], n + 1)
    points = np.column_stack([np.interp(target, length, dense[:, k]) for k in range(2)])
    points[0], points[-1] = p0, p1
    return points


def _inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(N,) bool: which of (N, 2) points lie inside the (P, 2) polygon (even-odd rule)."""
    x, y = points[:, 0:1], points[:, 1:2]  # (N, 1)
    px, py = polygon[:, 0], polygon[:, 1]
    qx, qy = np.roll(px, -1), np.roll(py, -1)
    straddles = (py > y) != (qy > y)  # (N, P)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = px + (y - py) * (qx - px) / (qy - py)
    return (np.count_nonzero(straddles & (x < x_cross), axis=1) % 2) == 1


def _distances(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """(N, S) float64 [m] from (N, 2) points to (S, 2, 2) segments."""
    start, direction = segments[:, 0], segments[:, 1] - segments[:, 0]  # (S, 2)
    rel = points[:, None, :] - start[None]  # (N, S, 2)
    t = np.einsum("nsk,sk->ns", rel, direction) / np.maximum((direction**2).sum(axis=1), 1e-12)
    return np.linalg.norm(rel - np.clip(t, 0.0, 1.0)[..., None] * direction[None], axis=2)


def _ccw(polygon: np.ndarray) -> np.ndarray:
    """(P, 2) polygon in counter-clockwise order (positive signed area)."""
    x, y = polygon[:, 0], polygon[:, 1]
    area2 = float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    return polygon if area2 > 0 else polygon[::-1].copy()


# --------------------------------------------------------------------------------------------
# Network specification: roads (arcs out of a junction) and junctions
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Road:
    """A road: an arc of constant curvature from ``start_xy``; d > 0 is left of its direction."""

    start_xy: tuple[float, float]  # [m], a junction centre
    heading_rad: float  # at the start, CCW from +x
    curvature_per_m: float  # [1/m], > 0 turns left
    length_m: float
    lanes_fwd: int  # lanes along the road direction (right of the centre line)
    lanes_bwd: int  # lanes against it (left of the centre line)
    lane_width_m: float
    speed_limit_mph: float
    shoulder_left_m: float = 0.0  # parking strip between the outer lane and the kerb, d > 0 side
    shoulder_right_m: float = 0.0  # same on the d < 0 side
    centre_line: RoadLineType = RoadLineType.SOLID_DOUBLE_YELLOW

    def points(self, s: np.ndarray, d: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) float64 [m] points at arc length ``s`` and left offset ``d``; (N,) heading [rad]."""
        s = np.asarray(s, np.float64)
        heading = self.heading_rad + self.curvature_per_m * s
        x0, y0 = self.start_xy
        if abs(self.curvature_per_m) < 1e-12:
            x = x0 + s * math.cos(self.heading_rad)
            y = y0 + s * math.sin(self.heading_rad)
        else:
            x = x0 + (np.sin(heading) - math.sin(self.heading_rad)) / self.curvature_per_m
            y = y0 - (np.cos(heading) - math.cos(self.heading_rad)) / self.curvature_per_m
        xy = np.column_stack([x - d * np.sin(heading), y + d * np.cos(heading)])
        return xy, heading

    def extent_m(self, side: int) -> float:
        """[m] from the centre line to the kerb on side +1 (d > 0) or -1 (d < 0)."""
        if side > 0:
            return self.lanes_bwd * self.lane_width_m + self.shoulder_left_m
        return self.lanes_fwd * self.lane_width_m + self.shoulder_right_m


@dataclass(frozen=True)
class _ArmSpec:
    """One road end at a junction: ``at_start`` when the road starts there (else it ends there)."""

    road: int
    at_start: bool = True
    stop: bool = False  # a stop sign controls the approach
    left_only: bool = False  # the innermost approach lane is an exclusive left-turn lane


@dataclass(frozen=True)
class SignalProgram:
    """Fixed-time two-group signal program; group A are the arms on the first arm's axis."""

    green_s: tuple[float, float]  # [s], group A, group B
    yellow_s: float
    all_red_s: float
    offset_s: float  # [s], cycle time at t = 0

    def states(self, group: int, t_s: np.ndarray) -> np.ndarray:
        """(T,) int8 SignalState of ``group`` (0 = A, 1 = B) at times ``t_s``."""
        inter = self.yellow_s + self.all_red_s
        cycle = self.green_s[0] + self.green_s[1] + 2 * inter
        start = 0.0 if group == 0 else self.green_s[0] + inter
        tau = (t_s + self.offset_s - start) % cycle
        green = self.green_s[group]
        return np.where(tau < green, SignalState.GO,
                        np.where(tau < green + self.yellow_s, SignalState.CAUTION,
                                 SignalState.STOP)).astype(np.int8)


@dataclass(frozen=True)
class _Junction:
    """Where arms meet. ``corner_radius_m``: [m] the kerb fillets' tangent points lie this far from
    where the two kerbs would meet (the fillet radius at a right-angle corner)."""

    centre_xy: tuple[float, float]
    arms: tuple[_ArmSpec, ...]
    corner_radius_m: float
    program: SignalProgram | None = None  # signalised when set
    crosswalk_width_m: float = 0.0  # crosswalks on every arm when > 0


@dataclass
class _Arm:
    """An arm's derived geometry (arm frame: s out from the centre, lat to the left)."""

    spec: _ArmSpec
    road: _Road
    angle_rad: float  # outward direction at the centre
    h_left_m: float  # kerb offset on the approach side
    h_right_m: float  # kerb offset on the exit side
    n_in: int
    n_out: int
    m_left_m: float = 0.0  # where the kerb leaves the arm for the corner, left side
    m_right_m: float = 0.0
    r_m: float = 0.0  # stop line: approach lanes end and exit lanes start here
    approach: list[int] = field(default_factory=list)  # lane ids, innermost first
    exits: list[int] = field(default_factory=list)

    def points(self, s: np.ndarray, lat: float) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) points at arm-frame (s, lat); (N,) outward heading [rad]."""
        s = np.asarray(s, np.float64)
        if self.spec.at_start:
            return self.road.points(s, lat)
        xy, heading = self.road.points(self.road.length_m - s, -lat)
        return xy, heading + math.pi

    def polygon(self, s0: float, s1: float, lat0: float, lat1: float) -> np.ndarray:
        """(P, 2) ccw polygon of the arm-frame box [s0, s1] x [lat0, lat1], edges following the road."""
        s = _samples(s0, s1, 2.0)
        inner, _ = self.points(s, lat0)
        outer, _ = self.points(s[::-1], lat1)
        return _ccw(np.concatenate([inner, outer]))


def _arms(roads: list[_Road], junction: _Junction) -> list[_Arm]:
    """Arm geometry in spec order, with kerb corner starts and stop lines.

    For the sector between arm a and the next arm b counter-clockwise (gap phi), a's left kerb
    meets b's right kerb at s_a = (h_b + h_a cos phi) / sin phi along a (straight-arm
    approximation); the corner fillet starts ``corner_radius_m`` further out. Sectors wider than
    ``OPEN_SECTOR_RAD`` have no corner (the kerb runs straight across). The stop line lies beyond
    both corners and, at signalised junctions, beyond the crosswalk.
    """
    arms = []
    for spec in junction.arms:
        road = roads[spec.road]
        if spec.at_start:
            angle = road.heading_rad
            left, right, n_in, n_out = road.extent_m(+1), road.extent_m(-1), road.lanes_bwd, road.lanes_fwd
        else:
            angle = road.heading_rad + road.curvature_per_m * road.length_m + math.pi
            left, right, n_in, n_out = road.extent_m(-1), road.extent_m(+1), road.lanes_fwd, road.lanes_bwd
        arms.append(_Arm(spec, road, angle % (2 * math.pi), left, right, n_in, n_out))
    order = sorted(range(len(arms)), key=lambda i: arms[i].angle_rad)
    radius = junction.corner_radius_m
    for k, i in enumerate(order):
        a, b = arms[i], arms[order[(k + 1) % len(order)]]
        gap = (b.angle_rad - a.angle_rad) % (2 * math.pi) or 2 * math.pi
        if gap > OPEN_SECTOR_RAD:
            a.m_left_m, b.m_right_m = radius, radius
            continue
        s_a = (b.h_right_m + a.h_left_m * math.cos(gap)) / math.sin(gap)
        s_b = (a.h_left_m + b.h_right_m * math.cos(gap)) / math.sin(gap)
        a.m_left_m, b.m_right_m = max(s_a, 0.0) + radius, max(s_b, 0.0) + radius
    for arm in arms:
        mouth = max(arm.m_left_m, arm.m_right_m)
        if junction.crosswalk_width_m > 0:
            arm.r_m = mouth + 0.5 + junction.crosswalk_width_m + 1.0
        else:
            arm.r_m = mouth + (1.0 if arm.spec.stop else 0.5)
    return arms


def _sorted_by_angle(arms: list[_Arm]) -> list[_Arm]:
    return sorted(arms, key=lambda arm: arm.angle_rad)


def _turn(a: _Arm, b: _Arm) -> str | None:
    """Movement from arm a's approach into arm b: straight, left, right, or None (U-turn)."""
    delta = _wrap(b.angle_rad - (a.angle_rad + math.pi))
    if abs(delta) < STRAIGHT_LIMIT_RAD:
        return "straight"
    if abs(delta) > math.radians(150.0):
        return None
    return "left" if delta > 0 else "right"


def _movements(a: _Arm, targets: list[tuple[_Arm, str]]) -> list[tuple[int, _Arm, int, str]]:
    """(approach lane k, exit arm, exit lane j, turn) for every connector of approach arm ``a``."""
    left_only = a.spec.left_only and a.n_in > 1
    through = list(range(1 if left_only else 0, a.n_in))
    out = []
    for b, turn in targets:
        if turn == "left":
            out.append((0, b, 0, turn))
        elif turn == "right":
            out.append((a.n_in - 1, b, b.n_out - 1, turn))
        else:
            shift = max(0, b.n_out - len(through))
            out += [(k, b, min(i + shift, b.n_out - 1), turn) for i, k in enumerate(through)]
    return out


# --------------------------------------------------------------------------------------------
# Network builder
# --------------------------------------------------------------------------------------------


@dataclass
class _LaneDraft:
    id: int
    xyz: np.ndarray
    speed_limit_mph: float
    entry: list[int] = field(default_factory=list)
    exit: list[int] = field(default_factory=list)
    left_neighbors: list[LaneNeighbor] = field(default_factory=list)
    right_neighbors: list[LaneNeighbor] = field(default_factory=list)
    left_boundaries: list[BoundarySegment] = field(default_factory=list)
    right_boundaries: list[BoundarySegment] = field(default_factory=list)

    def freeze(self) -> Lane:
        return Lane(id=self.id, xyz_m=self.xyz, lane_type=LaneType.SURFACE_STREET,
                    speed_limit_mph=self.speed_limit_mph,
                    entry_lanes=np.asarray(self.entry, np.int64), exit_lanes=np.asarray(self.exit, np.int64),
                    left_neighbors=tuple(self.left_neighbors), right_neighbors=tuple(self.right_neighbors),
                    left_boundaries=tuple(self.left_boundaries),
                    right_boundaries=tuple(self.right_boundaries))


class _Network:
    """Lanes, lines, kerbs, signs, crosswalks and signals of roads and junctions; ids in build order."""

    def __init__(self, roads: list[_Road], junctions: list[_Junction]) -> None:
        self.roads, self.junctions = roads, junctions
        self._next_id = 1
        self.lanes: dict[int, _LaneDraft] = {}
        self.road_lines: list[RoadLine] = []
        self.road_edges: list[RoadEdge] = []
        self.stop_signs: list[StopSign] = []
        self.crosswalks: list[Crosswalk] = []
        self.connectors: list[list[int]] = [[] for _ in junctions]
        self.arms = [_arms(roads, junction) for junction in junctions]
        self.ends: dict[int, dict[bool, _Arm]] = {}  # road -> at_start -> arm
        for arms in self.arms:
            for arm in arms:
                if arm.spec.at_start in self.ends.get(arm.spec.road, {}):
                    raise ValueError(f"road {arm.spec.road}: two junctions claim the same end")
                self.ends.setdefault(arm.spec.road, {})[arm.spec.at_start] = arm
        self.kerb_s: dict[tuple[int, int], tuple[float, float]] = {}  # (road, side) -> road-frame s range
        self.buildings_s: dict[tuple[int, int], list[tuple[float, float]]] = {}  # same, taken by buildings
        self.signal_lanes: list[int] = []
        self.signal_states: list[np.ndarray] = []
        for index in range(len(roads)):
            self._road(index)
        for index in range(len(junctions)):
            self._junction(index)

    def new_id(self) -> int:
        self._next_id += 1
        return self._next_id - 1

    def s_max(self, arm: _Arm) -> float:
        """[m] of arm-frame s that belongs to this arm's junction (half a road between two)."""
        ends = self.ends[arm.spec.road]
        return arm.road.length_m / 2 if len(ends) == 2 else arm.road.length_m

    def _road(self, index: int) -> None:
        road = self.roads[index]
        ends = self.ends.get(index, {})
        if True not in ends:
            raise ValueError(f"road {index}: does not start at a junction")
        start, end = ends[True], ends.get(False)
        s_lo, s_hi = start.r_m, road.length_m - (end.r_m if end else 0.0)
        if s_hi - s_lo < 2.0:
            raise ValueError(f"road {index}: {road.length_m:.1f} m is too short for its junction mouths")
        s = _samples(s_lo, s_hi)
        w = road.lane_width_m

        def line(d: float, line_type: RoadLineType) -> int:
            feature = RoadLine(self.new_id(), _xyz(road.points(s, d)[0]), line_type)
            self.road_lines.append(feature)
            return feature.id

        centre = line(0.0, road.centre_line)
        for side, count, shoulder in ((-1, road.lanes_fwd, road.shoulder_right_m),
                                      (+1, road.lanes_bwd, road.shoulder_left_m)):
            along = s if side < 0 else s[::-1]
            drafts = [_LaneDraft(self.new_id(), _xyz(road.points(along, side * (k + 0.5) * w)[0]),
                                 road.speed_limit_mph) for k in range(count)]
            last = len(s) - 1
            separators = [line(side * (k + 1) * w, RoadLineType.BROKEN_SINGLE_WHITE)
                          for k in range(count - 1)]
            edge_line = line(side * count * w, RoadLineType.SOLID_SINGLE_WHITE) if shoulder > 0 else None
            kerb_d = side * road.extent_m(side)
            kerb_lo = start.m_right_m if side < 0 else start.m_left_m
            kerb_hi = road.length_m - ((end.m_left_m if side < 0 else end.m_right_m) if end else 0.0)
            kerb = RoadEdge(self.new_id(), _xyz(road.points(_samples(kerb_lo, kerb_hi), kerb_d)[0]),
                            RoadEdgeType.BOUNDARY)
            self.road_edges.append(kerb)
            self.kerb_s[(index, side)] = (kerb_lo, kerb_hi)
            for k, draft in enumerate(drafts):
                left = centre if k == 0 else separators[k - 1]
                left_type = road.centre_line if k == 0 else RoadLineType.BROKEN_SINGLE_WHITE
                draft.left_boundaries.append(BoundarySegment(0, last, left, left_type))
                if k < count - 1:
                    right, right_type = separators[k], RoadLineType.BROKEN_SINGLE_WHITE
                elif edge_line is not None:
                    right, right_type = edge_line, RoadLineType.SOLID_SINGLE_WHITE
                else:
                    right, right_type = kerb.id, RoadLineType.UNKNOWN
                draft.right_boundaries.append(BoundarySegment(0, last, right, right_type))
                if k > 0:
                    between = (BoundarySegment(0, last, separators[k - 1], RoadLineType.BROKEN_SINGLE_WHITE),)
                    draft.left_neighbors.append(LaneNeighbor(drafts[k - 1].id, 0, last, 0, last, between))
                    drafts[k - 1].right_neighbors.append(LaneNeighbor(draft.id, 0, last, 0, last, between))
                self.lanes[draft.id] = draft
            ids = [draft.id for draft in drafts]
            # forward lanes (side -1) leave the start junction and approach the end junction
            (start.exits if side < 0 else start.approach).extend(ids)
            if end is not None:
                (end.approach if side < 0 else end.exits).extend(ids)

    def _junction(self, index: int) -> None:
        junction, arms = self.junctions[index], self.arms[index]
        t_s = _timestamps_s()
        groups = _signal_groups(arms)
        for a in arms:
            targets = [(b, kind) for b in arms if b is not a and (kind := _turn(a, b)) is not None]
            _, heading_a = a.points([a.r_m], 0.0)
            for k, b, j, turn in _movements(a, targets):
                lane_in, lane_out = self.lanes[a.approach[k]], self.lanes[b.exits[j]]
                _, heading_b = b.points([b.r_m], 0.0)
                t0, t1 = -_unit(heading_a[0]), _unit(heading_b[0])
                max_tangent = math.inf
                if turn == "right":  # follow the kerb corner: concentric with its fillet, `offset` inside
                    w = a.road.lane_width_m
                    offset = min(a.h_left_m - (k + 0.5) * w, b.h_right_m - (j + 0.5) * b.road.lane_width_m)
                    half_turn = abs(_wrap(math.atan2(t1[1], t1[0]) - math.atan2(t0[1], t0[0]))) / 2
                    max_tangent = junction.corner_radius_m + offset * math.tan(half_turn)
                xy = _curve(lane_in.xyz[-1, :2], t0, lane_out.xyz[0, :2], t1, turn != "straight", max_tangent)
                xyz = _xyz(xy)
                xyz[0], xyz[-1] = lane_in.xyz[-1], lane_out.xyz[0]
                draft = _LaneDraft(self.new_id(), xyz, min(lane_in.speed_limit_mph, lane_out.speed_limit_mph),
                                   entry=[lane_in.id], exit=[lane_out.id])
                lane_in.exit.append(draft.id)
                lane_out.entry.append(draft.id)
                self.lanes[draft.id] = draft
                self.connectors[index].append(draft.id)
                if junction.program is not None:
                    self.signal_lanes.append(draft.id)
                    self.signal_states.append(junction.program.states(groups[id(a)], t_s))
        ordered = _sorted_by_angle(arms)
        for k, a in enumerate(ordered):
            b = ordered[(k + 1) % len(ordered)]
            p0, h0 = a.points([a.m_left_m], a.h_left_m)
            p1, h1 = b.points([b.m_right_m], -b.h_right_m)
            corner = _curve(p0[0], -_unit(h0[0]), p1[0], _unit(h1[0]))
            self.road_edges.append(RoadEdge(self.new_id(), _xyz(corner), RoadEdgeType.BOUNDARY))
        for a in arms:
            if a.spec.stop:
                position, _ = a.points([a.r_m], a.h_left_m + 0.5)
                self.stop_signs.append(StopSign(self.new_id(), np.asarray(a.approach, np.int64),
                                                _xyz(position)[0]))
            if junction.crosswalk_width_m > 0:
                s0 = max(a.m_left_m, a.m_right_m) + 0.5
                s1 = s0 + junction.crosswalk_width_m
                corners = [a.points([s], lat)[0][0] for s, lat in ((s0, -a.h_right_m), (s1, -a.h_right_m),
                                                                    (s1, a.h_left_m), (s0, a.h_left_m))]
                self.crosswalks.append(Crosswalk(self.new_id(), _xyz(_ccw(np.stack(corners)))))

    def signals(self) -> TrafficSignals:
        if not self.signal_lanes:
            return TrafficSignals.empty(NUM_STEPS)
        stop_points = np.stack([self.lanes[i].xyz[0] for i in self.signal_lanes])
        state = np.stack(self.signal_states, axis=1)  # (T, S)
        return TrafficSignals(np.asarray(self.signal_lanes, np.int64), state,
                              np.ones(state.shape, bool), stop_points)

    def occluder(self, polygon: np.ndarray, height_m: float, kind: str) -> Occluder:
        return Occluder(self.new_id(), _ccw(polygon), round(height_m, 3), kind)

    @cached_property
    def _segments(self) -> tuple[np.ndarray, np.ndarray]:
        """(S, 2, 2) lane and (E, 2, 2) road-edge segments [m] of the finished network."""
        def stack(polylines: list[np.ndarray]) -> np.ndarray:
            return np.concatenate([np.stack([xy[:-1, :2], xy[1:, :2]], axis=1)
                                   for xy in polylines if len(xy) > 1])
        return (stack([lane.xyz for lane in self.lanes.values()]),
                stack([edge.xyz_m for edge in self.road_edges]))

    def clearance_m(self, polygon: np.ndarray, reach_m: float = 12.0) -> tuple[float, float]:
        """[m] from a (P, 2) polygon to the nearest lane centre line and kerb (inf beyond ``reach_m``)."""
        edges = np.stack([polygon, np.roll(polygon, -1, axis=0)], axis=1)  # (P, 2, 2)
        lo, hi = polygon.min(axis=0) - reach_m, polygon.max(axis=0) + reach_m
        out = []
        for segments in self._segments:
            near = segments[np.all((segments.max(axis=1) >= lo) & (segments.min(axis=1) <= hi), axis=1)]
            if not len(near):
                out.append(math.inf)
                continue
            ends = near.reshape(-1, 2)
            if _inside(ends, polygon).any():
                out.append(0.0)
                continue
            out.append(float(min(_distances(polygon, near).min(), _distances(ends, edges).min())))
        return out[0], out[1]


def _signal_groups(arms: list[_Arm]) -> dict[int, int]:
    """id(arm) -> 0 for the first arm and the arm most nearly opposite it, 1 for the others."""
    first = arms[0]
    opposite = min(arms[1:], key=lambda arm: abs(abs(_wrap(arm.angle_rad - first.angle_rad)) - math.pi))
    group_a = {id(first)}
    if abs(abs(_wrap(opposite.angle_rad - first.angle_rad)) - math.pi) < STRAIGHT_LIMIT_RAD:
        group_a.add(id(opposite))
    return {id(arm): 0 if id(arm) in group_a else 1 for arm in arms}


# --------------------------------------------------------------------------------------------
# Occluders and driveways placed along arms and roads
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BuildingSize:
    """A corner building: length along the arm, depth away from it, height [m]."""

    length_m: float
    depth_m: float
    height_m: float


def _corner_building(net: _Network, arm: _Arm, next_arm: _Arm, setback_m: float,
                     size: BuildingSize) -> Occluder | None:
    """The building on ``arm``'s left in the corner towards ``next_arm``, ``setback_m`` off both kerbs.

    Its face along the arm follows the kerb at the setback; its near end starts where it clears
    ``next_arm``'s kerb by the setback for straight arms, and moves out in 0.5 m steps until the
    whole outline clears every kerb by 0.95 setback and every lane by half a lane width + 0.2 m
    (curved arms, corner fillets). None when the sector is open or the arm is too short.
    """
    gap = (next_arm.angle_rad - arm.angle_rad) % (2 * math.pi)
    if gap > OPEN_SECTOR_RAD or gap <= 0:
        return None
    lat0 = arm.h_left_m + setback_m
    lat1 = lat0 + size.depth_m
    s0 = max((next_arm.h_right_m + setback_m + lat * math.cos(gap)) / math.sin(gap) for lat in (lat0, lat1))
    s0 = max(s0, 0.5)
    lane_clearance = 0.5 * max(arm.road.lane_width_m, next_arm.road.lane_width_m) + 0.2
    while True:
        s1 = min(s0 + size.length_m, net.s_max(arm) - 1.0)
        if s1 - s0 < 4.0:
            return None
        polygon = arm.polygon(s0, s1, lat0, lat1)
        to_lanes, to_kerbs = net.clearance_m(polygon)
        if to_lanes >= lane_clearance and to_kerbs >= 0.95 * setback_m:
            break
        s0 += 0.5
    length = arm.road.length_m
    side, span = (1, (s0, s1)) if arm.spec.at_start else (-1, (length - s1, length - s0))
    net.buildings_s.setdefault((arm.spec.road, side), []).append(span)
    return net.occluder(polygon, size.height_m, "building")


def _corner_buildings(net: _Network, junction: int, setback_m: float,
                      sizes: tuple[BuildingSize, ...]) -> list[Occluder]:
    """One building per closed corner of ``junction`` (corners in CCW order from the smallest angle)."""
    ordered = _sorted_by_angle(net.arms[junction])
    out = []
    for k, arm in enumerate(ordered):
        building = _corner_building(net, arm, ordered[(k + 1) % len(ordered)], setback_m,
                                    sizes[k % len(sizes)])
        if building is not None:
            out.append(building)
    return out


def _is_free(s0: float, s1: float, blocked: list[tuple[float, float]]) -> bool:
    """Whether [s0, s1] overlaps none of the ``blocked`` ranges."""
    return not any(b0 < s1 and s0 < b1 for b0, b1 in blocked)


def _parked_cars(net: _Network, road_index: int, side: int, density: float, rng: np.random.Generator,
                 blocked: list[tuple[float, float]] = ()) -> list[Occluder]:
    """Parked vehicles in the parking strip on ``side`` of a road, clear of the corners and ``blocked``.

    Slots are filled front to back with probability ``density``; a car is 4.2-5.2 m x 1.75-1.95 m,
    ``PARKED_GAP_M`` off the outer lane edge.
    """
    road = net.roads[road_index]
    shoulder = road.shoulder_left_m if side > 0 else road.shoulder_right_m
    lanes = road.lanes_bwd if side > 0 else road.lanes_fwd
    kerb_lo, kerb_hi = net.kerb_s[(road_index, side)]
    s, end = kerb_lo + 1.0 + rng.uniform(0.0, 2.0), kerb_hi - 1.0
    out = []
    while True:
        length, width = rng.uniform(4.2, 5.2), rng.uniform(1.75, 1.95)
        park = rng.random() < density
        if s + length > end:
            break
        if park and width + PARKED_GAP_M <= shoulder - 0.05 and _is_free(s, s + length, blocked):
            d0 = side * (lanes * road.lane_width_m + PARKED_GAP_M)
            d1 = d0 + side * width
            corners = np.array([[s, d0], [s + length, d0], [s + length, d1], [s, d1]])
            xy = np.concatenate([road.points(corners[i:i + 1, 0], corners[i, 1])[0] for i in range(4)])
            height = rng.uniform(1.45, 1.9)
            if net.clearance_m(xy)[0] >= 0.5 * road.lane_width_m + 0.1:
                out.append(net.occluder(xy, height, "parked_vehicle"))
        s += length + rng.uniform(0.8, 3.0)
    return out


def _driveways(net: _Network, road_index: int, side: int, count: int, rng: np.random.Generator,
               keep_out_m: float) -> tuple[list[Driveway], list[tuple[float, float]]]:
    """Up to ``count`` driveways across the kerb on ``side``, clear of buildings and of each other.

    Returns the ``Driveway`` features and their road-frame s ranges (kept free of parked cars).
    """
    road = net.roads[road_index]
    kerb_lo, kerb_hi = net.kerb_s[(road_index, side)]
    lo, hi = kerb_lo + keep_out_m, kerb_hi - keep_out_m
    out, taken = [], []
    buildings = net.buildings_s.get((road_index, side), [])
    for _ in range(count):
        width = rng.uniform(3.0, 5.0)
        s0 = rng.uniform(lo, hi - width) if hi - lo > width else None
        if s0 is None or not _is_free(s0 - 2.0, s0 + width + 2.0, taken + buildings):
            continue
        kerb = road.extent_m(side)
        xy, _ = road.points(np.array([s0, s0 + width]), side * (kerb - 0.3))
        far, _ = road.points(np.array([s0 + width, s0]), side * (kerb + 4.0))
        out.append(Driveway(net.new_id(), _xyz(_ccw(np.concatenate([xy, far])))))
        taken.append((s0, s0 + width))
    return out, taken


# --------------------------------------------------------------------------------------------
# Parameters: one frozen dataclass per family, sampled from the scene's own generator
# --------------------------------------------------------------------------------------------


def _uniform(rng: np.random.Generator, lo: float, hi: float, digits: int = 3) -> float:
    return round(float(rng.uniform(lo, hi)), digits)


def _pick(rng: np.random.Generator, options: tuple) -> object:
    return options[int(rng.integers(len(options)))]


def _curvature(rng: np.random.Generator) -> float:
    """[1/m], mild arcs (radius >= 250 m) or straight."""
    return 0.0 if rng.random() < 0.3 else _uniform(rng, -0.004, 0.004, 5)


def _buildings(rng: np.random.Generator, n: int, length: tuple[float, float], depth: tuple[float, float],
               height: tuple[float, float]) -> tuple[BuildingSize, ...]:
    return tuple(BuildingSize(_uniform(rng, *length), _uniform(rng, *depth), _uniform(rng, *height))
                 for _ in range(n))


def _program(rng: np.random.Generator) -> SignalProgram:
    green = (_uniform(rng, 15.0, 35.0, 1), _uniform(rng, 15.0, 35.0, 1))
    yellow, all_red = _uniform(rng, 3.0, 4.5, 1), _uniform(rng, 1.0, 2.0, 1)
    cycle = green[0] + green[1] + 2 * (yellow + all_red)
    return SignalProgram(green, yellow, all_red, _uniform(rng, 0.0, cycle, 1))


@dataclass(frozen=True)
class LeftTurnParams:
    """Unprotected left turn at a signalised 4-way junction (arms: 0 ego approach, 2 opposite)."""

    occlusion_variant: str  # "buildings", "queue" (opposite left-turn queue) or "buildings_and_queue"
    map_rotation_deg: float
    approach_angles_deg: tuple[float, ...]  # outward arm directions before rotation, arms 0..3
    curvature_per_m: tuple[float, ...]  # [1/m] per arm
    through_lanes: tuple[int, int]  # per direction, main axis (arms 0, 2) and cross axis (1, 3)
    left_turn_lane: tuple[bool, ...]  # exclusive left-turn lane per arm
    lane_width_m: float
    speed_limit_mph: tuple[float, float]  # main, cross
    arm_length_m: tuple[float, ...]
    corner_radius_m: float
    crosswalk_width_m: float
    occluder_setback_m: float
    buildings: tuple[BuildingSize, ...]  # per corner; empty without buildings
    signal: SignalProgram


@dataclass(frozen=True)
class TJunctionParams:
    """A side road joining a main road at a stop sign, hidden by buildings and/or parked cars."""

    occlusion_variant: str  # "buildings", "parked_cars" or "buildings_and_parked_cars"
    map_rotation_deg: float
    side_road_angle_deg: float  # outward, before rotation; main road arms at 0 and 180
    curvature_per_m: tuple[float, float, float]  # main east, main west, side
    main_lanes: int  # per direction
    lane_width_m: float
    speed_limit_mph: tuple[float, float]  # main, side
    arm_length_m: tuple[float, float, float]
    corner_radius_m: float
    parking_width_m: float  # main road: on the side-road side; side road: both sides
    parking_density: float
    occluder_setback_m: float
    buildings: tuple[BuildingSize, ...]


@dataclass(frozen=True)
class NarrowRoadParams:
    """A narrow two-way road with parked cars, stop-controlled side streets and driveways."""

    map_rotation_deg: float
    junction_spacing_m: tuple[float, ...]  # between consecutive side streets along the main road
    side_road_angles_deg: tuple[float, ...]  # outward, before rotation; main road along 0 / 180 deg
    curvature_per_m: tuple[float, ...]  # west end, east end, then each side street
    end_length_m: tuple[float, float]  # west and east dead-end pieces
    side_road_length_m: tuple[float, ...]
    lane_width_m: float
    speed_limit_mph: tuple[float, float]  # main, side
    corner_radius_m: float
    parking_width_m: float
    parking_density: float
    driveways_per_side: int
    occluder_setback_m: float
    buildings: tuple[BuildingSize, ...]


@dataclass(frozen=True)
class ConsecutiveParams:
    """Two junctions in a row on a main road, each signalised or stop-controlled."""

    map_rotation_deg: float
    junction_spacing_m: float  # centre to centre
    controls: tuple[str, str]  # "signal", "two_way_stop" or "all_way_stop" per junction
    approach_angles_deg: tuple[tuple[float, ...], tuple[float, ...]]  # outward, before rotation
    curvature_per_m: tuple[float, ...]  # dead-end arms in build order
    main_lanes: int
    cross_lanes: int
    lane_width_m: float
    speed_limit_mph: tuple[float, float]  # main, cross
    arm_length_m: float
    corner_radius_m: float
    crosswalk_width_m: float
    occluder_setback_m: float
    buildings: tuple[BuildingSize, ...]
    signals: tuple[SignalProgram | None, SignalProgram | None]


# --------------------------------------------------------------------------------------------
# Families
# --------------------------------------------------------------------------------------------

_Built = tuple[_Network, list[Occluder], list[Driveway], dict]


def _left_turn(rng: np.random.Generator, overrides: dict | None = None) -> tuple[LeftTurnParams, _Built]:
    variant = str(_pick(rng, ("buildings", "queue", "buildings_and_queue")))
    main, cross = int(rng.integers(1, 3)), int(rng.integers(1, 3))
    queue = variant != "buildings"
    main_left = queue or bool(rng.random() < 0.5)
    cross_left = bool(rng.random() < 0.3)
    params = LeftTurnParams(
        occlusion_variant=variant,
        map_rotation_deg=_uniform(rng, 0.0, 360.0, 2),
        approach_angles_deg=(0.0, _uniform(rng, 75.0, 105.0, 2), _uniform(rng, 172.0, 188.0, 2),
                             _uniform(rng, 255.0, 285.0, 2)),
        curvature_per_m=tuple(_curvature(rng) for _ in range(4)),
        through_lanes=(main, cross),
        left_turn_lane=(main_left, cross_left, main_left, cross_left),
        lane_width_m=_uniform(rng, 3.2, 3.8),
        speed_limit_mph=(float(_pick(rng, (25, 30, 35, 40, 45))), float(_pick(rng, (25, 30, 35)))),
        arm_length_m=tuple(_uniform(rng, 60.0, 90.0, 1) for _ in range(4)),
        corner_radius_m=_uniform(rng, 4.0, 8.0),
        crosswalk_width_m=_uniform(rng, 3.0, 4.5),
        occluder_setback_m=_uniform(rng, 1.5, 6.0),
        buildings=() if variant == "queue" else _buildings(rng, 4, (12, 30), (10, 25), (6, 30)),
        signal=_program(rng),
    )
    if overrides:  # after every draw, so the other parameters are those of the plain map
        params = dataclasses.replace(params, **overrides)
    p = params
    rotation = math.radians(p.map_rotation_deg)
    roads = []
    for arm in range(4):
        n = p.through_lanes[arm % 2]
        roads.append(_Road((0.0, 0.0), math.radians(p.approach_angles_deg[arm]) + rotation,
                           p.curvature_per_m[arm], p.arm_length_m[arm], lanes_fwd=n,
                           lanes_bwd=n + int(p.left_turn_lane[arm]), lane_width_m=p.lane_width_m,
                           speed_limit_mph=p.speed_limit_mph[arm % 2]))
    junction = _Junction((0.0, 0.0), tuple(_ArmSpec(i, left_only=p.left_turn_lane[i]) for i in range(4)),
                         p.corner_radius_m, program=p.signal, crosswalk_width_m=p.crosswalk_width_m)
    net = _Network(roads, [junction])
    occluders = _corner_buildings(net, 0, p.occluder_setback_m, p.buildings) if p.buildings else []
    ego, opposite = net.arms[0][0], net.arms[0][2]
    left_arm = next(b for b in net.arms[0] if b is not ego and _turn(ego, b) == "left")
    turn = next(c for c in net.connectors[0]
                if net.lanes[c].entry == [ego.approach[0]] and net.lanes[c].exit == [left_arm.exits[0]])
    layout = {"ego_route_lane_ids": [ego.approach[0], turn, left_arm.exits[0]],
              "queue_lane_ids": [opposite.approach[0]] if p.left_turn_lane[2] else []}
    return params, (net, occluders, [], layout)


def _t_junction(rng: np.random.Generator) -> tuple[TJunctionParams, _Built]:
    variant = str(_pick(rng, ("buildings", "parked_cars", "buildings_and_parked_cars")))
    side_sign = 1.0 if rng.random() < 0.5 else -1.0
    params = TJunctionParams(
        occlusion_variant=variant,
        map_rotation_deg=_uniform(rng, 0.0, 360.0, 2),
        side_road_angle_deg=round(side_sign * 90.0 + _uniform(rng, -20.0, 20.0, 2), 2),
        curvature_per_m=(_curvature(rng), _curvature(rng), _curvature(rng)),
        main_lanes=int(rng.integers(1, 3)),
        lane_width_m=_uniform(rng, 3.1, 3.7),
        speed_limit_mph=(float(_pick(rng, (25, 30, 35, 40, 45))), float(_pick(rng, (15, 20, 25)))),
        arm_length_m=(_uniform(rng, 60.0, 90.0, 1), _uniform(rng, 60.0, 90.0, 1),
                      _uniform(rng, 45.0, 70.0, 1)),
        corner_radius_m=_uniform(rng, 3.5, 7.0),
        parking_width_m=_uniform(rng, 2.4, 2.8) if variant != "buildings" else 0.0,
        parking_density=_uniform(rng, 0.5, 0.9) if variant != "buildings" else 0.0,
        occluder_setback_m=_uniform(rng, 1.5, 5.0),
        buildings=_buildings(rng, 3, (12, 28), (10, 20), (6, 25)) if variant != "parked_cars" else (),
    )
    p = params
    rotation = math.radians(p.map_rotation_deg)
    park = p.parking_width_m
    side_left = p.side_road_angle_deg > 0  # side road on the left of the east arm's outward direction
    # east arm (outward 0 deg): parking on its left if the side road is there; west arm mirrored
    roads = [
        _Road((0.0, 0.0), rotation, p.curvature_per_m[0], p.arm_length_m[0], p.main_lanes, p.main_lanes,
              p.lane_width_m, p.speed_limit_mph[0], shoulder_left_m=park if side_left else 0.0,
              shoulder_right_m=0.0 if side_left else park),
        _Road((0.0, 0.0), math.pi + rotation, p.curvature_per_m[1], p.arm_length_m[1], p.main_lanes,
              p.main_lanes, p.lane_width_m, p.speed_limit_mph[0], shoulder_left_m=0.0 if side_left else park,
              shoulder_right_m=park if side_left else 0.0),
        _Road((0.0, 0.0), math.radians(p.side_road_angle_deg) + rotation, p.curvature_per_m[2],
              p.arm_length_m[2], 1, 1, p.lane_width_m, p.speed_limit_mph[1], shoulder_left_m=park,
              shoulder_right_m=park),
    ]
    junction = _Junction((0.0, 0.0), (_ArmSpec(0), _ArmSpec(1), _ArmSpec(2, stop=True)), p.corner_radius_m)
    net = _Network(roads, [junction])
    occluders = _corner_buildings(net, 0, p.occluder_setback_m, p.buildings) if p.buildings else []
    if park > 0:
        for road in range(3):
            for side in (-1, 1):
                if (roads[road].shoulder_left_m if side > 0 else roads[road].shoulder_right_m) > 0:
                    occluders += _parked_cars(net, road, side, p.parking_density, rng)
    return params, (net, occluders, [], {})


def _narrow_road(rng: np.random.Generator) -> tuple[NarrowRoadParams, _Built]:
    n_side = int(rng.integers(2, 4))
    sides = [1.0 if rng.random() < 0.5 else -1.0 for _ in range(n_side)]
    params = NarrowRoadParams(
        map_rotation_deg=_uniform(rng, 0.0, 360.0, 2),
        junction_spacing_m=tuple(_uniform(rng, 40.0, 70.0, 1) for _ in range(n_side - 1)),
        side_road_angles_deg=tuple(round(s * 90.0 + _uniform(rng, -15.0, 15.0, 2), 2) for s in sides),
        curvature_per_m=tuple(_curvature(rng) for _ in range(2 + n_side)),
        end_length_m=(_uniform(rng, 40.0, 60.0, 1), _uniform(rng, 40.0, 60.0, 1)),
        side_road_length_m=tuple(_uniform(rng, 35.0, 55.0, 1) for _ in range(n_side)),
        lane_width_m=_uniform(rng, 2.7, 3.1),
        speed_limit_mph=(float(_pick(rng, (15, 20, 25))), float(_pick(rng, (15, 20)))),
        corner_radius_m=_uniform(rng, 3.0, 5.0),
        parking_width_m=_uniform(rng, 2.3, 2.6),
        parking_density=_uniform(rng, 0.5, 0.9),
        driveways_per_side=int(rng.integers(1, 4)),
        occluder_setback_m=_uniform(rng, 1.0, 4.0),
        buildings=_buildings(rng, 2, (8, 14), (8, 12), (5, 9)),
    )
    p = params
    rotation = math.radians(p.map_rotation_deg)
    heading = _unit(rotation)
    offsets = np.concatenate([[0.0], np.cumsum(p.junction_spacing_m)])
    centres = [tuple(float(v) for v in offset * heading) for offset in offsets]

    def main(start: tuple[float, float], angle: float, curvature: float, length: float) -> _Road:
        return _Road(start, angle, curvature, length, 1, 1, p.lane_width_m, p.speed_limit_mph[0],
                     p.parking_width_m, p.parking_width_m, RoadLineType.BROKEN_SINGLE_YELLOW)

    roads = [main(centres[0], rotation + math.pi, p.curvature_per_m[0], p.end_length_m[0]),
             main(centres[-1], rotation, p.curvature_per_m[1], p.end_length_m[1])]
    roads += [main(centres[i], rotation, 0.0, p.junction_spacing_m[i]) for i in range(n_side - 1)]
    side_roads = []
    for i in range(n_side):
        side_roads.append(len(roads))
        roads.append(_Road(centres[i], math.radians(p.side_road_angles_deg[i]) + rotation,
                           p.curvature_per_m[2 + i], p.side_road_length_m[i], 1, 1, p.lane_width_m,
                           p.speed_limit_mph[1], centre_line=RoadLineType.BROKEN_SINGLE_YELLOW))
    junctions = []
    for i in range(n_side):
        west = _ArmSpec(0) if i == 0 else _ArmSpec(2 + i - 1, at_start=False)
        east = _ArmSpec(1) if i == n_side - 1 else _ArmSpec(2 + i)
        junctions.append(_Junction(centres[i], (west, east, _ArmSpec(side_roads[i], stop=True)),
                                   p.corner_radius_m))
    net = _Network(roads, junctions)
    occluders = []
    for j in range(n_side):
        occluders += _corner_buildings(net, j, p.occluder_setback_m, p.buildings)
    driveways = []
    keep_out = 3.0
    for road in range(2 + n_side - 1):
        for side in (-1, 1):
            found, taken = _driveways(net, road, side, p.driveways_per_side, rng, keep_out)
            driveways += found
            occluders += _parked_cars(net, road, side, p.parking_density, rng,
                                      blocked=[(s0 - 1.0, s1 + 1.0) for s0, s1 in taken])
    return params, (net, occluders, driveways, {})


def _consecutive(rng: np.random.Generator) -> tuple[ConsecutiveParams, _Built]:
    controls = tuple(str(_pick(rng, ("signal", "two_way_stop", "all_way_stop"))) for _ in range(2))
    angles = []
    for _ in range(2):
        arms = [_uniform(rng, 80.0, 100.0, 2), _uniform(rng, 260.0, 280.0, 2)]
        if rng.random() < 0.3:
            arms.pop(int(rng.integers(2)))
        angles.append(tuple(arms))
    rotation_deg = _uniform(rng, 0.0, 360.0, 2)
    main, cross = int(rng.integers(1, 3)), int(rng.integers(1, 3))
    lane_width = _uniform(rng, 3.2, 3.7)
    corner = _uniform(rng, 4.0, 7.0)
    crosswalk = _uniform(rng, 3.0, 4.0)
    n_dead = 2 + len(angles[0]) + len(angles[1])
    curvatures = tuple(_curvature(rng) for _ in range(n_dead))
    speeds = (float(_pick(rng, (25, 30, 35, 40))), float(_pick(rng, (25, 30, 35))))
    arm_length = _uniform(rng, 50.0, 80.0, 1)
    signals = tuple(_program(rng) if c == "signal" else None for c in controls)
    rotation = math.radians(rotation_deg)

    def network(spacing: float) -> tuple[list[_Road], list[_Junction]]:
        centres = [(0.0, 0.0), tuple(float(v) for v in spacing * _unit(rotation))]
        roads = [_Road(centres[0], rotation, 0.0, spacing, main, main, lane_width, speeds[0])]
        specs: list[list[_ArmSpec]] = [[_ArmSpec(0, True)], [_ArmSpec(0, False)]]
        curvature = iter(curvatures)
        for j, outward in ((0, 180.0), (1, 0.0)):
            dead_ends = [(outward, main, speeds[0], False)] + [(a, cross, speeds[1], True) for a in angles[j]]
            for angle, lanes, speed, minor in dead_ends:
                specs[j].append(_ArmSpec(len(roads), stop=minor and controls[j] != "signal"))
                roads.append(_Road(centres[j], math.radians(angle) + rotation, next(curvature), arm_length,
                                   lanes, lanes, lane_width, speed))
        for j in range(2):
            if controls[j] == "all_way_stop":
                specs[j] = [dataclasses.replace(spec, stop=True) for spec in specs[j]]
        junctions = [_Junction(centres[j], tuple(specs[j]), corner, signals[j],
                               crosswalk if controls[j] == "signal" else 0.0) for j in range(2)]
        return roads, junctions

    roads, junctions = network(1000.0)
    mouths = [max(arm.r_m for arm in _arms(roads, junction) if arm.spec.road == 0) for junction in junctions]
    spacing = _uniform(rng, max(40.0, sum(mouths) + 12.0), 120.0, 1)
    params = ConsecutiveParams(
        map_rotation_deg=rotation_deg, junction_spacing_m=spacing, controls=controls,
        approach_angles_deg=(tuple(angles[0]), tuple(angles[1])), curvature_per_m=curvatures,
        main_lanes=main, cross_lanes=cross, lane_width_m=lane_width, speed_limit_mph=speeds,
        arm_length_m=arm_length, corner_radius_m=corner, crosswalk_width_m=crosswalk,
        occluder_setback_m=_uniform(rng, 1.5, 6.0),
        buildings=_buildings(rng, 8, (12, 25), (10, 20), (6, 25)), signals=signals)
    net = _Network(*network(spacing))
    occluders = []
    for j in range(2):
        occluders += _corner_buildings(net, j, params.occluder_setback_m, params.buildings[4 * j:4 * j + 4])
    return params, (net, occluders, [], {})


_BUILDERS = {"left_turn": _left_turn, "t_junction": _t_junction, "narrow_road": _narrow_road,
             "consecutive": _consecutive}


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def _json_ready(value: object) -> object:
    if dataclasses.is_dataclass(value):
        return {f.name: _json_ready(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_json_ready(v) for v in value]
    return value


def build_map(family: str, seed: int, index: int = 0) -> Scenario:
    """One synthetic scene of ``family``: map, signals and metadata, no agents.

    Args:
        family: one of ``FAMILIES``.
        seed: non-negative int, the scene set's seed.
        index: non-negative int, the scene's index in its set.

    Returns:
        ``Scenario`` with id ``f"{family}-s{seed}-{index:05d}"``, 91 steps of 0.1 s, current index 10,
        empty tracks (sdc_index -1); the same (family, seed, index) always gives the same bytes.

    Raises:
        ValueError: unknown family, or a negative / non-integer seed or index.
    """
    if family not in _BUILDERS:
        raise ValueError(f"unknown synthetic family {family!r}; known families: {', '.join(FAMILIES)}")
    for name, value in (("seed", seed), ("index", index)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
            raise ValueError(f"{family}: {name} must be a non-negative int, got {value!r}")
    seed, index = int(seed), int(index)
    rng = np.random.default_rng([seed, index, FAMILIES.index(family)])
    return _assemble(family, seed, index, *_BUILDERS[family](rng))


def _assemble(family: str, seed: int, index: int, params: object, built: _Built, suffix: str = "") -> Scenario:
    """The map scene of a family builder's parameters and network (``build_map``'s last step)."""
    net, occluders, driveways, layout = built
    lanes = tuple(draft.freeze() for draft in net.lanes.values())
    layout = {**layout,
              "junction_lane_ids": sorted(i for ids in net.connectors for i in ids),
              "junctions": [{"centre_m": list(junction.centre_xy), "lane_ids": ids,
                             "signalised": junction.program is not None}
                            for junction, ids in zip(net.junctions, net.connectors, strict=True)]}
    metadata = {"family": family, "seed": seed, "index": index, "generator": GENERATOR,
                "params": _json_ready(params), "layout": layout}
    road_map = RoadMap(lanes=lanes, road_lines=tuple(net.road_lines), road_edges=tuple(net.road_edges),
                       stop_signs=tuple(net.stop_signs), crosswalks=tuple(net.crosswalks),
                       driveways=tuple(driveways), occluders=tuple(occluders))
    return Scenario(
        scenario_id=f"{family}-s{seed}-{index:05d}{suffix}",
        timestamps_s=_timestamps_s(),
        current_index=CURRENT_INDEX,
        tracks=Tracks.empty(NUM_STEPS),
        sdc_index=-1,
        road_map=road_map,
        signals=net.signals(),
        metadata_json=json.dumps(metadata, sort_keys=True, separators=(",", ":")),
    )


def build_maps(family: str, n: int, seed: int) -> Iterator[Scenario]:
    """Scenes 0..n-1 of ``family`` under ``seed`` (each independent of ``n``)."""
    if family not in _BUILDERS:
        raise ValueError(f"unknown synthetic family {family!r}; known families: {', '.join(FAMILIES)}")
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise ValueError(f"{family}: n must be a non-negative int, got {n!r}")
    for index in range(int(n)):
        yield build_map(family, seed, index)


def junction_lane_ids(scenario: Scenario) -> frozenset[int]:
    """Ids of the connector lanes inside junctions.

    Synthetic scenes list them in their metadata. For other scenes (WOMD) they are inferred from
    topology: signal-controlled lanes and lanes that leave a fork (their entry lane has several
    exits) or enter a merge (their exit lane has several entries); then every lane that runs from
    an approach lane of those (or a neighbour of one) into an exit lane of those (or a neighbour).
    """
    metadata = scenario.metadata
    if metadata.get("generator") == GENERATOR and "junction_lane_ids" in metadata.get("layout", {}):
        return frozenset(int(i) for i in metadata["layout"]["junction_lane_ids"])
    lanes = scenario.road_map.lane_by_id

    def linked(ids: np.ndarray) -> list[Lane]:
        return [lanes[int(i)] for i in ids if int(i) in lanes]

    found = {int(i) for i in scenario.signals.lane_ids if int(i) in lanes}
    for lane in scenario.road_map.lanes:
        if (any(len(e.exit_lanes) > 1 for e in linked(lane.entry_lanes))
                or any(len(x.entry_lanes) > 1 for x in linked(lane.exit_lanes))):
            found.add(lane.id)
    approach, exits = set(), set()
    for lane in linked(np.asarray(sorted(found), np.int64)):
        for group, ends in ((approach, linked(lane.entry_lanes)), (exits, linked(lane.exit_lanes))):
            for end in ends:
                group.add(end.id)
                group.update(n.feature_id for n in end.left_neighbors + end.right_neighbors)
    for lane in scenario.road_map.lanes:
        if (set(lane.entry_lanes.tolist()) & approach and set(lane.exit_lanes.tolist()) & exits
                and lane.id not in approach | exits):
            found.add(lane.id)
    return frozenset(found)
