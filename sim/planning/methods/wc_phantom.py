"""WC-phantom: worst-case phantom vehicles at occlusion boundaries -> dynamic speed limit and stop line.

A worst-case phantom method close to Orzechowski et al. (ITSC 2018, "Tackling Occlusions & Limited
Sensor Range with Set-based Safety Verification"): one phantom vehicle is assumed at the occlusion
boundary of every lane that conflicts with the ego's path, driving at the lane limit and accelerating
to a top speed; its earliest arrival at the conflict point gives a stopping-distance speed limit and a
stop line (hard constraints). There is no risk term; the visible-agent collision term of the shared
optimizer stays. (It was registered as ``srq-p`` before; it is not Park et al.'s simplified
reachability quantification, which is ``sim.planning.methods.srqp``.)

Steps (numbered as in the code):

1. Conflict lanes (static, once per path and map): a lane conflicts where its centre line comes within
   ``conflict_distance_m`` of the ego path; its conflict point is the first such lane point in the
   lane's driving direction (where a vehicle on it enters the ego's corridor), at lane arc length
   ``u_c`` and ego-path arc length ``s_c``. Lanes that run along the path there (heading within
   ``min_conflict_angle_rad`` of the path's, either direction: the ego's own lanes, its branches,
   oncoming lanes and shallow merges) are not conflicts. Upstream of the conflict point lie the lane's
   earlier points and, through ``entry_lanes``, its predecessors' points, up to ``max_upstream_m``
   along the lanes; each with its distance ``d`` to the conflict point.
2. Occlusion boundary (per plan): of the conflicts ahead of the ego (within ``lookahead_m``), the
   upstream points are classified by line of sight from the ego's pose against the map's occluders and
   the visible agents' current boxes (``PlannerInput.visible``). The phantom
   sits at the occluded upstream point nearest the conflict point; a conflict with no occluded
   upstream point has no phantom (points beyond the sensor range count as seen unless
   ``phantoms_out_of_view``), nor one with a visible vehicle on its lanes between the phantom and the
   conflict point (the phantom cannot overtake it in lane; queued cross traffic would otherwise pin
   a phantom just behind its last car).
3. Simplified reachability: the phantom starts at ``v_p`` (the lane's speed limit, else
   ``phantom_speed_mps``) and accelerates at ``phantom_accel_mps2`` up to ``phantom_max_speed_mps``;
   its front reaches the conflict point after ``d_eff = max(d - phantom_length_m / 2, 0)`` at the
   earliest time ``t_p`` (closed form). Since it may also stop there, the conflict zone
   ``[s_c - zone_half_length_m, s_c + zone_half_length_m]`` is reachable for every ``t >= t_p``.
4. Who goes first: with the ego's predicted arc lengths ``s_pred(t)`` (its previous plan shifted by one
   step, continued at its last speed; constant current speed on the first call), the ego clears the
   zone (its rear past ``s_clear = s_c + zone_half_length_m + L_ego / 2``) at ``t_clear``. If
   ``t_clear + time_gap_s <= t_p`` the ego passes first and the phantom adds no constraint.
5. Constraints, with ``s_stop = s_c - zone_half_length_m - L_ego / 2`` (ego centre when its front
   reaches the zone):
   - dynamic speed limit ``v_k <= sqrt(2 |brake_mps2| max(s_stop - s_pred_k, 0))`` at every horizon
     step k: from its predicted position the ego can always stop before the zone should the phantom
     appear (the optimizer's speed bound ramps down from the current speed at comfortable braking,
     so the limit never makes the problem infeasible);
   - stop line ``s_k <= s_stop`` for the horizon steps with ``t_k >= t_p - time_gap_s``.
   Feasibility: if braking at the optimizer's ``a_min_mps2`` cannot stop the ego before ``s_stop``
   (``v0^2 / (2 |a_min|) > s_stop - s0``) the ego is committed and that phantom adds nothing: it
   proceeds, as the paper's baseline does. Constraints of several phantoms combine by the minimum.

Simplifications against the original: phantoms follow lane centre lines only (no pedestrians, no
lateral reachable set); one phantom per conflict (the nearest occluded point); the speed limit is
evaluated at predicted positions (a time-indexed bound, the optimizer takes no state-dependent one);
the visibility model is the project's ray model with the protocol's ``FovConfig`` (the one every
method is given in ``PlannerInput.fov``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scenarios.bounds import bounded, check_bounds
from scenarios.conflicts import corridor_entries
from scenarios.geometry import arc_length_m
from scenarios.model import Lane, RoadMap
from scenarios.visibility import POINT_OCCLUDED, POINT_OUT_OF_VIEW, point_visibility
from sim.planning.methods.base import Planner, PlannerInput, SpeedPlan, register_planner
from sim.planning.optimizer import OptimizerConfig, SpeedProblem
from sim.planning.path import ReferencePath

__all__ = ["Conflict", "Phantom", "WcPhantomConfig", "WcPhantomPlanner", "earliest_arrival_s", "find_conflicts"]



@dataclass(frozen=True)
class WcPhantomConfig:
    """WC-phantom settings (see the module docstring for the steps they belong to).

    Attributes:
        conflict_distance_m: step 1, a lane point this close to the ego path is in its corridor [m].
        min_conflict_angle_rad: step 1, lanes closer than this to the path's heading (or its reverse)
            at the conflict point run along the path and are no conflict [rad].
        max_upstream_m: step 1, how far upstream of a conflict point a phantom is looked for [m].
        lane_half_width_m: step 2, a visible vehicle whose centre is this close to an upstream lane point
            is on that lane and shields the phantoms behind it [m].
        lookahead_m: step 2, conflicts are considered up to this far ahead of the ego centre [m].
        phantoms_out_of_view: step 2, lane points beyond the sensor range/sector may hide a phantom too.
        phantom_speed_mps: step 3, phantom speed at the boundary where the lane gives no limit [m/s].
        use_lane_speed_limit: step 3, start the phantom at its lane's speed limit where there is one.
        phantom_max_speed_mps: step 3, the phantom's top speed (never below its start speed) [m/s].
        phantom_accel_mps2: step 3, the phantom's acceleration, >= 0 [m/s^2].
        phantom_length_m: step 3, phantom length; its front is half of it ahead of its centre [m].
        zone_half_length_m: steps 3-5, half the conflict zone's extent along the ego path [m].
        time_gap_s: steps 4-5, time the ego must have cleared the zone before the phantom [s].
        brake_mps2: step 5, deceleration of the dynamic speed limit, < 0 [m/s^2].
    """

    conflict_distance_m: float = bounded(2.5, low=0.0, high=50.0, low_open=True, why="a gap between paths")
    min_conflict_angle_rad: float = bounded(math.radians(20.0), low=0.0, high=math.pi / 2, high_open=True,
                                            why="an angle below a right angle")
    max_upstream_m: float = bounded(60.0, low=0.0, high=1000.0, low_open=True, why="a distance along a lane")
    lane_half_width_m: float = bounded(1.75, low=0.0, high=5.0, low_open=True, why="half a lane's width")
    lookahead_m: float = bounded(60.0, low=0.0, high=1000.0, low_open=True, why="a distance along the path")
    phantoms_out_of_view: bool = False
    phantom_speed_mps: float = bounded(11.2, low=0.0, high=70.0, low_open=True,
                                       why="a road speed")  # [m/s] 25 mph
    use_lane_speed_limit: bool = True
    phantom_max_speed_mps: float = bounded(13.4, low=0.0, high=70.0, low_open=True,
                                           why="a road speed")  # [m/s] 30 mph
    phantom_accel_mps2: float = bounded(2.0, low=0.0, high=15.0, why="a car's acceleration (1 g is 9.8 m/s^2)")
    phantom_length_m: float = bounded(4.5, low=0.0, high=30.0, why="a road vehicle's length")
    zone_half_length_m: float = bounded(2.5, low=0.0, high=100.0, why="half a conflict zone's length")
    time_gap_s: float = bounded(1.0, low=0.0, high=60.0, why="a time gap within a scene")
    brake_mps2: float = bounded(-3.0, low=-15.0, high=0.0, high_open=True, why="a car's braking (1 g is 9.8 "
                                "m/s^2)")

    def __post_init__(self) -> None:
        check_bounds(self)


@dataclass(frozen=True, eq=False)
class Conflict:
    """A lane entering the ego's corridor, with the lane points upstream of where it does (step 1).

    Attributes:
        lane_id: WOMD id of the lane whose point is the conflict point.
        s_m: [m] ego-path arc length of the conflict point.
        upstream_xy_m: (P, 2) float64 [m] upstream lane points (the conflict point included).
        upstream_d_m: (P,) float64 [m] distance along the lanes from each point to the conflict point.
        phantom_speed_mps: [m/s] speed a phantom on these lanes starts with.
    """

    lane_id: int
    s_m: float
    upstream_xy_m: np.ndarray
    upstream_d_m: np.ndarray
    phantom_speed_mps: float


@dataclass(frozen=True)
class Phantom:
    """A phantom vehicle at an occlusion boundary and what it implies (steps 2-5).

    Attributes:
        lane_id: lane of its conflict point.
        xy_m: (2,) float64 [m] its position.
        distance_m: [m] along the lanes to the conflict point.
        arrival_s: [s] earliest time its front reaches the conflict point.
        conflict_s_m: [m] ego-path arc length of the conflict point.
        stop_s_m: [m] ego-centre arc length where the ego's front reaches the conflict zone.
        constrained: whether it constrains the ego (False: the ego passes first or is committed).
    """

    lane_id: int
    xy_m: np.ndarray
    distance_m: float
    arrival_s: float
    conflict_s_m: float
    stop_s_m: float
    constrained: bool


def earliest_arrival_s(distance_m: float, speed_mps: float, accel_mps2: float, max_speed_mps: float) -> float:
    """Step 3: time [s] to cover ``distance_m`` from ``speed_mps``, accelerating up to ``max_speed_mps``."""
    if distance_m <= 0:
        return 0.0
    top = max(max_speed_mps, speed_mps)
    if accel_mps2 <= 0 or speed_mps >= top:
        return distance_m / speed_mps if speed_mps > 0 else math.inf
    ramp_m = (top * top - speed_mps * speed_mps) / (2.0 * accel_mps2)  # distance to reach the top speed
    if distance_m <= ramp_m:
        return (math.sqrt(speed_mps * speed_mps + 2.0 * accel_mps2 * distance_m) - speed_mps) / accel_mps2
    return (top - speed_mps) / accel_mps2 + (distance_m - ramp_m) / top


def _lane_arc_m(lane: Lane) -> np.ndarray:
    return arc_length_m(lane.xy_m)  # (P,)


def _upstream(road_map: RoadMap, lane: Lane, index: int, max_upstream_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Step 1: lane points upstream of ``lane``'s point ``index`` within ``max_upstream_m`` along the lanes.

    Walks ``entry_lanes`` backwards (each lane once; links to lanes missing from the cropped map are
    dead ends). Returns (P, 2) points and (P,) distances to the start point.
    """
    points, distances = [], []
    stack = [(lane, index, 0.0)]  # (lane, last upstream index, distance of that point)
    visited = {lane.id}
    while stack:
        current, last, offset = stack.pop()
        arc = _lane_arc_m(current)
        d = offset + arc[last] - arc[: last + 1]  # (last + 1,)
        keep = d <= max_upstream_m
        points.append(current.xy_m[: last + 1][keep])
        distances.append(d[keep])
        start_d = offset + arc[last]
        if start_d >= max_upstream_m:
            continue
        for entry_id in current.entry_lanes:
            entry = road_map.lane_by_id.get(int(entry_id))
            if entry is None or entry.id in visited:
                continue
            visited.add(entry.id)
            # The predecessor's last point is this lane's first point: continue one point before it.
            if entry.xy_m.shape[0] >= 2:
                entry_arc = _lane_arc_m(entry)
                stack.append((entry, entry.xy_m.shape[0] - 2, start_d + entry_arc[-1] - entry_arc[-2]))
    return np.concatenate(points), np.concatenate(distances)


def find_conflicts(path: ReferencePath, road_map: RoadMap, config: WcPhantomConfig) -> list[Conflict]:
    """Step 1: every lane entering the ego path's corridor at an angle, with its upstream points."""
    cos_aligned = math.cos(config.min_conflict_angle_rad)
    conflicts = []
    for entry in corridor_entries(path, road_map, config.conflict_distance_m):
        if abs(entry.cos) >= cos_aligned:
            continue
        lane = entry.lane
        points, distances = _upstream(road_map, lane, entry.index, config.max_upstream_m)
        speed = (lane.speed_limit_mps if config.use_lane_speed_limit and lane.speed_limit_mps > 0
                 else config.phantom_speed_mps)
        conflicts.append(Conflict(int(lane.id), float(entry.s_m[entry.index]), points, distances, float(speed)))
    return conflicts


@register_planner("wc-phantom")
class WcPhantomPlanner(Planner):
    """Worst-case phantoms (after Orzechowski et al. 2018): the shared optimizer plus phantom hard constraints."""

    config_class = WcPhantomConfig
    config: WcPhantomConfig

    def __init__(self, optimizer_config: OptimizerConfig | None = None, config: WcPhantomConfig | None = None) -> None:
        super().__init__(optimizer_config, config)
        self._conflict_key: tuple[ReferencePath, RoadMap] | None = None
        self._conflicts: list[Conflict] = []
        self._previous_s_m: np.ndarray | None = None
        self._previous_v_mps: np.ndarray | None = None
        self.last_phantoms: tuple[Phantom, ...] = ()

    def reset(self) -> None:
        super().reset()
        self._conflict_key = None
        self._conflicts = []
        self._previous_s_m = self._previous_v_mps = None
        self.last_phantoms = ()

    def _conflicts_for(self, path: ReferencePath, road_map: RoadMap) -> list[Conflict]:
        key = self._conflict_key
        if key is None or key[0] is not path or key[1] is not road_map:
            self._conflicts = find_conflicts(path, road_map, self.config)
            self._conflict_key = (path, road_map)
        return self._conflicts

    def _predicted_s_m(self, planner_input: PlannerInput, times_s: np.ndarray) -> np.ndarray:
        """Step 4: the ego's predicted arc length at ``times_s`` (previous plan, else constant speed)."""
        s0, v0 = planner_input.s_m, max(planner_input.speed_mps, 0.0)
        dt = self.optimizer.config.dt_s
        if self._previous_s_m is None or self._previous_v_mps is None:
            return s0 + v0 * times_s
        # The previous plan's step 1 is now; its later steps are this plan's steps 1..K-1.
        s_plan = np.concatenate([[s0], self._previous_s_m[1:] - self._previous_s_m[0] + s0])  # (K,)
        t_plan = dt * np.arange(s_plan.shape[0])  # (K,)
        last_v = float(self._previous_v_mps[-1])
        return np.where(times_s <= t_plan[-1], np.interp(times_s, t_plan, s_plan),
                        s_plan[-1] + last_v * (times_s - t_plan[-1]))

    def phantoms(self, planner_input: PlannerInput) -> list[Phantom]:
        """Steps 2-4: the phantoms of the conflicts ahead, and whether each constrains the ego."""
        cfg, opt = self.config, self.optimizer.config
        s0, v0 = planner_input.s_m, max(planner_input.speed_mps, 0.0)
        half_length = planner_input.ego_length_m / 2
        ahead = [c for c in self._conflicts_for(planner_input.path, planner_input.road_map)
                 if s0 - half_length < c.s_m + cfg.zone_half_length_m and c.s_m <= s0 + cfg.lookahead_m]
        if not ahead:
            return []
        # Blockers: the visible agents' current boxes.
        blockers = planner_input.visible.boxes  # (O, 5)
        xy = blockers[:, :2]  # (O, 2)
        points = np.concatenate([c.upstream_xy_m for c in ahead])  # (P, 2)
        codes = point_visibility(planner_input.ego_xy_m, planner_input.ego_yaw_rad, points, blockers,
                                 planner_input.road_map.occluders, planner_input.fov.config)
        hidden = (codes == POINT_OCCLUDED) | (cfg.phantoms_out_of_view & (codes == POINT_OUT_OF_VIEW))
        bounds = np.cumsum([0] + [c.upstream_d_m.shape[0] for c in ahead])
        phantoms = []
        for c, lo, hi in zip(ahead, bounds[:-1], bounds[1:], strict=True):
            occluded = np.flatnonzero(hidden[lo:hi])
            if occluded.size == 0:
                continue
            nearest = occluded[np.argmin(c.upstream_d_m[occluded])]
            distance = float(c.upstream_d_m[nearest])
            if xy.shape[0]:
                # A visible vehicle on the lane between the phantom and the conflict point shields it: the
                # phantom cannot overtake it in lane (the vehicle itself is the collision term's business).
                gap = np.linalg.norm(c.upstream_xy_m[:, None, :] - xy[None, :, :], axis=-1)  # (P_c, O)
                on_lane = gap.min(axis=0) <= cfg.lane_half_width_m  # (O,)
                agent_d = c.upstream_d_m[np.argmin(gap, axis=0)]  # (O,)
                if np.any(on_lane & (agent_d < distance)):
                    continue
            arrival = earliest_arrival_s(max(distance - cfg.phantom_length_m / 2, 0.0), c.phantom_speed_mps,
                                         cfg.phantom_accel_mps2, cfg.phantom_max_speed_mps)
            stop = c.s_m - cfg.zone_half_length_m - half_length
            clear = c.s_m + cfg.zone_half_length_m + half_length
            # Step 4: when does the ego clear the zone along its predicted motion?
            t_clear = self._clear_time_s(planner_input, clear)
            passes_first = t_clear + cfg.time_gap_s <= arrival
            # Step 5's feasibility test, with the optimizer's own tolerance on position bounds.
            committed = v0 * v0 / (2.0 * -opt.a_min_mps2) > stop - s0 + opt.bound_tol_m
            phantoms.append(Phantom(c.lane_id, points[lo + nearest].copy(), distance, arrival, c.s_m, stop,
                                    constrained=not (passes_first or committed)))
        return phantoms

    def _clear_time_s(self, planner_input: PlannerInput, clear_s_m: float) -> float:
        opt = self.optimizer.config
        times = opt.dt_s * np.arange(0, 4 * opt.horizon_steps + 1)  # (4K + 1,) four horizons ahead
        s_pred = self._predicted_s_m(planner_input, times)
        past = np.flatnonzero(s_pred >= clear_s_m)
        return float(times[past[0]]) if past.size else math.inf

    def constraints(self, planner_input: PlannerInput, phantoms: list[Phantom]) -> tuple[np.ndarray, np.ndarray]:
        """Step 5: (K,) speed limit [m/s] (inf: none) and (K,) stop line [m] (NaN: none)."""
        opt = self.optimizer.config
        k = opt.horizon_steps
        t = opt.dt_s * np.arange(1, k + 1)  # (K,)
        limit = np.full(k, np.inf)
        stop = np.full(k, np.nan)
        active = [p for p in phantoms if p.constrained]
        if not active:
            return limit, stop
        s_pred = self._predicted_s_m(planner_input, t)  # (K,)
        for p in active:
            room = np.maximum(p.stop_s_m - s_pred, 0.0)  # (K,)
            limit = np.minimum(limit, np.sqrt(2.0 * -self.config.brake_mps2 * room))
            line = np.where(t >= p.arrival_s - self.config.time_gap_s, p.stop_s_m, np.nan)
            stop = np.fmin(stop, line)  # fmin skips NaN
        return limit, stop

    def _plan(self, planner_input: PlannerInput) -> SpeedPlan:
        phantoms = self.phantoms(planner_input)
        limit, stop = self.constraints(planner_input, phantoms)
        self.last_phantoms = tuple(phantoms)
        base_limit = planner_input.speed_limit_mps * 1.1  # as in Planner.base_problem
        changes = {}
        if np.isfinite(limit).any():
            changes["speed_limit_mps"] = np.minimum(limit, base_limit)
        if np.isfinite(stop).any():
            changes["stop_s_m"] = stop
        problem: SpeedProblem = self.base_problem(planner_input, **changes)
        plan = self.optimizer.solve(problem)
        self._previous_s_m, self._previous_v_mps = np.asarray(plan.s_m), np.asarray(plan.v_mps)
        return plan
