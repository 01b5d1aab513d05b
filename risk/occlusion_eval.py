"""Does OPBP's predictor reach the ego's path? Its validation measures on logged scenes (``riskmap report opbp``).

Three numbers, on scenes the predictor never trained on:

1. Occupancy AUROC at the anchors, against "a hidden agent really is within ``label_radius_m``" (the
   training label, ``risk.occlusion_data`` step 5), over every sample of the scenes.
2. minADE / minFDE [m] over the S modes, at the occupied anchors (the same samples).
3. The *approach* share. An approach decision is a step of the logged ego at which an agent is hidden
   (valid, not seen, in a shadow), first comes into sight within the next ``approach_window_s`` (2 s) and
   is an occluded interactor of the scene (its logged path conflicts with the ego's: the selection's
   evidence, ``metadata["selection"]["interactions"]``, or the critical family's). At each one the
   predictor is queried as the planner queries it (the ego's and the visible agents' last H steps, each
   only where it was seen; the region of the path ahead), and the decision counts as *reached* when some
   kept (anchor, mode) pair, the planner's own rule (``OpbpConfig``: occupancy >= its threshold, weight
   >= ``min_weight``), comes within ``reach_m`` (2 m) of the ego's path ahead inside the 4 s horizon.

The share is what the planner can act on: a mode that never comes near the path adds nothing to the
collision term. Beside it: the median distance of the nearest kept mode to the path, the share of approach
decisions with an anchor within ``label_radius_m`` of the hidden interactor (anchor coverage) and with a
kept anchor there (occupancy recall).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np

from risk.occlusion_data import (
    AgentHistory,
    OcclusionDatasetConfig,
    anchor_to_ego_frame,
    build_dataset,
    find_region,
    interpolation_matrix,
    scene_features,
)
from scenarios.geometry import resample_every, to_frame
from scenarios.model import Scenario
from scenarios.visibility import FovConfig, agent_boxes, in_shadow, visibility_from_pose


@dataclass(frozen=True)
class ApproachConfig:
    """What counts as an approach decision and as reaching the path.

    Attributes:
        approach_window_s: [s] the hidden interactor first comes into sight within this time (the issue's 2 s;
            the paper's Fig. 4 speed window).
        reach_m: [m] a mode reaches the path when one of its points comes this close to a path point (about
            half a lane plus half a car's width: a box there overlaps the ego's lane).
        trajectory_step_s: [s] the modes are interpolated at this step before the distance is taken.
    """

    approach_window_s: float = 2.0
    reach_m: float = 2.0
    trajectory_step_s: float = 0.1


@dataclass(frozen=True)
class OpbpValidation:
    """``riskmap report opbp``'s numbers (JSON: ``asdict``).

    Attributes:
        auroc: occupancy AUROC over every anchor of every sample.
        min_ade_m, min_fde_m: [m] over the occupied anchors' S modes.
        positive_rate: occupied share of the anchors.
        num_samples, num_scenes, num_anchors, num_occupied: counts of the dataset measures.
        approach_decisions: count of approach decisions (over ``approach_scenes`` scenes).
        approach_reached: share of them where a kept mode comes within ``reach_m`` of the path.
        approach_covered: share with an anchor within ``label_radius_m`` of the hidden interactor.
        approach_flagged: share with a kept anchor (occupancy >= the threshold) within ``label_radius_m`` of it.
        approach_any_kept: share with any kept (anchor, mode) at all.
        nearest_mode_median_m: [m] median over the approach decisions with a kept mode of its nearest
            distance to the path.
    """

    auroc: float
    min_ade_m: float
    min_fde_m: float
    positive_rate: float
    num_samples: int
    num_scenes: int
    num_anchors: int
    num_occupied: int
    approach_decisions: int
    approach_scenes: int
    approach_reached: float
    approach_covered: float
    approach_flagged: float
    approach_any_kept: float
    nearest_mode_median_m: float

    def to_dict(self) -> dict:
        return asdict(self)


def interactor_ids(scenario: Scenario) -> set[int]:
    """Agent ids of the scene's occluded interactors (the log-only selection's evidence)."""
    ids: set[int] = set()
    for key in ("selection", "critical_selection"):
        meta = scenario.metadata.get(key) or {}
        for item in meta.get("interactions", []):
            ids.add(int(item["other_id"]))
        for item in meta.get("interactors", []):
            if not item.get("failed"):
                ids.add(int(item["other_id"]))
    return ids


def _ego_index(scenario: Scenario) -> int:
    meta = scenario.metadata.get("selection") or {}
    if "ego_id" in meta:
        return int(np.flatnonzero(scenario.tracks.ids == int(meta["ego_id"]))[0])
    return int(scenario.sdc_index)


@dataclass(frozen=True, eq=False)
class ApproachDecision:
    """One approach decision's outcome (for the report and tests).

    Attributes:
        scenario_id, step: where.
        agent_index: the hidden interactor's track row.
        reached: some kept mode within ``reach_m`` of the path.
        covered: an anchor within ``label_radius_m`` of the interactor.
        flagged: a kept anchor within ``label_radius_m`` of it.
        any_kept: any kept (anchor, mode).
        nearest_m: [m] nearest kept mode to the path (inf without one).
    """

    scenario_id: str
    step: int
    agent_index: int
    reached: bool
    covered: bool
    flagged: bool
    any_kept: bool
    nearest_m: float


def approach_decisions(scenario: Scenario, predictor, occupancy_threshold: float, min_weight: float,
                       fov: FovConfig | None = None,
                       config: ApproachConfig | None = None) -> list[ApproachDecision]:
    """Every approach decision of the scene's logged ego, queried as the OPBP planner queries the predictor."""
    from risk.scene_informer import predict_one

    fov = fov or FovConfig()
    config = config or ApproachConfig()
    fcfg = predictor.config.features
    tracks = scenario.tracks
    ego = _ego_index(scenario)
    wanted = interactor_ids(scenario)
    rows = [int(i) for i in np.flatnonzero(np.isin(tracks.ids, list(wanted)))]
    if not rows:
        return []
    t_count = tracks.num_steps
    visible = np.zeros((t_count, tracks.num_agents), bool)
    hidden = np.zeros((t_count, tracks.num_agents), bool)
    rays = {}
    for t in range(t_count):
        if not tracks.valid[ego, t]:
            continue
        boxes = agent_boxes(scenario, t)
        seen = visibility_from_pose(boxes[ego, :2], float(boxes[ego, 2]), boxes, tracks.valid[:, t],
                                    scenario.road_map.occluders, fov, ego_index=ego)
        visible[t] = seen.visible
        shadow, _ = in_shadow(tracks.xy_m[:, t], boxes[ego, :2], float(boxes[ego, 2]), seen.angles_rad,
                              seen.ray_distance_m, fov, 0.0)
        hidden[t] = tracks.valid[:, t] & ~seen.visible & shadow
        hidden[t, ego] = False
        rays[t] = seen
    window = max(round(config.approach_window_s / scenario.dt_s), 1)
    h = fcfg.history_steps
    interp_t = np.arange(0.0, fcfg.horizon_s + 1e-9, config.trajectory_step_s)
    interp = interpolation_matrix(interp_t, fcfg.future_times_s)  # (T', F)
    out = []
    for t in range(h - 1, t_count - 1):
        if t not in rays:
            continue
        targets = []
        for r in rows:
            if not hidden[t, r]:
                continue
            ahead = np.flatnonzero(visible[t + 1: t + 1 + window, r])
            if ahead.size:
                targets.append(r)
        if not targets:
            continue
        origin, heading = tracks.xy_m[ego, t], float(tracks.yaw_rad[ego, t])
        future = tracks.xy_m[ego, t:][tracks.valid[ego, t:]]
        if future.shape[0] < 2 or np.hypot(*(future[-1] - future[0])) < 1.0:
            continue
        # The planner's memory: each agent only at the steps it was seen (the ego always).
        seen_now = [ego] + [int(a) for a in np.flatnonzero(visible[t])]
        steps = np.arange(t - h + 1, t + 1)
        use = np.clip(steps, 0, None)
        known = visible[use][:, seen_now].T & (steps >= 0)[None]  # (A, H)
        known[0] = tracks.valid[ego, use] & (steps >= 0)
        history = AgentHistory(tracks.xy_m[seen_now][:, use], tracks.yaw_rad[seen_now][:, use],
                               tracks.vel_mps[seen_now][:, use], known & tracks.valid[seen_now][:, use])
        region = find_region(future, scenario.road_map, fcfg)
        seen = rays[t]
        features = scene_features(origin, heading, history, scenario.road_map, region, seen.angles_rad,
                                  seen.ray_distance_m, fov, fcfg)
        k = features.num_anchors
        target_local = to_frame(tracks.xy_m[targets, t], origin, heading)  # (Z, 2)
        covered = flagged = any_kept = reached = False
        nearest = math.inf
        if k:
            occ, modes, traj = predict_one(predictor.model, features)
            occ, modes, traj = occ[:k], modes[:k], traj[:k]
            gap = np.hypot(*(features.anchor_xy_m[:k, None] - target_local[None]).transpose(2, 0, 1))  # (k, Z)
            near = (gap <= fcfg.label_radius_m).any(axis=1)  # (k,)
            covered = bool(near.any())
            keep = (occ[:, None] >= occupancy_threshold) & (occ[:, None] * modes >= min_weight)  # (k, S)
            flagged = bool((near & keep.any(axis=1)).any())
            any_kept = bool(keep.any())
            if any_kept:
                local = anchor_to_ego_frame(features, traj.astype(np.float64))[keep]  # (O, F, 2) ego frame
                dense = np.einsum("tf,ofc->otc", interp, local).reshape(-1, 2)  # (O T', 2)
                path_local = to_frame(resample_every(future, 0.5), origin, heading)  # (Q, 2)
                from scipy.spatial import cKDTree

                nearest = float(cKDTree(path_local).query(dense)[0].min())
                reached = nearest <= config.reach_m
        out.append(ApproachDecision(scenario.scenario_id, t, int(targets[0]), reached, covered, flagged, any_kept,
                                    nearest))
    return out


def validate_opbp(scenes: Iterable[Scenario], predictor, occupancy_threshold: float = 0.5,
                  min_weight: float = 0.01, fov: FovConfig | None = None,
                  approach: ApproachConfig | None = None,
                  cache_dir: str | None = None) -> tuple[OpbpValidation, list[ApproachDecision]]:
    """The three measures of the module docstring on ``scenes`` (every sample; none should be a training scene)."""
    from risk.scene_informer import evaluate

    scenes = list(scenes)
    fov = fov or FovConfig()
    dataset_config = OcclusionDatasetConfig(features=predictor.config.features, fov=fov, val_fraction=0.0)
    dataset = build_dataset(scenes, dataset_config, cache_dir=cache_dir)
    ev = evaluate(predictor.model, dataset)
    decisions: list[ApproachDecision] = []
    for scenario in scenes:
        decisions += approach_decisions(scenario, predictor, occupancy_threshold, min_weight, fov, approach)
    n = len(decisions)

    def share(name: str) -> float:
        return float(np.mean([getattr(d, name) for d in decisions])) if n else math.nan

    kept = [d.nearest_m for d in decisions if math.isfinite(d.nearest_m)]
    result = OpbpValidation(
        auroc=ev.auroc, min_ade_m=ev.min_ade_m, min_fde_m=ev.min_fde_m, positive_rate=ev.positive_rate,
        num_samples=ev.num_samples, num_scenes=ev.num_scenes, num_anchors=ev.num_anchors,
        num_occupied=ev.num_occupied, approach_decisions=n,
        approach_scenes=len({d.scenario_id for d in decisions}), approach_reached=share("reached"),
        approach_covered=share("covered"), approach_flagged=share("flagged"), approach_any_kept=share("any_kept"),
        nearest_mode_median_m=float(np.median(kept)) if kept else math.nan)
    return result, decisions
