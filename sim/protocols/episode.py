"""One episode, whatever its world: the ego's set-up, the one loop both protocols run, and its record.

``run_episode(world, planner, task, fov)`` is the loop of DESIGN.md section 5, once for every protocol:

    observe -> estimate risk -> plan -> act -> step -> record

A ``World`` is where it runs: the log replay of the open loop (``sim.protocols.open_loop.LogReplayWorld``: the
ego moves along its logged path by its plan, everyone else replays) or SUMO (``sim.protocols.closed_loop.SumoWorld``:
the ego is a SUMO vehicle, traffic reacts, hidden agents are inserted unseen). The loop perceives through
``sim.planning.perception.perceive`` with the same sensor for every method and records the ego's side of the episode
(``EpisodeRecord``); the world records its agents, and the protocol builds the ``EpisodeLog`` from both
(``run_open_loop``; ``SumoWorld.finish``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

import sim.timing as timing
from scenarios.model import Scenario
from scenarios.selection import choose_ego, occluded_interactions, stored_choice
from scenarios.visibility import FovConfig, Visibility
from sim.config import OpenLoopConfig
from sim.planning.methods.base import Planner, SpeedPlan
from sim.planning.path import ReferencePath
from sim.planning.perception import EgoState, EgoTask, WorldState, perceive

END_TIME = "time_limit"
END_COLLISION = "collision"
END_GOAL = "goal"
END_ROUTE = "route_end"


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


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Observation:
    """What a world shows at one step: everyone else (``world``) and the ego (``ego``)."""

    world: WorldState
    ego: EgoState


class World(ABC):
    """Where one episode runs. The loop calls, per step i: ``observe``, ``saw``, ``end_reason``, then (unless
    it ended or it is the last step) ``act`` and ``advance``.

    Attributes:
        dt_s: [s] one step (the planner replans once per step).
        num_steps: steps the episode may record (its first is the start state).
    """

    dt_s: float
    num_steps: int

    def prepare(self, planner: Planner) -> None:  # noqa: B027 (most worlds need nothing of the planner)
        """Called once the planner has forgotten its previous episode, before the first step."""

    @abstractmethod
    def observe(self, i: int) -> Observation | None:
        """The world at step ``i``; None when the ego is gone from it (it left its route)."""

    def saw(self, i: int, observation: Observation, seen: Visibility) -> None:  # noqa: B027 (optional)
        """What the ego's sensor saw at step ``i`` (for the world's record of its agents)."""

    def end_reason(self, i: int, observation: Observation) -> str | None:
        """Why the episode ends at step ``i`` (a collision, the goal), or None to go on."""
        return None

    @abstractmethod
    def act(self, i: int, plan: SpeedPlan, observation: Observation) -> None:
        """Apply the plan made at step ``i`` (its first step)."""

    def advance(self, i: int) -> None:  # noqa: B027 (a log replay has nothing to step)
        """Step the world from ``i`` to ``i + 1``."""


@dataclass(frozen=True, eq=False)
class EpisodeRecord:
    """The ego's side of an episode as the loop recorded it: arrays over the world's ``num_steps`` (N), of
    which the first ``steps`` were recorded (rows after them are zeros; NaN solve times).

    Attributes:
        ego_xy_m: (N, 2) [m] the ego's position per step.
        ego_yaw_rad: (N,) [rad] its heading.
        ego_s_m: (N,) [m] its progress along its path.
        ego_speed_mps: (N,) [m/s] its speed.
        planner_ok: (N,) bool, the plan of that step was feasible (True where none was made).
        solve_time_s: (N,) [s] the planner's time at that step (NaN where none was made).
        steps: steps recorded: N, or fewer when the episode ended early.
        end_reason: ``time_limit``, ``collision``, ``goal`` or ``route_end``.
    """

    ego_xy_m: np.ndarray
    ego_yaw_rad: np.ndarray
    ego_s_m: np.ndarray
    ego_speed_mps: np.ndarray
    planner_ok: np.ndarray
    solve_time_s: np.ndarray
    steps: int
    end_reason: str


def run_episode(world: World, planner: Planner, task: EgoTask, fov: FovConfig) -> EpisodeRecord:
    """Run ``planner`` in ``world`` to the end: observe -> estimate risk -> plan -> act -> step -> record.

    Raises:
        ValueError: the world had no ego at its first step.
    """
    n = world.num_steps
    ego_xy, ego_yaw, ego_s, ego_speed = np.zeros((n, 2)), np.zeros(n), np.zeros(n), np.zeros(n)
    planner_ok, solve_time_s = np.ones(n, bool), np.full(n, np.nan)
    planner.reset()
    world.prepare(planner)
    end, steps = END_TIME, n
    for i in range(n):
        # observe: where the ego is, what its sensor sees from there.
        observation = world.observe(i)
        if observation is None:
            if i == 0:
                raise ValueError(f"scenario {task.scenario_id!r}: the world has no ego at its first step")
            end, steps = END_ROUTE, i
            break
        ego = observation.ego
        ego_xy[i], ego_yaw[i], ego_s[i], ego_speed[i] = ego.xy_m, ego.yaw_rad, ego.s_m, ego.speed_mps
        timing.lap("glue")
        planner_input, seen = perceive(observation.world, ego, task, fov, planner.horizon_steps, world.dt_s,
                                       sees_all=planner.sees_all_agents)
        timing.lap("perception")
        world.saw(i, observation, seen)
        reason = world.end_reason(i, observation)
        if reason is not None:
            end, steps = reason, i + 1
            break
        if i == n - 1:
            break
        # estimate risk, then plan.
        timing.lap("glue")
        planner_input = planner.estimate_risk(planner_input)
        timing.lap("risk")
        plan = planner.plan(planner_input)
        planner_ok[i], solve_time_s[i] = plan.ok, plan.solve_time_s
        # act, then step.
        world.act(i, plan, observation)
        world.advance(i)
    return EpisodeRecord(ego_xy, ego_yaw, ego_s, ego_speed, planner_ok, solve_time_s, steps, end)
