"""The paper's open-loop protocol: the ego's planner sets its speed along its logged path; the rest replays.

Per step (every 0.1 s over the first 8 s): observe (``sim.planning.perception.perceive``: field of view from
the ego's *replanned* pose, against the logged boxes of everyone else and the map's occluders) ->
estimate risk (the planner's risk model) -> plan (the method) -> act (advance along the path by the
plan's first step) -> record. Hidden agents enter the planner only through the method's own
reasoning, never through their logged tracks.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np

from results.episode import EpisodeLog
from risk.labels import GroundTruthRisk, ground_truth_risk
from scenarios.model import Scenario
from scenarios.visibility import FovConfig, Visibility, agent_boxes
from sim.config import OpenLoopConfig, RunConfig
from sim.planning.methods.base import Planner, PlannerInput, SpeedPlan
from sim.planning.perception import EgoState, EgoTask, WorldState, perceive
from sim.protocols import register_protocol
from sim.protocols.episode import EgoSetup, Observation, World, run_episode, setup_ego
from sim.protocols.hidden_agents import choose_hidden_agents, first_visible_s, seed_drives, with_hidden_tracks

PROTOCOL = "open_loop"


class LogReplayWorld(World):
    """The open loop's world: the ego moves along its logged path by its plan, everyone else replays the log.

    Args:
        scenario: the scene (with any generated hidden agents as extra tracks).
        ego: the episode's ego.
        first, last: the scene steps of the episode's first and last step.
        seed, fov: the episode's, for a diagnostic oracle of the logged scene (``risk.oracle``).
        s_m: [m] the ego's arc length along its path at ``first`` (its logged speed there is its speed).
    """

    def __init__(self, scenario: Scenario, ego: EgoSetup, first: int, last: int, seed: int, fov: FovConfig,
                 s_m: float = 0.0) -> None:
        tracks = scenario.tracks
        self.scenario, self.ego, self.first, self.seed, self.fov = scenario, ego, first, seed, fov
        self.dt_s = scenario.dt_s
        self.num_steps = last - first + 1
        self.others = np.array([a for a in range(tracks.num_agents) if a != ego.ego_index], np.int64)
        ego_size = tracks.box_size_m(first)[ego.ego_index]
        self.ego_length_m, self.ego_width_m = float(ego_size[0]), float(ego_size[1])
        self.s_m, self.speed_mps = s_m, float(tracks.speed_mps[ego.ego_index, first])
        self.visible = np.zeros((len(self.others), self.num_steps), bool)

    def prepare(self, planner: Planner) -> None:
        if planner.privileged:  # a diagnostic oracle of this logged scene
            planner.bind_episode(self.scenario, self.ego.ego_index, self.seed, self.fov)

    def observe(self, i: int) -> Observation:
        """The ego's pose on its path; everyone else's logged box at this step."""
        scenario, tracks, others, step = self.scenario, self.scenario.tracks, self.others, self.first + i
        xy, yaw = self.ego.path.pose_at(self.s_m)
        world = WorldState(step=step, t_s=float(scenario.timestamps_s[step]), agent_ids=tracks.ids[others],
                           boxes=agent_boxes(scenario, step)[others], vel_mps=tracks.vel_mps[others, step],
                           valid=tracks.valid[others, step])
        state = EgoState(xy_m=xy, yaw_rad=float(yaw), s_m=self.s_m, speed_mps=self.speed_mps,
                         length_m=self.ego_length_m, width_m=self.ego_width_m)
        return Observation(world, state)

    def saw(self, i: int, observation: Observation, seen: Visibility) -> None:
        self.visible[:, i] = seen.visible

    def act(self, i: int, plan: SpeedPlan, observation: Observation) -> None:
        """Follow the plan's first step."""
        self.s_m, self.speed_mps = float(plan.s_m[0]), float(max(plan.v_mps[0], 0.0))


def logged_planner_input(scenario: Scenario, ego: EgoSetup, step: int, fov: FovConfig, horizon_steps: int,
                         dt_s: float) -> PlannerInput:
    """What the planner is handed at scene ``step`` with the ego at its logged position (projected onto its
    path) and logged speed: the open loop's observation there, risk not yet estimated (figures, probes)."""
    tracks = scenario.tracks
    s_m = float(np.clip(ego.path.project(tracks.xy_m[ego.ego_index, step][None])[0][0], 0, ego.path.length_m))
    observation = LogReplayWorld(scenario, ego, step, step, 0, fov, s_m).observe(0)
    task = EgoTask(scenario.scenario_id, ego.path, ego.desired_speed_mps, ego.path.length_m, scenario.road_map)
    planner_input, _ = perceive(observation.world, observation.ego, task, fov, horizon_steps, dt_s)
    return planner_input


_TRUTHS: dict[tuple[Any, ...], tuple[Scenario, GroundTruthRisk]] = {}
_KEPT_TRUTHS = 16  # scenes whose labels a process keeps (a worker gets a scene's episodes one after another)


def _kept_truth(scenario: Scenario, ego_index: int, first: int, last: int, config: OpenLoopConfig) -> GroundTruthRisk:
    """The ground-truth labels of the episode's window, computed once per scene object and window: they depend on
    the logged scene alone (a scene with generated hidden agents is a new object per episode, so those are not
    shared), never on the method."""
    key = (id(scenario), ego_index, first, last, repr(config.risk))
    entry = _TRUTHS.get(key)
    if entry is None or entry[0] is not scenario:
        while len(_TRUTHS) >= _KEPT_TRUTHS:
            _TRUTHS.pop(next(iter(_TRUTHS)))
        entry = _TRUTHS[key] = (scenario, ground_truth_risk(scenario, ego_index, slice(first, last + 1), config.risk,
                                                                      lazy=True))
    return entry[1]


def forget_truths() -> None:
    """Drop this process's kept labels."""
    _TRUTHS.clear()


def run_open_loop(scenario: Scenario, planner: Planner, seed: int = 0, config: OpenLoopConfig | None = None,
                  ego_index: int | None = None, fov: FovConfig | None = None,
                  ego: EgoSetup | None = None) -> tuple[EpisodeLog, EgoSetup]:
    """One open-loop episode of ``planner`` on ``scenario``; returns its log and the ego set-up.

    The log replay has no randomness: ``seed`` labels the episode and seeds a diagnostic oracle's labels
    (``LogReplayWorld.prepare``); the protocol function (``open_loop_episode``) draws the generated hidden
    agents from it and adds them to the scene first. ``ego`` overrides the set-up.
    """
    config = config or OpenLoopConfig()
    fov = fov or FovConfig()
    tracks = scenario.tracks
    ego = ego or setup_ego(scenario, config, ego_index)
    first = config.start_step
    last = min(first + config.plan_steps, scenario.num_steps - 1)
    dt_s = scenario.dt_s
    if abs(planner.optimizer.config.dt_s - dt_s) > 0.01 * dt_s:  # real logs jitter by ~50 us
        raise ValueError(f"scenario {scenario.scenario_id!r}: the planner steps {planner.optimizer.config.dt_s} s, "
                         f"the scene {dt_s:.3f} s; the open loop replans once per scene step")
    truth = _kept_truth(scenario, ego.ego_index, first, last, config)
    task = EgoTask(scenario_id=scenario.scenario_id, path=ego.path, desired_speed_mps=ego.desired_speed_mps,
                   goal_s_m=ego.path.length_m, road_map=scenario.road_map)
    world = LogReplayWorld(scenario, ego, first, last, seed, fov)
    record = run_episode(world, planner, task, fov)

    others, num_steps = world.others, world.num_steps
    heading = np.stack([np.cos(record.ego_yaw_rad), np.sin(record.ego_yaw_rad)], axis=1)
    hidden = np.isin(others, np.asarray(ego.hidden_indices, np.int64))
    sizes = tracks.box_size_m(first)[others]
    elapsed = dt_s * np.arange(num_steps)
    log = EpisodeLog(
        scenario_id=scenario.scenario_id, method=planner.name, protocol=PROTOCOL, seed=seed,
        t_s=elapsed, ego_xy_m=record.ego_xy_m, ego_yaw_rad=record.ego_yaw_rad,
        ego_vel_mps=heading * record.ego_speed_mps[:, None], ego_s_m=record.ego_s_m, ego_length_m=world.ego_length_m,
        ego_width_m=world.ego_width_m, goal_s_m=ego.path.length_m - config.path_extension_m,
        agent_ids=tracks.ids[others], agent_xy_m=tracks.xy_m[others, first:last + 1],
        agent_yaw_rad=tracks.yaw_rad[others, first:last + 1], agent_vel_mps=tracks.vel_mps[others, first:last + 1],
        agent_length_m=np.maximum(sizes[:, 0], 0.1), agent_width_m=np.maximum(sizes[:, 1], 0.1),
        agent_valid=tracks.valid[others, first:last + 1], agent_visible=world.visible, agent_hidden=hidden,
        planner_ok=record.planner_ok, solve_time_s=record.solve_time_s,
        risk_at_ego=truth.risk_at(record.ego_xy_m, elapsed), risk_static_at_ego=truth.static_at(record.ego_xy_m))
    return log, ego


def _open_loop_seed_drives(config: RunConfig) -> tuple[str, ...]:
    return seed_drives(config.hidden)


@register_protocol(PROTOCOL, aliases=("open",), description="the paper's log replay: the ego's speed along "
                                                            "its logged path, everyone else replays",
                   seed_drives=_open_loop_seed_drives)
def open_loop_episode(scenario: Scenario, planner: Planner, seed: int, config: RunConfig
                      ) -> tuple[EpisodeLog, EgoSetup, dict[str, Any]]:
    """A runner episode under the open-loop protocol.

    The episode's generated hidden agents (``sim.protocols.hidden_agents.choose_hidden_agents``, the closed
    loop's too) replay as extra agents of the scene; they count among the ego's hidden agents.
    """
    ego = setup_ego(scenario, config.open_loop)
    first = config.open_loop.start_step
    choice = choose_hidden_agents(scenario, ego, seed, config.hidden, config.fov, first,
                                  config.open_loop.plan_steps + 1)
    scene = with_hidden_tracks(scenario, choice, first)
    added = tuple(range(scenario.tracks.num_agents, scene.tracks.num_agents))
    ego = dataclasses.replace(ego, hidden_indices=ego.hidden_indices + added)
    log, ego = run_open_loop(scene, planner, seed=seed, config=config.open_loop, fov=config.fov, ego=ego)
    entries = [{"id": int(scene.tracks.ids[a]), "kind": "hidden" if a in added else "log", "status": "replayed",
                **({"placed": True} if a in added else {})} for a in ego.hidden_indices]
    entries += [{"id": m.agent_id, "kind": "hidden", "status": "not_sampled", "reason": m.reason, "placed": False}
                for m in choice.missing]
    extras = {"end_reason": "time_limit", "hidden_generator": choice.generator,
              "risk_field": config.open_loop.risk.field_kind,
              "hidden_agents_requested": choice.requested, "hidden_agents_placed": len(added),
              "hidden_agents_inserted": len(added),
              "hidden_agents_json": json.dumps(entries),
              "hidden_first_visible_json": json.dumps(first_visible_s(log), sort_keys=True)}
    return log, ego, extras
