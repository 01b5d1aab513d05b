"""The paper's open-loop protocol: the ego's planner sets its speed along its logged path; the rest replays.

Per step (every 0.1 s over the first 8 s): observe (``sim.perception.perceive``: field of view from
the ego's *replanned* pose, against the logged boxes of everyone else and the map's occluders) ->
estimate risk (the planner's risk model) -> plan (the method) -> act (advance along the path by the
plan's first step) -> record. Hidden agents enter the planner only through the method's own
reasoning, never through their logged tracks.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from results.episode import EpisodeLog
from risk.labels import LabelConfig, ground_truth_risk
from scenarios.model import Scenario
from scenarios.selection import SelectionConfig, choose_ego, occluded_interactions, stored_choice
from scenarios.visibility import FovConfig, agent_boxes
from sim.hidden_agents import choose_hidden_agents, first_visible_s, seed_drives, with_hidden_tracks
from sim.methods.base import Planner
from sim.path import ReferencePath
from sim.perception import EgoState, EgoTask, WorldState, perceive
from sim.protocols import register_protocol

if TYPE_CHECKING:
    from sim.runner import RunConfig

PROTOCOL = "open_loop"


@dataclass(frozen=True)
class OpenLoopConfig:
    """Settings of the open-loop protocol.

    Attributes:
        plan_steps: re-planning steps from ``start_step`` (paper: the first 8 s at 10 Hz = 80).
        start_step: step the ego starts from (its logged state there).
        path_extension_m: [m] straight extension of the logged path, so a planner may drive on.
        default_speed_limit_mps: [m/s] desired speed where the map gives no speed limit.
        min_desired_speed_mps: [m/s] floor of the desired speed.
        selection: the occluded-interaction test that picks the ego and the hidden agents of a scene
            that does not store its ego (real WOMD scenes).
        risk: how the ground-truth risk labels of the Risk Score are built (``risk.labels.LabelConfig``).
    """

    plan_steps: int = 80
    start_step: int = 0
    path_extension_m: float = 30.0
    default_speed_limit_mps: float = 11.2  # [m/s] 25 mph, a US urban default
    min_desired_speed_mps: float = 5.0
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    risk: LabelConfig = field(default_factory=LabelConfig)

    def __post_init__(self) -> None:
        if self.plan_steps < 1 or self.start_step < 0:
            raise ValueError("OpenLoopConfig: plan_steps must be >= 1 and start_step >= 0")


@dataclass(frozen=True)
class EgoSetup:
    """The ego of an episode: which track, why, its path and its hidden counterparts."""

    ego_index: int
    reason: str
    path: ReferencePath
    hidden_indices: tuple[int, ...]
    desired_speed_mps: float


def _desired_speed_mps(scenario: Scenario, path: ReferencePath, config: OpenLoopConfig) -> float:
    """Speed limit of the lanes the path runs along (median), else the default; never below the floor."""
    limits = []
    probe = path.xy_m[:: max(len(path.xy_m) // 20, 1)]
    for lane in scenario.road_map.lanes:
        if lane.speed_limit_mph <= 0:
            continue
        gap = np.min(np.linalg.norm(lane.xy_m[None, :, :] - probe[:, None, :], axis=-1), axis=1)
        limits += [lane.speed_limit_mps] * int(np.count_nonzero(gap < 1.5))
    limit = float(np.median(limits)) if limits else config.default_speed_limit_mps
    return max(limit, config.min_desired_speed_mps)


def setup_ego(scenario: Scenario, config: OpenLoopConfig, ego_index: int | None = None) -> EgoSetup:
    """The episode's ego: ``ego_index`` if given, else the one the scene stores (the corpus chose it when
    it recorded the scene), else the paper's selection (the SDC when it has an occluded interaction,
    else the best vehicle)."""
    tracks = scenario.tracks
    if ego_index is None:
        choice = stored_choice(scenario) or choose_ego(scenario, config.selection, require_occlusion=False)
        if choice is None:
            raise ValueError(f"scenario {scenario.scenario_id!r}: no vehicle moves far enough over the "
                             "horizon to be the ego")
        ego_index, reason, interactions = choice.ego_index, choice.reason, choice.interactions
    else:
        if not 0 <= ego_index < tracks.num_agents:
            raise ValueError(f"scenario {scenario.scenario_id!r}: ego index {ego_index} outside the tracks")
        interactions = tuple(occluded_interactions(scenario, ego_index, config.selection))
        reason = "given"
    valid = tracks.valid[ego_index]
    if not valid[config.start_step]:
        raise ValueError(f"scenario {scenario.scenario_id!r}: ego track {int(tracks.ids[ego_index])} is "
                         f"not valid at the start step {config.start_step}")
    path = ReferencePath.from_points(tracks.xy_m[ego_index, config.start_step:][valid[config.start_step:]],
                                     extend_m=config.path_extension_m)
    desired = _desired_speed_mps(scenario, path, config)
    return EgoSetup(ego_index, reason, path, tuple(i.other_index for i in interactions), desired)


def run_open_loop(scenario: Scenario, planner: Planner, seed: int = 0, config: OpenLoopConfig | None = None,
                  ego_index: int | None = None, fov: FovConfig | None = None,
                  ego: EgoSetup | None = None) -> tuple[EpisodeLog, EgoSetup]:
    """One open-loop episode of ``planner`` on ``scenario``; returns its log and the ego set-up.

    The log replay has no randomness: ``seed`` only labels the episode (the runner's episode draws
    generated hidden agents from it and adds them to the scene first). ``ego`` overrides the set-up.
    """
    config = config or OpenLoopConfig()
    fov = fov or FovConfig()
    tracks = scenario.tracks
    ego = ego or setup_ego(scenario, config, ego_index)
    first = config.start_step
    last = min(first + config.plan_steps, scenario.num_steps - 1)
    num_steps = last - first + 1
    dt_s = scenario.dt_s
    if abs(planner.optimizer.config.dt_s - dt_s) > 0.01 * dt_s:  # real logs jitter by ~50 us
        raise ValueError(f"scenario {scenario.scenario_id!r}: the planner steps {planner.optimizer.config.dt_s} s, "
                         f"the scene {dt_s:.3f} s; the open loop replans once per scene step")
    others = np.array([a for a in range(tracks.num_agents) if a != ego.ego_index], np.int64)
    ego_size = tracks.box_size_m(first)[ego.ego_index]
    truth = ground_truth_risk(scenario, ego.ego_index, slice(first, last + 1), config.risk)
    task = EgoTask(scenario_id=scenario.scenario_id, path=ego.path, desired_speed_mps=ego.desired_speed_mps,
                   goal_s_m=ego.path.length_m, road_map=scenario.road_map)
    planner.reset()
    if getattr(planner.risk_model, "privileged", False):  # a diagnostic oracle of this logged scene (risk.oracle)
        planner.risk_model.bind_episode(scenario, ego.ego_index, seed, fov)

    s_m, speed_mps = 0.0, float(tracks.speed_mps[ego.ego_index, first])
    ego_xy = np.zeros((num_steps, 2))
    ego_yaw = np.zeros(num_steps)
    ego_s = np.zeros(num_steps)
    ego_speed = np.zeros(num_steps)
    visible = np.zeros((len(others), num_steps), bool)
    planner_ok = np.ones(num_steps, bool)
    solve_time_s = np.full(num_steps, np.nan)
    for i in range(num_steps):
        step = first + i
        # observe: the ego's pose on its path, what it can see from there.
        xy, yaw = ego.path.pose_at(s_m)
        ego_xy[i], ego_yaw[i], ego_s[i], ego_speed[i] = xy, yaw, s_m, speed_mps
        world = WorldState(step=step, t_s=float(scenario.timestamps_s[step]), agent_ids=tracks.ids[others],
                           boxes=agent_boxes(scenario, step)[others], vel_mps=tracks.vel_mps[others, step],
                           valid=tracks.valid[others, step])
        state = EgoState(xy_m=xy, yaw_rad=float(yaw), s_m=s_m, speed_mps=speed_mps,
                         length_m=float(ego_size[0]), width_m=float(ego_size[1]))
        planner_input, seen = perceive(world, state, task, fov, planner.horizon_steps, dt_s,
                                       sees_all=planner.sees_all_agents)
        visible[:, i] = seen.visible
        if i == num_steps - 1:
            break
        # estimate risk, then plan.
        plan = planner.plan(planner.estimate_risk(planner_input))
        planner_ok[i] = plan.ok
        solve_time_s[i] = plan.solve_time_s
        # act: follow the plan's first step.
        s_m, speed_mps = float(plan.s_m[0]), float(max(plan.v_mps[0], 0.0))

    heading = np.stack([np.cos(ego_yaw), np.sin(ego_yaw)], axis=1)
    hidden = np.isin(others, np.asarray(ego.hidden_indices, np.int64))
    sizes = tracks.box_size_m(first)[others]
    log = EpisodeLog(
        scenario_id=scenario.scenario_id, method=planner.name, protocol=PROTOCOL, seed=seed,
        t_s=dt_s * np.arange(num_steps), ego_xy_m=ego_xy, ego_yaw_rad=ego_yaw,
        ego_vel_mps=heading * ego_speed[:, None], ego_s_m=ego_s, ego_length_m=float(ego_size[0]),
        ego_width_m=float(ego_size[1]), goal_s_m=ego.path.length_m - config.path_extension_m,
        agent_ids=tracks.ids[others], agent_xy_m=tracks.xy_m[others, first:last + 1],
        agent_yaw_rad=tracks.yaw_rad[others, first:last + 1], agent_vel_mps=tracks.vel_mps[others, first:last + 1],
        agent_length_m=np.maximum(sizes[:, 0], 0.1), agent_width_m=np.maximum(sizes[:, 1], 0.1),
        agent_valid=tracks.valid[others, first:last + 1], agent_visible=visible, agent_hidden=hidden,
        planner_ok=planner_ok, solve_time_s=solve_time_s,
        risk_at_ego=truth.risk_at(ego_xy, dt_s * np.arange(num_steps)), risk_static_at_ego=truth.static_at(ego_xy))
    return log, ego


def _open_loop_seed_drives(config: RunConfig) -> tuple[str, ...]:
    return seed_drives(config.hidden)


@register_protocol(PROTOCOL, aliases=("open",), description="the paper's log replay: the ego's speed along "
                                                            "its logged path, everyone else replays",
                   seed_drives=_open_loop_seed_drives)
def open_loop_episode(scenario: Scenario, planner: Planner, seed: int, config: RunConfig
                      ) -> tuple[EpisodeLog, EgoSetup, dict[str, Any]]:
    """A runner episode under the open-loop protocol.

    The episode's generated hidden agents (``sim.hidden_agents.choose_hidden_agents``, the closed
    loop's too) replay as extra agents of the scene; they count among the ego's hidden agents.
    """
    ego = setup_ego(scenario, config.open_loop)
    first = config.open_loop.start_step
    choice = choose_hidden_agents(scenario, ego, seed, config.hidden, first, config.open_loop.plan_steps + 1)
    scene = with_hidden_tracks(scenario, choice, first)
    added = tuple(range(scenario.tracks.num_agents, scene.tracks.num_agents))
    ego = dataclasses.replace(ego, hidden_indices=ego.hidden_indices + added)
    log, ego = run_open_loop(scene, planner, seed=seed, config=config.open_loop, fov=config.fov, ego=ego)
    extras = {"end_reason": "time_limit", "hidden_generator": choice.generator,
              "risk_field": config.open_loop.risk.field_kind,
              "hidden_agents_inserted": len(added),
              "hidden_agents_json": json.dumps([{"id": int(scene.tracks.ids[a]), "kind": "hidden" if a in added
                                                 else "log", "status": "replayed"} for a in ego.hidden_indices]),
              "hidden_first_visible_json": json.dumps(first_visible_s(log), sort_keys=True)}
    return log, ego, extras
