"""Occluded-agent initial states in the ego's blind zones, and the hidden-agent type every generator returns.

Paper, Occlusion Interaction Data Generation / Initial State Generation: "based on map topology and the
ego vehicle's field of view, we sample start/end positions [s_s, s_e] and speeds [v_min, v_max] from a
uniform distribution ... within occluded lane segments". Here, from the ego's pose at a step:

1. Blind zones: ``scenarios.visibility.occluded_lane_segments`` from the ego's pose, with every valid
   agent but the ego as a blocker (plus the map's occluders), on vehicle lanes (not bike lanes),
   keeping runs at least ``min_segment_m`` long.
2. Conflicts (``scenarios.conflicts.lane_conflicts``): a lane point *conflicts* with the ego's path when it
   lies within ``conflict_distance_m`` of a point of the path and its lane direction differs from the path's
   by at least ``min_conflict_heading_rad`` (crossing or merging, not following in one lane; the threshold of
   ``scenarios.selection.SelectionConfig``). The *distance to conflict* from a lane position is the
   shortest arc length along the lane and its successor chains (``exit_lanes``, any branch) to a
   conflicting point ahead of it.
3. Sampling (seeded by the caller's ``rng``): a segment with probability proportional to its length,
   a position uniform over it, a speed uniform on ``speed_range_mps``, the heading of the lane there.
   A sample is kept only where (a) its distance to conflict is at most ``speed * horizon_s`` (it
   reaches the conflict within the horizon), (b) its box overlaps no valid agent, no occluder and no
   earlier sample, and (c) no point of its box is visible from the ego (the exact line-of-sight test
   of ``visibility_from_pose``: centre, corners and edge midpoints). At most ``max_attempts_per_agent``
   draws per wanted agent; a scene with fewer blind zones gives fewer agents.

Every ``InitialState`` records its lane, its segment and why it was kept (``reason``);
``sample_initial_states_report`` also says how each stage went (``SamplingReport``), so that a caller that got
fewer agents than it asked for can say why (``sim.protocols.hidden_agents``).

Dimension letters (DESIGN.md section 3): S samples (futures), T time steps, N points.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from scenarios import geometry
from scenarios.bounds import bounded, check_bounds
from scenarios.conflicts import distance_to_conflict, lane_conflicts
from scenarios.geometry import arc_length_m, forward_headings_rad
from scenarios.model import LaneType, RoadMap, Scenario
from scenarios.visibility import (
    POINT_VISIBLE,
    FovConfig,
    OccludedSegment,
    agent_boxes,
    box_sample_points,
    occluded_lane_segments,
    point_visibility,
)

HIDDEN_SOURCES = ("log", "rule", "diffusion")
"""Generators a ``HiddenAgent`` may come from."""


def _positive(value: object, where: str, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{where}: expected a finite number, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{where}: expected a number {'>=' if allow_zero else '>'} 0, got {value!r}")
    return float(value)


NO_GENERATOR = "none"
LOGGED_ONLY = (NO_GENERATOR, "log")
"""Generator names that add no agent: the scene's logged occluded agents are in it already."""


@dataclass(frozen=True)
class HiddenAgentConfig:
    """The hidden agents, from sampling through generation: whose futures they get, how many there are, and
    how their initial states are placed in the ego's blind zones (module docstring).

    The one config of the concept: an episode's (``sim.config.RunConfig.hidden``, a run's ``[hidden]`` table),
    the training labels' (``risk.dataset.DatasetConfig.hidden``) and ``riskmap generate``'s. Each use starts from
    its own defaults (``sim.config.RUN_HIDDEN``: none, 1 agent, 1 future, the episode's window;
    ``risk.dataset.LABEL_HIDDEN``: diffusion, 12 drawn, 3 futures); the class defaults are the paper's scene
    augmentation (Table II). The sensor is the caller's (``sample_initial_states(fov=...)``), so that every use
    hides the agents from the view it plans or labels with.

    Attributes:
        generator: whose futures the agents get: a generator of ``scenarios.generators`` (``rule``,
            ``diffusion``, ...), ``none`` / ``log`` (``LOGGED_ONLY``: no generated agent), or, for training
            labels only, ``occluded_lane`` (``risk.dataset``).
        num_agents: wanted agents (paper, Table II: interacting agents rise from 24.99 with the log to 37.42
            with sampled agents, about 12 more per scene); fewer where the blind zones give fewer.
        futures: futures asked of the generator per agent (an episode realises one, drawn by their weights).
        checkpoint: the diffusion generator's checkpoint file ("": the shipped one; the other generators have
            none).
        speed_range_mps: [m/s] (v_min, v_max) of the uniform speed (paper: uniform on [v_min, v_max],
            values not given). 2-12 m/s spans crawling to the 25 mph (11.2 m/s) urban limit.
        min_segment_m: [m] occluded runs shorter than this are not sampled from (a one-point run is
            a sliver of shadow, too short to hide a car's length).
        horizon_s: [s] a sample must reach a conflict within this time at its speed (the paper's 8 s);
            None: the episode's window (an episode's own span, ``sim.protocols.hidden_agents``).
        length_m: [m] box length of a sampled vehicle (WOMD's median passenger car, about 4.5 m).
        width_m: [m] box width (about 2.0 m).
        conflict_distance_m: [m] a lane point this close to the ego's path conflicts with it (about a
            lane's half width plus a margin; ``SelectionConfig.conflict_distance_m`` is 3 m between
            box centres).
        min_conflict_heading_rad: [rad] ... when its direction differs by at least this (0.35 rad, as
            ``SelectionConfig.min_heading_difference_rad``: crossing or merging, not car following).
        max_attempts_per_agent: draws per wanted agent before giving up (rejection sampling).
        min_placed: the fewest generated agents an episode must place (sampled hidden, and in the closed loop
            held by SUMO on their pose) for an ``ok`` row; fewer fails the row, naming each missing agent's
            reason. None (default): every requested one, since a row with fewer measures another condition
            than its config names (a sweep over ``num_agents`` would mix them). Labels ignore it.
    """

    generator: str = "rule"
    num_agents: int = bounded(12, low=0, high=100, why="agents per scene (the paper adds about 12); each is "
                              "sampled, generated and simulated, and labels splat each future on the grid")
    futures: int = bounded(3, low=1, high=100, why="futures per agent; the generator's memory grows with "
                           "agents x futures x steps")
    checkpoint: str = ""
    speed_range_mps: tuple[float, float] = bounded((2.0, 12.0), low=0.0, high=70.0, why="road speeds; 70 m/s "
                                                   "= 252 km/h")
    min_segment_m: float = bounded(2.0, low=0.0, high=1000.0, why="a length of occluded lane")
    horizon_s: float | None = bounded(8.0, low=0.0, high=600.0, low_open=True, why="a time within a scene "
                                      "(WOMD: 9.1 s)")
    length_m: float = bounded(4.5, low=0.0, high=30.0, low_open=True, why="a road vehicle's length (a "
                              "semi-trailer is about 20 m)")
    width_m: float = bounded(2.0, low=0.0, high=5.0, low_open=True, why="a road vehicle's width (at most "
                             "about 2.6 m)")
    conflict_distance_m: float = bounded(2.5, low=0.0, high=50.0, low_open=True, why="a gap between paths")
    min_conflict_heading_rad: float = bounded(0.35, low=0.0, high=math.pi, why="an angle between headings")
    max_attempts_per_agent: int = bounded(30, low=0, high=100_000, why="rejection draws per agent, each a "
                                          "visibility test")
    min_placed: int | None = bounded(None, low=0, high=100, why="agents, at most num_agents (capped there)")

    def __post_init__(self) -> None:
        check_bounds(self)
        if not isinstance(self.generator, str) or not self.generator:
            raise ValueError(f"HiddenAgentConfig.generator: expected a name, got {self.generator!r}")
        if not isinstance(self.checkpoint, str):
            raise ValueError(f"HiddenAgentConfig.checkpoint: expected a path, got {self.checkpoint!r}")
        for name, least in (("num_agents", 0), ("futures", 1), ("max_attempts_per_agent", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
                raise ValueError(f"HiddenAgentConfig.{name}: expected an int >= {least}, got {value!r}")
        least_placed = self.min_placed
        if least_placed is not None and (isinstance(least_placed, bool)
                                         or not isinstance(least_placed, int | np.integer) or least_placed < 0):
            raise ValueError(f"HiddenAgentConfig.min_placed: expected an int >= 0 or None (every requested agent), "
                             f"got {self.min_placed!r}")
        speeds = self.speed_range_mps
        if (not isinstance(speeds, tuple) or len(speeds) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in speeds)
                or not 0 <= speeds[0] <= speeds[1]):
            raise ValueError(f"HiddenAgentConfig.speed_range_mps: expected (v_min, v_max) with 0 <= v_min <= v_max, "
                             f"got {speeds!r}")
        if self.horizon_s is not None:
            _positive(self.horizon_s, "HiddenAgentConfig.horizon_s")
        for name in ("length_m", "width_m", "conflict_distance_m"):
            _positive(getattr(self, name), f"HiddenAgentConfig.{name}")
        for name in ("min_segment_m", "min_conflict_heading_rad"):
            _positive(getattr(self, name), f"HiddenAgentConfig.{name}", allow_zero=True)

    @property
    def generates(self) -> bool:
        """Whether the agents are generated (not ``LOGGED_ONLY``)."""
        return self.generator not in LOGGED_ONLY

    @property
    def required(self) -> int:
        """Agents an episode must place: ``min(min_placed, num_agents)``, every requested one by default."""
        wanted = self.num_agents if self.generates else 0
        return wanted if self.min_placed is None else min(int(self.min_placed), wanted)

    def sampling_horizon_s(self) -> float:
        """[s] the horizon the sampler reaches the conflict within (refused where the caller must give it)."""
        if self.horizon_s is None:
            raise ValueError("HiddenAgentConfig.horizon_s is None (the episode's window): give the window's span")
        return float(self.horizon_s)


@dataclass(frozen=True, eq=False)
class InitialState:
    """One sampled hidden vehicle at the step it is placed.

    Attributes:
        lane_id: WOMD lane id it stands on.
        segment: the occluded run of that lane it was drawn from.
        lane_s_m: [m] arc length along the lane.
        xy_m: (2,) float64 [m] box centre.
        yaw_rad: [rad] heading (the lane's direction there), CCW from +x.
        speed_mps: [m/s] speed along the heading (>= 0).
        length_m: [m] box length.
        width_m: [m] box width.
        step: scenario step it is placed at.
        reason: why it was kept (segment, conflict, distance and time to it), for the record.
        distance_to_conflict_m: [m] arc length along the lanes to the first conflict with the ego's path.
        conflict_lane_id: lane holding that conflict point.
    """

    lane_id: int
    segment: OccludedSegment
    lane_s_m: float
    xy_m: np.ndarray
    yaw_rad: float
    speed_mps: float
    length_m: float
    width_m: float
    step: int
    reason: str
    distance_to_conflict_m: float = math.nan
    conflict_lane_id: int = -1

    def __post_init__(self) -> None:
        xy = np.array(self.xy_m, dtype=np.float64)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            raise ValueError(f"InitialState on lane {self.lane_id}: xy_m must be 2 finite values, got {self.xy_m!r}")
        xy.setflags(write=False)
        object.__setattr__(self, "xy_m", xy)
        for name in ("speed_mps", "length_m", "width_m"):
            _positive(getattr(self, name), f"InitialState on lane {self.lane_id}: {name}", allow_zero=True)
        if not math.isfinite(self.yaw_rad):
            raise ValueError(f"InitialState on lane {self.lane_id}: yaw_rad must be finite, got {self.yaw_rad!r}")

    @property
    def box(self) -> np.ndarray:
        """(5,) float64 [cx_m, cy_m, yaw_rad, length_m, width_m]."""
        return np.array([self.xy_m[0], self.xy_m[1], self.yaw_rad, self.length_m, self.width_m])

    @property
    def vel_mps(self) -> np.ndarray:
        """(2,) float64 [m/s] velocity vector."""
        return self.speed_mps * np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad)])


@dataclass(frozen=True, eq=False)
class HiddenAgent:
    """S weighted futures of one agent the ego cannot see at first, from one generator.

    Attributes:
        agent_id: id of the agent (a logged track id, or a fresh id above the scene's for samples).
        initial: its sampled initial state; None for a logged agent (``log`` generator).
        t_s: (T,) float64 [s] times since ``start_step`` (0 first, strictly increasing).
        xy_m: (S, T, 2) float64 [m] box centre of future s at time t.
        yaw_rad: (S, T) float64 [rad] heading.
        vel_mps: (S, T, 2) float64 [m/s] velocity vector.
        weights: (S,) float64 probabilities of the futures, >= 0, summing to 1.
        source: the generator (``HIDDEN_SOURCES``).
        first_visible_step: (S,) int64 scenario step at which the ego (on its logged poses) first sees
            future s, -1 if never within the horizon.
        start_step: scenario step of ``t_s = 0``.
        length_m: [m] box length.
        width_m: [m] box width.
        valid: (S, T) bool, where the state exists (None: everywhere).
    """

    agent_id: int
    initial: InitialState | None
    t_s: np.ndarray
    xy_m: np.ndarray
    yaw_rad: np.ndarray
    vel_mps: np.ndarray
    weights: np.ndarray
    source: str
    first_visible_step: np.ndarray
    start_step: int = 0
    length_m: float = 4.5
    width_m: float = 2.0
    valid: np.ndarray | None = None

    def __post_init__(self) -> None:
        where = f"HiddenAgent {self.agent_id}"
        if self.source not in HIDDEN_SOURCES:
            raise ValueError(f"{where}: source must be one of {HIDDEN_SOURCES}, got {self.source!r}")
        t = np.array(self.t_s, dtype=np.float64)
        if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValueError(f"{where}: t_s must be (T,) finite and strictly increasing, got shape {t.shape}")
        xy = np.array(self.xy_m, dtype=np.float64)
        if xy.ndim != 3 or xy.shape[1:] != (t.size, 2) or xy.shape[0] < 1:
            raise ValueError(f"{where}: xy_m must be (S, {t.size}, 2) with S >= 1, got {xy.shape}")
        s = xy.shape[0]
        valid = np.ones((s, t.size), bool) if self.valid is None else np.array(self.valid, dtype=bool)
        if valid.shape != (s, t.size):
            raise ValueError(f"{where}: valid must be {(s, t.size)}, got {valid.shape}")
        yaw = np.array(self.yaw_rad, dtype=np.float64)
        vel = np.array(self.vel_mps, dtype=np.float64)
        if yaw.shape != (s, t.size) or vel.shape != (s, t.size, 2):
            raise ValueError(f"{where}: yaw_rad must be {(s, t.size)} and vel_mps {(s, t.size, 2)}, "
                             f"got {yaw.shape} and {vel.shape}")
        finite = np.isfinite(xy).all(-1) & np.isfinite(yaw) & np.isfinite(vel).all(-1)
        if np.any(valid & ~finite):
            sample, step = (int(v) for v in np.argwhere(valid & ~finite)[0])
            raise ValueError(f"{where}: future {sample} step {step} is not finite where valid")
        weights = np.array(self.weights, dtype=np.float64)
        if weights.shape != (s,) or not np.all(np.isfinite(weights)) or np.any(weights < 0) \
                or abs(float(weights.sum()) - 1.0) > 1e-9:
            raise ValueError(f"{where}: weights must be (S,) = ({s},) >= 0 summing to 1, got {weights.tolist()}")
        first = np.array(self.first_visible_step, dtype=np.int64)
        if first.shape != (s,) or np.any(first < -1):
            raise ValueError(f"{where}: first_visible_step must be (S,) = ({s},) ints >= -1, got {first.tolist()}")
        for name in ("length_m", "width_m"):
            _positive(getattr(self, name), f"{where}: {name}")
        for name, array in (("t_s", t), ("xy_m", xy), ("yaw_rad", yaw), ("vel_mps", vel), ("weights", weights),
                            ("first_visible_step", first), ("valid", valid)):
            array.setflags(write=False)
            object.__setattr__(self, name, array)

    @property
    def num_samples(self) -> int:
        return int(self.xy_m.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def first_valid_index(self) -> int:
        """Index into ``t_s`` of the first step where any future exists."""
        return int(np.flatnonzero(self.valid.any(axis=0))[0])

    def on_window(self, future: int, first_step: int, num_steps: int, dt_s: float,
                  agent_id: int | None = None) -> HiddenAgent | None:
        """Future ``future`` alone, on the window of ``num_steps`` scene steps from scene step ``first_step``:
        the one future an episode realises (the protocols drive it). Steps of the window outside the
        future's own are invalid (zeros); None when no step of the future falls in the window."""
        t = num_steps
        offset = self.start_step - first_step
        xy, yaw, vel, valid = np.zeros((t, 2)), np.zeros(t), np.zeros((t, 2)), np.zeros(t, bool)
        n = max(0, min(self.num_steps, t - offset))
        xy[offset:offset + n] = self.xy_m[future, :n]
        yaw[offset:offset + n] = self.yaw_rad[future, :n]
        vel[offset:offset + n] = self.vel_mps[future, :n]
        valid[offset:offset + n] = self.valid[future, :n]
        if not valid.any():
            return None
        return HiddenAgent(self.agent_id if agent_id is None else agent_id, self.initial, dt_s * np.arange(t),
                           xy[None], yaw[None], vel[None], np.ones(1), self.source,
                           self.first_visible_step[future:future + 1], first_step, self.length_m, self.width_m,
                           valid[None])


# --------------------------------------------------------------------------------------------
# Lane geometry: headings, successor chains, conflicts with the ego's path
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------


def _ego_pose_and_path(scenario: Scenario, ego_index: int, step: int, config: HiddenAgentConfig,
                       ego_xy_m: np.ndarray | None, ego_yaw_rad: float | None,
                       ego_path_xy_m: np.ndarray | None) -> tuple[np.ndarray, float, np.ndarray]:
    tracks = scenario.tracks
    if isinstance(step, bool) or not isinstance(step, int | np.integer) or not 0 <= step < tracks.num_steps:
        raise ValueError(f"scenario {scenario.scenario_id!r}: step {step!r} outside 0..{tracks.num_steps - 1}")
    if not 0 <= ego_index < tracks.num_agents:
        raise ValueError(f"scenario {scenario.scenario_id!r}: ego_index {ego_index} outside the "
                         f"{tracks.num_agents} tracks")
    logged = bool(tracks.valid[ego_index, step])
    if (ego_xy_m is None or ego_yaw_rad is None) and not logged:
        raise ValueError(f"scenario {scenario.scenario_id!r}: ego track {int(tracks.ids[ego_index])} is invalid "
                         f"at step {step}; pass ego_xy_m and ego_yaw_rad")
    xy = tracks.xy_m[ego_index, step] if ego_xy_m is None else np.asarray(ego_xy_m, np.float64)
    yaw = float(tracks.yaw_rad[ego_index, step]) if ego_yaw_rad is None else float(ego_yaw_rad)
    if xy.shape != (2,) or not np.all(np.isfinite(xy)) or not math.isfinite(yaw):
        raise ValueError(f"ego pose: expected finite xy (2,) and yaw, got {ego_xy_m!r}, {ego_yaw_rad!r}")
    if ego_path_xy_m is None:
        steps = round(config.sampling_horizon_s() / scenario.dt_s)
        window = slice(step, min(step + steps + 1, tracks.num_steps))
        path = tracks.xy_m[ego_index, window][tracks.valid[ego_index, window]]
    else:
        path = np.asarray(ego_path_xy_m, np.float64)
        if path.ndim != 2 or path.shape[1] != 2 or not np.all(np.isfinite(path)):
            raise ValueError(f"ego_path_xy_m: expected finite (N, 2) points, got shape {path.shape}")
    return xy, yaw, path


def _boxes_overlap(box: np.ndarray, others: np.ndarray) -> np.ndarray:
    """(M,) bool, whether box (5,) overlaps each of ``others`` (M, 5), boxes as (x, y, yaw, length, width)."""
    return geometry.boxes_overlap(others[:, :2] - box[:2], box[2], others[:, 2], box[3:5], others[:, 3:5])


def _hits_occluder(box: np.ndarray, road_map: RoadMap) -> bool:
    corners = box_sample_points(box[None])[0]  # (9, 2)
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    for occluder in road_map.occluders:
        polygon = occluder.polygon_m
        if np.any(polygon.min(axis=0) > hi) or np.any(polygon.max(axis=0) < lo):
            continue
        if geometry.points_in_polygon(corners, occluder.polygon_m).any():
            return True
        if geometry.points_in_polygon(occluder.polygon_m, geometry.box_corners(box[:2], box[2], box[3], box[4])).any():
            return True
    return False


@dataclass(frozen=True)
class SamplingReport:
    """What one ``sample_initial_states`` call found, stage by stage (module docstring), so that a shortfall
    can say why.

    Attributes:
        step: scenario step sampled at.
        wanted: agents asked for.
        found: agents kept.
        blind_segments: occluded vehicle-lane runs at least ``min_segment_m`` long.
        min_segment_m: [m] that length.
        reachable_segments: those from which the ego's path is within ``reach_m`` along the lanes.
        reach_m: [m] v_max * horizon, the farthest an agent can drive to the ego's path.
        horizon_s: [s] the horizon it must reach the path within.
        draws: rejection draws made.
        too_far: draws rejected by (a), the path not reached in time at the drawn speed.
        overlapping: draws rejected by (b), the box overlaps a vehicle, an occluder or an earlier sample.
        visible: draws rejected by (c), a point of the box visible.
    """

    step: int
    wanted: int
    found: int = 0
    blind_segments: int = 0
    min_segment_m: float = 0.0
    reachable_segments: int = 0
    reach_m: float = 0.0
    horizon_s: float = 0.0
    draws: int = 0
    too_far: int = 0
    overlapping: int = 0
    visible: int = 0

    def reason(self, range_m: float) -> str:
        """Why fewer than ``wanted`` were found, in words (``range_m``: [m] the sensor's range)."""
        if self.blind_segments == 0:
            return (f"no blind zone at step {self.step}: no vehicle lane within the sensor's {range_m:g} m is hidden "
                    f"behind a vehicle or an occluder over {self.min_segment_m:g} m or more")
        if self.reachable_segments == 0:
            return (f"no blind zone reaches the ego's path within {self.reach_m:.0f} m at step {self.step} "
                    f"({self.blind_segments} blind lane run(s), none within v_max x {self.horizon_s:.1f} s of a "
                    "conflict with the path)")
        return (f"{self.found} of {self.wanted} found at step {self.step} in {self.draws} draws over "
                f"{self.reachable_segments} blind lane run(s) reaching the ego's path: {self.too_far} too far "
                f"to reach it in {self.horizon_s:.1f} s at the drawn speed, {self.overlapping} overlapping a "
                f"vehicle or an earlier sample, {self.visible} visible")


def sample_initial_states(scenario: Scenario, ego_index: int, step: int, config: HiddenAgentConfig,
                          rng: np.random.Generator, fov: FovConfig | None = None,
                          ego_xy_m: np.ndarray | None = None, ego_yaw_rad: float | None = None,
                          ego_path_xy_m: np.ndarray | None = None) -> tuple[InitialState, ...]:
    """Hidden vehicles in the ego's blind zones at ``step`` that can reach its path (module docstring).

    Args:
        scenario: the scene.
        ego_index: the ego's track index.
        step: the scenario step the agents are placed at.
        config: sampling parameters.
        rng: the random generator (the only source of randomness: same seed, same samples).
        fov: the sensor model the agents are hidden from (default ``FovConfig()``).
        ego_xy_m: (2,) [m] the ego's position (default: logged at ``step``).
        ego_yaw_rad: [rad] its heading (default: logged at ``step``).
        ego_path_xy_m: (N, 2) [m] its path (default: its logged positions over ``horizon_s`` from ``step``).

    Returns:
        Up to ``config.num_agents`` initial states, in the order drawn.
    """
    return sample_initial_states_report(scenario, ego_index, step, config, rng, fov, ego_xy_m, ego_yaw_rad,
                                        ego_path_xy_m)[0]


def sample_initial_states_report(scenario: Scenario, ego_index: int, step: int, config: HiddenAgentConfig,
                                 rng: np.random.Generator, fov: FovConfig | None = None,
                                 ego_xy_m: np.ndarray | None = None, ego_yaw_rad: float | None = None,
                                 ego_path_xy_m: np.ndarray | None = None, avoid_boxes: np.ndarray | None = None,
                                 max_draws: int | None = None) -> tuple[tuple[InitialState, ...], SamplingReport]:
    """``sample_initial_states`` and its ``SamplingReport``; with the defaults the same draws from ``rng``.

    Args:
        avoid_boxes: (M, 5) [x_m, y_m, yaw_rad, length_m, width_m] boxes a sample must not overlap besides
            the scene's vehicles (agents placed already, at this step).
        max_draws: rejection draws in all (default ``num_agents * max_attempts_per_agent``).
    """
    if not isinstance(config, HiddenAgentConfig):
        raise ValueError(f"config: expected a HiddenAgentConfig, got {type(config).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected a numpy Generator, got {type(rng).__name__}")
    fov = FovConfig() if fov is None else fov
    horizon_s = config.sampling_horizon_s()
    origin, heading, path = _ego_pose_and_path(scenario, ego_index, step, config, ego_xy_m, ego_yaw_rad,
                                               ego_path_xy_m)
    tracks = scenario.tracks
    road_map = scenario.road_map
    boxes = agent_boxes(scenario, step)  # (A, 5)
    valid = tracks.valid[:, step].copy()
    valid[ego_index] = False
    blockers = boxes[valid]  # (N, 5)
    reach_m = config.speed_range_mps[1] * horizon_s
    report = SamplingReport(step=int(step), wanted=int(config.num_agents), min_segment_m=config.min_segment_m,
                            reach_m=reach_m, horizon_s=horizon_s)

    # 1. Blind zones on vehicle lanes.
    segments = [seg for seg in occluded_lane_segments(road_map, origin, heading, blockers, fov)
                if seg.length_m >= config.min_segment_m
                and road_map.lane_by_id[seg.lane_id].lane_type != LaneType.BIKE_LANE]
    report = dataclasses.replace(report, blind_segments=len(segments))
    if not segments or config.num_agents == 0 or path.shape[0] == 0:
        return (), report
    # 2. Conflicts of every lane with the ego's path.
    conflicts = lane_conflicts(road_map, path, config.conflict_distance_m, config.min_conflict_heading_rad, reach_m)
    segments = [seg for seg in segments
                if distance_to_conflict(conflicts, seg.lane_id, road_map.lane_by_id[seg.lane_id].length_m,
                                         seg.end_s_m)[0] <= reach_m + seg.length_m]
    report = dataclasses.replace(report, reachable_segments=len(segments))
    if not segments:
        return (), report
    lengths = np.array([seg.length_m for seg in segments])
    probability = lengths / lengths.sum()
    lane_arc = {seg.lane_id: arc_length_m(road_map.lane_by_id[seg.lane_id].xy_m) for seg in segments}
    lane_heading = {lane_id: forward_headings_rad(road_map.lane_by_id[lane_id].xy_m) for lane_id in lane_arc}

    # 3. Rejection sampling.
    placed: list[InitialState] = []
    placed_boxes = np.zeros((0, 5)) if avoid_boxes is None else np.asarray(avoid_boxes, np.float64).reshape(-1, 5)
    v_min, v_max = config.speed_range_mps
    draws = too_far = overlapping = visible = 0
    for _ in range(config.num_agents * config.max_attempts_per_agent if max_draws is None else max_draws):
        if len(placed) == config.num_agents:
            break
        draws += 1
        k = int(rng.choice(len(segments), p=probability))
        seg = segments[k]
        s_m = float(rng.uniform(seg.start_s_m, seg.end_s_m))
        speed = float(rng.uniform(v_min, v_max))
        lane = road_map.lane_by_id[seg.lane_id]
        arc, xy = lane_arc[seg.lane_id], lane.xy_m
        position = np.array([np.interp(s_m, arc, xy[:, 0]), np.interp(s_m, arc, xy[:, 1])])
        index = int(np.clip(np.searchsorted(arc, s_m, side="right") - 1, 0, max(xy.shape[0] - 2, 0)))
        yaw = float(lane_heading[seg.lane_id][index])
        distance, conflict_lane = distance_to_conflict(conflicts, seg.lane_id, lane.length_m, s_m)
        if not distance <= speed * horizon_s:  # (a) reaches the conflict within the horizon
            too_far += 1
            continue
        box = np.array([position[0], position[1], yaw, config.length_m, config.width_m])
        if _boxes_overlap(box, blockers).any() or _boxes_overlap(box, placed_boxes).any() \
                or _hits_occluder(box, road_map):  # (b) free space
            overlapping += 1
            continue
        codes = point_visibility(origin, heading, box_sample_points(box[None])[0], blockers, road_map.occluders, fov)
        if np.any(codes == POINT_VISIBLE):  # (c) hidden
            visible += 1
            continue
        reason = (f"occluded run {seg.start_s_m:.1f}-{seg.end_s_m:.1f} m of lane {seg.lane_id} "
                  f"(points {seg.start_index}-{seg.end_index}) seen from the ego at step {step}; reaches the "
                  f"ego's path on lane {conflict_lane} after {distance:.1f} m "
                  f"({distance / max(speed, 1e-9):.1f} s at {speed:.1f} m/s <= {horizon_s:g} s); "
                  "every box point hidden")
        placed.append(InitialState(lane_id=seg.lane_id, segment=seg, lane_s_m=s_m, xy_m=position, yaw_rad=yaw,
                                   speed_mps=speed, length_m=config.length_m, width_m=config.width_m, step=int(step),
                                   reason=reason, distance_to_conflict_m=distance, conflict_lane_id=conflict_lane))
        placed_boxes = np.concatenate([placed_boxes, box[None]])
    return tuple(placed), dataclasses.replace(report, found=len(placed), draws=draws, too_far=too_far,
                                              overlapping=overlapping, visible=visible)


def first_visible_steps(scenario: Scenario, ego_index: int, start_step: int, xy_m: np.ndarray, yaw_rad: np.ndarray,
                        length_m: float, width_m: float, valid: np.ndarray | None = None,
                        fov: FovConfig | None = None, exclude: Sequence[int] = ()) -> np.ndarray:
    """(S,) int64, the first scenario step at which the logged ego sees each future of one agent (-1: never).

    Future s is at ``xy_m[s, k]`` at step ``start_step + k``; steps past the scene's end or where the ego is not
    logged are skipped. The agent is seen when a point of its box is visible (``point_visibility``) with every
    other valid logged agent (but the ego and the track indices in ``exclude``) and the occluders as blockers.

    Args:
        xy_m: (S, T, 2) [m]; yaw_rad: (S, T) [rad]; valid: (S, T) bool (None: all).
    """
    fov = FovConfig() if fov is None else fov
    xy = np.asarray(xy_m, np.float64)
    yaw = np.asarray(yaw_rad, np.float64)
    s, t = yaw.shape
    valid = np.ones((s, t), bool) if valid is None else np.asarray(valid, bool)
    tracks = scenario.tracks
    first = np.full(s, -1, np.int64)
    keep = np.ones(tracks.num_agents, bool)
    keep[ego_index] = False
    keep[list(exclude)] = False
    for k in range(t):
        step = start_step + k
        if step >= tracks.num_steps:
            break
        pending = (first < 0) & valid[:, k]
        if not pending.any() or not tracks.valid[ego_index, step]:
            continue
        boxes = agent_boxes(scenario, step)
        blockers = boxes[keep & tracks.valid[:, step]]
        rows = np.flatnonzero(pending)
        agent = np.column_stack([xy[rows, k], yaw[rows, k], np.full(rows.size, length_m),
                                 np.full(rows.size, width_m)])  # (n, 5)
        points = box_sample_points(agent).reshape(-1, 2)  # (n * 9, 2)
        codes = point_visibility(boxes[ego_index, :2], float(boxes[ego_index, 2]), points, blockers,
                                 scenario.road_map.occluders, fov).reshape(rows.size, -1)
        seen = (codes == POINT_VISIBLE).any(axis=1)
        first[rows[seen]] = step
    return first


def fresh_agent_ids(scenario: Scenario, count: int) -> np.ndarray:
    """(count,) int64 track ids above every id of the scene, for sampled agents."""
    start = int(scenario.tracks.ids.max(initial=0)) + 1
    return np.arange(start, start + count, dtype=np.int64)
