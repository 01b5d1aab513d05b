"""Occluded interactions and the choice of ego (the paper's scene selection).

The paper evaluates on "real-world occlusion cases where occluded agents interact with the ego
vehicle". Here an *occluded interaction* of an ego with another vehicle is a path conflict (the two
come within ``conflict_distance_m`` of the same place within ``max_time_gap_s`` of each other, at
crossing or merging headings) such that the other vehicle was hidden from the ego (within sensing
range and the FOV sector, but out of line of sight) for at least ``min_hidden_steps`` steps before
the conflict.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from scenarios.geometry import polyline_length_m, wrap_angle_rad
from scenarios.model import ObjectType, Scenario
from scenarios.visibility import FovConfig, agent_boxes, visibility_from_pose


@dataclass(frozen=True)
class SelectionConfig:
    """Thresholds of the occluded-interaction test.

    Attributes:
        horizon_steps: steps from 0 considered (the paper uses the first 8 s: 81 steps at 10 Hz).
        min_ego_path_m: [m], an ego candidate must move at least this far.
        min_other_speed_mps: [m/s], the other vehicle must move at the conflict.
        conflict_distance_m: [m], box-centre paths closer than this conflict.
        max_time_gap_s: [s], ... when both reach the conflict within this time of each other.
        min_heading_difference_rad: [rad], crossing or merging, not car following in one lane.
        min_hidden_steps: hidden at least this many steps before the conflict.
        fov: the sensor model.
    """

    horizon_steps: int = 81
    min_ego_path_m: float = 10.0
    min_other_speed_mps: float = 1.0
    conflict_distance_m: float = 3.0
    max_time_gap_s: float = 4.0
    min_heading_difference_rad: float = 0.35
    min_hidden_steps: int = 5
    fov: FovConfig = field(default_factory=FovConfig)

    def __post_init__(self) -> None:
        for name in ("horizon_steps", "min_hidden_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"SelectionConfig.{name} must be >= 1")
        for name in ("min_ego_path_m", "min_other_speed_mps", "conflict_distance_m", "max_time_gap_s",
                     "min_heading_difference_rad"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"SelectionConfig.{name} must be finite and >= 0")


@dataclass(frozen=True)
class Conflict:
    """The closest same-time-window approach of two vehicles' paths."""

    other_index: int
    ego_step: int  # step at which the ego is at the conflict point
    other_step: int  # step at which the other vehicle is there
    gap_m: float  # [m] distance between the two positions
    time_gap_s: float  # [s] |t_other - t_ego|


@dataclass(frozen=True)
class OccludedInteraction:
    """A conflict with a vehicle the ego could not see for part of the approach."""

    other_index: int
    other_id: int
    ego_step: int
    other_step: int
    gap_m: float
    time_gap_s: float
    hidden_steps: int  # steps before the conflict with the other in view but out of line of sight
    first_visible_step: int  # first step the ego sees it (-1: never before the conflict)


@dataclass(frozen=True)
class EgoChoice:
    """The ego picked for a scene and why."""

    ego_index: int
    interactions: tuple[OccludedInteraction, ...]
    reason: str


def _path_length_m(xy: np.ndarray, valid: np.ndarray) -> float:
    return polyline_length_m(xy[valid])


def _candidates(scenario: Scenario, config: SelectionConfig) -> list[int]:
    tracks = scenario.tracks
    steps = min(config.horizon_steps, tracks.num_steps)
    out = []
    for a in range(tracks.num_agents):
        if tracks.object_type[a] != ObjectType.VEHICLE or not tracks.valid[a, :steps].all():
            continue
        if _path_length_m(tracks.xy_m[a, :steps], tracks.valid[a, :steps]) >= config.min_ego_path_m:
            out.append(a)
    return out


def path_conflicts(scenario: Scenario, ego_index: int, config: SelectionConfig) -> list[Conflict]:
    """Every other moving vehicle whose path conflicts with the ego's (closest approach each)."""
    tracks = scenario.tracks
    steps = min(config.horizon_steps, tracks.num_steps)
    dt_s = scenario.dt_s
    ego_xy = tracks.xy_m[ego_index, :steps]  # (T, 2)
    ego_yaw = tracks.yaw_rad[ego_index, :steps]
    max_lag = round(config.max_time_gap_s / dt_s)
    lag = np.abs(np.arange(steps)[:, None] - np.arange(steps)[None, :])  # (T, T)
    speeds = tracks.speed_mps[:, :steps]  # (A, T)
    ego_valid = tracks.valid[ego_index, :steps]  # (T,)
    conflicts = []
    for other in range(tracks.num_agents):
        if other == ego_index or tracks.object_type[other] != ObjectType.VEHICLE:
            continue
        valid = tracks.valid[other, :steps]
        if not valid.any():
            continue
        other_xy = tracks.xy_m[other, :steps]
        distance = np.linalg.norm(ego_xy[:, None, :] - other_xy[None, :, :], axis=-1)  # (T, T)
        heading_gap = np.abs(np.angle(np.exp(1j * (ego_yaw[:, None] - tracks.yaw_rad[other, :steps][None, :]))))
        speed = speeds[other]
        usable = (ego_valid[:, None] & valid[None, :] & (lag <= max_lag)
                  & (heading_gap >= config.min_heading_difference_rad)
                  & (speed[None, :] >= config.min_other_speed_mps))
        distance = np.where(usable, distance, np.inf)
        i, j = np.unravel_index(np.argmin(distance), distance.shape)
        if distance[i, j] < config.conflict_distance_m:
            conflicts.append(Conflict(other, int(i), int(j), float(distance[i, j]), abs(int(i) - int(j)) * dt_s))
    return conflicts


def occluded_interactions(scenario: Scenario, ego_index: int,
                          config: SelectionConfig | None = None) -> list[OccludedInteraction]:
    """The ego's conflicts with vehicles it could not see for part of their approach."""
    config = config or SelectionConfig()
    conflicts = path_conflicts(scenario, ego_index, config)
    if not conflicts:
        return []
    tracks = scenario.tracks
    last_step = max(c.ego_step for c in conflicts)
    in_view = np.zeros((last_step + 1, tracks.num_agents), bool)
    visible = np.zeros_like(in_view)
    for step in range(last_step + 1):
        boxes = agent_boxes(scenario, step)
        seen = visibility_from_pose(boxes[ego_index, :2], float(boxes[ego_index, 2]), boxes,
                                    tracks.valid[:, step], scenario.road_map.occluders, config.fov,
                                    ego_index=ego_index)
        in_view[step], visible[step] = seen.in_view, seen.visible
    out = []
    for c in conflicts:
        window = slice(0, c.ego_step + 1)
        hidden = int(np.count_nonzero(in_view[window, c.other_index] & ~visible[window, c.other_index]))
        if hidden < config.min_hidden_steps:
            continue
        seen_steps = np.flatnonzero(visible[window, c.other_index])
        out.append(OccludedInteraction(c.other_index, int(tracks.ids[c.other_index]), c.ego_step,
                                       c.other_step, c.gap_m, c.time_gap_s, hidden,
                                       int(seen_steps[0]) if seen_steps.size else -1))
    return out


def stored_choice(scenario: Scenario) -> EgoChoice | None:
    """The ego a scene builder stored in the scene's metadata (``selection``), or None.

    The corpus chooses its ego once when it records a scene and stores the choice, so that every
    method, seed and protocol uses the same ego without choosing again.
    """
    selection = scenario.metadata.get("selection")
    if not selection:
        return None
    tracks = scenario.tracks
    rows = {int(track_id): row for row, track_id in enumerate(tracks.ids)}
    ego_id = int(selection["ego_id"])
    if ego_id not in rows:
        raise ValueError(f"scenario {scenario.scenario_id!r}: stored ego id {ego_id} is not a track")
    interactions = []
    for item in selection.get("interactions", ()):
        other = int(item["other_id"])
        if other not in rows:
            raise ValueError(f"scenario {scenario.scenario_id!r}: stored hidden agent id {other} is not a track")
        interactions.append(OccludedInteraction(rows[other], other, int(item["ego_step"]), int(item["other_step"]),
                                                float(item["gap_m"]), float(item["time_gap_s"]),
                                                int(item["hidden_steps"]), int(item["first_visible_step"])))
    return EgoChoice(rows[ego_id], tuple(interactions), str(selection.get("reason", "stored")))


def may_conflict(scenario: Scenario, candidates: list[int], config: SelectionConfig) -> list[int]:
    """The candidates that ``path_conflicts`` could find a conflict for (a k-d tree test, slightly loose).

    Same masks as ``path_conflicts`` (valid moving vehicles, time gap, heading difference, distance)
    over all (agent, step) points at once, with thresholds widened by float tolerances, so it never
    drops a candidate that has a conflict; it only saves the exact test on those that cannot.
    """
    from scipy.spatial import cKDTree

    tracks = scenario.tracks
    if not candidates:
        return []
    steps = min(config.horizon_steps, tracks.num_steps)
    xy = tracks.xy_m[:, :steps]  # (A, T, 2)
    yaw = tracks.yaw_rad[:, :steps]  # (A, T)
    other_ok = (tracks.valid[:, :steps] & (tracks.speed_mps[:, :steps] >= config.min_other_speed_mps - 1e-9)
                & (tracks.object_type == ObjectType.VEHICLE)[:, None])  # (A, T)
    agent, step = np.nonzero(other_ok)  # (M,) usable other points
    if not agent.size:
        return []
    tree = cKDTree(xy[agent, step])
    ego = np.repeat(np.asarray(candidates), steps)  # (C * T,)
    ego_step = np.tile(np.arange(steps), len(candidates))
    neighbours = tree.query_ball_point(xy[ego, ego_step], config.conflict_distance_m + 1e-6)
    counts = np.array([len(n) for n in neighbours])
    if not counts.sum():
        return []
    rows = np.repeat(np.arange(ego.size), counts)  # (K,) pairs: ego point, other point
    cols = np.concatenate([np.asarray(n, dtype=np.int64) for n in neighbours if n])
    max_lag = round(config.max_time_gap_s / scenario.dt_s)
    gap = np.abs(wrap_angle_rad(yaw[ego[rows], ego_step[rows]] - yaw[agent[cols], step[cols]]))
    keep = ((agent[cols] != ego[rows]) & (np.abs(ego_step[rows] - step[cols]) <= max_lag)
            & (gap >= config.min_heading_difference_rad - 1e-6))
    found = set(ego[rows[keep]].tolist())
    return [c for c in candidates if c in found]


def choose_ego(scenario: Scenario, config: SelectionConfig | None = None,
               require_occlusion: bool = True) -> EgoChoice | None:
    """The vehicle with the most occluded interactions (the SDC on ties).

    Candidates drive at least ``min_ego_path_m`` and are valid over the whole horizon. The SDC is
    preferred where it qualifies, as the paper evaluates from the SDC's point of view. Candidates
    that ``may_conflict`` rules out are skipped (same answer, less work). Where no candidate has an
    occluded interaction: None, or with ``require_occlusion=False`` the candidate with the longest
    path (the SDC if it moves), with the reason saying so.
    """
    config = config or SelectionConfig()
    candidates = _candidates(scenario, config)
    # The rays are not used to decide visibility of boxes: one ray is enough.
    fast = dataclasses.replace(config, fov=dataclasses.replace(config.fov, num_rays=1))
    best: tuple[tuple[int, int, int], EgoChoice] | None = None
    for candidate in may_conflict(scenario, candidates, config):
        interactions = occluded_interactions(scenario, candidate, fast)
        if not interactions:
            continue
        score = (len(interactions), int(candidate == scenario.sdc_index),
                 max(i.hidden_steps for i in interactions))
        if best is None or score > best[0]:
            reason = (f"{len(interactions)} occluded interaction(s); longest hidden "
                      f"{score[2]} steps" + ("; the SDC" if candidate == scenario.sdc_index else ""))
            best = (score, EgoChoice(candidate, tuple(interactions), reason))
    if best is not None:
        return best[1]
    if require_occlusion or not candidates:
        return None
    tracks = scenario.tracks
    steps = min(config.horizon_steps, tracks.num_steps)
    fallback = max(candidates, key=lambda a: (a == scenario.sdc_index,
                                              _path_length_m(tracks.xy_m[a, :steps], tracks.valid[a, :steps])))
    return EgoChoice(fallback, (), "no occluded interaction in the scene: the longest-moving vehicle")
