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
import functools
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
    ObjectType,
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


# --------------------------------------------------------------------------------------------
# Occlusion-critical families (issue 17): the paper's four figure scenes with scripted traffic
# --------------------------------------------------------------------------------------------

CRITICAL_FAMILIES: dict[str, str] = {
    "critical_left_turn": "left_turn",
    "critical_t_junction": "t_junction",
    "critical_narrow_road": "narrow_road",
    "critical_consecutive": "consecutive",
}
"""Occlusion-critical family -> the map family it scripts traffic on. Each scene has an ego on the
minor movement (a permissive left turn, a stop-controlled side road or side street) and an agent on the
priority movement that reaches the conflict close in time to the ego's nominal (risk-ignorant)
progress while it is hidden: behind a large oncoming vehicle waiting in the junction to turn left from
the inner through lane (the left turn; Fig. 4's occluder, standing), behind corner buildings and parked
cars (T-junction, narrow road, consecutive intersections). Map
geometry, speeds, vehicle sizes, start speeds, arrival times and headways are drawn per scene; the
corpus builder keeps a scene only where ``scenarios.critical.select_scene`` finds the interactor."""

CRITICAL_GENERATOR = "riskmap.synthetic.critical/2"  # 2: the left turn's occluder waits
_CRITICAL_ID_BASE = 100  # track ids: ego 100, interactor 101, then occluding and context vehicles


@dataclass(frozen=True)
class _Route:
    """A lane sequence through one junction as a polyline (P points ~0.5 m apart)."""

    lane_ids: tuple[int, ...]
    xy_m: np.ndarray  # (P, 2) [m]
    s_m: np.ndarray  # (P,) [m] arc length
    junction_s_m: float  # [m] arc length where the connector starts (the stop line)
    approach_rad: float  # direction from the junction centre to the stop line (the arm)
    turn: str  # classify_turn of the connector
    speed_limit_mps: float  # [m/s] of the approach lane


def _lane_chain(lanes: dict[int, Lane], start: int, back_m: float, ahead_m: float) -> list[int]:
    """``start`` with predecessors until ``back_m`` lies before it and successors (straightest first)
    until ``ahead_m`` lies after it."""
    chain = [start]
    length = 0.0
    while length < back_m:
        entries = [int(i) for i in lanes[chain[0]].entry_lanes if int(i) in lanes and int(i) not in chain]
        if not entries:
            break
        chain.insert(0, entries[0])
        length += geometry.polyline_length_m(lanes[entries[0]].xy_m)
    length = 0.0
    while length < ahead_m:
        last = lanes[chain[-1]]
        exits = [int(i) for i in last.exit_lanes if int(i) in lanes and int(i) not in chain]
        if not exits:
            break
        end_yaw = _lane_yaw(last, -1)
        nxt = min(exits, key=lambda i: abs(_wrap(_lane_yaw(lanes[i], -1) - end_yaw)))
        chain.append(nxt)
        length += geometry.polyline_length_m(lanes[nxt].xy_m)
    return chain


def _lane_yaw(lane: Lane, at: int) -> float:
    xy = lane.xy_m
    d = xy[1] - xy[0] if at == 0 else xy[-1] - xy[-2]
    return math.atan2(float(d[1]), float(d[0]))


def _junction_routes(scenario: Scenario, junction: int, back_m: float = 120.0, ahead_m: float = 60.0) -> list[_Route]:
    """Every movement through junction ``junction`` of a synthetic map, as a route."""
    lanes = scenario.road_map.lane_by_id
    spec = scenario.metadata["layout"]["junctions"][junction]
    centre = np.asarray(spec["centre_m"], np.float64)
    routes = []
    for connector in spec["lane_ids"]:
        lane = lanes[int(connector)]
        if len(lane.entry_lanes) == 0 or len(lane.exit_lanes) == 0:
            continue
        entry = int(lane.entry_lanes[0])
        chain = _lane_chain(lanes, entry, back_m, 0.0)
        chain += _lane_chain(lanes, int(connector), 0.0, ahead_m)
        parts = [lanes[chain[0]].xy_m] + [lanes[i].xy_m[1:] for i in chain[1:]]
        xy = np.concatenate(parts)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        xy = xy[keep]
        s = arc_length_m(xy)
        stop = lanes[entry].xy_m[-1]
        junction_s = float(s[int(np.argmin(np.linalg.norm(xy - stop, axis=1)))])
        turn = geometry.classify_turn(geometry.heading_change_rad(_lane_yaw(lane, 0), _lane_yaw(lane, -1)))
        routes.append(_Route(tuple(chain), xy, s, junction_s, math.atan2(*(stop - centre)[::-1]), turn,
                             lanes[entry].speed_limit_mps or 11.2))
    return routes


def _route_crossing(a: _Route, b: _Route) -> tuple[float, float, float] | None:
    """(s on a, s on b, distance) of the closest approach of two routes at crossing headings, or None."""
    step = 2  # every second point (~1 m) is enough to find it
    pa, pb = a.xy_m[::step], b.xy_m[::step]
    distance = np.linalg.norm(pa[:, None] - pb[None], axis=-1)
    ya = np.arctan2(*np.gradient(pa, axis=0).T[::-1])
    yb = np.arctan2(*np.gradient(pb, axis=0).T[::-1])
    distance = np.where(np.abs(wrap_angle_rad(ya[:, None] - yb[None])) >= 0.35, distance, np.inf)
    i, j = np.unravel_index(np.argmin(distance), distance.shape)
    if not np.isfinite(distance[i, j]) or distance[i, j] > 1.5:
        return None
    return float(a.s_m[::step][i]), float(b.s_m[::step][j]), float(distance[i, j])


def _profile_s(v0: float, v_des: float, accel: float, dt_s: float, num_steps: int) -> np.ndarray:
    """(T,) [m] distance covered going from v0 to v_des at ``accel`` (the nominal progress rule)."""
    s, v = np.zeros(num_steps), v0
    for k in range(1, num_steps):
        v_next = v + float(np.clip(v_des - v, -accel * dt_s, accel * dt_s))
        s[k] = s[k - 1] + 0.5 * (v + v_next) * dt_s
        v = v_next
    return s


def _speeds_to_s(v: np.ndarray, dt_s: float) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt_s)])


@dataclass
class _Agent:
    route: _Route | None  # None: parked at ``fixed_pose``
    s_m: np.ndarray  # (T,) [m] arc length along the route per step (nan: not on the map)
    size_m: tuple[float, float, float]  # length, width, height
    fixed_pose: tuple[float, float, float] | None = None  # x, y, yaw of a parked vehicle


def _agents_to_tracks(agents: list[_Agent], num_steps: int, dt_s: float) -> Tracks:
    a = len(agents)
    xy, vel = np.zeros((a, num_steps, 2)), np.zeros((a, num_steps, 2))
    yaw, valid = np.zeros((a, num_steps)), np.zeros((a, num_steps), bool)
    for k, agent in enumerate(agents):
        if agent.route is None:
            x, y, heading = agent.fixed_pose
            xy[k] = (x, y)
            yaw[k] = heading
            valid[k] = True
            continue
        route = agent.route
        s = agent.s_m
        ok = np.isfinite(s) & (s >= 0) & (s <= route.s_m[-1])
        sc = np.clip(np.nan_to_num(s), 0.0, route.s_m[-1])
        xy[k, :, 0] = np.interp(sc, route.s_m, route.xy_m[:, 0])
        xy[k, :, 1] = np.interp(sc, route.s_m, route.xy_m[:, 1])
        ahead = np.column_stack([np.interp(sc + 0.5, route.s_m, route.xy_m[:, 0]),
                                 np.interp(sc + 0.5, route.s_m, route.xy_m[:, 1])])
        behind = np.column_stack([np.interp(sc - 0.5, route.s_m, route.xy_m[:, 0]),
                                  np.interp(sc - 0.5, route.s_m, route.xy_m[:, 1])])
        yaw[k] = np.arctan2(ahead[:, 1] - behind[:, 1], ahead[:, 0] - behind[:, 0])
        speed = np.gradient(np.nan_to_num(s), dt_s)
        vel[k] = np.column_stack([np.cos(yaw[k]), np.sin(yaw[k])]) * speed[:, None]
        valid[k] = ok
    sizes = np.array([agent.size_m for agent in agents], np.float64).reshape(a, 3)
    f32 = np.float32  # WOMD stores box sizes, heading and velocity as float32
    return Tracks(ids=_CRITICAL_ID_BASE + np.arange(a, dtype=np.int64),
                  object_type=np.full(a, int(ObjectType.VEHICLE), np.int8), xy_m=np.where(valid[..., None], xy, 0.0),
                  z_m=np.zeros((a, num_steps)), yaw_rad=np.where(valid, yaw, 0.0).astype(f32).astype(np.float64),
                  vel_mps=np.where(valid[..., None], vel, 0.0).astype(f32).astype(np.float64),
                  length_m=np.repeat(sizes[:, 0:1], num_steps, 1).astype(f32).astype(np.float64),
                  width_m=np.repeat(sizes[:, 1:2], num_steps, 1).astype(f32).astype(np.float64),
                  height_m=np.repeat(sizes[:, 2:3], num_steps, 1).astype(f32).astype(np.float64), valid=valid)


def _car(rng: np.random.Generator) -> tuple[float, float, float]:
    return (_uniform(rng, 4.2, 5.0, 2), _uniform(rng, 1.8, 2.0, 2), _uniform(rng, 1.4, 1.7, 2))


def _large(rng: np.random.Generator) -> tuple[float, float, float]:
    """A van, a box truck or a bus: what hides the car behind it (Fig. 4)."""
    return (_uniform(rng, 5.5, 12.0, 2), _uniform(rng, 2.2, 2.6, 2), _uniform(rng, 2.6, 3.8, 2))


def _axis_green(scenario: Scenario, junction: int, approach_rad: float) -> TrafficSignals:
    """The map's signals with junction ``junction``'s movements from the arms along ``approach_rad``
    (both ways) GO over the whole scene and the others STOP (the interactor's axis has green)."""
    signals = scenario.signals
    if signals.lane_ids.size == 0:
        return signals
    spec = scenario.metadata["layout"]["junctions"][junction]
    if not spec.get("signalised"):
        return signals
    lanes = scenario.road_map.lane_by_id
    centre = np.asarray(spec["centre_m"], np.float64)
    state = signals.state.copy()
    members = {int(i) for i in spec["lane_ids"]}
    for col, lane_id in enumerate(signals.lane_ids.tolist()):
        if int(lane_id) not in members:
            continue
        lane = lanes[int(lane_id)]
        entry = lanes[int(lane.entry_lanes[0])] if len(lane.entry_lanes) else lane
        arm = math.atan2(*(entry.xy_m[-1] - centre)[::-1])
        along = abs(math.sin(_wrap(arm - approach_rad))) < math.sin(math.radians(30.0))
        state[:, col] = int(SignalState.GO if along else SignalState.STOP)
    return TrafficSignals(lane_ids=signals.lane_ids, state=state, reported=np.ones_like(state, bool),
                          stop_point_m=signals.stop_point_m)


def _desired_mps(scenario: Scenario, path_xy_m: np.ndarray) -> float:
    from scenarios.critical import CriticalConfig, desired_speed_mps

    return desired_speed_mps(scenario, path_xy_m, CriticalConfig())


def _lateral_m(route: _Route, ego: _Route) -> float:
    """[m] how far the route's stop line lies from the ego's start (the outer lane is farther)."""
    stop = route.xy_m[int(np.argmin(np.abs(route.s_m - route.junction_s_m)))]
    return float(np.linalg.norm(stop - ego.xy_m[int(np.argmin(np.abs(ego.s_m - ego.junction_s_m)))]))


def _pick_movements(family: str, scenario: Scenario, rng: np.random.Generator
                    ) -> tuple[int, _Route, _Route, list[_Route]] | None:
    """(junction, ego route, interactor route, routes of the same approach as the interactor) of a
    family's scene, or None when the map has no such pair."""
    layout = scenario.metadata["layout"]
    junctions = list(range(len(layout["junctions"])))
    if family == "critical_consecutive":
        params = scenario.metadata["params"]
        # the ego crosses at a two-way stop; the interactor may come through the other junction, which
        # must not stop it (no all-way stop; a signal there is green along the main road)
        if "all_way_stop" in params["controls"]:
            return None
        junctions = [j for j in junctions if params["controls"][j] == "two_way_stop"]
    elif family == "critical_left_turn":
        params = scenario.metadata["params"]
        aligned = (abs(params["approach_angles_deg"][2] - 180.0) <= 3.0
                   and max(abs(params["curvature_per_m"][0]), abs(params["curvature_per_m"][2])) <= 0.001)
        # two through lanes (a vehicle waiting in the inner one hides a car in the outer one) on a straight
        # main road, and a left-turn lane for the ego but none opposite: then the oncoming through lanes run
        # straight through the junction (with one, they shift a lane over, and the hidden car predicted at
        # constant velocity there heads into the ego's lane long before it turns)
        turn_lanes = params["left_turn_lane"][0] and not params["left_turn_lane"][2]
        junctions = [0] if params["through_lanes"][0] == 2 and aligned and turn_lanes else []
    options = []
    for j in junctions:
        routes = _junction_routes(scenario, j)
        for ego in routes:
            if family == "critical_left_turn":
                if ego.lane_ids[-3:] != tuple(layout["ego_route_lane_ids"]) and not (
                        set(layout["ego_route_lane_ids"]) <= set(ego.lane_ids)):
                    continue
            elif family == "critical_narrow_road" and ego.turn in (geometry.TURN_STRAIGHT, geometry.TURN_UTURN):
                continue  # out of a side street: a turn
            if ego.turn == geometry.TURN_UTURN:
                continue
            for other in routes:
                if other.turn != geometry.TURN_STRAIGHT or abs(_wrap(other.approach_rad - ego.approach_rad)) < 0.5:
                    continue
                if family == "critical_left_turn" and abs(_wrap(other.approach_rad - ego.approach_rad)) < 2.6:
                    continue  # the oncoming approach only
                if family != "critical_left_turn" and abs(math.sin(_wrap(other.approach_rad - ego.approach_rad))) < 0.5:
                    continue  # the ego comes from a side road; the interactor along the main road
                if _route_crossing(ego, other) is None:
                    continue
                same = [r for r in routes if r.turn == geometry.TURN_STRAIGHT
                        and abs(_wrap(r.approach_rad - other.approach_rad)) < 0.3]
                if family == "critical_left_turn" and other is not max(same, key=lambda r: _lateral_m(r, ego)):
                    continue  # the interactor in the outer lane, behind the waiting vehicle in the inner one
                options.append((j, ego, other, same))
    if not options:
        return None
    return options[int(rng.integers(len(options)))]


@functools.lru_cache(maxsize=16)
def critical_map(family: str, seed: int, index: int) -> Scenario:
    """The map of scene ``index`` of a critical family: ``build_map(base family, seed, 64 * index + k)``
    for the first k < 64 whose map has the family's movements (``_pick_movements``; the left turn's needs
    two through lanes on a straight main road, a left-turn lane for the ego only)."""
    if family not in CRITICAL_FAMILIES:
        raise ValueError(f"unknown critical family {family!r}; known: {', '.join(CRITICAL_FAMILIES)}")
    for k in range(64):
        if family == "critical_left_turn":
            map_scene = _aligned_left_turn_map(seed, 64 * index + k)
        else:
            map_scene = build_map(CRITICAL_FAMILIES[family], seed, 64 * index + k)
        if _pick_movements(family, map_scene, np.random.default_rng(0)) is not None:
            return map_scene
    raise ValueError(f"{family}-s{seed}-{index:05d}: no map of 64 has the family's movements")


def _aligned_left_turn_map(seed: int, index: int) -> Scenario:
    """``build_map("left_turn", seed, index)`` with a straight main road (arms 0 and 2 opposite, no
    curvature), two through lanes, a left-turn lane for the ego and none opposite: the oncoming lanes run
    straight through the junction, so the hidden oncoming car predicted at constant velocity stays in its
    lane instead of looking head-on."""
    rng = np.random.default_rng([seed, index, FAMILIES.index("left_turn")])
    plain, _ = _left_turn(np.random.default_rng([seed, index, FAMILIES.index("left_turn")]))
    angles, curvature, lanes = plain.approach_angles_deg, plain.curvature_per_m, plain.left_turn_lane
    overrides = {"approach_angles_deg": (0.0, angles[1], 180.0, angles[3]),
                 "curvature_per_m": (0.0, curvature[1], 0.0, curvature[3]),
                 "through_lanes": (2, plain.through_lanes[1]), "left_turn_lane": (True, lanes[1], False, lanes[3])}
    return _assemble("left_turn", seed, index, *_left_turn(rng, overrides), suffix="-aligned")


def build_critical_scene(family: str, seed: int, index: int, attempt: int = 0,
                         delay_s: float | None = None) -> Scenario:
    """One occlusion-critical scene of ``family`` (``CRITICAL_FAMILIES``): map + scripted traffic.

    Steps:
        1. The map: ``build_map(base family, seed, 64 * index + k)`` for the first k whose map has the
           family's movements (a two-way-stop junction for consecutive intersections).
        2. Ego: a minor movement (left turn across the oncoming approach; out of a side road or side
           street), starting at 0.97-1.0 x its nominal cruise speed (the median speed limit along the
           path it will drive, as the open loop's planner takes it; so that the nominal progress and a
           planner that keeps its speed agree) where its nominal progress
           (``scenarios.critical.nominal_progress``'s rule) reaches the conflict at a drawn 3.5-6.5 s
           (earlier where the approach is shorter, not before 3 s).
        3. Interactor: a car on the priority approach at a drawn 0.95-1.02 x its speed limit, reaching
           the conflict a drawn 0.2 s before to 0.3 s after the nominal ego.
        4. Occluders: at the left turn a large oncoming vehicle (van, box truck, bus) that waits in
           the junction to turn left from the inner of two through lanes, its front 3-6 m short of the
           ego's path (behind the stop line it stands too far from the ego's line of sight), the
           interactor in the outer one (the textbook occluded left turn; a moving lead that crosses first
           made a careful planner wait until the car it hid had passed, and a lead still coming, predicted
           at constant velocity, kept the ego from turning: no hazard in either); elsewhere the map's
           buildings and parked cars.
        5. The logged ego is a careful driver: it follows the nominal profile, brakes at 2.5 m/s^2 to
           1-2 m/s 2 s before the conflict, lets the interactor pass and goes on at 1.5 m/s^2, so the
           log itself is collision-free and its path runs through the conflict.
        6. Signals: at every signalised junction the interactor's axis GO, the other movements STOP, for
           the whole scene (consecutive intersections: no all-way stop, which would stop it).

    ``attempt`` redraws the traffic (not the map); the same (family, seed, index, attempt) always gives
    the same scene. ``delay_s`` [s] replaces the drawn interactor delay after the nominal ego (studies of
    the timing; every other draw stays). Raises ``ValueError`` when no map of the first 8 has the movements.
    """
    if family not in CRITICAL_FAMILIES:
        raise ValueError(f"unknown critical family {family!r}; known: {', '.join(CRITICAL_FAMILIES)}")
    map_scene = critical_map(family, seed, index)
    code = list(CRITICAL_FAMILIES).index(family)
    rng = np.random.default_rng([seed, index, 1000 + code, attempt])
    picked = _pick_movements(family, map_scene, rng)
    if picked is None:  # critical_map checked it
        raise ValueError(f"{family}-s{seed}-{index:05d}: the map has no movements of the family")
    base = CRITICAL_FAMILIES[family]
    junction, ego_route, other_route, same = picked
    variant = "waiting" if family == "critical_left_turn" else "map"  # what hides the interactor
    dt_s, num_steps = DT_S, NUM_STEPS
    s_ego_c, s_other_c, _ = _route_crossing(ego_route, other_route)
    # 2. the ego's nominal progress
    cruise = _uniform(rng, 0.97, 1.0, 3)  # the ego starts at cruise: the nominal and NOAP's progress agree
    t_ego = _uniform(rng, 3.5, 6.5, 2)
    s0 = 0.0
    for _ in range(3):  # the cruise speed is the speed limit along the path the ego will drive (from s0 on)
        ahead = ego_route.xy_m[(ego_route.s_m >= s0) & (ego_route.s_m <= s_ego_c + 60.0)]
        v_des = _desired_mps(map_scene, ahead)
        v0 = round(v_des * cruise, 3)
        nominal = _profile_s(v0, v_des, 1.5, dt_s, num_steps)
        k_ego = round(t_ego / dt_s)
        if nominal[k_ego] > s_ego_c:  # a short approach: arrive as late as it allows, not before 3 s
            k_ego = int(np.searchsorted(nominal, s_ego_c, side="right")) - 1
            if k_ego * dt_s < 3.0:
                raise ValueError(f"{family}-s{seed}-{index:05d}: the ego's approach is too short")
        s0 = s_ego_c - nominal[k_ego]
    t_ego = round(k_ego * dt_s, 2)
    # 3. the interactor
    # about its speed limit, where SUMO's car-following keeps it in the closed loop (so its timing holds)
    v_other = other_route.speed_limit_mps * _uniform(rng, 0.95, 1.02, 3)
    drawn = _uniform(rng, -0.2, 0.3, 2)
    delay_s = drawn if delay_s is None else float(delay_s)
    t_other = t_ego + delay_s
    t_s = np.arange(num_steps) * dt_s
    other_s = s_other_c - v_other * (t_other - t_s)
    agents_other = [_Agent(other_route, np.where(other_s >= 0, other_s, np.nan), _car(rng))]
    # 4. the occluding vehicle at the left turn: a large oncoming one that has pulled into the junction
    # from the inner through lane to turn left and waits there the whole scene, its front a drawn 3-6 m
    # short of where the ego's path crosses its lane. Behind the stop line it would stand too far from the
    # ego's line of sight to the outer lane (which crosses the inner lane about halfway) to hide anything.
    if variant == "waiting":
        lane = min(same, key=lambda r: _lateral_m(r, ego_route))  # the nearer lane hides best
        size = _large(rng)
        crossing = _route_crossing(ego_route, lane)
        front_s = (crossing[1] if crossing else lane.junction_s_m) - _uniform(rng, 3.0, 6.0, 2)
        waiting_s = max(front_s, lane.junction_s_m) - 0.5 * size[0]
        agents_other.append(_Agent(lane, np.full(num_steps, waiting_s), size))
    layout = map_scene.metadata["layout"]
    # 5. the logged ego: careful, lets the interactor pass
    v = np.empty(num_steps)
    v[0] = v0
    yield_from = max(k_ego - round(2.0 / dt_s), 1)
    crawl = _uniform(rng, 1.0, 2.0, 2)
    passed = round((t_other + 1.2) / dt_s)
    for k in range(1, num_steps):
        if k < yield_from:
            target, rate = v_des, 1.5
        elif k < passed:
            target, rate = crawl, 2.5
        else:
            target, rate = v_des, 1.5
        v[k] = v[k - 1] + float(np.clip(target - v[k - 1], -rate * dt_s, rate * dt_s))
    ego_s = s0 + _speeds_to_s(v, dt_s)
    ego = _Agent(ego_route, ego_s, (_uniform(rng, 4.4, 5.0, 2), _uniform(rng, 1.85, 2.0, 2), 1.6))
    tracks = _agents_to_tracks([ego, *agents_other], num_steps, dt_s)
    signals = map_scene.signals
    for j in range(len(layout["junctions"])):  # green along the interactor's axis wherever there is a signal
        signals = _axis_green(map_scene.replace(signals=signals), j, other_route.approach_rad)
    metadata = dict(map_scene.metadata)
    metadata.update(family=family, map_family=base, map_scenario_id=map_scene.scenario_id, seed=seed, index=index,
                    scene_generator=CRITICAL_GENERATOR,
                    script={"attempt": attempt, "junction": junction, "ego_lane_ids": list(ego_route.lane_ids),
                            "interactor_lane_ids": list(other_route.lane_ids), "ego_start_speed_mps": v0,
                            "ego_desired_speed_mps": round(v_des, 3), "ego_nominal_arrival_s": t_ego,
                            "interactor_speed_mps": round(v_other, 3), "interactor_arrival_s": t_other,
                            "waiting_vehicle": variant == "waiting", "occluder": variant,
                            "num_agents": tracks.num_agents})
    metadata.setdefault("layout", layout)
    return map_scene.replace(
        scenario_id=f"{family}-s{seed}-{index:05d}-a{attempt}", tracks=tracks, sdc_index=0,
        signals=signals, metadata_json=json.dumps(_json_ready(metadata), sort_keys=True, separators=(",", ":")))
