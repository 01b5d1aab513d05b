"""Occlusion-critical scenes: the log-only selection of the evaluation scenes (issue 17, item 1).

The paper evaluates on "real-world occlusion cases where occluded agents interact with the ego
vehicle". A scene qualifies from its log and the sensor model alone, never from a method's outcome.
An agent is an *occluded interactor* of the ego when all of these hold (``CriticalConfig`` holds the
thresholds, each with its reason):

1. **Conflict.** Its logged path conflicts with the ego's logged path: box centres come within
   ``conflict_distance_m`` at headings at least ``min_heading_difference_rad`` apart, and the two paths'
   geometry types the conflict as ``crossing``, ``merging`` or ``oncoming_left_turn``
   (``scenarios.selection.classify_interaction``; ``following`` and ``passing`` are not conflicts).
   It moves at least ``min_other_speed_mps`` there.
2. **In time.** Against the ego's *nominal progress* (``nominal_progress``: a risk-ignorant driver
   that starts from its logged position and speed at step 0 and goes to the speed limit of the
   lanes under its path at ``nominal_accel_mps2``, braking for nothing; the open loop's own reach
   target with nothing in the way), the agent reaches the conflict within ``max_time_gap_s`` of the
   ego, both within the first ``horizon_s`` (the paper's 8 s).
3. **Hidden, then seen late.** Seen from the ego's nominal poses through the sensor model
   (``scenarios.visibility.visibility_from_pose``, ``FovConfig``), the agent is in range and sector
   but out of line of sight for at least ``min_hidden_s`` just before it first becomes visible, and
   it first becomes visible no more than ``max_visible_lead_s`` before it reaches the conflict (never
   visible before the conflict counts as a lead of 0 s).

A scene is kept when some ego candidate (the SDC first, then any other vehicle valid at step 0
that moves ``min_ego_path_m``; the SDC wins where it qualifies) has an occluded interactor. Every
kept scene stores its evidence per interactor (``Interactor``: the agent, the hidden interval, the
first-visible time, the conflict point, the time gap, the type); every scene left out names its
*nearest candidate* (the ego/agent pair that passed most of the tests in the order above) and the
test it failed, with the value and the threshold, so a reader can see whether the scene or the
selection is at fault.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scenarios.geometry import arc_length_m, wrap_angle_rad
from scenarios.model import ObjectType, Scenario
from scenarios.selection import CONFLICT_TYPES, classify_interaction
from scenarios.visibility import FovConfig, agent_boxes, visibility_from_pose

# The tests in order; a candidate's progress is the index of the first it fails.
TESTS: tuple[str, ...] = ("conflict", "conflict_type", "ego_reaches", "time_gap", "hidden", "seen_late")


@dataclass(frozen=True)
class CriticalConfig:
    """Thresholds of the occlusion-critical selection, fixed from the paper and physics before any run.

    Attributes:
        horizon_s: [s] 8.0, the paper evaluates "the initial 8 seconds" of each scene.
        conflict_distance_m: [m] 3.0, box centres this close overlap for two cars at a crossing
            angle (half a car length 2.3 m plus half a width 0.9 m = 3.2 m), and it is less than a
            lane width (2.7-3.8 m), so a car in the next lane is not a conflict by distance alone.
        min_heading_difference_rad: [rad] 0.35 (20 deg), below it two cars share a lane direction
            (car following), which is not a crossing or a merge at the conflict point.
        min_other_speed_mps: [m/s] 1.0, a parked or queued car is an occluder, not an interactor.
        max_time_gap_s: [s] 2.0, post-encroachment times under 1-2 s are the traffic-conflict
            technique's serious conflicts; a car of 4.5 m at 8 m/s clears a 3.5 m lane in 1 s.
        min_hidden_s: [s] 1.0, hidden at least the lower end of a driver's perception-reaction time
            (1.0-1.5 s): long enough that it is not a flicker of the sensor model, and the same one
            second the hazard measure asks to be unseen.
        max_visible_lead_s: [s] 3.0, first seen at most the critical-moment TTC (3 s) before it
            reaches the conflict: less than a reaction (1.5 s) plus a comfortable stop from 8 m/s at
            3.4 m/s^2 (AASHTO's stopping-sight deceleration: 2.4 s) = 3.9 s, so a driver who sees it
            then cannot stop comfortably before the conflict.
        nominal_accel_mps2: [m/s^2] 1.5, a comfortable acceleration (0.15 g), the speed optimizer's
            ``reach_accel_mps2``; the nominal ego brakes at the same 1.5 m/s^2 where it starts above
            the limit.
        default_speed_limit_mps: [m/s] 11.2 (25 mph, a US urban default) where no lane gives a limit.
        min_desired_speed_mps: [m/s] 5.0, floor of the nominal cruise speed (the open loop's).
        lane_match_m: [m] 1.5, a lane's speed limit applies to path points this close to it.
        path_extension_m: [m] 30.0, the logged path is extended straight (as the open loop does).
        min_ego_path_m: [m] 10.0, an ego candidate other than the SDC moves at least this far.
        egos: ``"any"`` (the SDC first, then other vehicles) or ``"sdc"`` (the SDC only).
        fov: the sensor model (the one every method perceives through).
    """

    horizon_s: float = 8.0
    conflict_distance_m: float = 3.0
    min_heading_difference_rad: float = 0.35
    min_other_speed_mps: float = 1.0
    max_time_gap_s: float = 2.0
    min_hidden_s: float = 1.0
    max_visible_lead_s: float = 3.0
    nominal_accel_mps2: float = 1.5
    default_speed_limit_mps: float = 11.2
    min_desired_speed_mps: float = 5.0
    lane_match_m: float = 1.5
    path_extension_m: float = 30.0
    min_ego_path_m: float = 10.0
    egos: str = "any"
    fov: FovConfig = field(default_factory=FovConfig)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and (not math.isfinite(value) or value < 0):
                raise ValueError(f"CriticalConfig.{f.name} must be finite and >= 0, got {value}")
        if self.horizon_s <= 0 or self.nominal_accel_mps2 <= 0:
            raise ValueError("CriticalConfig: horizon_s and nominal_accel_mps2 must be > 0")
        if self.egos not in ("any", "sdc"):
            raise ValueError(f"CriticalConfig.egos must be 'any' or 'sdc', got {self.egos!r}")


@dataclass(frozen=True)
class NominalProgress:
    """The ego's risk-ignorant progress along its logged path (shapes: T steps, P path points).

    Attributes:
        path_xy_m: (P, 2) float64 [m], the logged path from step 0 (valid points), extended straight.
        path_s_m: (P,) float64 [m], arc length of each path point.
        desired_speed_mps: [m/s] the cruise speed (median speed limit of the lanes under the path).
        s_m: (T,) float64 [m], nominal arc length at each step.
        xy_m: (T, 2) float64 [m], nominal box centre at each step.
        yaw_rad: (T,) float64 [rad], nominal heading at each step.
    """

    path_xy_m: np.ndarray
    path_s_m: np.ndarray
    desired_speed_mps: float
    s_m: np.ndarray
    xy_m: np.ndarray
    yaw_rad: np.ndarray


@dataclass(frozen=True)
class Interactor:
    """The evidence for one occluded interactor of the ego (or, for a candidate that failed, how far
    it got: ``failed`` names the test, ``value`` and ``threshold`` say by how much)."""

    other_index: int
    other_id: int
    conflict_xy_m: tuple[float, float]  # [m] the ego's path point at the conflict
    conflict_gap_m: float  # [m] closest box-centre distance of the two paths there
    interaction_type: str  # crossing, merging, oncoming_left_turn (or following / passing: failed)
    ego_arrival_s: float  # [s] nominal ego at the conflict (inf: not within the horizon)
    other_arrival_s: float  # [s] the agent at the conflict (logged)
    time_gap_s: float  # [s] |other - ego|
    hidden_from_s: float  # [s] start of the hidden interval just before first visible (nan: none)
    hidden_to_s: float  # [s] its end (the first-visible time)
    hidden_s: float  # [s] its length
    first_visible_s: float  # [s] first time seen from the nominal ego (nan: not before the conflict)
    visible_lead_s: float  # [s] other_arrival_s - first-visible time (0 if never seen before it)
    failed: str = ""  # the first test of ``TESTS`` it failed, "" when it qualifies
    value: float = float("nan")
    threshold: float = float("nan")

    @property
    def passed(self) -> int:
        """How many of ``TESTS`` it passed in order."""
        return TESTS.index(self.failed) if self.failed else len(TESTS)

    def to_dict(self) -> dict[str, Any]:
        def clean(v: Any) -> Any:
            if isinstance(v, float):
                return None if not math.isfinite(v) else round(v, 3)
            if isinstance(v, tuple):
                return [clean(x) for x in v]
            return v
        return {f.name: clean(getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class SceneSelection:
    """The selection's verdict on one scene.

    Attributes:
        scenario_id: the scene.
        kept: some ego candidate has an occluded interactor.
        ego_index: the chosen ego (kept), or the nearest candidate's ego, or -1 (no candidate).
        interactors: the chosen ego's occluded interactors (kept), best first.
        nearest: the candidate pair that got furthest (for a scene left out; the best for a kept one).
        reason: one line: why it was kept or left out.
        candidates: ego candidates examined.
    """

    scenario_id: str
    kept: bool
    ego_index: int
    interactors: tuple[Interactor, ...]
    nearest: Interactor | None
    reason: str
    candidates: int

    def evidence(self, scenario: Scenario) -> dict[str, Any]:
        """The JSON evidence to store in the scene's metadata (``critical_selection``)."""
        ego_id = int(scenario.tracks.ids[self.ego_index]) if self.ego_index >= 0 else -1
        return {"kept": self.kept, "ego_id": ego_id, "reason": self.reason,
                "interactors": [i.to_dict() for i in self.interactors],
                "nearest": self.nearest.to_dict() if self.nearest is not None else None}


def desired_speed_mps(scenario: Scenario, path_xy_m: np.ndarray, config: CriticalConfig) -> float:
    """Median speed limit of the lanes within ``lane_match_m`` of the path, else the default; floored."""
    limits: list[float] = []
    probe = path_xy_m[:: max(len(path_xy_m) // 20, 1)]
    for lane in scenario.road_map.lanes:
        if lane.speed_limit_mph <= 0 or lane.xy_m.shape[0] == 0:
            continue
        gap = np.min(np.linalg.norm(lane.xy_m[None, :, :2] - probe[:, None, :], axis=-1), axis=1)
        limits += [lane.speed_limit_mps] * int(np.count_nonzero(gap < config.lane_match_m))
    limit = float(np.median(limits)) if limits else config.default_speed_limit_mps
    return max(limit, config.min_desired_speed_mps)


def _path(scenario: Scenario, ego_index: int, config: CriticalConfig) -> tuple[np.ndarray, np.ndarray]:
    tracks = scenario.tracks
    xy = tracks.xy_m[ego_index, tracks.valid[ego_index]]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-3])
    xy = xy[keep]
    if xy.shape[0] < 2:
        heading = float(tracks.yaw_rad[ego_index, int(np.argmax(tracks.valid[ego_index]))])
    else:
        heading = math.atan2(*(xy[-1] - xy[-2])[::-1])
    extra = xy[-1] + np.arange(1, int(config.path_extension_m) + 1)[:, None] * np.array(
        [math.cos(heading), math.sin(heading)])  # (E, 2), 1 m apart
    xy = np.concatenate([xy, extra])
    return xy, arc_length_m(xy)


def nominal_progress(scenario: Scenario, ego_index: int, config: CriticalConfig | None = None) -> NominalProgress:
    """The ego's nominal, risk-ignorant progress along its logged path (module docstring, test 2).

    From the logged speed at step 0 the speed goes to the desired speed at ``nominal_accel_mps2``
    (up or down) and stays there: v(t+dt) = v + clip(v_des - v, -a dt, a dt), s(t+dt) = s + v dt.
    """
    config = config or CriticalConfig()
    tracks = scenario.tracks
    if not tracks.valid[ego_index, 0]:
        raise ValueError(f"scenario {scenario.scenario_id!r}: ego track {int(tracks.ids[ego_index])} is not "
                         "valid at step 0")
    path_xy, path_s = _path(scenario, ego_index, config)
    desired = desired_speed_mps(scenario, path_xy, config)
    dt_s = scenario.dt_s
    t = scenario.num_steps
    s, v = np.zeros(t), float(tracks.speed_mps[ego_index, 0])
    for k in range(1, t):
        v_next = v + float(np.clip(desired - v, -config.nominal_accel_mps2 * dt_s, config.nominal_accel_mps2 * dt_s))
        s[k] = s[k - 1] + 0.5 * (v + v_next) * dt_s
        v = v_next
    s = np.minimum(s, path_s[-1])
    xy = np.column_stack([np.interp(s, path_s, path_xy[:, 0]), np.interp(s, path_s, path_xy[:, 1])])
    ahead = np.column_stack([np.interp(s + 0.5, path_s, path_xy[:, 0]), np.interp(s + 0.5, path_s, path_xy[:, 1])])
    behind = np.column_stack([np.interp(s - 0.5, path_s, path_xy[:, 0]),
                              np.interp(s - 0.5, path_s, path_xy[:, 1])])
    d = ahead - behind
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return NominalProgress(path_xy, path_s, desired, s, xy, yaw)


def _ego_candidates(scenario: Scenario, config: CriticalConfig) -> list[int]:
    tracks = scenario.tracks
    out = []
    sdc = scenario.sdc_index
    if 0 <= sdc < tracks.num_agents and tracks.valid[sdc, 0]:
        out.append(int(sdc))
    if config.egos == "sdc":
        return out
    for a in range(tracks.num_agents):
        if a == sdc or tracks.object_type[a] != ObjectType.VEHICLE or not tracks.valid[a, 0]:
            continue
        xy = tracks.xy_m[a, tracks.valid[a]]
        if np.linalg.norm(xy[-1] - xy[0]) >= config.min_ego_path_m:
            out.append(a)
    return out


class _Sight:
    """Visibility of every agent from the nominal ego poses, computed lazily step by step."""

    def __init__(self, scenario: Scenario, ego_index: int, nominal: NominalProgress, config: CriticalConfig) -> None:
        self.scenario, self.ego, self.nominal = scenario, ego_index, nominal
        self.fov = dataclasses.replace(config.fov, num_rays=1)  # rays do not decide box visibility
        self.rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def at(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(A,) in_view, (A,) visible at ``step``."""
        if step not in self.rows:
            boxes = agent_boxes(self.scenario, step)
            seen = visibility_from_pose(self.nominal.xy_m[step], float(self.nominal.yaw_rad[step]), boxes,
                                        self.scenario.tracks.valid[:, step], self.scenario.road_map.occluders,
                                        self.fov, ego_index=self.ego)
            self.rows[step] = (seen.in_view, seen.visible)
        return self.rows[step]


def _examine(scenario: Scenario, ego_index: int, other: int, nominal: NominalProgress, sight: _Sight,
             config: CriticalConfig) -> Interactor | None:
    """The tests of the module docstring for one (ego, other) pair; None where there is no conflict point."""
    tracks = scenario.tracks
    dt_s = scenario.dt_s
    horizon = min(round(config.horizon_s / dt_s), tracks.num_steps - 1)
    valid = np.flatnonzero(tracks.valid[other, : horizon + 1])
    if valid.size == 0:
        return None
    other_xy = tracks.xy_m[other, valid]  # (V, 2)
    other_yaw = tracks.yaw_rad[other, valid]
    path_xy, path_s = nominal.path_xy_m, nominal.path_s_m
    path_yaw = np.arctan2(*np.gradient(path_xy, axis=0).T[::-1])  # (P,)
    distance = np.linalg.norm(path_xy[:, None, :] - other_xy[None, :, :], axis=-1)  # (P, V)
    heading = np.abs(wrap_angle_rad(path_yaw[:, None] - other_yaw[None, :]))
    masked = np.where(heading >= config.min_heading_difference_rad, distance, np.inf)
    p, v = np.unravel_index(np.argmin(masked), masked.shape)
    gap = float(masked[p, v])
    step = int(valid[v])
    base = {"other_index": other, "other_id": int(tracks.ids[other]),
            "conflict_xy_m": (float(path_xy[p, 0]), float(path_xy[p, 1])), "conflict_gap_m": gap,
            "interaction_type": "", "ego_arrival_s": math.inf, "other_arrival_s": step * dt_s,
            "time_gap_s": math.inf, "hidden_from_s": math.nan, "hidden_to_s": math.nan, "hidden_s": 0.0,
            "first_visible_s": math.nan, "visible_lead_s": math.nan}
    if not math.isfinite(gap):
        return None
    if gap >= config.conflict_distance_m:
        return Interactor(**base, failed="conflict", value=gap, threshold=config.conflict_distance_m)
    speed = float(tracks.speed_mps[other, step])
    if speed < config.min_other_speed_mps:
        return Interactor(**base, failed="conflict", value=speed, threshold=config.min_other_speed_mps)
    ego_valid = tracks.valid[ego_index]
    ego_xy, ego_yaw = tracks.xy_m[ego_index, ego_valid], tracks.yaw_rad[ego_index, ego_valid]
    ego_point = int(np.argmin(np.linalg.norm(ego_xy - path_xy[p], axis=1)))
    all_valid = tracks.valid[other]
    other_point = int(np.count_nonzero(all_valid[:step]))
    kind = classify_interaction(ego_xy, ego_yaw, ego_point, tracks.xy_m[other, all_valid],
                                tracks.yaw_rad[other, all_valid], other_point)
    base["interaction_type"] = kind
    if kind not in CONFLICT_TYPES:
        return Interactor(**base, failed="conflict_type")
    reached = np.flatnonzero(nominal.s_m[: horizon + 1] >= path_s[p])
    if reached.size == 0:
        return Interactor(**base, failed="ego_reaches", value=float(nominal.s_m[horizon] - path_s[p]), threshold=0.0)
    ego_arrival = int(reached[0]) * dt_s
    time_gap = abs(step * dt_s - ego_arrival)
    base.update(ego_arrival_s=ego_arrival, time_gap_s=time_gap)
    if time_gap > config.max_time_gap_s + 1e-9:
        return Interactor(**base, failed="time_gap", value=time_gap, threshold=config.max_time_gap_s)
    # 3. visibility from the nominal poses up to the agent's arrival at the conflict
    first_visible = step
    for k in range(step + 1):
        if tracks.valid[other, k] and sight.at(k)[1][other]:
            first_visible = k
            break
    hidden_from = first_visible
    while hidden_from > 0:
        k = hidden_from - 1
        in_view, visible = sight.at(k)
        if not (tracks.valid[other, k] and in_view[other] and not visible[other]):
            break
        hidden_from = k
    hidden_s = (first_visible - hidden_from) * dt_s
    lead = (step - first_visible) * dt_s
    seen = first_visible < step or bool(sight.at(step)[1][other])
    base.update(hidden_from_s=hidden_from * dt_s if hidden_s > 0 else math.nan, hidden_to_s=first_visible * dt_s,
                hidden_s=hidden_s, first_visible_s=first_visible * dt_s if seen else math.nan, visible_lead_s=lead)
    if hidden_s < config.min_hidden_s - 1e-9:
        return Interactor(**base, failed="hidden", value=hidden_s, threshold=config.min_hidden_s)
    if lead > config.max_visible_lead_s + 1e-9:
        return Interactor(**base, failed="seen_late", value=lead, threshold=config.max_visible_lead_s)
    return Interactor(**base)


def _rank(item: Interactor) -> tuple[int, float]:
    """Further in the tests first; then the smaller relative miss of the failed test (qualifying: the
    smaller time gap)."""
    if not item.failed:
        return (item.passed, -item.time_gap_s)
    miss = abs(item.value - item.threshold) / max(abs(item.threshold), 1.0) if math.isfinite(item.value) else 1e9
    return (item.passed, -miss)


def select_scene(scenario: Scenario, config: CriticalConfig | None = None) -> SceneSelection:
    """The occlusion-critical selection of one scene (module docstring): kept or not, with the evidence.

    The ego is the first candidate (the SDC first) with an occluded interactor; its interactors are
    listed best first (smallest time gap). Reads the log and the sensor model only.
    """
    config = config or CriticalConfig()
    tracks = scenario.tracks
    candidates = _ego_candidates(scenario, config)
    nearest: tuple[int, Interactor] | None = None
    for ego in candidates:
        nominal = nominal_progress(scenario, ego, config)
        sight = _Sight(scenario, ego, nominal, config)
        found = []
        for other in range(tracks.num_agents):
            if other == ego or tracks.object_type[other] != ObjectType.VEHICLE:
                continue
            item = _examine(scenario, ego, other, nominal, sight, config)
            if item is None:
                continue
            if not item.failed:
                found.append(item)
            if nearest is None or _rank(item) > _rank(nearest[1]):
                nearest = (ego, item)
        if found:
            found.sort(key=lambda i: (i.time_gap_s, i.other_id))
            best = found[0]
            kinds = ", ".join(sorted({i.interaction_type for i in found}))
            reason = (f"{len(found)} occluded interactor(s) ({kinds}); agent {best.other_id} hidden "
                      f"{best.hidden_s:.1f} s, seen {best.visible_lead_s:.1f} s before the conflict, time gap "
                      f"{best.time_gap_s:.1f} s" + ("; the SDC" if ego == scenario.sdc_index else ""))
            return SceneSelection(scenario.scenario_id, True, ego, tuple(found), best, reason, len(candidates))
    if nearest is None:
        reason = ("no ego candidate (no vehicle valid at step 0 that moves)" if not candidates
                  else f"no path conflict for any of {len(candidates)} ego candidate(s)")
        return SceneSelection(scenario.scenario_id, False, -1, (), None, reason, len(candidates))
    ego, item = nearest
    reason = f"nearest: ego {int(tracks.ids[ego])} / agent {item.other_id} failed {describe_failure(item)}"
    return SceneSelection(scenario.scenario_id, False, ego, (), item, reason, len(candidates))


def describe_failure(item: Interactor) -> str:
    """The failed test of a candidate in words, with its value and threshold."""
    if item.failed == "conflict":
        return (f"conflict (closest {item.conflict_gap_m:.1f} m >= {item.threshold:.1f} m)"
                if item.threshold == CriticalConfig.conflict_distance_m or item.value == item.conflict_gap_m
                else f"conflict (speed {item.value:.1f} m/s < {item.threshold:.1f} m/s)")
    if item.failed == "conflict_type":
        return f"conflict_type ({item.interaction_type} is not one of {', '.join(CONFLICT_TYPES)})"
    if item.failed == "ego_reaches":
        return f"ego_reaches (the nominal ego stops {-item.value:.1f} m short of the conflict within the horizon)"
    if item.failed == "time_gap":
        return f"time_gap ({item.value:.1f} s > {item.threshold:.1f} s)"
    if item.failed == "hidden":
        return f"hidden ({item.value:.1f} s < {item.threshold:.1f} s before first visible)"
    if item.failed == "seen_late":
        return f"seen_late (seen {item.value:.1f} s > {item.threshold:.1f} s before the conflict)"
    return "nothing"


def selection_metadata(selection: SceneSelection, scenario: Scenario) -> dict[str, Any]:
    """The ``selection`` metadata the episodes read (``scenarios.selection.stored_choice``), from a kept
    scene's interactors; every item also carries the full evidence."""
    if not selection.kept:
        raise ValueError(f"scenario {scenario.scenario_id!r}: selection_metadata of a scene left out")
    tracks = scenario.tracks
    dt_s = scenario.dt_s
    items = []
    for i in selection.interactors:
        ego_step = round(i.ego_arrival_s / dt_s)
        other_step = round(i.other_arrival_s / dt_s)
        first = -1 if not math.isfinite(i.first_visible_s) else round(i.first_visible_s / dt_s)
        items.append({"other_id": i.other_id, "ego_step": ego_step, "other_step": other_step,
                      "gap_m": round(i.conflict_gap_m, 3), "time_gap_s": round(i.time_gap_s, 3),
                      "hidden_steps": round(i.hidden_s / dt_s), "first_visible_step": first,
                      "type": i.interaction_type, "evidence": i.to_dict()})
    return {"ego_id": int(tracks.ids[selection.ego_index]), "reason": selection.reason, "selection": "critical",
            "preferred_types": [], "interactions": items}


SELECTED_SHARD = "selected.tfrecord"
TABLE_NAME = "selection.parquet"


def mark_selected(scenario: Scenario, selection: SceneSelection) -> Scenario:
    """A kept scene with its ego as the SDC, its interactors as ``objects_of_interest`` and the evidence in
    its metadata (``critical_selection``, and the ``selection`` the episodes read)."""
    import json

    metadata = scenario.metadata
    metadata["critical_selection"] = selection.evidence(scenario)
    metadata["selection"] = selection_metadata(selection, scenario)
    hidden = sorted({i.other_id for i in selection.interactors})
    return scenario.replace(sdc_index=selection.ego_index,
                            tracks_to_predict=np.array([selection.ego_index], np.int64),
                            prediction_difficulty=np.zeros(1, np.int8), objects_of_interest=np.array(hidden, np.int64),
                            metadata_json=json.dumps(metadata, sort_keys=True, separators=(",", ":")))


def selection_row(selection: SceneSelection, scenario: Scenario, source: str = "", record: int = -1) -> dict[str, Any]:
    """One table row: the verdict, the reason and the best (kept) or nearest (left out) candidate's evidence."""
    item = selection.interactors[0] if selection.kept else selection.nearest
    ego_id = int(scenario.tracks.ids[selection.ego_index]) if selection.ego_index >= 0 else -1
    row: dict[str, Any] = {"scenario_id": scenario.scenario_id, "source": source, "record": record,
                           "kept": selection.kept, "reason": selection.reason, "ego_id": ego_id,
                           "ego_is_sdc": selection.ego_index == scenario.sdc_index and selection.ego_index >= 0,
                           "candidates": selection.candidates, "interactors": len(selection.interactors)}
    fields = ("other_id", "interaction_type", "failed", "value", "threshold", "conflict_gap_m", "ego_arrival_s",
              "other_arrival_s", "time_gap_s", "hidden_s", "hidden_from_s", "first_visible_s", "visible_lead_s")
    for name in fields:
        value = getattr(item, name) if item is not None else None
        row[name] = (float("nan") if value is None and name not in ("other_id", "interaction_type", "failed")
                     else value)
    row["other_id"] = int(row["other_id"]) if row["other_id"] is not None else -1
    row["interaction_type"] = row["interaction_type"] or ""
    row["failed"] = row["failed"] or ""
    row["tests_passed"] = item.passed if item is not None else 0
    return row


def select_shards(paths: list[str], out_dir: str, config: CriticalConfig | None = None,
                  on_error: str = "skip") -> Any:
    """Scan WOMD shards (real or synthetic) with ``select_scene``: the kept scenes (marked by
    ``mark_selected``) go to ``out_dir/selected.tfrecord``, one row per scene (kept or left out, with the
    reason) to ``out_dir/selection.parquet``. Returns the table (pandas); a record that cannot be read is
    a row with ``failed="read"`` where ``on_error="skip"``."""
    import os
    from pathlib import Path

    import pandas as pd

    from scenarios import tfrecord
    from scenarios.womd import ReadReport, encode_scenario, iter_scenes_with_refs

    config = config or CriticalConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = ReadReport()
    rows, kept = [], []
    for ref, scenario in iter_scenes_with_refs(paths, on_error=on_error, report=report):
        selection = select_scene(scenario, config)
        rows.append(selection_row(selection, scenario, str(ref.path), int(ref.record_index)))
        if selection.kept:
            kept.append(encode_scenario(mark_selected(scenario, selection)))
    for problem in report.skipped:
        rows.append({"scenario_id": "", "source": str(getattr(problem, "path", "")), "record": -1,
                     "kept": False, "reason": str(problem), "failed": "read"})
    tfrecord.write_records(out / SELECTED_SHARD, kept, compress=False)
    table = pd.DataFrame(rows)
    temporary = out / f".{TABLE_NAME}.tmp"
    table.to_parquet(temporary, index=False)
    os.replace(temporary, out / TABLE_NAME)
    return table
