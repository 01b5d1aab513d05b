"""The perception step every protocol shares: world state -> what the ego sees -> ``PlannerInput``.

Both protocols describe the world at a step as a ``WorldState`` (the log's boxes in the open loop,
SUMO's vehicles in the closed loop) and the ego as an ``EgoState`` on its ``EgoTask``; ``perceive``
casts the field-of-view rays from the ego's pose, decides which agents are visible (line of sight
against the map's occluders and the other agents' boxes), predicts the visible ones under constant
velocity, and packs it all into the frozen ``PlannerInput``. Hidden agents reach a planner only
through its own reasoning (its risk model, phantoms, a predictor), never through their true tracks;
the one exception is the full-observability reference (``sim.planning.methods.full_obs``), a planner that
declares ``sees_all_agents``: it is handed every agent that exists now, seen or not (``sees_all``), with
the same sensor reading and the same prediction, so it bounds what seeing through occluders could gain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenarios.model import RoadMap
from scenarios.visibility import FovConfig, Visibility, visibility_from_pose
from sim.planning.methods.base import FieldOfView, PlannerInput, PredictedAgents, VisibleAgents
from sim.planning.path import ReferencePath


@dataclass(frozen=True, eq=False)
class WorldState:
    """Everything but the ego at one instant, as the simulator has it (ground truth).

    Attributes:
        step: protocol step index.
        t_s: [s] time of the step.
        agent_ids: (A,) int64 track / vehicle ids.
        boxes: (A, 5) float64 [cx_m, cy_m, yaw_rad, length_m, width_m], box centres.
        vel_mps: (A, 2) float64 [m/s] velocity vectors.
        valid: (A,) bool, the agent exists now (invalid agents neither block nor are seen).
    """

    step: int
    t_s: float
    agent_ids: np.ndarray
    boxes: np.ndarray
    vel_mps: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        a = np.shape(self.agent_ids)[0]
        for name, shape in (("boxes", (a, 5)), ("vel_mps", (a, 2)), ("valid", (a,))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"WorldState.{name}: expected {shape}, got {np.shape(getattr(self, name))}")

    @property
    def num_agents(self) -> int:
        return int(np.shape(self.agent_ids)[0])


@dataclass(frozen=True)
class EgoState:
    """The ego's own state (it knows it exactly).

    Attributes:
        xy_m: (2,) float64 [m] box centre; ``yaw_rad`` [rad] heading.
        s_m: [m] arc length along its reference path; ``speed_mps`` [m/s].
        length_m, width_m: [m] its box.
    """

    xy_m: np.ndarray
    yaw_rad: float
    s_m: float
    speed_mps: float
    length_m: float
    width_m: float


@dataclass(frozen=True, eq=False)
class EgoTask:
    """What the ego is asked to do in an episode: its path, its speed, its goal, on a known map.

    Attributes:
        scenario_id: scene id.
        path: the fixed reference path.
        desired_speed_mps: [m/s] cruise speed (speed limit of the path's lanes).
        goal_s_m: [m] arc length the ego tries to reach.
        road_map: the static map the ego is assumed to know.
    """

    scenario_id: str
    path: ReferencePath
    desired_speed_mps: float
    goal_s_m: float
    road_map: RoadMap


def perceive(world: WorldState, ego: EgoState, task: EgoTask, fov: FovConfig, horizon_steps: int,
             dt_s: float, sees_all: bool = False) -> tuple[PlannerInput, Visibility]:
    """Observe -> visibility -> ``PlannerInput`` (risk not yet estimated), and the raw ``Visibility``.

    Args:
        world: the other agents now.
        ego: the ego now.
        task: the episode's path, speed, goal and map.
        fov: the sensor model (the same for every method).
        horizon_steps: K of the planner's horizon, for the constant-velocity prediction.
        dt_s: [s] horizon step.
        sees_all: hand the planner every valid agent, seen or hidden (the full-observability
            reference); the returned ``Visibility`` is the sensor's either way, so logs record what
            the sensor saw.
    """
    seen = visibility_from_pose(ego.xy_m, float(ego.yaw_rad), world.boxes, world.valid,
                                task.road_map.occluders, fov)
    v = np.flatnonzero(world.valid if sees_all else seen.visible)
    boxes = world.boxes[v]
    visible = VisibleAgents(ids=world.agent_ids[v], xy_m=boxes[:, :2], yaw_rad=boxes[:, 2],
                            vel_mps=world.vel_mps[v], length_m=boxes[:, 3], width_m=boxes[:, 4])
    predicted = PredictedAgents.constant_velocity(world.agent_ids[v], boxes[:, :2], boxes[:, 2], world.vel_mps[v],
                                                  boxes[:, 3], boxes[:, 4], horizon_steps, dt_s)
    field_of_view = FieldOfView(config=fov, origin_xy_m=seen.origin_xy_m, heading_rad=seen.heading_rad,
                                angles_rad=seen.angles_rad, distance_m=seen.ray_distance_m)
    planner_input = PlannerInput(
        scenario_id=task.scenario_id, step=world.step, t_s=world.t_s, path=task.path, s_m=ego.s_m,
        speed_mps=ego.speed_mps, ego_xy_m=np.asarray(ego.xy_m, np.float64), ego_yaw_rad=float(ego.yaw_rad),
        ego_length_m=ego.length_m, ego_width_m=ego.width_m, speed_limit_mps=task.desired_speed_mps,
        goal_s_m=task.goal_s_m, fov=field_of_view, visible=visible, predicted=predicted, road_map=task.road_map)
    return planner_input, seen
