"""Perception uncertainty beyond the field of view: is the ego's view blocked where lanes lead into its path?

Paper, Experimental Setup: the risk model trains on "1,000 training scenes with potential perception
uncertainty beyond the field of view". That is a property of the ego's view and the map, not of what
happened: a scene qualifies when, at some step of the ego's approach, a stretch of a lane that leads
into the ego's path (it crosses or joins the path, or is oncoming traffic the path turns across) is
hidden from the ego by an agent or an occluder. No logged occluded interaction is required, so in a
pool of such scenes an agent that is actually hidden and conflicting is as rare as traffic makes it.

numpy only; the visibility geometry is ``scenarios.visibility``'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scenarios.model import LaneType, Scenario
from scenarios.visibility import FovConfig, agent_boxes, occluded_lane_segments


@dataclass(frozen=True)
class ViewUncertaintyConfig:
    """When a scene has perception uncertainty beyond the FOV (module docstring).

    Attributes:
        steps: scene steps whose views are checked (the ego's approach over the open loop's 8 s).
        path_gap_m: [m] a lane leads into the path when one of its points (or of its successors'
            within ``lead_m``) comes this close to the ego's logged path: about half a lane.
        min_heading_rad: [rad] ... at a heading differing from the path's there by more than this
            (20 deg; the ego's own lane and its neighbours, parallel to the path, do not count).
        lead_m: [m] how far upstream of the path a lane's hidden stretch may lie (successor chain).
        min_hidden_m: [m] a hidden stretch shorter than this (less than a car) does not count.
        fov: the sensor model.
    """

    steps: tuple[int, ...] = (0, 10, 20, 30, 40, 50, 60, 70)
    path_gap_m: float = 2.0
    min_heading_rad: float = 0.35
    lead_m: float = 40.0
    min_hidden_m: float = 5.0
    fov: FovConfig = field(default_factory=FovConfig)


def lanes_into_path(scenario: Scenario, ego_index: int, config: ViewUncertaintyConfig | None = None) -> set[int]:
    """Ids of the vehicle lanes that lead into the ego's logged path (themselves or through successors
    within ``lead_m``), at a heading other than the path's."""
    config = config or ViewUncertaintyConfig()
    tracks = scenario.tracks
    path = tracks.xy_m[ego_index, tracks.valid[ego_index]]  # (E, 2)
    if path.shape[0] < 2:
        return set()
    step = np.diff(path, axis=0)
    path_heading = np.arctan2(step[:, 1], step[:, 0])  # (E-1,)
    moving = np.hypot(step[:, 0], step[:, 1]) > 1e-3
    road_map = scenario.road_map
    touches: set[int] = set()
    for lane in road_map.lanes:
        if int(lane.lane_type) == int(LaneType.BIKE_LANE) or lane.xy_m.shape[0] < 2:
            continue
        xy = lane.xy_m
        gap = np.linalg.norm(xy[:, None, :] - path[None, :-1, :], axis=-1)  # (P, E-1)
        gap = np.where(moving[None, :], gap, np.inf)
        near = gap.min(axis=1) <= config.path_gap_m  # (P,)
        if not near.any():
            continue
        lane_step = np.diff(xy, axis=0, append=xy[-1:] + (xy[-1:] - xy[-2:-1]))
        lane_heading = np.arctan2(lane_step[:, 1], lane_step[:, 0])  # (P,)
        closest = gap.argmin(axis=1)  # (P,)
        turn = np.abs(np.angle(np.exp(1j * (lane_heading - path_heading[closest]))))
        if np.any(near & (turn > config.min_heading_rad)):
            touches.add(int(lane.id))
    # Upstream: lanes whose successor chain reaches a touching lane within lead_m.
    by_id = road_map.lane_by_id
    leading = set(touches)
    frontier = {lane_id: 0.0 for lane_id in touches}
    while frontier:
        nxt: dict[int, float] = {}
        for lane_id, dist in frontier.items():
            for entry in by_id[lane_id].entry_lanes.tolist() if lane_id in by_id else ():
                if entry not in by_id or entry in leading:
                    continue
                xy = by_id[entry].xy_m
                length = float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
                if dist < config.lead_m:
                    leading.add(int(entry))
                    nxt[int(entry)] = dist + length
        frontier = nxt
    return leading


def view_blocked_into_path(scenario: Scenario, ego_index: int,
                           config: ViewUncertaintyConfig | None = None) -> tuple[bool, dict[str, float | int]]:
    """Whether the ego's view is blocked where lanes lead into its path, and the evidence.

    At each of ``config.steps`` where the ego is logged: the occluded lane segments seen from its logged
    pose (other agents' boxes and static occluders block), kept where they lie on a lane of
    ``lanes_into_path`` and are at least ``min_hidden_m`` long.

    Returns:
        (qualifies, evidence): evidence holds ``steps_blocked`` (views with such a stretch),
        ``longest_hidden_m`` and ``lanes_into_path`` (count).
    """
    config = config or ViewUncertaintyConfig()
    lanes = lanes_into_path(scenario, ego_index, config)
    tracks = scenario.tracks
    others = np.array([a for a in range(tracks.num_agents) if a != ego_index], np.int64)
    blocked_steps, longest = 0, 0.0
    if lanes:
        for step in config.steps:
            if step >= scenario.num_steps or not tracks.valid[ego_index, step]:
                continue
            boxes = agent_boxes(scenario, step)[others][tracks.valid[others, step]]
            segments = occluded_lane_segments(scenario.road_map, tracks.xy_m[ego_index, step],
                                              float(tracks.yaw_rad[ego_index, step]), boxes, config.fov)
            hidden = [seg.end_s_m - seg.start_s_m for seg in segments
                      if seg.lane_id in lanes and seg.end_s_m - seg.start_s_m >= config.min_hidden_m]
            if hidden:
                blocked_steps += 1
                longest = max(longest, max(hidden))
    return blocked_steps > 0, {"steps_blocked": blocked_steps, "longest_hidden_m": round(longest, 2),
                               "lanes_into_path": len(lanes)}


def pool_ego(scenario: Scenario, selection: Any, rng: np.random.Generator,
             config: ViewUncertaintyConfig | None = None) -> tuple[Any, dict[str, float | int]] | None:
    """The training pool's ego, chosen as a recording car is: without regard to what it meets.

    Candidates are the vehicles logged over the whole horizon that drive at least
    ``selection.min_ego_path_m`` (the selection's own rule); they are tried in a seeded random order
    and the first whose view is blocked where lanes lead into its path (``view_blocked_into_path``) is
    the ego. Its occluded interactions (``scenarios.selection.occluded_interactions``) are recorded,
    not required, so their share in the pool is what the traffic makes it.

    Returns:
        (``scenarios.selection.EgoChoice``, the view evidence), or None where no candidate qualifies.
    """
    from scenarios.geometry import polyline_length_m
    from scenarios.model import ObjectType
    from scenarios.selection import EgoChoice, occluded_interactions

    config = config or ViewUncertaintyConfig()
    tracks = scenario.tracks
    steps = min(selection.horizon_steps, tracks.num_steps)
    candidates = [a for a in range(tracks.num_agents)
                  if tracks.object_type[a] == ObjectType.VEHICLE and tracks.valid[a, :steps].all()
                  and polyline_length_m(tracks.xy_m[a, :steps]) >= selection.min_ego_path_m]
    for a in rng.permutation(np.asarray(candidates, np.int64)).tolist():
        blocked, evidence = view_blocked_into_path(scenario, int(a), config)
        if blocked:
            interactions = tuple(occluded_interactions(scenario, int(a), selection))
            kinds = ", ".join(sorted({i.interaction_type for i in interactions})) or "none"
            reason = (f"training pool: a random vehicle whose view is blocked into its path "
                      f"({evidence['steps_blocked']} views); occluded interactions: {kinds}")
            return EgoChoice(int(a), interactions, reason), evidence
    return None
