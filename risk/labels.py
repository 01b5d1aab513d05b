"""Ground-truth risk labels of a scene: the unified risk field built as the paper builds its labels.

Paper, Implementation Details (Risk Field Modeling): "For each scene, we include the initial states of
sampled occluded vehicles and the multimodal trajectory distributions of all traffic participants."
So a label is computed from

- every logged agent's S weighted futures (``WeightedFutures``; the logged future alone is S = 1 with
  weight 1), built by ``scene_futures`` from the modes that ``FutureConfig`` names, and
- hidden agents (``HiddenAgentBatch``, N hidden agents as arrays): initial states plus weighted futures from
  any generator. ``model_futures`` gives constant-velocity and lane-following futures from initial states;
  diffusion samples enter through the same ``WeightedFutures`` type, unchanged.

Every future is weighted by its probability (the weights of an agent sum to 1) in R_flow and
R_collision (``risk.field.unified_risk_field``, paper eqs. for R_flow, C_collision, R_collision and
R_total). ``ground_truth_risk`` gives the paper's static ``(H, W)`` field (summed over the window: the
default, ``LabelConfig.field_kind = "static"``) and the time-indexed ``(K, H, W)`` field, one slice
per step, kept as an option to compare against; the Risk Score reads the chosen one.
``window_label_field`` builds one field of either kind (a training sample's label).

Dimension letters (DESIGN.md section 3): A agents, S futures (modes), K time steps, H x W grid cells,
N hidden agents, P polyline points.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from risk.field import GridSpec, RiskField, RiskFieldConfig, unified_risk_field
from scenarios.bounds import bounded, check_bounds
from scenarios.geometry import arc_length_m
from scenarios.model import ObjectType, RoadMap, Scenario

FUTURE_MODES = ("log", "constant_velocity", "lane_following")
"""Names of the futures ``scene_futures`` can build for a logged agent."""

FIELD_KINDS = ("static", "time")
"""The label field's kinds (``LabelConfig.field_kind``): the paper's static field, or time-indexed."""

_MAX_ROUTE_LANES = 64  # lanes a lane-following future may chain through (guards against lane-graph cycles)


# --------------------------------------------------------------------------------------------
# Weighted futures
# --------------------------------------------------------------------------------------------


def _bool_array(value: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype != np.bool_:
        raise ValueError(f"{name}: expected dtype bool, got {array.dtype}")
    if array.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {array.shape}")
    return array


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, copy=True)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class WeightedFutures:
    """S weighted futures of each of A agents over K time steps.

    Attributes:
        xy_m: (A, S, K, 2) float64 [m], box centre of future s of agent a at step k (any value where
            not valid).
        valid: (A, S, K) bool, whether that position exists.
        weights: (A, S) float64 [-], probability of each future: >= 0, and for each agent either all 0
            (the agent contributes nothing) or summing to 1. A future with no valid step must weigh 0.
    """

    xy_m: np.ndarray
    valid: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        valid = np.asarray(self.valid)
        if valid.ndim != 3:
            raise ValueError(f"WeightedFutures.valid: expected shape (A, S, K), got {valid.shape}")
        a, s, k = valid.shape
        valid = _bool_array(valid, "WeightedFutures.valid", (a, s, k))
        xy = np.asarray(self.xy_m, dtype=np.float64)
        if xy.shape != (a, s, k, 2):
            raise ValueError(f"WeightedFutures.xy_m: expected shape {(a, s, k, 2)}, got {xy.shape}")
        bad = valid & ~np.isfinite(xy).all(axis=-1)
        if bad.any():
            agent, mode, step = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(f"WeightedFutures.xy_m: agent {agent} future {mode} step {step}: non-finite "
                             "position where valid")
        weights = np.asarray(self.weights, dtype=np.float64)
        if weights.shape != (a, s):
            raise ValueError(f"WeightedFutures.weights: expected shape {(a, s)}, got {weights.shape}")
        if not np.all(np.isfinite(weights)) or np.any(weights < 0):
            agent = int(np.argwhere(~(np.isfinite(weights) & (weights >= 0)))[0][0])
            raise ValueError(f"WeightedFutures.weights: agent {agent}: expected finite weights >= 0, "
                             f"got {weights[agent].tolist()}")
        empty = (weights > 0) & ~valid.any(axis=2)
        if empty.any():
            agent, mode = (int(v) for v in np.argwhere(empty)[0])
            raise ValueError(f"WeightedFutures.weights: agent {agent} future {mode} has weight "
                             f"{weights[agent, mode]} but no valid step")
        total = weights.sum(axis=1)  # (A,)
        off = (total > 0) & (np.abs(total - 1.0) > 1e-9)
        if off.any():
            agent = int(np.flatnonzero(off)[0])
            raise ValueError(f"WeightedFutures.weights: agent {agent}: weights sum to {total[agent]:.6g}, "
                             "expected 1 (or all 0)")
        object.__setattr__(self, "xy_m", _frozen(np.where(valid[..., None], xy, np.nan)))
        object.__setattr__(self, "valid", _frozen(valid))
        object.__setattr__(self, "weights", _frozen(weights))

    @property
    def num_agents(self) -> int:
        return int(self.valid.shape[0])

    @property
    def num_futures(self) -> int:
        return int(self.valid.shape[1])

    @property
    def num_steps(self) -> int:
        return int(self.valid.shape[2])

    @staticmethod
    def logged(xy_m: Any, valid: Any) -> WeightedFutures:
        """The logged future of each agent as its only one (S = 1, weight 1; 0 for an agent never valid).

        Args:
            xy_m: (A, K, 2) float64 [m] logged positions.
            valid: (A, K) bool.
        """
        valid = np.asarray(valid)
        if valid.ndim != 2:
            raise ValueError(f"valid: expected shape (A, K), got {valid.shape}")
        weights = valid.any(axis=1, keepdims=True).astype(np.float64)  # (A, 1)
        return WeightedFutures(np.asarray(xy_m, np.float64)[:, None], valid[:, None], weights)

    @staticmethod
    def from_modes(xy_m: Any, valid: Any, mode_weights: Any) -> WeightedFutures:
        """Futures whose weights are ``mode_weights (S,)`` renormalised per agent over its valid futures.

        Args:
            xy_m: (A, S, K, 2) float64 [m].
            valid: (A, S, K) bool.
            mode_weights: (S,) float64 >= 0, the prior weight of each mode (e.g. of the logged, the
                constant-velocity and the lane-following future).
        """
        valid = np.asarray(valid)
        prior = np.asarray(mode_weights, np.float64)
        if valid.ndim != 3 or prior.shape != (valid.shape[1],):
            raise ValueError(f"mode_weights: expected shape (S,) = ({valid.shape[1] if valid.ndim == 3 else '?'},), "
                             f"got {prior.shape}")
        present = valid.any(axis=2)  # (A, S)
        raw = np.where(present, prior[None, :], 0.0)  # (A, S)
        total = raw.sum(axis=1, keepdims=True)
        weights = np.divide(raw, total, out=np.zeros_like(raw), where=total > 0)
        return WeightedFutures(xy_m, valid, weights)

    @staticmethod
    def concatenate(*parts: WeightedFutures) -> WeightedFutures:
        """The agents of every part, in order; parts with fewer futures are padded with empty ones."""
        if not parts:
            raise ValueError("concatenate: needs at least one WeightedFutures")
        steps = {p.num_steps for p in parts}
        if len(steps) != 1:
            raise ValueError(f"concatenate: parts span different numbers of steps {sorted(steps)}")
        k = steps.pop()
        s = max(p.num_futures for p in parts)
        xy, valid, weights = [], [], []
        for p in parts:
            pad = s - p.num_futures
            xy.append(np.concatenate([p.xy_m, np.full((p.num_agents, pad, k, 2), np.nan)], axis=1))
            valid.append(np.concatenate([p.valid, np.zeros((p.num_agents, pad, k), bool)], axis=1))
            weights.append(np.concatenate([p.weights, np.zeros((p.num_agents, pad))], axis=1))
        return WeightedFutures(np.concatenate(xy), np.concatenate(valid), np.concatenate(weights))


@dataclass(frozen=True, eq=False)
class HiddenAgentBatch:
    """N agents the ego cannot see, as arrays: their initial states and weighted futures.

    The labels' array form of hidden agents: built from a generator's ``scenarios.hidden.HiddenAgent`` list,
    or from initial states and ``model_futures`` (``risk.dataset.occluded_lane_agents``), so a label is
    computed with array operations over all of them at once.

    Attributes:
        initial_xy_m: (N, 2) float64 [m], box centre at the first step of the window.
        initial_yaw_rad: (N,) float64 [rad], heading, CCW from +x.
        initial_speed_mps: (N,) float64 [m/s], speed (>= 0).
        futures: their S weighted futures over the K steps of the window (N agents).
        source: the generator that made them (``rule``, ``diffusion``, ``constant_velocity`` ...).
    """

    initial_xy_m: np.ndarray
    initial_yaw_rad: np.ndarray
    initial_speed_mps: np.ndarray
    futures: WeightedFutures
    source: str

    def __post_init__(self) -> None:
        if not isinstance(self.futures, WeightedFutures):
            raise ValueError(f"HiddenAgentBatch.futures: expected WeightedFutures, got {type(self.futures).__name__}")
        n = self.futures.num_agents
        for name, shape in (("initial_xy_m", (n, 2)), ("initial_yaw_rad", (n,)), ("initial_speed_mps", (n,))):
            array = np.asarray(getattr(self, name), dtype=np.float64)
            if array.shape != shape:
                raise ValueError(f"HiddenAgentBatch.{name}: expected shape {shape} (one per future's agent), "
                                 f"got {array.shape}")
            if not np.all(np.isfinite(array)):
                raise ValueError(f"HiddenAgentBatch.{name}: holds NaN or infinite values")
            object.__setattr__(self, name, _frozen(array))
        if np.any(self.initial_speed_mps < 0):
            agent = int(np.flatnonzero(self.initial_speed_mps < 0)[0])
            raise ValueError(f"HiddenAgentBatch.initial_speed_mps: agent {agent}: negative speed "
                             f"{self.initial_speed_mps[agent]}")
        if not isinstance(self.source, str) or not self.source:
            raise ValueError(f"HiddenAgentBatch.source: expected a generator name, got {self.source!r}")

    @property
    def num_agents(self) -> int:
        return self.futures.num_agents


# --------------------------------------------------------------------------------------------
# Model futures from initial states (the modes until a generator exists)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FutureConfig:
    """Which futures a logged agent gets, their prior weights, and how lane following snaps to lanes.

    The paper builds labels from "multimodal trajectory distributions" without naming the predictor.
    Until the diffusion generator provides samples, each agent gets up to three futures from its state
    at the first step of the window: the logged one, constant velocity (its velocity vector kept) and
    lane following (its speed kept along the straightest successor chain of the lane it drives on).

    Attributes:
        modes: names from ``FUTURE_MODES``, no repeats. ``("log",)`` is the single logged future.
        mode_weights: [-] prior weight of each mode, > 0, one per mode; renormalised per agent over
            the futures it has (an agent not valid at the first step has only its log; a pedestrian or
            one off every lane has no lane-following future). Default: the logged future, what happened,
            keeps half; the two model futures, what the agent's state alone predicts, share the rest.
        lane_snap_m: [m] an agent farther than this from every lane centre line has no lane-following
            future. 2 m is a little more than half a lane (3.5-3.7 m): the agent is on that lane.
        lane_heading_tolerance_rad: [rad] the lane's direction must be within this of the agent's
            heading (45 deg: a car that is turning still matches its lane; an oncoming lane does not).
    """

    modes: tuple[str, ...] = FUTURE_MODES
    mode_weights: tuple[float, ...] = bounded((0.5, 0.25, 0.25), low=0.0, high=1e6, low_open=True,
                                              why="relative weights, renormalised per agent")
    lane_snap_m: float = bounded(2.0, low=0.0, high=50.0, why="a distance to a lane centre line")
    lane_heading_tolerance_rad: float = bounded(math.pi / 4, low=0.0, high=math.pi, why="an angle between "
                                                "headings")

    def __post_init__(self) -> None:
        check_bounds(self)
        unknown = [m for m in self.modes if m not in FUTURE_MODES]
        if not self.modes or unknown or len(set(self.modes)) != len(self.modes):
            raise ValueError(f"FutureConfig.modes: expected distinct names from {FUTURE_MODES}, got {self.modes!r}")
        if len(self.mode_weights) != len(self.modes) or not all(
                isinstance(w, int | float) and not isinstance(w, bool) and math.isfinite(w) and w > 0
                for w in self.mode_weights):
            raise ValueError(f"FutureConfig.mode_weights: expected one weight > 0 per mode {self.modes}, "
                             f"got {self.mode_weights!r}")
        for name in ("lane_snap_m", "lane_heading_tolerance_rad"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"FutureConfig.{name}: expected a finite number > 0, got {value!r}")


def constant_velocity_futures(xy_m: Any, vel_mps: Any, elapsed_s: Any) -> np.ndarray:
    """(N, K, 2) float64 [m], positions xy + vel * t of N agents keeping their velocity vectors.

    Args:
        xy_m: (N, 2) [m] positions at t = 0.
        vel_mps: (N, 2) [m/s] velocity vectors.
        elapsed_s: (K,) [s] times since t = 0.
    """
    xy = np.asarray(xy_m, np.float64)
    vel = np.asarray(vel_mps, np.float64)
    t = np.asarray(elapsed_s, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or vel.shape != xy.shape or t.ndim != 1:
        raise ValueError(f"constant_velocity_futures: expected xy (N, 2), vel (N, 2), times (K,), got "
                         f"{xy.shape}, {vel.shape}, {t.shape}")
    return xy[:, None, :] + vel[:, None, :] * t[None, :, None]  # (N, K, 2)


def _lane_route(road_map: RoadMap, lane_index: int, start_m: float, length_m: float) -> np.ndarray:
    """(P, 2) [m] polyline from arc length ``start_m`` of a lane on along its straightest successors.

    At each lane end the exit lane whose first direction turns least from the current one is taken;
    where the lane graph ends (or loops) the route goes on straight, so it is ``length_m`` long.
    """
    lanes = road_map.lanes
    by_id = road_map.lane_by_id
    lane = lanes[lane_index]
    xy = lane.xy_m
    s = arc_length_m(xy)  # (P,)
    keep = s > start_m
    start_xy = np.array([np.interp(start_m, s, xy[:, 0]), np.interp(start_m, s, xy[:, 1])])
    points = [start_xy[None], xy[keep]]
    covered = float(s[-1] - start_m)
    seen = {lane.id}
    while covered < length_m and len(seen) < _MAX_ROUTE_LANES:
        heading = lane.xy_m[-1] - lane.xy_m[-2]  # direction at the current lane's end
        options = [by_id[int(i)] for i in lane.exit_lanes if int(i) in by_id and int(i) not in seen]
        options = [o for o in options if o.xy_m.shape[0] >= 2]
        if not options:
            break

        first_step = [o.xy_m[1] - o.xy_m[0] for o in options]  # direction each exit starts in
        turn = [abs(math.atan2(heading[0] * d[1] - heading[1] * d[0], heading @ d)) for d in first_step]
        lane = options[int(np.argmin(turn))]
        seen.add(lane.id)
        points.append(lane.xy_m[1:])
        covered += lane.length_m
    route = np.concatenate(points)
    if covered < length_m:  # dead end: go on straight along the last lane's end direction
        direction = lane.xy_m[-1] - lane.xy_m[-2]
        norm = float(np.linalg.norm(direction))
        direction = direction / norm if norm > 0 else np.array([1.0, 0.0])
        route = np.concatenate([route, (route[-1] + direction * (length_m - covered + 1.0))[None]])
    return route


def _along(route: np.ndarray, distance_m: np.ndarray) -> np.ndarray:
    """(K, 2) [m] points at arc lengths ``distance_m (K,)`` along polyline ``route (P, 2)``."""
    s = arc_length_m(route)
    keep = np.concatenate([[True], np.diff(s) > 0])  # np.interp needs increasing arc lengths
    return np.stack([np.interp(distance_m, s[keep], route[keep, 0]),
                     np.interp(distance_m, s[keep], route[keep, 1])], axis=-1)


def lane_following_futures(xy_m: Any, yaw_rad: Any, speed_mps: Any, road_map: RoadMap, elapsed_s: Any,
                           config: FutureConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Positions of N agents that keep their speed along the lane they drive on.

    An agent matches the nearest lane centre line point within ``config.lane_snap_m`` whose lane
    direction is within ``config.lane_heading_tolerance_rad`` of its heading; it then drives from its
    projection onto that lane along the straightest successor chain (``_lane_route``).

    Args:
        xy_m: (N, 2) [m] positions at t = 0.
        yaw_rad: (N,) [rad] headings.
        speed_mps: (N,) [m/s] speeds (>= 0).
        road_map: the lanes.
        elapsed_s: (K,) [s] times since t = 0, >= 0.
        config: snapping parameters (``FutureConfig``).

    Returns:
        ((N, K, 2) float64 [m] positions, NaN for an agent without a lane; (N,) bool, it has one).
    """
    config = config or FutureConfig()
    xy = np.asarray(xy_m, np.float64)
    yaw = np.asarray(yaw_rad, np.float64)
    speed = np.asarray(speed_mps, np.float64)
    t = np.asarray(elapsed_s, np.float64)
    n = xy.shape[0] if xy.ndim == 2 else -1
    if xy.shape != (n, 2) or yaw.shape != (n,) or speed.shape != (n,) or t.ndim != 1:
        raise ValueError(f"lane_following_futures: expected xy (N, 2), yaw (N,), speed (N,), times (K,), got "
                         f"{xy.shape}, {yaw.shape}, {speed.shape}, {t.shape}")
    out = np.full((n, t.shape[0], 2), np.nan)
    found = np.zeros(n, bool)
    lanes = [lane for lane in road_map.lanes if lane.xy_m.shape[0] >= 2]
    if not lanes or n == 0:
        return out, found
    index_of = {lane.id: i for i, lane in enumerate(road_map.lanes)}
    # 1. Every lane segment: start (G, 2), direction (G, 2), length (G,), lane index and arc offset (G,).
    starts, ends, lane_idx, offset = [], [], [], []
    for lane in lanes:
        p = lane.xy_m
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        starts.append(p[:-1])
        ends.append(p[1:])
        lane_idx.append(np.full(p.shape[0] - 1, index_of[lane.id]))
        offset.append(np.concatenate([[0.0], np.cumsum(seg)[:-1]]))
    start, end = np.concatenate(starts), np.concatenate(ends)  # (G, 2)
    lane_idx, offset = np.concatenate(lane_idx), np.concatenate(offset)  # (G,)
    direction = end - start  # (G, 2)
    length = np.linalg.norm(direction, axis=1)  # (G,)
    unit = direction / np.maximum(length, 1e-12)[:, None]
    # 2. Nearest aligned segment of each agent: projection, distance, heading difference, (N, G).
    rel = xy[:, None, :] - start[None]  # (N, G, 2)
    along = np.clip(np.einsum("ngd,gd->ng", rel, unit), 0.0, length[None])  # (N, G) [m]
    gap = np.linalg.norm(rel - along[..., None] * unit[None], axis=-1)  # (N, G) [m]
    seg_yaw = np.arctan2(unit[:, 1], unit[:, 0])  # (G,)
    turn = np.abs(np.angle(np.exp(1j * (seg_yaw[None] - yaw[:, None]))))  # (N, G) [rad]
    gap = np.where((turn <= config.lane_heading_tolerance_rad) & (length[None] > 0), gap, np.inf)
    best = gap.argmin(axis=1)  # (N,)
    rows = np.arange(n)
    found = gap[rows, best] <= config.lane_snap_m
    # 3. Drive the route at constant speed.
    for i in np.flatnonzero(found):
        g = best[i]
        travel_m = speed[i] * t  # (K,)
        route = _lane_route(road_map, int(lane_idx[g]), float(offset[g] + along[i, g]),
                            float(travel_m.max(initial=0.0)) + 1.0)
        out[i] = _along(route, travel_m)
    return out, found


def model_futures(xy_m: Any, yaw_rad: Any, vel_mps: Any, object_type: Any, road_map: RoadMap, elapsed_s: Any,
                  config: FutureConfig | None = None) -> WeightedFutures:
    """The model modes of ``config.modes`` (constant velocity, lane following) from N initial states.

    For sampled hidden agents until a generator provides their futures: ``"log"`` is skipped (they
    have none). Lane following is built for vehicles only (``ObjectType.VEHICLE``).

    Args:
        xy_m: (N, 2) [m]; yaw_rad: (N,) [rad]; vel_mps: (N, 2) [m/s]; object_type: (N,) ``ObjectType``.
        road_map: the lanes; elapsed_s: (K,) [s] times since the initial state.
    """
    config = config or FutureConfig()
    xy = np.asarray(xy_m, np.float64)
    vel = np.asarray(vel_mps, np.float64)
    kinds = np.asarray(object_type)
    t = np.asarray(elapsed_s, np.float64)
    n, k = xy.shape[0], t.shape[0]
    modes = [(m, w) for m, w in zip(config.modes, config.mode_weights, strict=True) if m != "log"]
    if not modes:
        raise ValueError(f"model_futures: FutureConfig.modes {config.modes} names no model future")
    xy_out = np.full((n, len(modes), k, 2), np.nan)
    valid = np.zeros((n, len(modes), k), bool)
    for j, (mode, _) in enumerate(modes):
        if mode == "constant_velocity":
            xy_out[:, j] = constant_velocity_futures(xy, vel, t)
            valid[:, j] = True
        else:
            speed = np.hypot(vel[:, 0], vel[:, 1])
            lane_xy, found = lane_following_futures(xy, yaw_rad, speed, road_map, t, config)
            found &= kinds == int(ObjectType.VEHICLE)
            xy_out[found, j] = lane_xy[found]
            valid[found, j] = True
    return WeightedFutures.from_modes(xy_out, valid, [w for _, w in modes])


def scene_futures(scenario: Scenario, agents: Any, steps: slice, config: FutureConfig | None = None) -> WeightedFutures:
    """Weighted futures of logged ``agents (A,)`` (track indices) over the window ``steps``.

    The logged future is the track itself. The model futures start from each agent's logged state at
    the window's first step (an agent not valid there has only its logged future).
    """
    config = config or FutureConfig()
    tracks = scenario.tracks
    agents = np.asarray(agents, np.int64)
    first = steps.start or 0
    k = len(range(*steps.indices(scenario.num_steps)))
    if k == 0:
        raise ValueError(f"scenario {scenario.scenario_id!r}: the window {steps} holds no step")
    elapsed = scenario.dt_s * np.arange(k)  # uniform clock (real logs jitter by ~50 us)
    xy = np.full((agents.shape[0], len(config.modes), k, 2), np.nan)
    valid = np.zeros((agents.shape[0], len(config.modes), k), bool)
    start_valid = tracks.valid[agents, first]  # (A,)
    model = None
    if any(m != "log" for m in config.modes):
        model = model_futures(tracks.xy_m[agents, first], tracks.yaw_rad[agents, first],
                              tracks.vel_mps[agents, first], tracks.object_type[agents], scenario.road_map,
                              elapsed, config)
    j_model = 0
    for j, mode in enumerate(config.modes):
        if mode == "log":
            xy[:, j] = tracks.xy_m[agents, steps]
            valid[:, j] = tracks.valid[agents, steps]
            continue
        xy[:, j] = model.xy_m[:, j_model]
        valid[:, j] = model.valid[:, j_model] & start_valid[:, None]
        j_model += 1
    return WeightedFutures.from_modes(xy, valid, config.mode_weights)


# --------------------------------------------------------------------------------------------
# Labels
# --------------------------------------------------------------------------------------------


def _default_field() -> RiskFieldConfig:
    return RiskFieldConfig(time_sigma_s=0.5)


@dataclass(frozen=True)
class LabelConfig:
    """How a scene's ground-truth risk labels are built. The paper gives none of these values.

    The field's own parameters (``field``, ``risk.field.RiskFieldConfig``, each default explained
    there): lambda = ``decay_per_m`` (1/m), delta = ``collision_distance_m`` (3 m), alpha = ``alpha``
    (1), beta = ``beta`` (2), sigma = ``gaussian_sigma_m`` (1 m in space) and ``time_sigma_s`` (0.5 s
    across the slices here; 0 in ``RiskFieldConfig``'s own default), the stationary filter
    v_min = ``v_min_mps`` (0.5 m/s, applied to each future separately), the footprint radius
    ``splat_radius_m`` (1.5 m). ``field.per_time_bins`` is not used: the time-indexed label has one
    slice per step, so the Risk Score reads the slice of each step's own time.

    Attributes:
        field: the unified risk field's parameters.
        futures: the futures of each logged agent and their weights.
        static_modes: the futures of the static label where they differ from ``futures`` (None, the
            default: the same futures). ``("log",)`` is the static field of earlier runs.
        field_kind: which field is *the* label (``FIELD_KINDS``): ``"static"`` (default, the paper's:
            R_flow and R_collision summed over the window, one (H, W) map; one risk per anchor) or
            ``"time"`` (one slice per step, (K, H, W); issue 8's reading of "spatiotemporal", kept to
            compare against). The Risk Score reads the chosen one.
        grid_margin_m: [m] the grid covers the ego's logged positions of the window plus this margin
            plus ``path_extension_m`` on every side; agent points outside it are dropped.
        path_extension_m: [m] the open loop extends the ego's logged path by this much
            (``OpenLoopConfig.path_extension_m``, 30 m), so a planner that drives on beyond the logged
            end still reads the field. Earlier code added it to the margin as an unnamed 30 m.
        resolution_m: [m] cell side (paper: 0.5 m).
    """

    field: RiskFieldConfig = dataclasses.field(default_factory=_default_field)
    futures: FutureConfig = dataclasses.field(default_factory=FutureConfig)
    static_modes: tuple[str, ...] | None = None
    field_kind: str = "static"
    grid_margin_m: float = bounded(20.0, low=0.0, high=500.0, why="a margin of the label grid, whose cells grow "
                                   "with its side squared")
    path_extension_m: float = bounded(30.0, low=0.0, high=1000.0, why="a path extension; the grid grows with "
                                      "it")
    resolution_m: float = bounded(0.5, low=0.05, high=10.0, why="a cell side: below 5 cm a 400 m scene is "
                                  "64 M cells (0.5 GB a float64 grid); above 10 m a cell is wider than a road")

    def __post_init__(self) -> None:
        check_bounds(self)
        if not isinstance(self.field, RiskFieldConfig):
            raise ValueError(f"LabelConfig.field: expected a RiskFieldConfig, got {type(self.field).__name__}")
        if not isinstance(self.futures, FutureConfig):
            raise ValueError(f"LabelConfig.futures: expected a FutureConfig, got {type(self.futures).__name__}")
        if self.field_kind not in FIELD_KINDS:
            raise ValueError(f"LabelConfig.field_kind: expected one of {FIELD_KINDS}, got {self.field_kind!r}")
        unknown = [m for m in (self.static_modes or ()) if m not in FUTURE_MODES]
        if self.static_modes is not None and (not self.static_modes or unknown):
            raise ValueError(f"LabelConfig.static_modes: expected names from {FUTURE_MODES}, got {self.static_modes!r}")
        for name, strict in (("grid_margin_m", False), ("path_extension_m", False), ("resolution_m", True)):
            value = getattr(self, name)
            if (not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value)
                    or value < 0 or (strict and value == 0)):
                raise ValueError(f"LabelConfig.{name}: expected a finite number {'>' if strict else '>='} 0, "
                                 f"got {value!r}")

    @property
    def static_futures(self) -> FutureConfig:
        """The ``FutureConfig`` of the static label: ``static_modes`` with the same relative weights
        (``futures`` itself where ``static_modes`` is None)."""
        if self.static_modes is None:
            return self.futures
        weight = dict(zip(FUTURE_MODES, (0.5, 0.25, 0.25), strict=True))
        weight.update(zip(self.futures.modes, self.futures.mode_weights, strict=True))
        return dataclasses.replace(self.futures, modes=self.static_modes,
                                   mode_weights=tuple(weight[m] for m in self.static_modes))


def label_field(futures: WeightedFutures, elapsed_s: Any, ego_xy_m: Any, grid: GridSpec,
                config: RiskFieldConfig | None = None, per_time: bool = False, ego_valid: Any = None) -> RiskField:
    """The unified risk field of weighted futures (paper, Occlusion Risk Modeling) on ``grid``.

    Each future's points and collision events count with its weight (``unified_risk_field``'s
    ``mode_weights``), so an agent adds as much as one trajectory, spread over its futures.

    Args:
        futures: every agent's weighted futures over K steps (logged and hidden agents together).
        elapsed_s: (K,) [s] strictly increasing times of the steps.
        ego_xy_m: (K, 2) [m] the ego's path of the collision term, at those times.
        grid: the cells.
        config: field parameters.
        per_time: one slice per step, (K, H, W) (``config.per_time_bins`` is replaced by K); else (H, W).
        ego_valid: (K,) bool, steps where the ego's position exists (None: all).
    """
    config = config or RiskFieldConfig()
    if not isinstance(futures, WeightedFutures):
        raise ValueError(f"futures: expected WeightedFutures, got {type(futures).__name__}")
    if per_time:
        config = dataclasses.replace(config, per_time_bins=futures.num_steps)
    return unified_risk_field(futures.xy_m, futures.valid, elapsed_s, ego_xy_m, grid, config,
                              mode_weights=futures.weights, per_time=per_time, ego_valid=ego_valid)


@dataclass(frozen=True, eq=False)
class GroundTruthRisk:
    """A scene's ground-truth risk labels from the ego's point of view.

    Attributes:
        static: (H, W) field of the same futures (``LabelConfig.static_futures``) summed over the
            window, on the grid of ``time_indexed``.
        kind: the label's kind (``LabelConfig.field_kind``): which of the two ``risk_at`` reads.
        make_time_indexed: builds ``time_indexed`` (the (K, H, W) field, one slice per step of the window; ``times_s``
            the steps' times since the window's first step), on first use: most episodes read the static field alone,
            and the time-indexed one costs the labels' most.
    """

    static: RiskField
    kind: str = "static"
    make_time_indexed: Callable[[], RiskField] = dataclasses.field(default=lambda: None, repr=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.static, RiskField) and not self.static.per_time):
            raise ValueError("GroundTruthRisk.static: expected a static RiskField")
        if self.kind not in FIELD_KINDS:
            raise ValueError(f"GroundTruthRisk.kind: expected one of {FIELD_KINDS}, got {self.kind!r}")

    @functools.cached_property
    def time_indexed(self) -> RiskField:
        """(K, H, W) field, one slice per step of the window (built on first use)."""
        field = self.make_time_indexed()
        if not (isinstance(field, RiskField) and field.per_time):
            raise ValueError("GroundTruthRisk.time_indexed: expected a per-time RiskField")
        return field

    @property
    def field(self) -> RiskField:
        """The label field of ``kind``."""
        return self.static if self.kind == "static" else self.time_indexed

    def risk_at(self, xy_m: Any, elapsed_s: Any) -> np.ndarray:
        """(T,) risk(t_i) at ``xy_m (T, 2)`` [m]: the static field there, or (``kind = "time"``) its slice
        of time ``elapsed_s (T,)`` [s] (nearest slice)."""
        if self.kind == "static":
            return self.static.sample(xy_m)
        return self.time_indexed.sample_at_time(xy_m, elapsed_s)

    def static_at(self, xy_m: Any) -> np.ndarray:
        """(T,) risk of the static label at ``xy_m (T, 2)`` [m]."""
        return self.static.sample(xy_m)


def _ego_window(scenario: Scenario, ego_index: int, steps: slice) -> tuple[np.ndarray, np.ndarray]:
    tracks = scenario.tracks
    ego_xy = tracks.xy_m[ego_index, steps]  # (K, 2)
    ego_valid = tracks.valid[ego_index, steps]
    if not ego_valid.any():
        raise ValueError(f"scenario {scenario.scenario_id!r}: ego track {int(tracks.ids[ego_index])} "
                         "has no valid step in the window")
    # Where the ego is not logged, its last known position stands in; no collision event forms there.
    index = np.maximum.accumulate(np.where(ego_valid, np.arange(len(ego_valid)), 0))
    first = int(np.argmax(ego_valid))
    index = np.where(np.arange(len(ego_valid)) < first, first, index)
    return ego_xy[index], ego_valid


def _with_hidden(futures: WeightedFutures, hidden: HiddenAgentBatch | None, num_steps: int) -> WeightedFutures:
    """``futures`` followed by ``hidden``'s, which must span the window's ``num_steps`` steps (None: unchanged)."""
    if hidden is None:
        return futures
    if not isinstance(hidden, HiddenAgentBatch):
        raise ValueError(f"hidden: expected HiddenAgentBatch, got {type(hidden).__name__}")
    if hidden.futures.num_steps != num_steps:
        raise ValueError(f"hidden: futures span {hidden.futures.num_steps} steps, the window {num_steps}")
    return WeightedFutures.concatenate(futures, hidden.futures)


def ground_truth_risk(scenario: Scenario, ego_index: int, steps: slice | None = None,
                      config: LabelConfig | None = None, hidden: HiddenAgentBatch | None = None,
                      lazy: bool = False) -> GroundTruthRisk:
    """The paper's labels of a scene (Implementation Details, Risk Field Modeling), static and time-indexed.

    1. Futures: every agent but the ego gets ``scene_futures`` (``config.futures``); ``hidden`` adds
       sampled occluded agents with their generator's futures (none until a generator exists: the
       logged occluded agents are among the logged agents already).
    2. Grid: the ego's logged positions plus ``grid_margin_m + path_extension_m`` (0.5 m cells).
    3. Time-indexed field (K, H, W): one slice per step, slice times = the steps' times since the
       window's first step; the collision term uses the ego's logged path (paper: "the ego vehicle's
       planned path"). Max-normalised over all slices to [0, 1].
    4. Static field (H, W): the same futures (or those of ``config.static_modes``) summed over the window.
    5. ``kind`` = ``config.field_kind``: which of the two ``risk_at`` (the Risk Score) reads.

    ``lazy`` leaves the time-indexed field to be built on first use (``GroundTruthRisk.time_indexed``).
    """
    config = config or LabelConfig()
    steps = steps if steps is not None else slice(0, scenario.num_steps)
    tracks = scenario.tracks
    others = np.array([a for a in range(tracks.num_agents) if a != ego_index], np.int64)
    ego_xy, ego_valid = _ego_window(scenario, ego_index, steps)
    k = ego_xy.shape[0]
    elapsed = scenario.dt_s * np.arange(k)  # uniform clock (real logs jitter by ~50 us)
    grid = GridSpec.around(ego_xy[ego_valid], margin_m=config.grid_margin_m + config.path_extension_m,
                           resolution_m=config.resolution_m)
    futures = _with_hidden(scene_futures(scenario, others, steps, config.futures), hidden, k)

    def time_indexed() -> RiskField:  # the same numbers whenever it is built (a pure function of the futures)
        return label_field(futures, elapsed, ego_xy, grid, config.field, per_time=True, ego_valid=ego_valid)

    static_futures = futures if config.static_modes is None else _with_hidden(
        scene_futures(scenario, others, steps, config.static_futures), hidden, k)
    static = label_field(static_futures, elapsed, ego_xy, grid, config.field, per_time=False, ego_valid=ego_valid)
    truth = GroundTruthRisk(static=static, kind=config.field_kind, make_time_indexed=time_indexed)
    if not lazy:
        truth.time_indexed  # noqa: B018 (built now)
    return truth


def window_label_field(scenario: Scenario, ego_index: int, steps: slice, config: LabelConfig | None = None,
                       hidden: HiddenAgentBatch | None = None, kind: str | None = None,
                       grid: GridSpec | None = None) -> RiskField:
    """One label field of the window ``steps``: static (H, W) or time-indexed (K, H, W) (``kind``,
    default ``config.field_kind``), from every other agent's futures (``config.futures``) and ``hidden``.

    ``ground_truth_risk``'s construction for one kind only (a training sample needs one): the grid
    (unless given) covers the ego's logged positions of the window plus ``grid_margin_m +
    path_extension_m``; the collision term uses the ego's logged path of the window.
    """
    config = config or LabelConfig()
    kind = kind or config.field_kind
    if kind not in FIELD_KINDS:
        raise ValueError(f"kind: expected one of {FIELD_KINDS}, got {kind!r}")
    tracks = scenario.tracks
    others = np.array([a for a in range(tracks.num_agents) if a != ego_index], np.int64)
    ego_xy, ego_valid = _ego_window(scenario, ego_index, steps)
    elapsed = scenario.dt_s * np.arange(ego_xy.shape[0])
    if grid is None:
        grid = GridSpec.around(ego_xy[ego_valid], margin_m=config.grid_margin_m + config.path_extension_m,
                               resolution_m=config.resolution_m)
    futures = _with_hidden(scene_futures(scenario, others, steps, config.futures), hidden, ego_xy.shape[0])
    return label_field(futures, elapsed, ego_xy, grid, config.field, per_time=kind == "time", ego_valid=ego_valid)


def scene_risk_field(scenario: Scenario, ego_index: int, steps: slice | None = None,
                     config: RiskFieldConfig | None = None, margin_m: float = 20.0,
                     resolution_m: float = 0.5, per_time: bool = False,
                     path_extension_m: float = 30.0) -> RiskField:
    """The unified risk field of the logged futures alone (S = 1, weight 1), from the ego's point of view.

    The earlier ground truth (the static label of ``ground_truth_risk`` with its default
    ``static_modes``). The grid covers the ego's logged positions plus ``margin_m + path_extension_m``
    (see ``LabelConfig``) at ``resolution_m`` (paper: 0.5 m).
    """
    tracks = scenario.tracks
    steps = steps if steps is not None else slice(0, scenario.num_steps)
    others = np.array([a for a in range(tracks.num_agents) if a != ego_index], np.int64)
    ego_xy, ego_valid = _ego_window(scenario, ego_index, steps)
    grid = GridSpec.around(ego_xy[ego_valid], margin_m=margin_m + path_extension_m, resolution_m=resolution_m)
    futures = WeightedFutures.logged(tracks.xy_m[others, steps], tracks.valid[others, steps])
    elapsed = scenario.dt_s * np.arange(ego_xy.shape[0])
    config = config or RiskFieldConfig()
    if per_time:  # the earlier per-time field: config.per_time_bins slices
        return unified_risk_field(futures.xy_m, futures.valid, elapsed, ego_xy, grid, config,
                                  mode_weights=futures.weights, per_time=True, ego_valid=ego_valid)
    return label_field(futures, elapsed, ego_xy, grid, config, ego_valid=ego_valid)


def hidden_agents_from_generated(agents: Any, window_start_step: int, num_steps: int) -> HiddenAgentBatch | None:
    """``scenarios.hidden.HiddenAgent`` s (any generator) -> the ``HiddenAgentBatch`` of a label window.

    Future s of an agent is at ``xy_m[s, k]`` at scenario step ``start_step + k``; it lands at window index
    ``start_step + k - window_start_step`` where that is in ``0..num_steps - 1`` (and nowhere else). Agents
    with fewer futures than the most are padded with empty futures of weight 0. The initial state is the
    sampled one, or for a logged agent its first valid state in the window.

    Args:
        agents: sequence of ``scenarios.hidden.HiddenAgent``.
        window_start_step: scenario step of the window's first slice.
        num_steps: K, slices of the window.

    Returns:
        ``HiddenAgentBatch`` with ``source`` the agents' generator (``+``-joined where several), or None where
        ``agents`` is empty.
    """
    from scenarios.hidden import HiddenAgent

    agents = list(agents)
    if not agents:
        return None
    if isinstance(num_steps, bool) or not isinstance(num_steps, int | np.integer) or num_steps < 1:
        raise ValueError(f"num_steps: expected an int >= 1, got {num_steps!r}")
    for i, agent in enumerate(agents):
        if not isinstance(agent, HiddenAgent):
            raise ValueError(f"agents[{i}]: expected a scenarios.hidden.HiddenAgent, got {type(agent).__name__}")
    n, s, k = len(agents), max(a.num_samples for a in agents), int(num_steps)
    xy = np.full((n, s, k, 2), np.nan)
    valid = np.zeros((n, s, k), bool)
    weights = np.zeros((n, s))
    initial_xy, initial_yaw, initial_speed = np.zeros((n, 2)), np.zeros(n), np.zeros(n)
    for i, agent in enumerate(agents):
        index = agent.start_step + np.arange(agent.num_steps) - window_start_step  # (T,) window index per step
        inside = (index >= 0) & (index < k)
        agent_valid = agent.valid & inside[None, :]  # (S, T)
        for j in range(agent.num_samples):
            keep = np.flatnonzero(agent_valid[j])
            xy[i, j, index[keep]] = agent.xy_m[j, keep]
            valid[i, j, index[keep]] = True
        present = valid[i, :agent.num_samples].any(axis=1)  # (S,)
        raw = np.where(present, agent.weights, 0.0)
        if raw.sum() > 0:
            weights[i, :agent.num_samples] = raw / raw.sum()
        if agent.initial is not None:
            initial_xy[i], initial_yaw[i], initial_speed[i] = agent.initial.xy_m, agent.initial.yaw_rad, \
                agent.initial.speed_mps
        else:
            j, t = (int(v) for v in np.argwhere(agent.valid)[0]) if agent.valid.any() else (0, 0)
            initial_xy[i], initial_yaw[i] = agent.xy_m[j, t], agent.yaw_rad[j, t]
            initial_speed[i] = float(np.hypot(*agent.vel_mps[j, t]))
    sources = sorted({a.source for a in agents})
    return HiddenAgentBatch(initial_xy_m=initial_xy, initial_yaw_rad=initial_yaw, initial_speed_mps=initial_speed,
                            futures=WeightedFutures(xy, valid, weights), source="+".join(sources))
