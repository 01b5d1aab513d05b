"""Occluded interactions and the choice of ego (the paper's scene selection).

The paper evaluates on "real-world occlusion cases where occluded agents interact with the ego
vehicle". Here an *occluded interaction* of an ego with another vehicle is a path conflict (the two
come within ``conflict_distance_m`` of the same place within ``max_time_gap_s`` of each other, at
crossing or merging headings) such that the other vehicle was hidden from the ego (within sensing
range and the FOV sector, but out of line of sight) for at least ``min_hidden_steps`` steps before
the conflict.

Every conflict gets a type from the two paths' geometry (``classify_interaction``): ``crossing``,
``merging``, ``oncoming_left_turn``, ``following``, or ``passing`` for paths that come close but
neither cross nor join (traffic in the adjacent or the opposite lane). The default selection keeps
the paper's kinds of scene only (``CONFLICT_TYPES``: an unprotected left turn across oncoming
traffic, a car from a side road crossing or joining the ego's road); car following and passing are
recorded by ``path_conflicts`` but are not occluded *conflicts*.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from scenarios.bounds import bounded, check_bounds
from scenarios.geometry import (
    STRAIGHT_LIMIT_RAD,
    TURN_LEFT,
    arc_length_m,
    classify_turn,
    heading_change_rad,
    point_segment_distance_m,
    polyline_length_m,
    segment_distance_m,
    wrap_angle_rad,
)
from scenarios.model import ObjectType, Scenario
from scenarios.visibility import FovConfig, agent_boxes, visibility_from_pose

CROSSING, MERGING, ONCOMING_LEFT_TURN, FOLLOWING, PASSING = (
    "crossing", "merging", "oncoming_left_turn", "following", "passing")
INTERACTION_TYPES: tuple[str, ...] = (CROSSING, MERGING, ONCOMING_LEFT_TURN, FOLLOWING, PASSING)
CONFLICT_TYPES: tuple[str, ...] = (CROSSING, MERGING, ONCOMING_LEFT_TURN)
"""The interaction types the default selection takes: the two paths cross or join."""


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
        interaction_types: the interaction types (``INTERACTION_TYPES``) that count as occluded
            interactions; the default ``CONFLICT_TYPES`` leaves out ``following`` and ``passing``.
        same_path_distance_m: [m] a path point this close to the other path (and heading along it)
            lies on it: less than half of the narrowest lane width (2.7 m), so adjacent lanes never do.
        same_path_heading_rad: [rad] ... with at most this heading difference to the nearest point.
        path_piece_m: [m] (near, far) arc-length window before and after each conflict point whose
            points decide whether the paths were one before it and are one after it; the 3 m near
            the conflict are left out, where any two conflicting paths are close.
        fov: the sensor model.
    """

    horizon_steps: int = bounded(81, low=1, high=10_000, why="steps of a log searched (WOMD: 91); each is a "
                                 "visibility test of every agent")
    min_ego_path_m: float = bounded(10.0, low=0.0, high=10_000.0, why="a path length within a scene")
    min_other_speed_mps: float = bounded(1.0, low=0.0, high=70.0, why="a road speed; 70 m/s = 252 km/h")
    conflict_distance_m: float = bounded(3.0, low=0.0, high=50.0, why="a gap between paths; 50 m is no conflict")
    max_time_gap_s: float = bounded(4.0, low=0.0, high=600.0, why="a time within a scene")
    min_heading_difference_rad: float = bounded(0.35, low=0.0, high=math.pi, why="an angle between headings")
    min_hidden_steps: int = bounded(5, low=1, high=10_000, why="steps of a log")
    interaction_types: tuple[str, ...] = CONFLICT_TYPES
    same_path_distance_m: float = bounded(1.0, low=0.0, high=50.0, why="a gap between paths")
    same_path_heading_rad: float = bounded(0.5, low=0.0, high=math.pi, why="an angle between headings")
    path_piece_m: tuple[float, float] = bounded((3.0, 12.0), low=0.0, high=1000.0, why="lengths along a path")
    fov: FovConfig = field(default_factory=FovConfig)

    def __post_init__(self) -> None:
        check_bounds(self)
        for name in ("horizon_steps", "min_hidden_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"SelectionConfig.{name} must be >= 1")
        for name in ("min_ego_path_m", "min_other_speed_mps", "conflict_distance_m", "max_time_gap_s",
                     "min_heading_difference_rad", "same_path_distance_m", "same_path_heading_rad"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"SelectionConfig.{name} must be finite and >= 0")
        types = self.interaction_types
        if not isinstance(types, tuple) or not types or any(t not in INTERACTION_TYPES for t in types):
            raise ValueError(f"SelectionConfig.interaction_types must be a non-empty tuple of "
                             f"{', '.join(INTERACTION_TYPES)}, got {types!r}")
        near, far = self.path_piece_m
        if not (np.isfinite(near) and np.isfinite(far) and 0 <= near < far):
            raise ValueError(f"SelectionConfig.path_piece_m must be (near, far) with 0 <= near < far, "
                             f"got {self.path_piece_m!r}")


@dataclass(frozen=True)
class Conflict:
    """The closest same-time-window approach of two vehicles' paths."""

    other_index: int
    ego_step: int  # step at which the ego is at the conflict point
    other_step: int  # step at which the other vehicle is there
    gap_m: float  # [m] distance between the two positions
    time_gap_s: float  # [s] |t_other - t_ego|
    interaction_type: str  # one of INTERACTION_TYPES (classify_interaction)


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
    interaction_type: str  # one of INTERACTION_TYPES (classify_interaction)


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


def _on_path(points_xy_m: np.ndarray, points_yaw_rad: np.ndarray, path_xy_m: np.ndarray, path_yaw_rad: np.ndarray,
             config: SelectionConfig) -> np.ndarray:
    """(N,) bool: which points lie on the (P, 2) path, near it and heading along it (same direction)."""
    if path_xy_m.shape[0] < 2 or points_xy_m.shape[0] == 0:
        return np.zeros(points_xy_m.shape[0], bool)
    distance = point_segment_distance_m(points_xy_m, path_xy_m[:-1], path_xy_m[1:])  # (N, P - 1)
    nearest = np.argmin(distance, axis=1)  # (N,)
    heading = np.abs(wrap_angle_rad(points_yaw_rad - path_yaw_rad[nearest]))
    return (distance[np.arange(nearest.size), nearest] <= config.same_path_distance_m) & (
        heading <= config.same_path_heading_rad)


def _piece(s_m: np.ndarray, conflict_s_m: float, sign: float, config: SelectionConfig) -> np.ndarray:
    """(P,) bool: the path points ``near..far`` metres before (sign -1) or after (sign +1) the conflict."""
    near, far = config.path_piece_m
    offset = sign * (s_m - conflict_s_m)
    return (offset >= near) & (offset <= far)


def _shared(a_xy: np.ndarray, a_yaw: np.ndarray, a_mask: np.ndarray, b_xy: np.ndarray, b_yaw: np.ndarray,
            config: SelectionConfig) -> bool | None:
    """Whether most of path a's piece ``a_mask`` lies on path b; None where the piece has under 2 points."""
    if np.count_nonzero(a_mask) < 2:
        return None
    return bool(np.mean(_on_path(a_xy[a_mask], a_yaw[a_mask], b_xy, b_yaw, config)) >= 0.5)


def _with_approach(xy: np.ndarray, yaw: np.ndarray, point: int,
                   length_m: float) -> tuple[np.ndarray, np.ndarray, int]:
    """The path with straight points (0.5 m apart) put before its start along its first heading, so that
    at least ``length_m`` of path lies before ``point``; the conflict point's new index."""
    missing = length_m - polyline_length_m(xy[: point + 1])
    if missing <= 0:
        return xy, yaw, point
    back = np.arange(np.ceil(missing / 0.5), 0, -1) * 0.5  # (E,) [m] behind the first point, far to near
    direction = np.array([np.cos(yaw[0]), np.sin(yaw[0])])
    extra = xy[0] - back[:, None] * direction  # (E, 2)
    return np.concatenate([extra, xy]), np.concatenate([np.full(back.size, yaw[0]), yaw]), point + back.size


def classify_interaction(ego_xy_m: np.ndarray, ego_yaw_rad: np.ndarray, ego_point: int, other_xy_m: np.ndarray,
                         other_yaw_rad: np.ndarray, other_point: int,
                         config: SelectionConfig | None = None) -> str:
    """The type of a conflict between two paths (one of ``INTERACTION_TYPES``), from their geometry.

    Args:
        ego_xy_m, other_xy_m: (P, 2) / (Q, 2) the two vehicles' box-centre paths, in time order.
        ego_yaw_rad, other_yaw_rad: (P,) / (Q,) their headings (CCW from +x).
        ego_point, other_point: indices of the conflict point on each path (the closest approach).
        config: the same-path thresholds (``same_path_distance_m``, ``same_path_heading_rad``,
            ``path_piece_m``).

    Steps:
        0. A path that starts less than ``far`` metres before its conflict point (a vehicle that was
           already there when the recording began) is extended backwards along its first heading,
           so that a leader ahead of the ego in its lane still shows the lane they shared.
        1. A piece of a path lies *on* the other path where at least half of its points are within
           ``same_path_distance_m`` of it and head along it within ``same_path_heading_rad``. The
           paths are *one before* the conflict where the piece ``path_piece_m`` before the conflict
           point of either path lies on the other path, and *one after* likewise.
        2. One before: ``following`` (the same lane, whether or not one turns off later).
        3. One after only: ``merging`` (they join).
        4. Neither: where the paths come no closer than ``same_path_distance_m`` within ``far``
           metres of the conflict points they never cross: ``passing`` (adjacent or opposite lane).
        5. Else they cross: ``oncoming_left_turn`` where the ego's path is a left turn
           (``scenarios.geometry.classify_turn`` of its first-to-last heading change) and the other
           starts heading against the ego's start (within ``STRAIGHT_LIMIT_RAD`` of opposite),
           otherwise ``crossing``.
    """
    config = config or SelectionConfig()
    ego_xy, other_xy = np.asarray(ego_xy_m, np.float64), np.asarray(other_xy_m, np.float64)
    ego_yaw, other_yaw = np.asarray(ego_yaw_rad, np.float64), np.asarray(other_yaw_rad, np.float64)
    for name, xy, yaw, point in (("ego", ego_xy, ego_yaw, ego_point), ("other", other_xy, other_yaw, other_point)):
        if xy.ndim != 2 or xy.shape[1] != 2 or yaw.shape != (xy.shape[0],) or xy.shape[0] == 0:
            raise ValueError(f"classify_interaction: {name} path must be (P, 2) with (P,) headings, "
                             f"got {xy.shape} and {yaw.shape}")
        if not 0 <= int(point) < xy.shape[0]:
            raise ValueError(f"classify_interaction: {name}_point {point} is not a point of its "
                             f"{xy.shape[0]}-point path")
    ego_turn = classify_turn(heading_change_rad(float(ego_yaw[0]), float(ego_yaw[-1])))
    oncoming = abs(wrap_angle_rad(float(other_yaw[0]) - float(ego_yaw[0]))) >= np.pi - STRAIGHT_LIMIT_RAD
    far = config.path_piece_m[1]
    ego_xy, ego_yaw, ego_point = _with_approach(ego_xy, ego_yaw, int(ego_point), far)
    other_xy, other_yaw, other_point = _with_approach(other_xy, other_yaw, int(other_point), far)
    ego_s, other_s = arc_length_m(ego_xy), arc_length_m(other_xy)
    ego_c, other_c = float(ego_s[ego_point]), float(other_s[other_point])
    # 1.-2. one before / one after, either way round
    one = {}
    for sign in (-1.0, 1.0):
        votes = (_shared(ego_xy, ego_yaw, _piece(ego_s, ego_c, sign, config), other_xy, other_yaw, config),
                 _shared(other_xy, other_yaw, _piece(other_s, other_c, sign, config), ego_xy, ego_yaw, config))
        one[sign] = any(v for v in votes if v is not None)
    if one[-1.0]:
        return FOLLOWING
    if one[1.0]:  # 3.
        return MERGING
    # 4. do the paths cross near the conflict?
    ego_near = ego_xy[np.abs(ego_s - ego_c) <= far]
    other_near = other_xy[np.abs(other_s - other_c) <= far]
    if ego_near.shape[0] >= 2 and other_near.shape[0] >= 2:
        closest = segment_distance_m(ego_near[:-1, None], ego_near[1:, None], other_near[None, :-1],
                                     other_near[None, 1:])  # (P - 1, Q - 1), 0 where two segments cross
        if float(closest.min()) > config.same_path_distance_m:
            return PASSING
    # 5. an unprotected left turn across oncoming traffic?
    return ONCOMING_LEFT_TURN if ego_turn == TURN_LEFT and oncoming else CROSSING


def interaction_type(scenario: Scenario, ego_index: int, other_index: int, ego_step: int, other_step: int,
                     config: SelectionConfig | None = None) -> str:
    """``classify_interaction`` of two tracks' valid paths over the whole scene, at a conflict (steps)."""
    tracks = scenario.tracks
    paths = []
    for agent, step in ((ego_index, ego_step), (other_index, other_step)):
        valid = tracks.valid[agent]
        if not valid[step]:
            raise ValueError(f"interaction_type: agent {agent} is not valid at its conflict step {step}")
        paths.append((tracks.xy_m[agent, valid], tracks.yaw_rad[agent, valid],
                      int(np.count_nonzero(valid[:step]))))
    (ego_xy, ego_yaw, ego_point), (other_xy, other_yaw, other_point) = paths
    return classify_interaction(ego_xy, ego_yaw, ego_point, other_xy, other_yaw, other_point, config)


def path_conflicts(scenario: Scenario, ego_index: int, config: SelectionConfig) -> list[Conflict]:
    """Every other moving vehicle whose path conflicts with the ego's (closest approach each), typed.

    All types are returned (``following`` and ``passing`` too); ``occluded_interactions`` keeps
    those of ``config.interaction_types``.
    """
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
            kind = interaction_type(scenario, ego_index, other, int(i), int(j), config)
            conflicts.append(Conflict(other, int(i), int(j), float(distance[i, j]), abs(int(i) - int(j)) * dt_s,
                                      kind))
    return conflicts


def occluded_interactions(scenario: Scenario, ego_index: int,
                          config: SelectionConfig | None = None) -> list[OccludedInteraction]:
    """The ego's conflicts of ``config.interaction_types`` with vehicles it could not see for part of
    their approach."""
    config = config or SelectionConfig()
    conflicts = [c for c in path_conflicts(scenario, ego_index, config)
                 if c.interaction_type in config.interaction_types]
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
                                       int(seen_steps[0]) if seen_steps.size else -1, c.interaction_type))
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
        kind = item.get("type")
        if kind is None:  # a corpus from before interactions were typed
            kind = interaction_type(scenario, rows[ego_id], rows[other], int(item["ego_step"]), int(item["other_step"]))
        elif kind not in INTERACTION_TYPES:
            raise ValueError(f"scenario {scenario.scenario_id!r}: stored interaction type {kind!r} is not one of "
                             f"{', '.join(INTERACTION_TYPES)}")
        interactions.append(OccludedInteraction(rows[other], other, int(item["ego_step"]), int(item["other_step"]),
                                                float(item["gap_m"]), float(item["time_gap_s"]),
                                                int(item["hidden_steps"]), int(item["first_visible_step"]), kind))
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
               require_occlusion: bool = True, preferred_types: tuple[str, ...] = ()) -> EgoChoice | None:
    """The vehicle with the most occluded interactions (the SDC on ties).

    Candidates drive at least ``min_ego_path_m`` and are valid over the whole horizon. A candidate
    with an interaction of ``preferred_types`` (a scene family's own kind, say ``oncoming_left_turn``
    in the left-turn family) beats one without; then the count of occluded interactions decides,
    then the SDC is preferred where it qualifies, as the paper evaluates from the SDC's point of
    view, then the longest hidden approach. Candidates that ``may_conflict`` rules out are skipped
    (same answer, less work). Where no candidate has an occluded interaction: None, or with
    ``require_occlusion=False`` the candidate with the longest path (the SDC if it moves), with the
    reason saying so.
    """
    config = config or SelectionConfig()
    unknown = [t for t in preferred_types if t not in INTERACTION_TYPES]
    if unknown:
        raise ValueError(f"choose_ego: preferred interaction type(s) {unknown} are not {', '.join(INTERACTION_TYPES)}")
    candidates = _candidates(scenario, config)
    # The rays are not used to decide visibility of boxes: one ray is enough.
    fast = dataclasses.replace(config, fov=dataclasses.replace(config.fov, num_rays=1))
    best: tuple[tuple[int, int, int, int], EgoChoice] | None = None
    for candidate in may_conflict(scenario, candidates, config):
        interactions = occluded_interactions(scenario, candidate, fast)
        if not interactions:
            continue
        preferred = sum(i.interaction_type in preferred_types for i in interactions)
        score = (int(preferred > 0), len(interactions), int(candidate == scenario.sdc_index),
                 max(i.hidden_steps for i in interactions))
        if best is None or score > best[0]:
            kinds = ", ".join(sorted({i.interaction_type for i in interactions}))
            reason = (f"{len(interactions)} occluded interaction(s) ({kinds}); longest hidden "
                      f"{score[3]} steps" + ("; the SDC" if candidate == scenario.sdc_index else ""))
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
