"""SRQ-P: Simplified Reachability Quantification -> dynamic speed limit (a hard constraint on the optimizer).

The paper's Baseline2 (Park et al., RA-L 2023; DESIGN.md section 4): "Simplified Reachability
Quantification to efficiently compute the risk posed by potential phantom agents in occluded areas
... translated into a dynamic speed limit, which serves as a hard constraint for re-planning on the
ego vehicle's original path". The reachable-mass math is ``risk.srq`` (equations 1-5 there); this
module finds the phantom lanes, reads the field of view and imposes the limit. Nothing else differs
from NOAP: the same optimizer, weights, visible-agent collision term and replanning.

Steps (numbered as in the code):

1. Phantom lanes (static, once per path and map): every lane entering the ego path's corridor
   (centre line within ``conflict_distance_m``) from outside it: crossing lanes, the oncoming lane a
   left turn cuts across, merge targets. Not phantom lanes: continuations of a lane already in the
   corridor (the ego's own lanes and their branches) and lanes entering it head-on. A lane's conflict
   points are its corridor points from where it enters, with lane coordinate ``u >= 0`` and lateral
   offset ``e`` from the path; upstream lie the lane's segments and, through ``entry_lanes``, its
   predecessors', up to ``v_max T`` along the lanes (farther phantoms cannot reach ``u >= 0`` within T),
   each segment with the distances of its ends to the entry point (``u = -d``).
2. Unseen intervals (per plan): an upstream segment is unseen when the field-of-view rays
   (``PlannerInput.fov``, the sensor reading every method gets) do not reach its midpoint: occluded,
   outside the sector, or beyond the sensor range (beyond range counts as unseen).
3. Reachable mass: per conflict point ahead, eq. 2 summed over the unseen segments (additive, so the
   same as over the merged intervals), weighted by eq. 3 at the point's lateral offset; per lane the
   largest over its conflict points; the decision's risk is the sum over the lanes (eq. 4).
4. Speed limit (eq. 5), imposed as the optimizer's hard speed bound; the optimizer keeps it feasible by
   never bounding the speed below comfortable braking from the current speed (``a_comfort_mps2``),
   the same ramp every method's bound has.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from risk.srq import SrqConfig, lateral_weight, reachable_mass, speed_limit_mps, unseen_intervals
from scenarios.conflicts import corridor_entries, corridor_mask
from scenarios.geometry import arc_length_m
from scenarios.model import Lane, RoadMap
from scenarios.visibility import rays_see
from sim.planning.methods.base import Planner, PlannerInput, SpeedPlan, register_planner
from sim.planning.optimizer import OptimizerConfig
from sim.planning.path import ReferencePath

__all__ = ["PhantomLane", "SrqpPlanner", "SrqpState", "find_phantom_lanes"]


@dataclass(frozen=True, eq=False)
class PhantomLane:
    """A lane leading into the ego's path and the lane segments upstream of where it enters (step 1).

    Attributes:
        lane_id: WOMD id of the lane that enters the corridor.
        entry_s_m: [m] ego-path arc length of the entry point.
        conflict_u_m: (J,) float64 [m] lane coordinate of the conflict points (0 at the entry).
        conflict_s_m: (J,) float64 [m] their ego-path arc lengths.
        conflict_offset_m: (J,) float64 [m] their lateral offsets from the ego path.
        segment_mid_xy_m: (S, 2) float64 [m] upstream segment midpoints.
        segment_d_m: (S, 2) float64 [m] distance of each segment's far and near end to the entry point.
        segment_piece: (S,) int64, which lane of the upstream tree the segment lies on.
    """

    lane_id: int
    entry_s_m: float
    conflict_u_m: np.ndarray
    conflict_s_m: np.ndarray
    conflict_offset_m: np.ndarray
    segment_mid_xy_m: np.ndarray
    segment_d_m: np.ndarray
    segment_piece: np.ndarray


@dataclass(frozen=True)
class SrqpState:
    """What one SRQ-P decision found (for inspection and tests).

    Attributes:
        risk: the decision's risk (eq. 4).
        lane_risk: lane id -> its weighted reachable mass.
        intervals: lane id -> unseen intervals ``(s_s, s_e)`` [m] in its conflict coordinate.
        speed_limit_mps: [m/s] the limit imposed (inf: none).
    """

    risk: float
    lane_risk: dict[int, float]
    intervals: dict[int, list[tuple[float, float]]]
    speed_limit_mps: float


def _upstream_segments(road_map: RoadMap, lane: Lane, index: int, max_upstream_m: float,
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 1: segments upstream of ``lane``'s point ``index``: (S, 2) midpoints, (S, 2) [far, near] d, (S,) piece."""
    mids, dists, pieces = [], [], []
    stack = [(lane, index, 0.0)]  # (lane, point the walk reaches it at, distance of that point)
    visited = {lane.id}
    piece = 0
    while stack:
        current, last, offset = stack.pop()
        arc = arc_length_m(current.xy_m)  # (P,)
        d = offset + arc[last] - arc[: last + 1]  # (last + 1,) distance of each point to the entry
        keep = d[1:] < max_upstream_m  # (last,) segment k-1 -> k has its near end at d[k]
        xy = current.xy_m[: last + 1, :2]
        mids.append(((xy[:-1] + xy[1:]) / 2)[keep])
        dists.append(np.stack([d[:-1], d[1:]], axis=1)[keep])
        pieces.append(np.full(int(keep.sum()), piece, np.int64))
        piece += 1
        start_d = float(d[0])
        if start_d >= max_upstream_m:
            continue
        for entry_id in current.entry_lanes:
            entry = road_map.lane_by_id.get(int(entry_id))
            if entry is None or entry.id in visited or entry.xy_m.shape[0] < 2:
                continue
            visited.add(entry.id)
            stack.append((entry, entry.xy_m.shape[0] - 1, start_d))  # its last point is this lane's first
    return np.concatenate(mids), np.concatenate(dists), np.concatenate(pieces)


def find_phantom_lanes(path: ReferencePath, road_map: RoadMap, config: SrqConfig) -> list[PhantomLane]:
    """Step 1: every lane that enters the ego path's corridor from outside it, with its upstream segments."""
    reach = config.conflict_distance_m
    max_upstream = config.phantom_max_speed_mps * config.horizon_s
    cos_head_on = math.cos(config.min_conflict_angle_rad)
    lanes = []
    for entry in corridor_entries(path, road_map, reach):
        lane, xy, index, near, s, lateral = entry.lane, entry.xy_m, entry.index, entry.near, entry.s_m, entry.lateral_m
        if entry.cos <= -cos_head_on:
            continue  # head-on in the ego's own corridor: not a lane that leads into its path
        if index == 0:
            predecessors = [road_map.lane_by_id.get(int(i)) for i in lane.entry_lanes]
            before = [p.xy_m[-2, :2] for p in predecessors if p is not None and p.xy_m.shape[0] >= 2]
            if (before and corridor_mask(path, np.array(before), reach).any()) or (not before
                                                                                 and entry.cos >= cos_head_on):
                continue  # the continuation of a lane already in the corridor (the ego's own lanes)
        arc = arc_length_m(xy)
        run = index + np.flatnonzero(np.cumprod(near[index:]))  # the corridor points from the entry on
        u = arc[run] - arc[index]
        run = run[u <= max_upstream]
        mids, dists, pieces = _upstream_segments(road_map, lane, index, max_upstream)
        lanes.append(PhantomLane(int(lane.id), float(s[index]), arc[run] - arc[index], s[run], lateral[run],
                                 mids, dists, pieces))
    return lanes


@register_planner("srq-p")
class SrqpPlanner(Planner):
    """SRQ-P (Park et al., RA-L 2023): the shared optimizer under a speed limit from phantoms' reachable mass."""

    config_class = SrqConfig
    config: SrqConfig

    def __init__(self, optimizer_config: OptimizerConfig | None = None, config: SrqConfig | None = None) -> None:
        super().__init__(optimizer_config, config)
        self._lanes_key: tuple[ReferencePath, RoadMap] | None = None
        self._lanes: list[PhantomLane] = []
        self.last_state: SrqpState | None = None

    def reset(self) -> None:
        super().reset()
        self._lanes_key = None
        self._lanes = []
        self.last_state = None

    def phantom_lanes(self, path: ReferencePath, road_map: RoadMap) -> list[PhantomLane]:
        """Step 1, cached per (path, map)."""
        key = self._lanes_key
        if key is None or key[0] is not path or key[1] is not road_map:
            self._lanes = find_phantom_lanes(path, road_map, self.config)
            self._lanes_key = (path, road_map)
        return self._lanes

    def assess(self, planner_input: PlannerInput) -> SrqpState:
        """Steps 2-4: the unseen intervals, the decision's risk and its speed limit."""
        cfg = self.config
        s0, rear = planner_input.s_m, planner_input.s_m - planner_input.ego_length_m / 2
        lookahead = s0 + cfg.lookahead_s * planner_input.speed_limit_mps
        # Lanes whose corridor the ego's rear has not yet left (a perpendicular crossing spans 2 reach).
        ahead = [p for p in self.phantom_lanes(planner_input.path, planner_input.road_map)
                 if rear <= p.entry_s_m + 2 * cfg.conflict_distance_m and p.entry_s_m <= lookahead]
        if not ahead:
            return SrqpState(0.0, {}, {}, math.inf)
        # Step 2: one ray lookup for every upstream segment of every lane ahead.
        fov = planner_input.fov
        mids = np.concatenate([p.segment_mid_xy_m for p in ahead])  # (S_total, 2)
        seen = rays_see(mids, fov.origin_xy_m, fov.heading_rad, fov.angles_rad, fov.distance_m,
                        fov.config.range_m, fov.config.fov_rad)  # (S_total,)
        bounds = np.cumsum([0] + [p.segment_d_m.shape[0] for p in ahead])
        lane_risk: dict[int, float] = {}
        intervals: dict[int, list[tuple[float, float]]] = {}
        for p, lo, hi in zip(ahead, bounds[:-1], bounds[1:], strict=True):
            unseen = ~seen[lo:hi]  # (S,)
            points = (p.conflict_s_m >= rear) & (p.conflict_s_m <= lookahead)  # (J,) conflict points ahead
            if not unseen.any() or not points.any():
                continue
            d = p.segment_d_m[unseen]  # (S_u, 2) [far, near]
            # Step 3: eq. 2 per (conflict point, unseen segment), summed over segments; eq. 3 weight.
            mass = reachable_mass(p.conflict_u_m[points][:, None], -d[None, :, 0], -d[None, :, 1],
                                  cfg.phantom_max_speed_mps, cfg.horizon_s).sum(axis=1)  # (J_ahead,)
            weighted = mass * lateral_weight(p.conflict_offset_m[points], cfg.lane_width_m)  # (J_ahead,)
            value = float(weighted.max())
            if value > 0:
                lane_risk[p.lane_id] = lane_risk.get(p.lane_id, 0.0) + value
                intervals.setdefault(p.lane_id, []).extend(unseen_intervals(p.segment_d_m, unseen, p.segment_piece))
        risk = float(sum(lane_risk.values()))  # eq. 4
        return SrqpState(risk, lane_risk, intervals, speed_limit_mps(risk, cfg))

    def _plan(self, planner_input: PlannerInput) -> SpeedPlan:
        state = self.assess(planner_input)
        self.last_state = state
        base_limit = planner_input.speed_limit_mps * 1.1  # as in Planner.base_problem
        changes = {}
        if math.isfinite(state.speed_limit_mps):
            changes["speed_limit_mps"] = min(state.speed_limit_mps, base_limit)
        return self.optimizer.solve(self.base_problem(planner_input, **changes))
