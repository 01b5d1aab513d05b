"""The occlusion-critical scene families: the paper's four figure scenes with scripted traffic, their knobs
and their benign twins.

Each scene (``build_critical_scene``) is a synthetic map of ``scenarios.synthetic`` with an ego on the minor
movement and an interactor on the priority movement that reaches the conflict close in time to the ego's
nominal (risk-ignorant) progress while it is hidden. Its parameters are drawn per scene from a seeded
generator; the ones a study may fix are the *knobs* (``CRITICAL_KNOBS``, read by sweeps as
``corpus.knobs.NAME``, by frontiers and by falsification), declared here beside the code that reads them.

Benign twins (``twin`` knob): the same map, seed and draws with the interactor removed (``removed``) or
passing the conflict ``twin_shift_s`` before the nominal ego (``shifted``), so the scene prices caution:
a planner that slows there gains nothing.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from scenarios import geometry
from scenarios.geometry import arc_length_m, wrap_angle_rad
from scenarios.knobs import Knob, check_knobs
from scenarios.model import Lane, ObjectType, Scenario, SignalState, Tracks, TrafficSignals
from scenarios.synthetic import (
    DT_S,
    FAMILIES,
    NUM_STEPS,
    _assemble,
    _json_ready,
    _left_turn,
    _uniform,
    _wrap,
    build_map,
)

TWINS: tuple[str, ...] = ("critical", "removed", "shifted")
"""``critical``: the scene as drawn; ``removed``: its interactor removed; ``shifted``: its interactor passes
the conflict ``twin_shift_s`` before the nominal ego. The last two are its benign twins."""
BENIGN_TWINS: tuple[str, ...] = TWINS[1:]

CRITICAL_KNOBS: dict[str, Knob] = {k.name: k for k in (
    Knob("ego_arrival_s", "float", "s", "when the nominal (risk-ignorant) ego reaches the conflict",
         "uniform 3.5-6.5 s; a short approach arrives as late as it allows", low=3.0, high=7.0),
    Knob("ego_cruise_factor", "float", "-", "the ego's start speed as a share of its cruise speed (the speed limit)",
         "uniform 0.97-1.0", low=0.8, high=1.0),
    Knob("interactor_delay_s", "float", "s", "when the interactor reaches the conflict after the nominal ego "
         "(negative: before)", "uniform -0.2 to 0.3 s", low=-4.0, high=4.0),
    Knob("interactor_speed_factor", "float", "-", "the interactor's speed as a share of its lane's speed limit",
         "uniform 0.95-1.02", low=0.7, high=1.2),
    Knob("occluder_length_m", "float", "m", "length of the large vehicle waiting in the junction (it hides "
         "the interactor)", "uniform 5.5-12 m (van, box truck, bus)", low=4.5, high=14.0,
         families=("critical_left_turn",)),
    Knob("occluder_setback_m", "float", "m", "how far the waiting vehicle's front stands short of the ego's path",
         "uniform 3-6 m", low=1.0, high=10.0, families=("critical_left_turn",)),
    Knob("twin", "choice", "", "the scene as drawn, or a benign twin of it", "critical", choices=TWINS),
    Knob("twin_shift_s", "float", "s", "how long before the nominal ego the interactor of a 'shifted' twin "
         "passes the conflict", "4.0 s (TWIN_SHIFT_S)",
         low=2.0, high=6.0),
)}
"""Every knob of the occlusion-critical families, declared once (``scenarios.knobs.Knob``)."""

TWIN_SHIFT_S = 4.0  # [s] the critical TTC (3 s) plus a second for the car to clear the conflict: every shifted
# twin then falls outside the selection's conflict (at 3.0 s, 1 of 16 twins of seed 3 still passed it)


@dataclass(frozen=True)
class CriticalKnobs:
    """The knobs a corpus fixes (None: drawn per scene as ``CRITICAL_KNOBS`` says). Values are checked against
    their declared domains at construction.

    Attributes:
        ego_arrival_s: [s] nominal ego arrival at the conflict.
        ego_cruise_factor: [-] start speed / cruise speed.
        interactor_delay_s: [s] interactor arrival after the nominal ego.
        interactor_speed_factor: [-] interactor speed / its speed limit.
        occluder_length_m: [m] the waiting vehicle's length (left turn).
        occluder_setback_m: [m] the waiting vehicle's front short of the ego's path (left turn).
        twin: one of ``TWINS``.
        twin_shift_s: [s] the shifted twin's interactor passes this long before the nominal ego.
    """

    ego_arrival_s: float | None = None
    ego_cruise_factor: float | None = None
    interactor_delay_s: float | None = None
    interactor_speed_factor: float | None = None
    occluder_length_m: float | None = None
    occluder_setback_m: float | None = None
    twin: str = "critical"
    twin_shift_s: float = TWIN_SHIFT_S

    def __post_init__(self) -> None:
        for name, value in check_knobs(self.set_values(), CRITICAL_KNOBS, where="knobs.").items():
            object.__setattr__(self, name, value)
        if self.twin != "critical" and self.interactor_delay_s is not None:
            raise ValueError("knobs.interactor_delay_s is the critical scene's; a benign twin sets its own "
                             f"(twin = {self.twin!r})")

    def set_values(self) -> dict[str, Any]:
        """The knobs that differ from the drawn scene (twin and twin_shift_s count only off their defaults)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) is not None}
        if out.get("twin") == "critical":
            out.pop("twin")
        if out.get("twin_shift_s") == TWIN_SHIFT_S:
            out.pop("twin_shift_s")
        return out

    @property
    def is_default(self) -> bool:
        return not self.set_values()

    @staticmethod
    def from_dict(values: dict[str, Any]) -> CriticalKnobs:
        """Knobs from plain data (a spec table, a scene's metadata), refusing unknown names by name."""
        check_knobs(values, CRITICAL_KNOBS, where="knobs.")
        return CriticalKnobs(**values)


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


def _knob(value: float | None, drawn: float) -> float:
    """A knob's value where it is set, else the value drawn (drawn either way, so the draws stay in step)."""
    return drawn if value is None else float(value)


def knob_suffix(knobs: CriticalKnobs) -> str:
    """The scene-id suffix of a scene built with knobs: the twin kind, then a short digest of the other values
    (``removed``, ``shifted``, ``k3f2a9c1d``), so each knob setting is its own scene id."""
    import hashlib

    values = knobs.set_values()
    twin = values.pop("twin", None)
    parts = [twin] if twin else []
    if values:
        parts.append("k" + hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()[:8])
    return "-".join(parts)


def _agents_to_tracks(agents: list[_Agent], num_steps: int, dt_s: float, ids: np.ndarray | None = None) -> Tracks:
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
    return Tracks(ids=_CRITICAL_ID_BASE + np.arange(a, dtype=np.int64) if ids is None else np.asarray(ids, np.int64),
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
                         knobs: CriticalKnobs | None = None) -> Scenario:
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
    the same scene. ``knobs`` (``CriticalKnobs``) replace drawn values after they are drawn, so every other
    draw stays (a knob left unset gives the scene bitwise as without knobs), and choose a benign twin. The
    knobs set go into ``metadata["knobs"]`` with the
    effective value of every knob. Raises ``ValueError`` when no map of the first 64 has the movements or a
    knob does not apply to the family.
    """
    if family not in CRITICAL_FAMILIES:
        raise ValueError(f"unknown critical family {family!r}; known: {', '.join(CRITICAL_FAMILIES)}")
    knobs = knobs or CriticalKnobs()
    for name in knobs.set_values():
        if CRITICAL_KNOBS[name].families and family not in CRITICAL_KNOBS[name].families:
            raise ValueError(f"knob {name!r} applies to {', '.join(CRITICAL_KNOBS[name].families)} only, "
                             f"not {family!r}")
    effective: dict[str, Any] = {"twin": knobs.twin}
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
    cruise = _knob(knobs.ego_cruise_factor, _uniform(rng, 0.97, 1.0, 3))  # starts at cruise: nominal = NOAP's
    t_ego = _knob(knobs.ego_arrival_s, _uniform(rng, 3.5, 6.5, 2))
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
    speed_factor = _knob(knobs.interactor_speed_factor, _uniform(rng, 0.95, 1.02, 3))
    v_other = other_route.speed_limit_mps * speed_factor
    delay_s = _knob(knobs.interactor_delay_s, _uniform(rng, -0.2, 0.3, 2))
    if knobs.twin == "shifted":  # passes the conflict well before the nominal ego: out of conflict
        delay_s = -knobs.twin_shift_s
    t_other = t_ego + delay_s
    effective.update(ego_arrival_s=t_ego, ego_cruise_factor=cruise, interactor_delay_s=delay_s,
                     interactor_speed_factor=speed_factor)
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
        size = (_knob(knobs.occluder_length_m, size[0]), *size[1:])
        crossing = _route_crossing(ego_route, lane)
        setback = _knob(knobs.occluder_setback_m, _uniform(rng, 3.0, 6.0, 2))
        effective.update(occluder_length_m=size[0], occluder_setback_m=setback)
        front_s = (crossing[1] if crossing else lane.junction_s_m) - setback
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
    agents = [ego, *agents_other]
    ids = _CRITICAL_ID_BASE + np.arange(len(agents), dtype=np.int64)  # ego 100, interactor 101, ...
    if knobs.twin == "removed":  # the same scene without its interactor; every other track keeps its id
        agents, ids = [agents[0], *agents[2:]], np.delete(ids, 1)
    tracks = _agents_to_tracks(agents, num_steps, dt_s, ids)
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
    scenario_id = f"{family}-s{seed}-{index:05d}-a{attempt}"
    if not knobs.is_default:  # a scene without knobs keeps its bytes (and its hash) as before knobs existed
        if knobs.twin != "critical":
            effective["twin_shift_s"] = knobs.twin_shift_s
        metadata["knobs"] = {"set": knobs.set_values(), "effective": effective, "drawn_scene_id": scenario_id}
        if knobs.twin != "critical":
            metadata["twin"] = {"kind": knobs.twin, "of": scenario_id}
        scenario_id = f"{scenario_id}-{knob_suffix(knobs)}"
    metadata.setdefault("layout", layout)
    return map_scene.replace(
        scenario_id=scenario_id, tracks=tracks, sdc_index=0,
        signals=signals, metadata_json=json.dumps(_json_ready(metadata), sort_keys=True, separators=(",", ":")))



def scene_hazard(scenario: Scenario) -> str:
    """``critical`` (an occlusion-critical scene: its stored selection names an occluded interactor),
    ``benign`` (a benign twin of one), or ``unlabelled`` (any other scene)."""
    metadata = scenario.metadata
    if metadata.get("twin", {}).get("kind", "critical") != "critical":
        return "benign"
    selection = metadata.get("selection") or {}
    if selection.get("selection") == "critical" and selection.get("interactions"):
        return "critical"
    return "unlabelled"
