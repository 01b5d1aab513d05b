"""One planner interface for every method, and the registry that names them.

Every method (NOAP, O-Risk, SRQ-P, OPBP, Ours) is a ``Planner`` whose ``plan(PlannerInput) ->
SpeedPlan`` sets the ego's speed along its fixed reference path with the shared speed optimizer
(DESIGN.md section 4). Methods differ only in what they add to the optimizer's problem: a risk
profile along the path, predicted occluded agents, or a dynamic speed limit. The base class times
every call and checks its output (nuPlan's habit), so the protocols never need to.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scenarios.model import RoadMap
from sim.optimizer import OptimizerConfig, SpeedOptimizer, SpeedProblem, SpeedSolution
from sim.path import ReferencePath

SpeedPlan = SpeedSolution
"""A planner's output: the optimizer's speed profile over the horizon (or its braking fallback)."""


@dataclass(frozen=True, eq=False)
class PredictedAgents:
    """Agents the planner reacts to, with their predicted boxes over the planning horizon.

    Attributes:
        ids: (O,) int64, track ids.
        xy_m: (O, K, 2) float64 [m], predicted box centres at horizon steps 1..K.
        yaw_rad: (O, K) float64 [rad], predicted headings.
        length_m: (O,) float64 [m].
        width_m: (O,) float64 [m].
    """

    ids: np.ndarray
    xy_m: np.ndarray
    yaw_rad: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray

    def __post_init__(self) -> None:
        o = np.shape(self.ids)[0]
        if np.ndim(self.xy_m) != 3 or np.shape(self.xy_m)[0] != o or np.shape(self.xy_m)[2] != 2:
            raise ValueError(f"PredictedAgents.xy_m: expected (O={o}, K, 2), got {np.shape(self.xy_m)}")
        k = np.shape(self.xy_m)[1]
        for name, shape in (("yaw_rad", (o, k)), ("length_m", (o,)), ("width_m", (o,))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"PredictedAgents.{name}: expected {shape}, got {np.shape(getattr(self, name))}")

    @property
    def num_agents(self) -> int:
        return int(np.shape(self.ids)[0])

    @staticmethod
    def constant_velocity(ids: np.ndarray, xy_m: np.ndarray, yaw_rad: np.ndarray, vel_mps: np.ndarray,
                          length_m: np.ndarray, width_m: np.ndarray, horizon_steps: int,
                          dt_s: float) -> PredictedAgents:
        """Each agent keeps its velocity vector: xy (O, 2), yaw (O,), vel (O, 2) now -> K steps ahead."""
        t = dt_s * np.arange(1, horizon_steps + 1)  # (K,)
        future = xy_m[:, None, :] + vel_mps[:, None, :] * t[None, :, None]  # (O, K, 2)
        return PredictedAgents(ids=np.asarray(ids, np.int64), xy_m=future,
                               yaw_rad=np.repeat(np.asarray(yaw_rad, np.float64)[:, None], horizon_steps, axis=1),
                               length_m=np.asarray(length_m, np.float64), width_m=np.asarray(width_m, np.float64))

    @staticmethod
    def empty(horizon_steps: int) -> PredictedAgents:
        return PredictedAgents(np.zeros(0, np.int64), np.zeros((0, horizon_steps, 2)), np.zeros((0, horizon_steps)),
                               np.zeros(0), np.zeros(0))


@dataclass(frozen=True, eq=False)
class PlannerInput:
    """What a planner knows at one planning instant (nothing of hidden agents' true tracks).

    Attributes:
        scenario_id: scene id (for logs and error messages).
        step: index of the protocol step.
        t_s: [s] time of the step.
        path: the fixed reference path.
        s_m: [m] ego arc length along ``path``.
        speed_mps: [m/s] ego speed.
        ego_xy_m: (2,) float64 [m] ego box centre; ``ego_yaw_rad`` [rad] its heading.
        ego_length_m, ego_width_m: [m] ego box.
        speed_limit_mps: [m/s] legal / desired cruise speed along the path here.
        goal_s_m: [m] arc length the ego tries to reach.
        visible: visible agents and their predicted boxes over the horizon.
        fov_angles_rad: (R,) float64 [rad] ray angles of the ego's sensor.
        fov_distance_m: (R,) float64 [m] first-hit distance per ray (the risk network's input).
        road_map: the static map (lanes, occluders) the ego is assumed to know.
    """

    scenario_id: str
    step: int
    t_s: float
    path: ReferencePath
    s_m: float
    speed_mps: float
    ego_xy_m: np.ndarray
    ego_yaw_rad: float
    ego_length_m: float
    ego_width_m: float
    speed_limit_mps: float
    goal_s_m: float
    visible: PredictedAgents
    fov_angles_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fov_distance_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    road_map: RoadMap = field(default_factory=RoadMap)


def path_occupancy_s(path: ReferencePath, agents: PredictedAgents, s_now_m: float, ego_length_m: float,
                     ego_width_m: float, lateral_margin_m: float = 0.3, lookahead_m: float = 80.0) -> np.ndarray:
    """(O, K) float64 [m]: the ego-centre arc length at which the ego's front would touch each agent.

    An agent's predicted box occupies the path at a horizon step when one of its corners comes within
    half the ego's width (plus a margin) of the path, or its corners lie on both sides of it. The
    nearest occupied arc length ahead, less half the ego's length, is what the optimizer keeps its
    distance from. NaN where the agent is off the path or behind the ego.
    """
    o, k = agents.num_agents, agents.xy_m.shape[1] if agents.num_agents else 0
    if o == 0:
        return np.zeros((0, agents.xy_m.shape[1]))
    half = np.stack([agents.length_m, agents.width_m], axis=1) / 2  # (O, 2)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)  # (4, 2)
    cos, sin = np.cos(agents.yaw_rad), np.sin(agents.yaw_rad)  # (O, K)
    local = signs[None, :, :] * half[:, None, :]  # (O, 4, 2)
    corners = np.stack([
        agents.xy_m[:, :, None, 0] + cos[..., None] * local[:, None, :, 0] - sin[..., None] * local[:, None, :, 1],
        agents.xy_m[:, :, None, 1] + sin[..., None] * local[:, None, :, 0] + cos[..., None] * local[:, None, :, 1],
    ], axis=-1)  # (O, K, 4, 2)
    # Centres first: only agents whose centre passes within reach of the path need their corners.
    window = (s_now_m - ego_length_m, s_now_m + lookahead_m)
    _, centre_lateral = path.project(agents.xy_m.reshape(-1, 2), window)
    near_path = np.abs(centre_lateral.reshape(o, k)) <= ego_width_m / 2 + lateral_margin_m + np.hypot(*half.T)[:, None]
    s = np.full((o, k, 4), np.nan)
    lateral = np.full((o, k, 4), np.inf)
    if near_path.any():
        s_near, lateral_near = path.project(corners[near_path].reshape(-1, 2), window)
        s[near_path], lateral[near_path] = s_near.reshape(-1, 4), lateral_near.reshape(-1, 4)
    reach = ego_width_m / 2 + lateral_margin_m
    near = np.abs(lateral) <= reach  # (O, K, 4)
    straddles = (lateral.max(axis=-1) > 0) & (lateral.min(axis=-1) < 0) & (
        np.abs(lateral).min(axis=-1) <= reach + np.max(half))  # (O, K)
    occupied = near.any(axis=-1) | straddles
    nearest = np.min(np.where(near | straddles[..., None], s, np.inf), axis=-1)  # (O, K)
    front = nearest - ego_length_m / 2
    # Only what lies beyond the ego's front bumper can be yielded to; a box across the ego's own body
    # (a car crossing where the ego is now) is not an obstacle ahead.
    ahead = occupied & (nearest > s_now_m + ego_length_m / 2) & np.isfinite(nearest)
    # A follower (behind the ego now, heading the same way) would have to drive through the ego to get
    # ahead of it under constant velocity: slowing down cannot avoid that, so it is not yielded to.
    ego_xy, ego_yaw = path.pose_at(s_now_m)
    heading = np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
    behind = (agents.xy_m[:, 0] - ego_xy) @ heading < 0  # (O,)
    aligned = np.cos(agents.yaw_rad[:, 0] - ego_yaw) > np.cos(np.pi / 3)  # (O,) within 60 degrees
    ahead &= ~(behind & aligned)[:, None]
    return np.where(ahead, front, np.nan)


class Planner(ABC):
    """A method. Subclasses implement ``_plan``; ``plan`` times it and checks the output."""

    name: str = ""

    def __init__(self, optimizer_config: OptimizerConfig | None = None) -> None:
        self.optimizer = SpeedOptimizer(optimizer_config or OptimizerConfig())

    @property
    def horizon_steps(self) -> int:
        return self.optimizer.config.horizon_steps

    def reset(self) -> None:
        """Forget the previous episode (warm starts, internal state)."""
        self.optimizer.reset()

    def plan(self, planner_input: PlannerInput) -> SpeedPlan:
        start = time.perf_counter()
        plan = self._plan(planner_input)
        elapsed = time.perf_counter() - start
        k = self.horizon_steps
        if np.shape(plan.v_mps) != (k,) or not np.all(np.isfinite(plan.v_mps)) or np.any(plan.v_mps < -1e-6):
            raise ValueError(f"planner {self.name}: invalid plan at step {planner_input.step} of "
                             f"{planner_input.scenario_id} (shape {np.shape(plan.v_mps)}, K={k})")
        return SpeedSolution(plan.t_s, plan.s_m, plan.v_mps, plan.a_mps2, plan.status, plan.ok, elapsed,
                             plan.iterations, plan.admm_iterations, plan.cost)

    @abstractmethod
    def _plan(self, planner_input: PlannerInput) -> SpeedPlan: ...

    def base_problem(self, planner_input: PlannerInput, **changes: Any) -> SpeedProblem:
        """The shared problem: reach the desired speed, keep off visible agents, stay on the path."""
        obstacles = path_occupancy_s(planner_input.path, planner_input.visible, planner_input.s_m,
                                     planner_input.ego_length_m, planner_input.ego_width_m)
        fields: dict[str, Any] = dict(
            s0_m=planner_input.s_m, v0_mps=max(planner_input.speed_mps, 0.0),
            path_length_m=planner_input.path.length_m, desired_speed_mps=planner_input.speed_limit_mps,
            speed_limit_mps=planner_input.speed_limit_mps * 1.1,
            obstacle_s_m=obstacles if obstacles.shape[0] else None)
        fields.update(changes)
        return SpeedProblem(**fields)


PLANNERS: dict[str, Callable[..., Planner]] = {}


def register_planner(name: str) -> Callable[[type[Planner]], type[Planner]]:
    """Class decorator: make a planner available under ``name`` (refuses duplicates)."""

    key = name.lower()

    def decorator(cls: type[Planner]) -> type[Planner]:
        if key in PLANNERS:
            raise ValueError(f"planner {name!r} is registered twice")
        cls.name = key
        PLANNERS[key] = cls
        return cls

    return decorator


def make_planner(name: str, optimizer_config: OptimizerConfig | None = None) -> Planner:
    """A new planner of method ``name``; unknown names raise KeyError listing the known ones."""
    key = name.lower()
    if key not in PLANNERS:
        raise KeyError(f"unknown method {name!r}; known: {', '.join(sorted(PLANNERS))}")
    return PLANNERS[key](optimizer_config)


@register_planner("noap")
class NoapPlanner(Planner):
    """Non-Occlusion-Aware Planning: the shared optimizer with visible agents only, no risk term."""

    def _plan(self, planner_input: PlannerInput) -> SpeedPlan:
        return self.optimizer.solve(self.base_problem(planner_input))


# The other built-in methods live in modules of their own; importing them registers them.
from sim import srqp as _srqp  # noqa: E402, F401
