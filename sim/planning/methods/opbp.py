"""OPBP: Occlusion-Prediction-Based Planning on a Scene-Informer-style predictor (the paper's Baseline1).

The paper: "Trajectory planning based on the state-of-the-art occlusion trajectory prediction method
Scene Informer [Lange et al., ICRA 2024]. This method considers potential risks in occluded areas by
reasoning about blind zones and outputting predicted trajectories of occluded agents, then evaluates
these predicted trajectories using the collision cost term C_collision." The predictor is
``risk.scene_informer`` (inputs and anchors ``risk.occlusion_data``), trained by ``riskmap train opbp`` on
scenes no evaluation corpus holds (docs/methods.md, "OPBP"); ``oracle-opbp`` below is its diagnostic
twin. Nothing else differs from NOAP: the same optimizer, weights, visible-agent collision rows (first,
unchanged), sensor and replanning.

Per decision (numbered as in the code):

1. Observe: remember the ego's pose and the visible agents' states of this step (the planner's own
   track history; at most H = 11 steps, nothing of what it did not see).
2. Predict: the anchors in the shadows of the region that meets the ego path, and per anchor the
   occupancy probability p_occ, the mode probabilities p_1..p_S and S trajectories over 4 s.
3. Predicted obstacles: every (anchor, mode) with ``p_occ >= occupancy_threshold`` and weight
   ``w = p_occ * p_mode >= min_weight`` becomes a box (``agent_length_m`` x ``agent_width_m``) moving
   along the mode's trajectory (linear in time between the predicted points, heading along the
   motion), and ``path_occupancy_s`` gives its arc length on the path per horizon step.
4. Weights without changing the optimizer: the collision term is ``exp(-d / L)``; for a predicted
   obstacle weighted by w, ``w exp(-d / L) = exp(-(d + L ln(1/w)) / L)``, so its arc length is shifted
   ahead by ``L ln(1/w)`` (exact; L = ``OptimizerConfig.collision_scale_m``). The optimizer keeps, per
   step, the nearest obstacle: predicted ones therefore enter as ``max_o w_o exp(-d_o / L)``, so the
   neighbouring anchors that see the same hidden agent do not add up.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from risk.occlusion_data import (
    AgentHistory,
    Region,
    anchor_to_ego_frame,
    find_region,
    interpolation_matrix,
    scene_features,
)
from scenarios.bounds import bounded, check_bounds
from sim.planning.methods.base import (
    Planner,
    PlannerInput,
    PredictedAgents,
    SpeedPlan,
    path_occupancy_s,
    register_planner,
)
from sim.planning.optimizer import OptimizerConfig

__all__ = ["OpbpConfig", "OpbpPlanner", "OpbpPrediction", "OracleOpbpPlanner", "interpolation_matrix"]


@dataclass(frozen=True)
class OpbpConfig:
    """OPBP's free parameters, each with its source.

    Attributes:
        checkpoint: predictor file ("" = the shipped ``risk/checkpoints/scene_informer.pt``, trained by
            ``riskmap train opbp`` on scenes disjoint from every evaluation corpus; its provenance is in the file).
        occupancy_threshold: anchors at or above this occupancy probability are planned around. 0.5:
            the decision threshold of a probability trained with cross-entropy; MatchInformer
            (Rothenhäusler et al., 2026), building on Scene Informer, draws the trajectories of anchors
            above 0.5. Neither the paper nor Scene Informer states the planner's threshold.
        min_weight: (anchor, mode) pairs with ``p_occ * p_mode`` below this are dropped (their shifted
            term, ``< 0.01 exp(-d / L)``, is under 1 % of a visible obstacle's); computational only.
        agent_length_m, agent_width_m: [m] box of a predicted agent: the median vehicle box of the
            built-in corpus (4.77 m x 1.86 m; the corpus has vehicles only).
        region_refresh_m: [m] the region that meets the path ahead (``risk.occlusion_data`` step 1) is
            recomputed each time the ego has moved this far (the training samples use the path ahead).
        torch_threads: torch threads for the prediction (1: one per worker process, as benchmarked).
    """

    checkpoint: str = ""
    occupancy_threshold: float = bounded(0.5, low=0.0, high=1.0, why="a probability")
    min_weight: float = bounded(0.01, low=0.0, high=1.0, low_open=True, why="a probability")
    agent_length_m: float = bounded(4.77, low=0.0, high=30.0, low_open=True, why="a road vehicle's length")
    agent_width_m: float = bounded(1.86, low=0.0, high=5.0, low_open=True, why="a road vehicle's width")
    region_refresh_m: float = bounded(5.0, low=0.0, high=1000.0, low_open=True, why="a distance along the path")
    torch_threads: int = bounded(1, low=1, high=256, why="threads of one process")

    def __post_init__(self) -> None:
        check_bounds(self)
        if not 0.0 <= self.occupancy_threshold <= 1.0:
            raise ValueError(f"OpbpConfig.occupancy_threshold must be in [0, 1], got {self.occupancy_threshold}")
        if not 0.0 < self.min_weight <= 1.0:
            raise ValueError(f"OpbpConfig.min_weight must be in (0, 1], got {self.min_weight}")
        for name in ("agent_length_m", "agent_width_m", "region_refresh_m"):
            if not math.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ValueError(f"OpbpConfig.{name} must be finite and > 0, got {getattr(self, name)}")
        if self.torch_threads < 1:
            raise ValueError(f"OpbpConfig.torch_threads must be >= 1, got {self.torch_threads}")


@dataclass(frozen=True, eq=False)
class OpbpPrediction:
    """What one decision predicted (for inspection and tests).

    Attributes:
        anchor_xy_m: (N', 2) float64 [m] world positions of the real anchors.
        occupancy: (N',) float64 occupancy probabilities.
        mode_probability: (N', S) float64.
        trajectories_xy_m: (N', S, F, 2) float64 [m] world positions at the predicted times.
        weights: (O,) float64 ``p_occ * p_mode`` of the obstacles that entered the collision term.
        obstacle_s_m: (O, K) float64 [m] their shifted arc lengths (NaN: off the path).
    """

    anchor_xy_m: np.ndarray
    occupancy: np.ndarray
    mode_probability: np.ndarray
    trajectories_xy_m: np.ndarray
    weights: np.ndarray
    obstacle_s_m: np.ndarray


@functools.cache
def _predictor(path: str):  # type: ignore[no-untyped-def]
    from risk.scene_informer import load_checkpoint

    return load_checkpoint(path or None)


@register_planner("opbp")
class OpbpPlanner(Planner):
    """OPBP (paper's Baseline1): predicted trajectories of occluded agents (Scene Informer) in the collision term."""

    config_class = OpbpConfig
    config: OpbpConfig

    def __init__(self, optimizer_config: OptimizerConfig | None = None, config: OpbpConfig | None = None) -> None:
        super().__init__(optimizer_config, config)
        self.last_prediction: OpbpPrediction | None = None
        self._reset_memory()

    def _reset_memory(self) -> None:
        self._ego_seen: dict[int, tuple[np.ndarray, float, np.ndarray]] = {}
        self._agents_seen: dict[int, dict[int, tuple[np.ndarray, float, np.ndarray]]] = {}
        self._region_key: tuple[object, object, float] | None = None
        self._region: Region | None = None

    def reset(self) -> None:
        super().reset()
        self.last_prediction = None
        self._reset_memory()

    @property
    def predictor(self):  # type: ignore[no-untyped-def]
        return _predictor(self.config.checkpoint)

    def check_run_config(self, run_config: Any) -> None:
        """The Scene Informer checkpoint is read (missing or corrupt: ValueError naming it) before any episode."""
        super().check_run_config(run_config)
        _ = self.predictor

    def _observe(self, planner_input: PlannerInput, history_steps: int) -> AgentHistory:
        """Step 1: remember this step, return the ego's and the visible agents' last H steps."""
        step = planner_input.step
        heading = np.array([math.cos(planner_input.ego_yaw_rad), math.sin(planner_input.ego_yaw_rad)])
        self._ego_seen[step] = (planner_input.ego_xy_m, planner_input.ego_yaw_rad, heading * planner_input.speed_mps)
        visible = planner_input.visible
        for row, agent_id in enumerate(visible.ids.tolist()):
            self._agents_seen.setdefault(agent_id, {})[step] = (visible.xy_m[row], float(visible.yaw_rad[row]),
                                                                visible.vel_mps[row])
        window = range(step - history_steps + 1, step + 1)
        for memory in (self._ego_seen, *self._agents_seen.values()):  # forget what is older than the window
            for old in [s for s in memory if s < window.start]:
                del memory[old]
        tracks = [self._ego_seen] + [self._agents_seen[i] for i in visible.ids.tolist()]
        a, h = len(tracks), history_steps
        xy, yaw, vel, valid = np.zeros((a, h, 2)), np.zeros((a, h)), np.zeros((a, h, 2)), np.zeros((a, h), bool)
        for r, memory in enumerate(tracks):
            for c, s in enumerate(window):
                if s in memory:
                    xy[r, c], yaw[r, c], vel[r, c] = memory[s]
                    valid[r, c] = True
        return AgentHistory(xy, yaw, vel, valid)

    def _region_ahead(self, planner_input: PlannerInput) -> Region:
        path, cfg = planner_input.path, self.config
        bucket = math.floor(planner_input.s_m / cfg.region_refresh_m) * cfg.region_refresh_m
        key = (path, planner_input.road_map, bucket)
        if self._region_key is None or self._region_key[0] is not path or self._region_key[1] is not \
                planner_input.road_map or self._region_key[2] != bucket:
            ahead = path.xy_m[path.s_m >= bucket]
            ahead = path.xy_m[-2:] if ahead.shape[0] < 2 else ahead
            self._region = find_region(ahead, planner_input.road_map, self.predictor.config.features)
            self._region_key = key
        return self._region  # type: ignore[return-value]

    def predict(self, planner_input: PlannerInput) -> OpbpPrediction:
        """Steps 1-4: the weighted predicted obstacles of this decision."""
        import torch

        from risk.scene_informer import predict_one

        torch.set_num_threads(self.config.torch_threads)
        predictor, cfg = self.predictor, self.config
        features_cfg = predictor.config.features
        history = self._observe(planner_input, features_cfg.history_steps)
        fov = planner_input.fov
        origin, heading = planner_input.ego_xy_m, planner_input.ego_yaw_rad
        # Step 2: anchors and the prediction.
        features = scene_features(origin, heading, history, planner_input.road_map, self._region_ahead(planner_input),
                                  fov.angles_rad, fov.distance_m, fov.config, features_cfg)
        k_real = features.num_anchors
        k = self.horizon_steps
        empty = OpbpPrediction(np.zeros((0, 2)), np.zeros(0), np.zeros((0, predictor.config.num_modes)),
                               np.zeros((0, predictor.config.num_modes, features_cfg.future_points, 2)),
                               np.zeros(0), np.zeros((0, k)))
        if k_real == 0:
            return empty
        occ, modes, traj = predict_one(predictor.model, features)
        occ, modes, traj = occ[:k_real].astype(np.float64), modes[:k_real].astype(np.float64), traj[:k_real]
        c, s = math.cos(heading), math.sin(heading)
        rotation = np.array([[c, s], [-s, c]])  # ego frame row vectors -> world: p @ rotation
        local = anchor_to_ego_frame(features, traj.astype(np.float64))  # (N', S, F, 2) ego frame
        world = origin + local @ rotation  # (N', S, F, 2)
        anchors_world = origin + features.anchor_xy_m[:k_real] @ rotation  # (N', 2)
        # Step 3: the (anchor, mode) pairs that enter the collision term.
        weight = occ[:, None] * modes  # (N', S)
        keep = (occ[:, None] >= cfg.occupancy_threshold) & (weight >= cfg.min_weight)  # (N', S)
        if not keep.any():
            return OpbpPrediction(anchors_world, occ, modes, world, np.zeros(0), np.zeros((0, k)))
        paths = world[keep]  # (O, F, 2)
        w_o = weight[keep]  # (O,)
        interp = interpolation_matrix(self.horizon_t_s, features_cfg.future_times_s)  # (K, F)
        xy_k = np.einsum("kf,ofc->okc", interp, paths)  # (O, K, 2)
        step = np.diff(np.concatenate([paths[:, :1], xy_k], axis=1), axis=1)  # (O, K, 2) motion per step
        lane_yaw = (features.anchor_heading_rad[:k_real] + heading)[np.nonzero(keep)[0]]  # (O,)
        moving = np.hypot(step[..., 0], step[..., 1]) > 1e-3  # (O, K)
        yaw_k = np.where(moving, np.arctan2(step[..., 1], step[..., 0]), lane_yaw[:, None])  # (O, K)
        o = paths.shape[0]
        agents = PredictedAgents(ids=-1 - np.arange(o, dtype=np.int64), xy_m=xy_k, yaw_rad=yaw_k,
                                 length_m=np.full(o, cfg.agent_length_m), width_m=np.full(o, cfg.agent_width_m))
        arc = path_occupancy_s(planner_input.path, agents, planner_input.s_m, planner_input.ego_length_m,
                               planner_input.ego_width_m)  # (O, K)
        # Step 4: w exp(-d/L) = exp(-(d + L ln(1/w))/L).
        shifted = arc + self.optimizer.config.collision_scale_m * np.log(1.0 / w_o)[:, None]
        on_path = np.isfinite(shifted).any(axis=1)
        return OpbpPrediction(anchors_world, occ, modes, world, w_o[on_path], shifted[on_path])

    def _plan(self, planner_input: PlannerInput) -> SpeedPlan:
        prediction = self.predict(planner_input)
        self.last_prediction = prediction
        problem = self.base_problem(planner_input)
        if prediction.obstacle_s_m.shape[0] == 0:
            return self.optimizer.solve(problem)
        visible = problem.obstacle_s_m if problem.obstacle_s_m is not None else np.zeros((0, self.horizon_steps))
        return self.optimizer.solve(self.base_problem(
            planner_input, obstacle_s_m=np.concatenate([visible, prediction.obstacle_s_m], axis=0)))


@register_planner("oracle-opbp")
class OracleOpbpPlanner(OpbpPlanner):
    """Diagnostic, open loop only: OPBP with a perfect predictor, fed the logged futures of the agents hidden now.

    Not a method of the paper. At each step every agent that is valid, not seen and inside a shadow of the
    ego's sensor (``risk.occlusion_data`` step 5's hidden agents, from the planner's own rays) enters OPBP's
    collision term with weight 1 along its logged future (its box, its track, linear between logged
    steps). Nothing else differs from OPBP. Where it beats NOAP and OPBP does not, OPBP's shortfall lies in
    the prediction; where it does not either, in the cost (the collision term's reach) or the scenes.
    """

    protocols = ("open_loop",)
    privileged = True

    def __init__(self, optimizer_config: OptimizerConfig | None = None, config: OpbpConfig | None = None) -> None:
        super().__init__(optimizer_config, config)
        self._scenario = None

    def bind_episode(self, scenario: Any, ego_index: int, seed: int, fov: Any) -> None:
        self._scenario, self._ego_index = scenario, ego_index

    def check_run_config(self, run_config: Any) -> None:
        Planner.check_run_config(self, run_config)  # it reads no checkpoint

    def predict(self, planner_input: PlannerInput) -> OpbpPrediction:
        from scenarios.visibility import in_shadow

        scenario = self._scenario
        k = self.horizon_steps
        empty = OpbpPrediction(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 1)), np.zeros((0, 1, 0, 2)),
                               np.zeros(0), np.zeros((0, k)))
        if scenario is None or scenario.scenario_id != planner_input.scenario_id:
            raise ValueError(f"planner {self.name}: privileged oracle not bound to scenario "
                             f"{planner_input.scenario_id!r} (only the open loop binds oracles to their logged scene)")
        tracks = scenario.tracks
        t0 = float(scenario.timestamps_s[0])
        step = int(np.clip(round((planner_input.t_s - t0) / scenario.dt_s), 0, tracks.num_steps - 1))
        seen = set(planner_input.visible.ids.tolist())
        rows = [a for a in range(tracks.num_agents) if a != self._ego_index and tracks.valid[a, step]
                and int(tracks.ids[a]) not in seen]
        if not rows:
            return empty
        fov = planner_input.fov
        shadow, _ = in_shadow(tracks.xy_m[rows, step], planner_input.ego_xy_m, planner_input.ego_yaw_rad,
                              fov.angles_rad, fov.distance_m, fov.config, 0.0)
        rows = [r for r, s in zip(rows, shadow, strict=True) if s]
        if not rows:
            return empty
        times = scenario.timestamps_s[step] + self.horizon_t_s  # (K,)
        logged_t = scenario.timestamps_s
        xy = np.zeros((len(rows), k, 2))
        yaw = np.zeros((len(rows), k))
        keep = np.ones(len(rows), bool)
        for i, r in enumerate(rows):
            valid = tracks.valid[r] & (np.arange(tracks.num_steps) >= step)
            if valid.sum() < 2:
                keep[i] = False
                continue
            # Held at the last logged state past the log's end (the agent stays where it was last seen).
            xy[i, :, 0] = np.interp(times, logged_t[valid], tracks.xy_m[r, valid, 0])
            xy[i, :, 1] = np.interp(times, logged_t[valid], tracks.xy_m[r, valid, 1])
            yaw[i] = np.interp(times, logged_t[valid], np.unwrap(tracks.yaw_rad[r, valid]))
        if not keep.any():
            return empty
        rows = [r for r, ok in zip(rows, keep, strict=True) if ok]
        size = tracks.box_size_m(step)[rows]  # (O, 2)
        agents = PredictedAgents(ids=tracks.ids[rows].astype(np.int64), xy_m=xy[keep], yaw_rad=yaw[keep],
                                 length_m=size[:, 0], width_m=size[:, 1])
        arc = path_occupancy_s(planner_input.path, agents, planner_input.s_m, planner_input.ego_length_m,
                               planner_input.ego_width_m)  # (O, K); weight 1: no shift
        on_path = np.isfinite(arc).any(axis=1)
        current = tracks.xy_m[rows, step]
        return OpbpPrediction(current, np.ones(len(rows)), np.ones((len(rows), 1)), xy[keep][:, None],
                              np.ones(int(on_path.sum())), arc[on_path])
