"""The Scenario model: what happened in one scene, as frozen dataclasses of numpy arrays.

Dimension letters (DESIGN.md section 3): A agents, T time steps, P polyline points, L lanes,
S signal-controlled lanes. Positions are WOMD box centres in metres in the scenario's own frame,
yaw is radians counter-clockwise from +x. Fields that WOMD stores as float32 (box sizes, heading,
velocity) hold float32-representable float64 values after a read.

Construction validates and raises ``ValueError`` that names the bad element.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np


class ObjectType(enum.IntEnum):
    """WOMD ``Track.ObjectType``."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class LaneType(enum.IntEnum):
    """WOMD ``LaneCenter.LaneType``."""

    UNDEFINED = 0
    FREEWAY = 1
    SURFACE_STREET = 2
    BIKE_LANE = 3


class RoadLineType(enum.IntEnum):
    """WOMD ``RoadLine.RoadLineType``."""

    UNKNOWN = 0
    BROKEN_SINGLE_WHITE = 1
    SOLID_SINGLE_WHITE = 2
    SOLID_DOUBLE_WHITE = 3
    BROKEN_SINGLE_YELLOW = 4
    BROKEN_DOUBLE_YELLOW = 5
    SOLID_SINGLE_YELLOW = 6
    SOLID_DOUBLE_YELLOW = 7
    PASSING_DOUBLE_YELLOW = 8


class RoadEdgeType(enum.IntEnum):
    """WOMD ``RoadEdge.RoadEdgeType``."""

    UNKNOWN = 0
    BOUNDARY = 1
    MEDIAN = 2


class SignalState(enum.IntEnum):
    """WOMD ``TrafficSignalLaneState.State``."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


MPH_TO_MPS = 0.44704  # [m/s per mph]
_LANE_TYPES = frozenset(int(v) for v in LaneType)
_ROAD_LINE_TYPES = frozenset(int(v) for v in RoadLineType)
_ROAD_EDGE_TYPES = frozenset(int(v) for v in RoadEdgeType)


def _as_array(value: Any, dtype: Any, where: str) -> np.ndarray:
    """``value`` as a read-only array of ``dtype``. The caller's array is never frozen: a writeable one is
    copied, a read-only one (another model's field, say) is shared, since nobody can change it."""
    kind = np.dtype(dtype)
    if isinstance(value, np.ndarray) and value.dtype == kind:  # already right: nothing to convert or range-check
        if value.flags.writeable:
            value = value.copy()
        value.setflags(write=False)
        return value
    try:
        if kind.kind in "iu":
            raw = np.asarray(value)
            if raw.size and raw.dtype.kind in "iu":
                info = np.iinfo(kind)
                if raw.min() < info.min or raw.max() > info.max:
                    bad = raw[(raw < info.min) | (raw > info.max)].ravel()[0]
                    raise ValueError(f"{where}: value {int(bad)} does not fit {kind.name}")
        array = np.array(value, dtype=dtype)  # a copy, so the caller's data stays the caller's
    except (TypeError, OverflowError) as error:
        raise ValueError(f"{where}: cannot be read as {kind.name}: {error}") from None
    array.setflags(write=False)
    return array


def _check_shape(array: np.ndarray, shape: tuple[int | None, ...], where: str) -> None:
    if array.ndim != len(shape) or any(
        want is not None and have != want for have, want in zip(array.shape, shape, strict=True)
    ):
        expected = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{where}: expected shape {expected}, got {array.shape}")


def _check_finite(array: np.ndarray, where: str) -> None:
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{where}: holds NaN or infinite values")


def _freeze(obj: Any, name: str, value: Any, dtype: Any, shape: tuple[int | None, ...],
            where: str, finite: bool = True) -> np.ndarray:
    array = _as_array(value, dtype, f"{where}.{name}")
    _check_shape(array, shape, f"{where}.{name}")
    if finite and array.dtype.kind == "f":
        _check_finite(array, f"{where}.{name}")
    object.__setattr__(obj, name, array)
    return array


def _polyline(obj: Any, name: str, where: str) -> np.ndarray:
    return _freeze(obj, name, getattr(obj, name), np.float64, (None, 3), where)


def _check_min_points(array: np.ndarray, min_points: int, where: str) -> None:
    if array.shape[0] < min_points:
        raise ValueError(f"{where}: needs at least {min_points} point(s), got {array.shape[0]}")


def arrays_equal(a: Any, b: Any) -> bool:
    """Deep equality of dataclasses, tuples and numpy arrays (NaN equals NaN, dtypes must match)."""
    if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b):
        if type(a) is not type(b):
            return False
        return all(
            arrays_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return (a.dtype == b.dtype and a.shape == b.shape
                and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f")))
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(arrays_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


# --------------------------------------------------------------------------------------------
# Tracks
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Tracks:
    """Every agent's states over the scene (struct of arrays).

    Attributes:
        ids: (A,) int64, WOMD track ids (unique).
        object_type: (A,) int8, ``ObjectType`` values.
        xy_m: (A, T, 2) float64 [m], box centre.
        z_m: (A, T) float64 [m], box centre height.
        yaw_rad: (A, T) float64 [rad], CCW from +x.
        vel_mps: (A, T, 2) float64 [m/s], velocity vector in the scenario frame.
        length_m: (A, T) float64 [m], box length (WOMD labels it per step).
        width_m: (A, T) float64 [m], box width.
        height_m: (A, T) float64 [m], box height.
        valid: (A, T) bool, whether the state at that step was observed.
    """

    ids: np.ndarray
    object_type: np.ndarray
    xy_m: np.ndarray
    z_m: np.ndarray
    yaw_rad: np.ndarray
    vel_mps: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    height_m: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        ids = _freeze(self, "ids", self.ids, np.int64, (None,), "tracks")
        n = ids.shape[0]
        otype = _freeze(self, "object_type", self.object_type, np.int8, (n,), "tracks")
        valid = _freeze(self, "valid", self.valid, np.bool_, (n, None), "tracks")
        t = valid.shape[1]
        _freeze(self, "xy_m", self.xy_m, np.float64, (n, t, 2), "tracks")
        _freeze(self, "vel_mps", self.vel_mps, np.float64, (n, t, 2), "tracks")
        for name in ("z_m", "yaw_rad", "length_m", "width_m", "height_m"):
            _freeze(self, name, getattr(self, name), np.float64, (n, t), "tracks")
        if len(np.unique(ids)) != n:
            values, counts = np.unique(ids, return_counts=True)
            raise ValueError(f"tracks.ids: duplicate track id(s) {values[counts > 1].tolist()}")
        bad_type = ~np.isin(otype, [int(v) for v in ObjectType])
        if bad_type.any():
            i = int(np.flatnonzero(bad_type)[0])
            raise ValueError(f"track {int(ids[i])}: unknown object_type {int(otype[i])}")
        for name in ("length_m", "width_m", "height_m"):
            negative = (getattr(self, name) < 0) & valid
            if negative.any():
                i, step = (int(v) for v in np.argwhere(negative)[0])
                raise ValueError(f"track {int(ids[i])} step {step}: negative {name}")

    @property
    def num_agents(self) -> int:
        return int(self.ids.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.valid.shape[1])

    @property
    def speed_mps(self) -> np.ndarray:
        """(A, T) float64 [m/s], norm of the velocity vector."""
        return np.hypot(self.vel_mps[..., 0], self.vel_mps[..., 1])

    def box_size_m(self, step: int) -> np.ndarray:
        """(A, 2) float64 [m], (length, width) at ``step``, or at the first valid step where invalid."""
        first_valid = np.where(self.valid.any(axis=1), self.valid.argmax(axis=1), 0)
        use = np.where(self.valid[:, step], step, first_valid)
        rows = np.arange(self.num_agents)
        return np.stack([self.length_m[rows, use], self.width_m[rows, use]], axis=1)

    @staticmethod
    def empty(num_steps: int) -> Tracks:
        """No agents over ``num_steps`` steps."""
        zeros2 = np.zeros((0, num_steps, 2))
        zeros = np.zeros((0, num_steps))
        return Tracks(ids=np.zeros(0, np.int64), object_type=np.zeros(0, np.int8), xy_m=zeros2,
                      z_m=zeros, yaw_rad=zeros, vel_mps=zeros2, length_m=zeros, width_m=zeros,
                      height_m=zeros, valid=np.zeros((0, num_steps), bool))


# --------------------------------------------------------------------------------------------
# Map features
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BoundarySegment:
    """A stretch of a lane bounded by a road line or road edge (indices into the lane polyline)."""

    lane_start_index: int
    lane_end_index: int
    boundary_feature_id: int
    boundary_type: int  # RoadLineType; UNKNOWN when the boundary is a road edge


@dataclass(frozen=True, eq=False)
class LaneNeighbor:
    """A neighbouring lane over an index range of both polylines, with the lines between them."""

    feature_id: int
    self_start_index: int
    self_end_index: int
    neighbor_start_index: int
    neighbor_end_index: int
    boundaries: tuple[BoundarySegment, ...] = ()


@dataclass(frozen=True, eq=False)
class Lane:
    """A lane centre line.

    Attributes:
        id: WOMD map feature id.
        xyz_m: (P, 3) float64 [m], centre-line points about 0.5 m apart (P >= 1).
        lane_type: ``LaneType`` value.
        speed_limit_mph: [mph] as stored in WOMD (0 = unknown); see ``speed_limit_mps``.
        interpolating: WOMD flag for lanes interpolated across intersections.
        entry_lanes: (E,) int64, ids of lanes whose last point is this lane's first point.
        exit_lanes: (X,) int64, ids of lanes whose first point is this lane's last point.
    """

    id: int
    xyz_m: np.ndarray
    lane_type: int = LaneType.SURFACE_STREET
    speed_limit_mph: float = 0.0
    interpolating: bool = False
    entry_lanes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    exit_lanes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    left_neighbors: tuple[LaneNeighbor, ...] = ()
    right_neighbors: tuple[LaneNeighbor, ...] = ()
    left_boundaries: tuple[BoundarySegment, ...] = ()
    right_boundaries: tuple[BoundarySegment, ...] = ()

    def __post_init__(self) -> None:
        where = f"lane {self.id}"
        xyz = _polyline(self, "xyz_m", where)
        _check_min_points(xyz, 1, f"{where}.xyz_m")
        _freeze(self, "entry_lanes", self.entry_lanes, np.int64, (None,), where)
        _freeze(self, "exit_lanes", self.exit_lanes, np.int64, (None,), where)
        if int(self.lane_type) not in _LANE_TYPES:
            raise ValueError(f"{where}: unknown lane_type {self.lane_type}")
        if not np.isfinite(self.speed_limit_mph) or self.speed_limit_mph < 0:
            raise ValueError(f"{where}: speed_limit_mph must be finite and >= 0, got {self.speed_limit_mph}")
        num_points = xyz.shape[0]
        for side in ("left_neighbors", "right_neighbors"):
            for neighbor in getattr(self, side):
                for index in (neighbor.self_start_index, neighbor.self_end_index):
                    if not 0 <= index < num_points:
                        raise ValueError(f"{where}.{side}: neighbour {neighbor.feature_id} index "
                                         f"{index} outside the lane's {num_points} points")

    @property
    def xy_m(self) -> np.ndarray:
        """(P, 2) float64 [m]."""
        return self.xyz_m[:, :2]

    @property
    def speed_limit_mps(self) -> float:
        """[m/s], 0 when WOMD gives none."""
        return self.speed_limit_mph * MPH_TO_MPS

    @property
    def length_m(self) -> float:
        """[m], polyline arc length."""
        return float(np.linalg.norm(np.diff(self.xy_m, axis=0), axis=1).sum())


@dataclass(frozen=True, eq=False)
class RoadLine:
    """A painted line. ``xyz_m``: (P, 3) float64 [m]."""

    id: int
    xyz_m: np.ndarray
    line_type: int = RoadLineType.UNKNOWN

    def __post_init__(self) -> None:
        _polyline(self, "xyz_m", f"road_line {self.id}")
        if int(self.line_type) not in _ROAD_LINE_TYPES:
            raise ValueError(f"road_line {self.id}: unknown line_type {self.line_type}")


@dataclass(frozen=True, eq=False)
class RoadEdge:
    """A road boundary (kerb or median). ``xyz_m``: (P, 3) float64 [m]."""

    id: int
    xyz_m: np.ndarray
    edge_type: int = RoadEdgeType.UNKNOWN

    def __post_init__(self) -> None:
        _polyline(self, "xyz_m", f"road_edge {self.id}")
        if int(self.edge_type) not in _ROAD_EDGE_TYPES:
            raise ValueError(f"road_edge {self.id}: unknown edge_type {self.edge_type}")


@dataclass(frozen=True, eq=False)
class StopSign:
    """A stop sign controlling ``lanes`` ((N,) int64 lane ids) at ``position_m`` ((3,) float64 [m])."""

    id: int
    lanes: np.ndarray
    position_m: np.ndarray

    def __post_init__(self) -> None:
        where = f"stop_sign {self.id}"
        _freeze(self, "lanes", self.lanes, np.int64, (None,), where)
        _freeze(self, "position_m", self.position_m, np.float64, (3,), where)


@dataclass(frozen=True, eq=False)
class PolygonFeature:
    """A crosswalk, speed bump or driveway: ``polygon_m`` (P, 3) float64 [m], closure implied."""

    id: int
    polygon_m: np.ndarray

    def __post_init__(self) -> None:
        _polyline_polygon(self, f"{type(self).__name__.lower()} {self.id}")


def _polyline_polygon(obj: Any, where: str) -> None:
    _freeze(obj, "polygon_m", obj.polygon_m, np.float64, (None, 3), where)


class Crosswalk(PolygonFeature):
    """A pedestrian crossing."""


class SpeedBump(PolygonFeature):
    """A speed bump."""


class Driveway(PolygonFeature):
    """A driveway entrance."""


@dataclass(frozen=True, eq=False)
class Occluder:
    """A static view blocker that WOMD does not have (building footprint, wall, hedge).

    Attributes:
        id: feature id, unique among all map features.
        polygon_m: (P, 2) float64 [m], footprint, counter-clockwise, P >= 3, closure implied.
        height_m: [m], blocks the view when taller than the sensor.
        kind: free-text class, e.g. ``building`` or ``parked_vehicle``.
    """

    id: int
    polygon_m: np.ndarray
    height_m: float = 10.0
    kind: str = "building"

    def __post_init__(self) -> None:
        where = f"occluder {self.id}"
        polygon = _freeze(self, "polygon_m", self.polygon_m, np.float64, (None, 2), where)
        _check_min_points(polygon, 3, f"{where}.polygon_m")
        if not np.isfinite(self.height_m) or self.height_m <= 0:
            raise ValueError(f"{where}: height_m must be > 0, got {self.height_m}")
        x, y = polygon[:, 0], polygon[:, 1]
        area2 = float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        if abs(area2) < 1e-9:
            raise ValueError(f"{where}: polygon has zero area")


@dataclass(frozen=True, eq=False)
class RoadMap:
    """Every static map feature of a scenario, by type, in WOMD order within each type."""

    lanes: tuple[Lane, ...] = ()
    road_lines: tuple[RoadLine, ...] = ()
    road_edges: tuple[RoadEdge, ...] = ()
    stop_signs: tuple[StopSign, ...] = ()
    crosswalks: tuple[Crosswalk, ...] = ()
    speed_bumps: tuple[SpeedBump, ...] = ()
    driveways: tuple[Driveway, ...] = ()
    occluders: tuple[Occluder, ...] = ()

    FEATURE_KINDS = ("lane", "road_line", "road_edge", "stop_sign", "crosswalk", "speed_bump",
                     "driveway", "occluder")

    def __post_init__(self) -> None:
        seen: dict[int, str] = {}
        for kind, features in self.by_kind().items():
            object.__setattr__(self, _plural(kind), tuple(features))
            for feature in features:
                if feature.id in seen:
                    raise ValueError(f"map feature id {feature.id} is used by a {seen[feature.id]} "
                                     f"and a {kind}")
                seen[feature.id] = kind

    def by_kind(self) -> dict[str, tuple[Any, ...]]:
        """Feature kind (``FEATURE_KINDS``) -> features."""
        return {kind: getattr(self, _plural(kind)) for kind in self.FEATURE_KINDS}

    @cached_property
    def lane_by_id(self) -> Mapping[int, Lane]:
        return {lane.id: lane for lane in self.lanes}

    def dangling_links(self) -> list[tuple[int, str, int]]:
        """(lane id, link kind, missing id) for entry/exit/neighbour links to absent lanes.

        WOMD crops maps around the scene, so real records have some; a converter must treat them
        as dead ends.
        """
        missing = []
        for lane in self.lanes:
            for kind, ids in (("entry", lane.entry_lanes), ("exit", lane.exit_lanes),
                              ("left", [n.feature_id for n in lane.left_neighbors]),
                              ("right", [n.feature_id for n in lane.right_neighbors])):
                missing += [(lane.id, kind, int(i)) for i in ids if int(i) not in self.lane_by_id]
        return missing


def _plural(kind: str) -> str:
    return kind + "s"


# --------------------------------------------------------------------------------------------
# Signals and the scenario
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TrafficSignals:
    """Traffic-signal states of the lanes they control, per step.

    Attributes:
        lane_ids: (S,) int64, controlled lanes (WOMD: the lanes inside the intersection).
        state: (T, S) int8, ``SignalState`` per step; UNKNOWN where not reported.
        reported: (T, S) bool, whether the log reported the lane at that step.
        stop_point_m: (S, 3) float64 [m], where traffic stops for the lane.
    """

    lane_ids: np.ndarray
    state: np.ndarray
    reported: np.ndarray
    stop_point_m: np.ndarray

    def __post_init__(self) -> None:
        ids = _freeze(self, "lane_ids", self.lane_ids, np.int64, (None,), "signals")
        s = ids.shape[0]
        state = _freeze(self, "state", self.state, np.int8, (None, s), "signals")
        _freeze(self, "reported", self.reported, np.bool_, state.shape, "signals")
        _freeze(self, "stop_point_m", self.stop_point_m, np.float64, (s, 3), "signals")
        if len(np.unique(ids)) != s:
            raise ValueError("signals.lane_ids: a lane appears twice")
        never = ~self.reported.any(axis=0)
        if never.any():
            raise ValueError(f"signals: lane {int(ids[np.argmax(never)])} is never reported (drop the column)")
        bad = ~np.isin(state, [int(v) for v in SignalState])
        if bad.any():
            step, col = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(f"signal of lane {int(ids[col])} step {step}: "
                             f"unknown state {int(state[step, col])}")

    @property
    def num_steps(self) -> int:
        return int(self.state.shape[0])

    @staticmethod
    def empty(num_steps: int) -> TrafficSignals:
        return TrafficSignals(lane_ids=np.zeros(0, np.int64), state=np.zeros((num_steps, 0), np.int8),
                              reported=np.zeros((num_steps, 0), bool), stop_point_m=np.zeros((0, 3)))


@dataclass(frozen=True, eq=False)
class Scenario:
    """One scene: tracks, map, signals and the labels WOMD attaches to them.

    Attributes:
        scenario_id: WOMD scenario id (non-empty).
        timestamps_s: (T,) float64 [s], strictly increasing.
        current_index: index of the "current" step (WOMD motion set: 10).
        tracks: every agent's states over the T steps.
        sdc_index: index into tracks of the self-driving car (-1 when none).
        road_map: static map features.
        signals: traffic-signal states over the T steps (or none).
        tracks_to_predict: (Q,) int64, indices into tracks.
        prediction_difficulty: (Q,) int8, WOMD difficulty level of each.
        objects_of_interest: (I,) int64, track ids.
        metadata_json: JSON object text; synthetic scenes record their family, seed and
            parameters here. Empty for WOMD records.
    """

    scenario_id: str
    timestamps_s: np.ndarray
    current_index: int
    tracks: Tracks
    sdc_index: int
    road_map: RoadMap
    signals: TrafficSignals
    tracks_to_predict: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    prediction_difficulty: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    objects_of_interest: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    metadata_json: str = ""

    def __post_init__(self) -> None:
        where = f"scenario {self.scenario_id!r}"
        if not isinstance(self.scenario_id, str) or not self.scenario_id:
            raise ValueError("scenario: scenario_id must be a non-empty string")
        ts = _freeze(self, "timestamps_s", self.timestamps_s, np.float64, (None,), where)
        t = ts.shape[0]
        if t and np.any(np.diff(ts) <= 0):
            raise ValueError(f"{where}: timestamps_s must increase strictly")
        if t and not 0 <= self.current_index < t:
            raise ValueError(f"{where}: current_index {self.current_index} outside 0..{t - 1}")
        if self.tracks.num_agents and self.tracks.num_steps != t:
            raise ValueError(f"{where}: tracks have {self.tracks.num_steps} steps, timestamps {t}")
        if self.signals.lane_ids.size and self.signals.num_steps != t:
            raise ValueError(f"{where}: signals have {self.signals.num_steps} steps, timestamps {t}")
        if not -1 <= self.sdc_index < self.tracks.num_agents:
            raise ValueError(f"{where}: sdc_index {self.sdc_index} outside the "
                             f"{self.tracks.num_agents} tracks")
        ttp = _freeze(self, "tracks_to_predict", self.tracks_to_predict, np.int64, (None,), where)
        _freeze(self, "prediction_difficulty", self.prediction_difficulty, np.int8, ttp.shape, where)
        _freeze(self, "objects_of_interest", self.objects_of_interest, np.int64, (None,), where)
        out_of_range = (ttp < 0) | (ttp >= self.tracks.num_agents)
        if out_of_range.any():
            raise ValueError(f"{where}: tracks_to_predict index {int(ttp[out_of_range][0])} "
                             f"outside the {self.tracks.num_agents} tracks")
        if self.metadata_json:
            try:
                parsed = json.loads(self.metadata_json)
            except json.JSONDecodeError as error:
                raise ValueError(f"{where}: metadata_json is not JSON: {error}") from None
            if not isinstance(parsed, dict):
                raise ValueError(f"{where}: metadata_json must hold a JSON object")

    @property
    def num_steps(self) -> int:
        return int(self.timestamps_s.shape[0])

    @property
    def dt_s(self) -> float:
        """[s], median step length (0.1 s in WOMD)."""
        return float(np.median(np.diff(self.timestamps_s))) if self.num_steps > 1 else 0.1

    @property
    def metadata(self) -> dict[str, Any]:
        return json.loads(self.metadata_json) if self.metadata_json else {}

    def equals(self, other: Scenario) -> bool:
        """Exact equality of every field (arrays compared by value and dtype)."""
        return arrays_equal(self, other)

    def replace(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, **changes)
