"""The planner interface every method implements, what it is given, and the registry that names methods.

Every method (NOAP, O-Risk, SRQ-P, OPBP, Ours) is a ``Planner`` whose ``plan(PlannerInput) ->
SpeedPlan`` sets the ego's speed along its fixed reference path with the shared speed optimizer
(DESIGN.md section 4). Methods differ only in what they add to the optimizer's problem: a risk
profile along the path (from the risk model they name), predicted occluded agents, or a dynamic
speed limit. The base class times every call and checks its output (nuPlan's habit), so the
protocols never need to.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

import sim.timing as timing
from risk.models import PathRisk, RiskModel, RiskQuery, make_risk_model
from scenarios.geometry import box_corners, compiled_kernels, to_frame
from scenarios.model import RoadMap
from scenarios.registry import Registry
from scenarios.visibility import FovConfig
from sim.planning.optimizer import OptimizerConfig, SpeedOptimizer, SpeedProblem, SpeedSolution
from sim.planning.path import ReferencePath

SpeedPlan = SpeedSolution
"""A planner's output: the optimizer's speed profile over the horizon (or its braking fallback)."""


def _frozen(value: Any, dtype: Any) -> np.ndarray:
    array = np.array(value, dtype=dtype)  # a copy: the caller's array stays writeable
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)
class VisibleAgents:
    """The agents the ego sees now, with their current states (what its sensors measure).

    Attributes:
        ids: (V,) int64 track ids.
        xy_m: (V, 2) float64 [m] box centres.
        yaw_rad: (V,) float64 [rad] headings, CCW from +x.
        vel_mps: (V, 2) float64 [m/s] velocity vectors.
        length_m: (V,) float64 [m]; ``width_m`` (V,) float64 [m].
    """

    ids: np.ndarray
    xy_m: np.ndarray
    yaw_rad: np.ndarray
    vel_mps: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray

    def __post_init__(self) -> None:
        v = np.shape(self.ids)[0] if np.ndim(self.ids) == 1 else -1
        for name, dtype, shape in (("ids", np.int64, (v,)), ("xy_m", np.float64, (v, 2)),
                                   ("yaw_rad", np.float64, (v,)), ("vel_mps", np.float64, (v, 2)),
                                   ("length_m", np.float64, (v,)), ("width_m", np.float64, (v,))):
            array = _frozen(getattr(self, name), dtype)
            if v < 0 or array.shape != shape:
                raise ValueError(f"VisibleAgents.{name}: expected {shape}, got {array.shape}")
            object.__setattr__(self, name, array)

    @property
    def num_agents(self) -> int:
        return int(self.ids.shape[0])

    @property
    def boxes(self) -> np.ndarray:
        """(V, 5) float64 [cx_m, cy_m, yaw_rad, length_m, width_m], the visibility code's box layout."""
        return np.column_stack([self.xy_m, self.yaw_rad, self.length_m, self.width_m]).reshape(-1, 5)

    @staticmethod
    def empty() -> VisibleAgents:
        return VisibleAgents(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)),
                             np.zeros(0), np.zeros(0))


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
    def from_visible(visible: VisibleAgents, horizon_steps: int, dt_s: float) -> PredictedAgents:
        """The visible agents under constant velocity (the shared prediction of every method)."""
        return PredictedAgents.constant_velocity(visible.ids, visible.xy_m, visible.yaw_rad, visible.vel_mps,
                                                 visible.length_m, visible.width_m, horizon_steps, dt_s)

    @staticmethod
    def empty(horizon_steps: int) -> PredictedAgents:
        return PredictedAgents(np.zeros(0, np.int64), np.zeros((0, horizon_steps, 2)), np.zeros((0, horizon_steps)),
                               np.zeros(0), np.zeros(0))


@dataclass(frozen=True, eq=False)
class FieldOfView:
    """The ego's sensor reading at one pose: the rays and the region they cover.

    Attributes:
        config: the sensor model (range, sector, ray count), the same for every method.
        origin_xy_m: (2,) float64 [m] sensor origin (the ego's box centre).
        heading_rad: [rad] sensor heading.
        angles_rad: (R,) float64 [rad] absolute ray angles, CCW from +x, increasing.
        distance_m: (R,) float64 [m] first-hit distance per ray (``config.range_m`` where none).
    """

    config: FovConfig
    origin_xy_m: np.ndarray
    heading_rad: float
    angles_rad: np.ndarray
    distance_m: np.ndarray

    def __post_init__(self) -> None:
        for name in ("origin_xy_m", "angles_rad", "distance_m"):
            object.__setattr__(self, name, _frozen(getattr(self, name), np.float64))
        if self.origin_xy_m.shape != (2,) or self.angles_rad.shape != self.distance_m.shape:
            raise ValueError(f"FieldOfView: origin {self.origin_xy_m.shape}, angles {self.angles_rad.shape} "
                             f"and distances {self.distance_m.shape} do not fit")

    @cached_property
    def polygon_m(self) -> np.ndarray:
        """(R, 2) or (R + 1, 2) float64 [m]: the seen region, ray ends in order (the origin closes a sector)."""
        ends = self.origin_xy_m + self.distance_m[:, None] * np.stack([np.cos(self.angles_rad),
                                                                       np.sin(self.angles_rad)], axis=1)
        if not self.config.full_circle:
            ends = np.vstack([self.origin_xy_m[None], ends])
        return ends


@dataclass(frozen=True, eq=False)
class EgoFrameMap:
    """The static map in the ego's frame (x forward, y left, metres), for learned models.

    Attributes:
        lane_ids: (L,) int64 WOMD lane ids.
        lane_types: (L,) int64 WOMD lane types.
        lanes_xy_m: L arrays (P_l, 2) float64 [m], lane centre lines.
        road_edges_xy_m: arrays (P, 2) float64 [m], road edges.
        occluders_xy_m: arrays (P, 2) float64 [m], static occluder polygons.
    """

    lane_ids: np.ndarray
    lane_types: np.ndarray
    lanes_xy_m: tuple[np.ndarray, ...]
    road_edges_xy_m: tuple[np.ndarray, ...]
    occluders_xy_m: tuple[np.ndarray, ...]

    @staticmethod
    def from_map(road_map: RoadMap, origin_xy_m: np.ndarray, heading_rad: float) -> EgoFrameMap:
        def frame(xy: np.ndarray) -> np.ndarray:
            return to_frame(np.asarray(xy)[:, :2], origin_xy_m, heading_rad)

        return EgoFrameMap(
            lane_ids=np.array([lane.id for lane in road_map.lanes], np.int64),
            lane_types=np.array([int(lane.lane_type) for lane in road_map.lanes], np.int64),
            lanes_xy_m=tuple(frame(lane.xy_m) for lane in road_map.lanes),
            road_edges_xy_m=tuple(frame(edge.xyz_m) for edge in road_map.road_edges),
            occluders_xy_m=tuple(frame(o.polygon_m) for o in road_map.occluders))


@dataclass(frozen=True, eq=False)
class PlannerInput:
    """What a planner knows at one planning instant (nothing of hidden agents' true tracks).

    Built by ``sim.planning.perception.perceive`` for every protocol; ``risk`` is filled by the planner's risk
    model after perception.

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
        fov: the sensor reading (rays, covered polygon, and the sensor model, once for every method).
        visible: the agents seen now, with current states.
        predicted: the visible agents' predicted boxes over the horizon (constant velocity).
        road_map: the static map (lanes, occluders) the ego is assumed to know, world frame;
            ``ego_frame_map`` is the same in the ego frame.
        risk: ``R(s, t)`` on the planning horizon from the planner's risk model, or None.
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
    fov: FieldOfView
    visible: VisibleAgents
    predicted: PredictedAgents
    road_map: RoadMap = field(default_factory=RoadMap)
    risk: PathRisk | None = None

    @cached_property
    def ego_frame_map(self) -> EgoFrameMap:
        return EgoFrameMap.from_map(self.road_map, self.ego_xy_m, self.ego_yaw_rad)

    def risk_query(self, horizon_t_s: np.ndarray) -> RiskQuery:
        """What the planner's risk model is given (see ``risk.models.RiskQuery``)."""
        return RiskQuery(scenario_id=self.scenario_id, t_s=self.t_s, path_xy_m=self.path.xy_m,
                         path_s_m=self.path.s_m, s_now_m=self.s_m, speed_mps=self.speed_mps,
                         ego_xy_m=self.ego_xy_m, ego_yaw_rad=self.ego_yaw_rad, horizon_t_s=horizon_t_s,
                         fov_angles_rad=self.fov.angles_rad, fov_distance_m=self.fov.distance_m,
                         road_map=self.road_map, fov_config=self.fov.config)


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
    kernels = compiled_kernels()
    if kernels is not None:
        return _path_occupancy_compiled(kernels, path, agents, s_now_m, ego_length_m, ego_width_m, lateral_margin_m,
                                        lookahead_m)
    half = np.stack([agents.length_m, agents.width_m], axis=1) / 2  # (O, 2)
    window = (s_now_m - ego_length_m, s_now_m + lookahead_m)
    # 1. A follower (behind the ego now, heading the same way) would have to drive through the ego to
    #    get ahead of it under constant velocity: slowing down cannot avoid that, so it is not yielded
    #    to (and not projected).
    ego_xy, ego_yaw = path.pose_at(s_now_m)
    heading = np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
    behind = (agents.xy_m[:, 0] - ego_xy) @ heading < 0  # (O,)
    aligned = np.cos(agents.yaw_rad[:, 0] - ego_yaw) > np.cos(np.pi / 3)  # (O,) within 60 degrees
    follower = behind & aligned
    # 2. Arc length and lateral offset of the corners of every other predicted box whose centre comes
    #    near the path (the others cannot occupy it). A stationary agent's K boxes are one box: it is
    #    projected once and its numbers repeated over the horizon.
    stationary = np.all(agents.xy_m == agents.xy_m[:, :1], axis=(1, 2)) & np.all(
        agents.yaw_rad == agents.yaw_rad[:, :1], axis=1)  # (O,)
    distinct = np.ones((o, k), bool)
    distinct[stationary, 1:] = False
    distinct[follower] = False
    reach = ego_width_m / 2 + lateral_margin_m
    rows, s, lateral = _corners_on_path(path, window, agents, distinct, reach)  # (N,) flat (O, K) indices, (N, 4)
    occupancy = np.full((o, k), np.nan)
    if rows.size:
        # 3. Occupied where a corner comes within reach or the corners straddle the path.
        near = np.abs(lateral) <= reach  # (N, 4)
        straddles = (lateral.max(axis=-1) > 0) & (lateral.min(axis=-1) < 0) & (
            np.abs(lateral).min(axis=-1) <= reach + np.max(half))  # (N,)
        occupied = near.any(axis=-1) | straddles
        touching = near | straddles[..., None]  # (N, 4)
        nearest = np.min(np.where(touching, s, np.inf), axis=-1)  # (N,)
        farthest = np.max(np.where(touching & np.isfinite(s), s, -np.inf), axis=-1)  # (N,)
        # 4. Only what reaches beyond the ego's front bumper can be yielded to. A box wholly behind the
        #    bumper (a car beside or across the ego's own body) is not an obstacle ahead; one that reaches
        #    past the bumper from behind it (a car crossing just in front of the ego's nose) blocks the ego
        #    where it stands: driving on would push the nose into it.
        bumper = s_now_m + ego_length_m / 2
        ahead = occupied & np.isfinite(nearest) & (farthest > bumper)
        front = np.maximum(nearest - ego_length_m / 2, s_now_m)
        occupancy.reshape(-1)[rows[ahead]] = front[ahead]
    occupancy[stationary] = occupancy[stationary, :1]
    return occupancy


def _path_occupancy_compiled(kernels: Any, path: ReferencePath, agents: PredictedAgents, s_now_m: float,
                             ego_length_m: float, ego_width_m: float, lateral_margin_m: float,
                             lookahead_m: float) -> np.ndarray:
    """``path_occupancy_s``'s numbers from the compiled kernels (scenarios.kernels): its steps 1-4 in three calls
    (candidates, their nearest path vertices, the projection and occupancy); the cosines and the follower test
    stay numpy's, and where two vertices tie for nearest the KD-tree of ``ReferencePath.project`` answers."""
    o, k = agents.xy_m.shape[:2]
    window = (s_now_m - ego_length_m, s_now_m + lookahead_m)
    ego_xy, ego_yaw = path.pose_at(s_now_m)
    heading = np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
    behind = (agents.xy_m[:, 0] - ego_xy) @ heading < 0  # (O,)
    follower = behind & (np.cos(agents.yaw_rad[:, 0] - ego_yaw) > np.cos(np.pi / 3))
    reach = ego_width_m / 2 + lateral_margin_m
    xy, yaw = np.ascontiguousarray(agents.xy_m, np.float64), np.ascontiguousarray(agents.yaw_rad, np.float64)
    length, width = np.ascontiguousarray(agents.length_m), np.ascontiguousarray(agents.width_m)
    seg_min, seg_max = path.segment_bounds_m
    rows, points, centre_reach, stationary = kernels.occupancy_candidates(
        xy, yaw, np.cos(yaw), np.sin(yaw), length, width, follower, reach, path.s_m, seg_min, seg_max,
        float(window[0]), float(window[1]), 8)
    if rows.size == 0:
        return np.full((o, k), np.nan)
    # ``project``'s KD-tree query, by an x sweep (the same answer where no two vertices tie).
    vertex, unique = kernels.nearest_vertices(points, path.xy_m, path.vertex_x_order, min(12, len(path.s_m)))
    if not unique:  # two vertices at exactly the same distance: the KD-tree's order decides, as in ``project``
        vertex = path.nearest_vertices(points).astype(np.int64, copy=False)
    return kernels.occupancy_from_projection(
        points, vertex, path.s_m, *path.vertex_segments,
        float(window[0]), float(window[1]), rows, centre_reach, stationary, length, width, k, reach,
        float(s_now_m), float(ego_length_m))


def _corners_on_path(path: ReferencePath, s_window_m: tuple[float, float], agents: PredictedAgents,
                     boxes: np.ndarray, reach_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The predicted boxes selected by ``boxes`` (O, K) bool whose centre comes within ``reach_m`` [m]
    plus the box's half diagonal of the path: (N,) int64 flat indices into (O, K), and the arc length
    and signed lateral offset of their corners, (N, 4) float64 [m] each (NaN, inf where off the path).
    """
    o, k = boxes.shape
    # 1. Centres within this of the path need their corners projected.
    centre_reach = np.broadcast_to((reach_m + np.hypot(agents.length_m / 2, agents.width_m / 2))[:, None],
                                   (o, k))[boxes]  # (B,)
    centres = agents.xy_m[boxes]  # (B, 2)
    # 2. Cheap pruning first: a centre farther from every path segment ``project`` may match in the
    #    window than the bounding boxes of runs of those segments allow cannot pass the test of step 3,
    #    so it is left out of the projections (the same result from fewer points).
    may_reach = _may_reach_path(path, s_window_m, centres, centre_reach)  # (B,)
    if not may_reach.any():
        return np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros((0, 4))
    # 3. Centres and corners of those in one projection; only boxes whose centre passes within reach
    #    of the path are kept.
    rows = np.flatnonzero(boxes)[may_reach]  # (C,) flat (o, k) indices
    size = np.stack([agents.length_m, agents.width_m], axis=1)[rows // k]  # (C, 2)
    xy, yaw = agents.xy_m.reshape(-1, 2)[rows], agents.yaw_rad.reshape(-1)[rows]
    corners = box_corners(xy, yaw, size[:, 0], size[:, 1])  # (C, 4, 2)
    s_all, lateral_all = path.project(np.concatenate([xy, corners.reshape(-1, 2)]), s_window_m)
    c = rows.shape[0]
    near = np.abs(lateral_all[:c]) <= centre_reach[may_reach]  # (C,)
    return rows[near], s_all[c:].reshape(-1, 4)[near], lateral_all[c:].reshape(-1, 4)[near]


def _may_reach_path(path: ReferencePath, s_window_m: tuple[float, float], points_xy_m: np.ndarray,
                    reach_m: np.ndarray, run: int = 8) -> np.ndarray:
    """(N,) bool: False where point n of ``points_xy_m`` (N, 2) [m] lies farther than ``reach_m[n]``
    [m] from every segment that ``ReferencePath.project`` may match in ``s_window_m``.

    A conservative test on bounding boxes: ``project`` measures a point's offset to a segment next to
    one of its nearest vertices inside the window (or returns inf), and no such offset can be shorter
    than the gap between the point and the bounding box of a run of ``run`` consecutive segments
    holding that one. A slack of 1 um keeps rounding from pruning a point ``project`` would find
    within reach.
    """
    inside = np.flatnonzero((path.s_m >= s_window_m[0]) & (path.s_m <= s_window_m[1]))
    if inside.size == 0:
        return np.zeros(points_xy_m.shape[0], bool)  # no vertex in the window: every projection is off the path
    # Segments that start or end at a vertex inside the window.
    first, last = max(int(inside[0]) - 1, 0), min(int(inside[-1]), len(path.s_m) - 2)
    seg_min, seg_max = path.segment_bounds_m  # (M - 1, 2) each
    starts = np.arange(0, last - first + 1, run)
    low = np.minimum.reduceat(seg_min[first:last + 1], starts, axis=0)  # (B, 2) per run of segments
    high = np.maximum.reduceat(seg_max[first:last + 1], starts, axis=0)
    gap = np.maximum(np.maximum(low[None] - points_xy_m[:, None], points_xy_m[:, None] - high[None]), 0.0)  # (N, B, 2)
    distance = np.sqrt(np.min(np.einsum("nbd,nbd->nb", gap, gap), axis=1))  # (N,)
    return distance <= reach_m + 1e-6

class Planner(ABC):
    """A method. Subclasses implement ``_plan``; ``plan`` times it and checks the output.

    Class attributes:
        name: the registry key (set by ``register_planner``).
        risk_model_name: the risk model (``risk.models``) whose ``R(s, t)`` the episode loop
            (``sim.protocols.episode.run_episode``, through ``estimate_risk``) puts into ``PlannerInput.risk``
            before ``plan``.
        config_class: the frozen dataclass of the method's own free parameters (None: it has none);
            the runner records the one in use in the run manifest (``RunConfig.method_configs``).
        protocols: the canonical protocol names the method can run under (None: every protocol);
            ``RunConfig`` refuses any other pairing before work starts.
        sees_all_agents: the protocols hand it every agent that exists, hidden ones included
            (``sim.planning.perception.perceive(sees_all=True)``); only the full-observability reference does.
    """

    name: str = ""
    risk_model_name: str = "none"
    config_class: type | None = None
    protocols: tuple[str, ...] | None = None
    sees_all_agents: bool = False

    def __init__(self, optimizer_config: OptimizerConfig | None = None, config: Any = None) -> None:
        self.optimizer = SpeedOptimizer(optimizer_config or OptimizerConfig())
        self.risk_model: RiskModel = make_risk_model(self.risk_model_name)
        self.config = self.checked_config(config)

    @classmethod
    def checked_config(cls, config: Any) -> Any:
        """``config``, or the default ``config_class()``; a config of another class raises ValueError."""
        if cls.config_class is None:
            if config is not None:
                raise ValueError(f"planner {cls.name or cls.__name__}: takes no config, got {type(config).__name__}")
            return None
        if config is None:
            return cls.config_class()
        if not isinstance(config, cls.config_class):
            raise ValueError(f"planner {cls.name or cls.__name__}: config must be a {cls.config_class.__name__}, "
                             f"got {type(config).__name__}")
        return config

    @property
    def horizon_steps(self) -> int:
        return self.optimizer.config.horizon_steps

    @property
    def horizon_t_s(self) -> np.ndarray:
        """(K,) float64 [s] times of the horizon steps after now."""
        return self.optimizer.config.dt_s * np.arange(1, self.horizon_steps + 1)

    @property
    def privileged(self) -> bool:
        """A diagnostic oracle that reads the logged scene (future tracks, hidden agents): only the open loop runs
        it, after ``bind_episode``. Default: its risk model's flag (``risk.oracle``)."""
        return bool(getattr(self.risk_model, "privileged", False))

    def bind_episode(self, scenario: Any, ego_index: int, seed: int, fov: Any) -> None:
        """Hand a privileged planner its episode's logged scene (the open loop calls it before the first step).
        Default: bind its risk model."""
        self.risk_model.bind_episode(scenario, ego_index, seed, fov)

    def check_run_config(self, run_config: Any) -> None:
        """Raise ValueError (naming the file or field) when this method cannot run under ``run_config``
        (``sim.config.RunConfig``); ``riskmap run`` and every sweep point ask it before any episode runs.
        Default: its risk model's check (a learned model's sensor); a method that loads more overrides it."""
        self.risk_model.check_run_config(run_config)

    def reset(self) -> None:
        """Forget the previous episode (warm starts, the solver's state, internal state): a planner kept across
        episodes plans the next as a new one would."""
        self.optimizer.start_over()
        self.risk_model.reset()

    def estimate_risk(self, planner_input: PlannerInput) -> PlannerInput:
        """The input with ``risk`` filled by this planner's risk model (unchanged for ``none``)."""
        risk = self.risk_model.predict(planner_input.risk_query(self.horizon_t_s))
        if risk is None:
            return planner_input
        if risk.num_steps != self.horizon_steps:
            raise ValueError(f"risk model {self.risk_model.name}: {risk.num_steps} horizon steps, the planner "
                             f"plans {self.horizon_steps}")
        return dataclasses.replace(planner_input, risk=risk)

    def plan(self, planner_input: PlannerInput) -> SpeedPlan:
        start = time.perf_counter()
        plan = self._plan(planner_input)
        elapsed = time.perf_counter() - start
        k = self.horizon_steps
        if np.shape(plan.v_mps) != (k,) or not np.all(np.isfinite(plan.v_mps)) or np.any(plan.v_mps < -1e-6):
            raise ValueError(f"planner {self.name}: invalid plan at step {planner_input.step} of "
                             f"{planner_input.scenario_id} (shape {np.shape(plan.v_mps)}, K={k})")
        timed = copy.copy(plan)  # the whole method's time, not the solver's (``replace`` without re-checking the
        object.__setattr__(timed, "solve_time_s", elapsed)  # plan's fields: a few us of every step)
        return timed

    @abstractmethod
    def _plan(self, planner_input: PlannerInput) -> SpeedPlan: ...

    def base_problem(self, planner_input: PlannerInput, **changes: Any) -> SpeedProblem:
        """The shared problem: reach the desired speed, keep off visible agents, stay on the path, and
        weigh the risk model's ``R(s, t)`` where there is one."""
        timing.lap("glue")
        obstacles = path_occupancy_s(planner_input.path, planner_input.predicted, planner_input.s_m,
                                     planner_input.ego_length_m, planner_input.ego_width_m)
        timing.lap("obstacles")
        fields: dict[str, Any] = dict(
            s0_m=planner_input.s_m, v0_mps=max(planner_input.speed_mps, 0.0),
            path_length_m=planner_input.path.length_m, desired_speed_mps=planner_input.speed_limit_mps,
            speed_limit_mps=planner_input.speed_limit_mps * 1.1,
            obstacle_s_m=obstacles if obstacles.shape[0] else None)
        if planner_input.risk is not None:
            fields.update(risk_s_m=planner_input.risk.s_m, risk_values=planner_input.risk.values)
        fields.update(changes)
        problem = SpeedProblem(**fields)
        timing.lap("qp_setup")
        return problem


PLANNERS: Registry[Callable[..., Planner]] = Registry("method", casefold=True)


def _named(key: str, cls: type[Planner]) -> type[Planner]:
    cls.name = key
    return cls


def register_planner(name: str) -> Callable[[type[Planner]], type[Planner]]:
    """Class decorator: make a planner available under ``name`` (refuses duplicates)."""
    return PLANNERS.decorator(name, _named)


def unregister_planner(name: str) -> None:
    """Remove ``name`` from the registry (for methods defined in tests or notebooks)."""
    PLANNERS.remove(name)


def make_planner(name: str, optimizer_config: OptimizerConfig | None = None, config: Any = None) -> Planner:
    """A new planner of method ``name`` (with its own ``config``, default its defaults); unknown names raise
    KeyError listing the known ones."""
    planner = PLANNERS.lookup(name)
    if config is None:
        return planner(optimizer_config)
    return planner(optimizer_config, config=config)
