"""The paper's evaluation metrics, as pure functions of an ``EpisodeLog`` (DESIGN.md section 6).

TTC between the ego and another agent is the time until their oriented boxes first overlap when
both keep their current velocity vectors (so it covers crossing conflicts, not only car following).
It is computed in closed form with the separating-axis theorem (``ttc_oriented_boxes``). Raw TTC is
stored (``inf`` = never on a collision course). TTC_avg (``ttc_avg_s``) is the paper's: the mean of
the finite TTCs at or below ``ttc_cap_s`` (default ``DEFAULT_TTC_CAP_S``), reported with the share of
pairs that had one (``ttc_pair_fraction``); the cap-substituted mean is ``ttc_avg_capped_s``. Tables
state the cap and the rule for episodes without a finite TTC.

At fault (DESIGN.md section 6, nuPlan's collision-type rule, ``at_fault_pairs``): the all-agent columns
keep the paper's meaning; beside them ``ttc_min_at_fault_s``, ``ttc_avg_at_fault_s``,
``critical_moments_at_fault`` and ``collision_at_fault`` count a (step, agent) pair against the ego only
when the ego moves and the agent is ahead of it or beside it (crossing its path), or stands still. A
follower running into the ego from behind, and anything meeting a stopped ego, do not count.

Episode metrics live in a registry (``METRICS``) keyed by name: ``register_metric`` refuses a
duplicate name, ``metric`` raises ``KeyError`` listing the known names. ``compute_metrics`` evaluates
many at once and shares the pairwise TTC between them. ``step_table`` gives per-step columns for the
Parquet store. Only numpy is imported here.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from results.episode import EpisodeLog
from results.stuck import (
    SHORT_SHARE,
    STUCK_STAND_S,
    EgoReference,
    episode_nominal_progress_m,
    longest_run_s,
    standing_clear,
)
from scenarios.geometry import box_corners, box_pair_axes
from scenarios.registry import Registry

DEFAULT_TTC_CAP_S = 100.0  # [s] cap applied to TTC before averaging (TTC_avg); state it in tables
CRITICAL_TTC_S = 3.0  # [s] a step is a critical moment when min TTC over agents is below this (paper)
STOPPED_SPEED_MPS = 5e-3  # [m/s] at or below this the ego / an agent is stopped (nuPlan's stopped_speed_threshold)
BEHIND_ANGLE_RAD = np.deg2rad(150.0)  # [rad] an agent beyond this bearing from the ego's heading is behind it
# (nuPlan's is_agent_behind, angle_tolerance 150 deg)
AXIS_SPEED_EPS_MPS = 1e-9  # [m/s] relative speed along a box axis treated as exactly zero
_PAIR_CHUNK = 16384  # pairs per chunk in the box-distance computation (bounds temporary memory)


# --------------------------------------------------------------------------------------------
# Oriented-box geometry
# --------------------------------------------------------------------------------------------


def _check_pair(name: str, array: np.ndarray) -> None:
    if array.shape[-1:] != (2,):
        raise ValueError(f"{name}: expected shape (..., 2), got {array.shape}")


def ttc_oriented_boxes(d0_m: np.ndarray, rel_vel_mps: np.ndarray, yaw_a_rad: np.ndarray,
                       yaw_b_rad: np.ndarray, size_a_m: np.ndarray, size_b_m: np.ndarray,
                       horizon_s: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Time to collision of box pairs moving at constant velocity, in closed form (vectorised).

    DESIGN.md section 6: with relative position d(t) = d0 + r t of box b's centre from box a's, the
    boxes overlap at time t iff, on each of the 4 separating axes k (both boxes' heading and normal),
    |k.d0 + (k.r) t| <= h_k, where h_k is the sum of both boxes' half extents projected on k. Each
    axis gives one interval of t; their intersection [t_enter, t_exit] is when the boxes overlap.
    Touching counts as overlapping (closed intervals). All inputs broadcast against each other.

    Args:
        d0_m: (..., 2) [m], centre of box b minus centre of box a, now.
        rel_vel_mps: (..., 2) [m/s], velocity of b minus velocity of a.
        yaw_a_rad: (...) [rad], heading of box a, CCW from +x.
        yaw_b_rad: (...) [rad], heading of box b.
        size_a_m: (..., 2) [m], (length, width) of box a.
        size_b_m: (..., 2) [m], (length, width) of box b.
        horizon_s: [s] look-ahead; a TTC beyond it is reported as inf.

    Returns:
        ttc_s: (...) float64 [s], max(t_enter, 0) if t_enter <= t_exit and t_exit >= 0 (and within
            the horizon), else inf; 0 where the boxes overlap now.
        overlapping_now: (...) bool, the boxes overlap (or touch) at t = 0.
    """
    d0 = np.asarray(d0_m, dtype=np.float64)
    rel = np.asarray(rel_vel_mps, dtype=np.float64)
    size_a = np.asarray(size_a_m, dtype=np.float64)
    size_b = np.asarray(size_b_m, dtype=np.float64)
    for name, array in (("d0_m", d0), ("rel_vel_mps", rel), ("size_a_m", size_a), ("size_b_m", size_b)):
        _check_pair(name, array)
    horizon_s = float(horizon_s)
    if not horizon_s > 0:
        raise ValueError(f"horizon_s: expected a positive look-ahead, got {horizon_s}")

    # 1-2. The 4 candidate separating axes (a's and b's heading and normal) and h_k, both boxes' half
    # extents projected on each (scenarios.geometry.box_pair_axes), (..., 4, 2) and (..., 4).
    axes, half = box_pair_axes(yaw_a_rad, yaw_b_rad, size_a, size_b)

    # 3. Per axis, |p + q t| <= h with p = k.d0, q = k.r: branch on q == 0 before dividing.
    p = np.einsum("...kj,...j->...k", axes, d0)  # (..., 4)
    q = np.einsum("...kj,...j->...k", axes, rel)  # (..., 4)
    inside_now = np.abs(p) <= half  # (..., 4)
    moving = np.abs(q) > AXIS_SPEED_EPS_MPS
    q_safe = np.where(moving, q, 1.0)
    with np.errstate(over="ignore"):
        t_lo = (-half - p) / q_safe
        t_hi = (half - p) / q_safe
    # A still axis overlaps for all t (inside now) or never.
    enter_k = np.where(moving, np.minimum(t_lo, t_hi), np.where(inside_now, -np.inf, np.inf))
    exit_k = np.where(moving, np.maximum(t_lo, t_hi), np.where(inside_now, np.inf, -np.inf))

    # 4. Intersect the axis intervals; TTC is the first non-negative overlap time.
    t_enter = enter_k.max(axis=-1)  # (...)
    t_exit = exit_k.min(axis=-1)
    hit = (t_enter <= t_exit) & (t_exit >= 0) & (t_enter <= horizon_s)
    ttc_s = np.where(hit, np.maximum(t_enter, 0.0), np.inf)
    return ttc_s, inside_now.all(axis=-1)


def _box_corners(centre_m: np.ndarray, yaw_rad: np.ndarray, size_m: np.ndarray) -> np.ndarray:
    """(N, 4, 2) [m] corners, counter-clockwise, of N boxes with centres (N, 2), yaw (N,), size (N, 2)."""
    return box_corners(centre_m, yaw_rad, size_m[:, 0], size_m[:, 1])


def _corner_to_edge_distance_m(corners: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(N,) [m] minimum distance from any of 4 corners (N, 4, 2) to any edge of a polygon (N, 4, 2)."""
    start = polygon  # (N, 4, 2)
    edge = np.roll(polygon, -1, axis=1) - polygon  # (N, 4, 2)
    to_point = corners[:, :, None, :] - start[:, None, :, :]  # (N, 4 corners, 4 edges, 2)
    edge_sq = np.einsum("nej,nej->ne", edge, edge)[:, None, :]  # (N, 1, 4)
    along = np.einsum("ncej,nej->nce", to_point, edge)  # (N, 4, 4)
    frac = np.clip(np.divide(along, edge_sq, out=np.zeros_like(along), where=edge_sq > 0), 0.0, 1.0)
    offset = to_point - frac[..., None] * edge[:, None, :, :]  # (N, 4, 4, 2)
    return np.hypot(offset[..., 0], offset[..., 1]).min(axis=(1, 2))


def box_distance_m(centre_a_m: np.ndarray, yaw_a_rad: np.ndarray, size_a_m: np.ndarray,
                   centre_b_m: np.ndarray, yaw_b_rad: np.ndarray, size_b_m: np.ndarray) -> np.ndarray:
    """Minimum distance between oriented boxes (0 where they overlap or touch), vectorised.

    Two disjoint convex polygons are closest at a corner of one and an edge of the other, so the
    distance is the smallest of the 2 x 16 corner-to-edge distances.

    Args:
        centre_a_m: (..., 2) [m], centre of box a.
        yaw_a_rad: (...) [rad], heading of box a, CCW from +x.
        size_a_m: (..., 2) [m], (length, width) of box a.
        centre_b_m, yaw_b_rad, size_b_m: the same for box b.

    Returns:
        (...) float64 [m] box-to-box distance.
    """
    arrays = [np.asarray(v, dtype=np.float64) for v in (centre_a_m, size_a_m, centre_b_m, size_b_m)]
    for name, array in zip(("centre_a_m", "size_a_m", "centre_b_m", "size_b_m"), arrays, strict=True):
        _check_pair(name, array)
    yaw_a = np.asarray(yaw_a_rad, dtype=np.float64)
    yaw_b = np.asarray(yaw_b_rad, dtype=np.float64)
    shape = np.broadcast_shapes(*(a.shape[:-1] for a in arrays), yaw_a.shape, yaw_b.shape)
    centre_a, size_a, centre_b, size_b = (np.broadcast_to(a, (*shape, 2)).reshape(-1, 2) for a in arrays)
    yaw_a = np.broadcast_to(yaw_a, shape).reshape(-1)  # (N,)
    yaw_b = np.broadcast_to(yaw_b, shape).reshape(-1)
    _, overlapping = ttc_oriented_boxes(centre_b - centre_a, np.zeros_like(centre_a), yaw_a, yaw_b,
                                        size_a, size_b)
    distance = np.zeros(centre_a.shape[0])
    for lo in range(0, centre_a.shape[0], _PAIR_CHUNK):
        part = slice(lo, lo + _PAIR_CHUNK)
        corners_a = _box_corners(centre_a[part], yaw_a[part], size_a[part])
        corners_b = _box_corners(centre_b[part], yaw_b[part], size_b[part])
        distance[part] = np.minimum(_corner_to_edge_distance_m(corners_a, corners_b),
                                    _corner_to_edge_distance_m(corners_b, corners_a))
    return np.where(overlapping, 0.0, distance).reshape(shape)


# --------------------------------------------------------------------------------------------
# Ego vs every agent, every step
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PairwiseTTC:
    """Ego-vs-agent safety measures at every step.

    Attributes:
        ttc_s: (T, A) float64 [s], raw TTC (inf = never on a collision course, or agent not valid).
        overlap: (T, A) bool, ego and agent boxes overlap (touch) at that step; False where not valid.
        distance_m: (T, A) float64 [m], box-to-box distance (0 when overlapping; inf where not valid).
        valid: (T, A) bool, the agent exists at that step (``EpisodeLog.agent_valid`` transposed).
    """

    ttc_s: np.ndarray
    overlap: np.ndarray
    distance_m: np.ndarray
    valid: np.ndarray


def pairwise_ttc(log: EpisodeLog, horizon_s: float = np.inf) -> PairwiseTTC:
    """Raw TTC, overlap flag and box distance between the ego and each agent at each step.

    Both keep their velocity vectors of that step (DESIGN.md section 6). Invalid agent steps give
    ttc inf, overlap False, distance inf, whatever their stored state.
    """
    valid = log.agent_valid.T  # (T, A)
    mask2 = valid[..., None]  # (T, A, 1)
    agent_xy = np.where(mask2, np.swapaxes(log.agent_xy_m, 0, 1), 0.0)  # (T, A, 2)
    agent_vel = np.where(mask2, np.swapaxes(log.agent_vel_mps, 0, 1), 0.0)  # (T, A, 2)
    agent_yaw = np.where(valid, log.agent_yaw_rad.T, 0.0)  # (T, A)
    agent_size = np.stack([log.agent_length_m, log.agent_width_m], axis=-1)[None]  # (1, A, 2)
    ego_size = np.array([log.ego_length_m, log.ego_width_m])
    ego_xy = log.ego_xy_m[:, None, :]  # (T, 1, 2)
    ego_yaw = log.ego_yaw_rad[:, None]  # (T, 1)

    ttc_s, overlap = ttc_oriented_boxes(agent_xy - ego_xy, agent_vel - log.ego_vel_mps[:, None, :],
                                        ego_yaw, agent_yaw, ego_size, agent_size, horizon_s=horizon_s)
    distance = np.full(valid.shape, np.inf)
    steps, agents = np.nonzero(valid)
    if steps.size:
        distance[steps, agents] = box_distance_m(log.ego_xy_m[steps], log.ego_yaw_rad[steps], ego_size,
                                                 agent_xy[steps, agents], agent_yaw[steps, agents],
                                                 agent_size[0, agents])
    ttc_s = np.where(valid, ttc_s, np.inf)
    overlap = overlap & valid
    for array in (ttc_s, overlap, distance, valid):
        array.setflags(write=False)
    return PairwiseTTC(ttc_s=ttc_s, overlap=overlap, distance_m=distance, valid=valid)


def cap_ttc_s(ttc_s: np.ndarray, ttc_cap_s: float = DEFAULT_TTC_CAP_S) -> np.ndarray:
    """TTC capped at ``ttc_cap_s`` (inf becomes the cap), for averages; state the cap with the result."""
    ttc_cap_s = float(ttc_cap_s)
    if not ttc_cap_s > 0 or not np.isfinite(ttc_cap_s):
        raise ValueError(f"ttc_cap_s: expected a finite positive cap, got {ttc_cap_s}")
    return np.minimum(np.asarray(ttc_s, dtype=np.float64), ttc_cap_s)


# --------------------------------------------------------------------------------------------
# Metric registry
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class MetricContext:
    """What a metric function sees: the log, the analysis settings and the shared pairwise TTC."""

    log: EpisodeLog
    ttc_cap_s: float = DEFAULT_TTC_CAP_S
    horizon_s: float = np.inf
    reference: EgoReference | None = None  # the ego's path and desired speed (the stuck metrics)

    @cached_property
    def standing_clear_s(self) -> float:
        """[s] the longest time the ego stood with a clear way (``results.stuck``; NaN without a reference)."""
        if self.reference is None:
            return float("nan")
        return longest_run_s(standing_clear(self.log, self.reference), self.log.dt_s)

    @cached_property
    def nominal_progress_m(self) -> float:
        """[m] the risk-ignorant driver's progress over the episode's time (NaN without a reference)."""
        if self.reference is None:
            return float("nan")
        return episode_nominal_progress_m(self.log, self.reference)

    @cached_property
    def pairs(self) -> PairwiseTTC:
        return pairwise_ttc(self.log, horizon_s=self.horizon_s)

    @cached_property
    def conflict_ttc_s(self) -> np.ndarray:
        """(C,) float64 [s], every finite TTC at or below ``ttc_cap_s`` over steps and valid pairs."""
        pairs = self.pairs
        ttc = pairs.ttc_s[pairs.valid]
        return ttc[ttc <= self.ttc_cap_s]

    @cached_property
    def step_ttc_min_s(self) -> np.ndarray:
        """(T,) float64 [s], min raw TTC over agents at each step (inf if none)."""
        return self.pairs.ttc_s.min(axis=1, initial=np.inf)

    @cached_property
    def ahead(self) -> np.ndarray:
        """(T, A) bool, the agent's centre is not behind the ego's centre along the ego's heading."""
        log = self.log
        offset = log.agent_xy_m - log.ego_xy_m[None]  # (A, T, 2)
        heading = np.stack([np.cos(log.ego_yaw_rad), np.sin(log.ego_yaw_rad)], axis=-1)  # (T, 2)
        return (np.einsum("atd,td->at", offset, heading) >= 0).T  # (T, A)

    @cached_property
    def at_fault(self) -> np.ndarray:
        """(T, A) bool, a conflict of this pair would count against the ego (``at_fault_pairs``)."""
        return at_fault_pairs(self.log, self.pairs.overlap)

    @cached_property
    def step_ttc_min_at_fault_s(self) -> np.ndarray:
        """(T,) float64 [s], min raw TTC over the pairs that count against the ego (inf if none)."""
        return np.where(self.at_fault, self.pairs.ttc_s, np.inf).min(axis=1, initial=np.inf)

    @cached_property
    def step_ttc_min_ahead_s(self) -> np.ndarray:
        """(T,) float64 [s], min raw TTC over agents ahead of the ego (see ``ahead``)."""
        return np.where(self.ahead, self.pairs.ttc_s, np.inf).min(axis=1, initial=np.inf)


def at_fault_pairs(log: EpisodeLog, overlap: np.ndarray | None = None) -> np.ndarray:
    """(T, A) bool: nuPlan's rule for whether a conflict of the ego with agent a at step t is the ego's fault.

    nuPlan (``nuplan.planning.metrics.utils.collision_utils.get_collision_type``) types a collision as
    stopped-ego, stopped-track, active-rear, active-front or active-lateral, and its at-fault
    collisions and TTC keep stopped-track, front and lateral ones. Here, per step and agent:

    1. The ego is stopped (speed <= ``STOPPED_SPEED_MPS``): not at fault, whoever moves.
    2. The agent is stopped: at fault (the ego drives into a standing obstacle), wherever it stands.
    3. The agent is behind the ego (its centre beyond ``BEHIND_ANGLE_RAD`` of the ego's heading, seen
       from the ego's centre; nuPlan measures from the rear axle): not at fault (it runs into the ego).
    4. Otherwise (ahead or beside, crossing the ego's path): at fault.
    5. While the two boxes overlap (``overlap`` (T, A) bool, where given), a pair keeps the verdict of
       the step its contact began: a replayed follower that drives on through the ego does not turn
       into an agent ahead of it.

    Invalid agent steps are False.
    """
    ego_moving = np.linalg.norm(log.ego_vel_mps, axis=-1) > STOPPED_SPEED_MPS  # (T,)
    agent_stopped = np.linalg.norm(log.agent_vel_mps, axis=-1).T <= STOPPED_SPEED_MPS  # (T, A)
    offset = np.swapaxes(log.agent_xy_m, 0, 1) - log.ego_xy_m[:, None, :]  # (T, A, 2)
    heading = np.stack([np.cos(log.ego_yaw_rad), np.sin(log.ego_yaw_rad)], axis=-1)  # (T, 2)
    along = np.einsum("tad,td->ta", offset, heading)  # (T, A)
    across = heading[:, None, 0] * offset[..., 1] - heading[:, None, 1] * offset[..., 0]  # (T, A)
    behind = np.abs(np.arctan2(across, along)) > BEHIND_ANGLE_RAD  # (T, A)
    fault = ego_moving[:, None] & (agent_stopped | ~behind) & log.agent_valid.T  # (T, A)
    if overlap is not None and overlap.any():
        steps = np.arange(fault.shape[0])[:, None]  # (T, 1)
        began = overlap & ~np.vstack([np.zeros((1, overlap.shape[1]), bool), overlap[:-1]])  # (T, A)
        source = np.maximum.accumulate(np.where(began | ~overlap, steps, 0), axis=0)  # (T, A) step of the verdict
        fault = np.take_along_axis(fault, source, axis=0) & log.agent_valid.T
    return fault


MetricFn = Callable[[MetricContext], float]


@dataclass(frozen=True)
class Metric:
    """A registered episode metric.

    Attributes:
        name: registry key, e.g. ``ttc_min_s``.
        unit: unit of the value (``s``, ``m``, ``count``, ``bool``, ...).
        higher_is_better: direction of improvement; None where neither (e.g. a time stamp).
        fn: the function of a ``MetricContext`` that computes it.
    """

    name: str
    unit: str
    higher_is_better: bool | None
    fn: MetricFn

    @property
    def description(self) -> str:
        """First line of the metric function's docstring."""
        return (self.fn.__doc__ or "").strip().split("\n")[0]

    def __call__(self, log: EpisodeLog, *, ttc_cap_s: float = DEFAULT_TTC_CAP_S,
                 horizon_s: float = np.inf) -> float:
        return float(self.fn(MetricContext(log, ttc_cap_s=ttc_cap_s, horizon_s=horizon_s)))


METRICS: Registry[Metric] = Registry("metric")
"""Every registered episode metric, by name, in registration order."""


def register_metric(name: str, unit: str, higher_is_better: bool | None) -> Callable[[MetricFn], MetricFn]:
    """Decorator that registers ``fn(context) -> float`` as metric ``name``; refuses duplicate names."""
    return METRICS.decorator(name, lambda key, fn: Metric(name=key, unit=unit, higher_is_better=higher_is_better,
                                                          fn=fn))


def metric(name: str) -> Metric:
    """The registered metric ``name``; ``KeyError`` listing the known names if there is none."""
    return METRICS.lookup(name)


def compute_metrics(log: EpisodeLog, names: Iterable[str] | None = None,
                    ttc_cap_s: float = DEFAULT_TTC_CAP_S, horizon_s: float = np.inf,
                    context: MetricContext | None = None) -> dict[str, float]:
    """Evaluates metrics ``names`` (default: all registered) on one episode.

    Args:
        log: the episode.
        names: metric names; an unknown one raises ``KeyError``.
        ttc_cap_s: [s] cap on TTC for averages (``ttc_avg_s``).
        horizon_s: [s] TTC look-ahead; TTC beyond it counts as inf.
        context: a ``MetricContext`` of this log to reuse (its pairwise TTC is then computed once for
            the metrics and ``step_table``); its cap and horizon win over the arguments.

    Returns:
        name -> value as float (bools as 0.0 / 1.0, counts as whole floats), in the order asked.
    """
    cap_ttc_s(np.inf, ttc_cap_s)  # validates the cap before any work
    selected = [metric(name) for name in (METRICS if names is None else names)]
    if context is None:
        context = MetricContext(log, ttc_cap_s=float(ttc_cap_s), horizon_s=float(horizon_s))
    elif context.log is not log:
        raise ValueError("compute_metrics: the context belongs to another episode log")
    return {m.name: float(m.fn(context)) for m in selected}


# --------------------------------------------------------------------------------------------
# The metrics
# --------------------------------------------------------------------------------------------


@register_metric("ttc_min_s", unit="s", higher_is_better=True)
def _ttc_min_s(ctx: MetricContext) -> float:
    """Minimum finite TTC over steps and agents (inf if never on a collision course; 0 on contact).

    Paper, Evaluation Metrics: "the minimum time to a collision between the ego vehicle and any other
    traffic participant across all timesteps". An episode with no finite TTC keeps inf here; the
    table counts such episodes and states the rule it applies to them (``results.tables``).
    """
    return float(ctx.step_ttc_min_s.min())


@register_metric("ttc_avg_s", unit="s", higher_is_better=True)
def _ttc_avg_s(ctx: MetricContext) -> float:
    """Mean of all finite TTCs at or below ttc_cap_s, pooled over steps and valid pairs (NaN if none).

    Paper, Evaluation Metrics: "the average time to a collision across all timesteps and all agent
    pairs". Only a pair on a collision course has a time to collision, so pairs that never meet are
    left out (see ``ttc_pair_fraction`` for how many had one) rather than counted at the cap, which
    would make the mean the cap itself (``ttc_avg_capped_s``). DESIGN.md section 6.
    """
    ttc = ctx.conflict_ttc_s
    return float(ttc.mean()) if ttc.size else np.nan


@register_metric("ttc_pair_fraction", unit="fraction", higher_is_better=None)
def _ttc_pair_fraction(ctx: MetricContext) -> float:
    """Fraction of the valid (step, agent) pairs whose TTC is finite and at most ttc_cap_s (NaN if no pair).

    The share of pairs that ``ttc_avg_s`` averages over; state it beside TTC_avg.
    """
    pairs = ctx.pairs
    count = int(np.count_nonzero(pairs.valid))
    return float(ctx.conflict_ttc_s.size / count) if count else np.nan


@register_metric("ttc_avg_capped_s", unit="s", higher_is_better=True)
def _ttc_avg_capped_s(ctx: MetricContext) -> float:
    """Mean over all steps and valid pairs of TTC capped at ttc_cap_s (NaN if no pair); secondary.

    Never-meeting pairs enter at the cap. Since only a few % of pairs are ever on a collision course,
    this is close to the cap on any data set; kept for comparison with earlier runs (it was
    ``ttc_avg_s`` before the paper's definition replaced it).
    """
    pairs = ctx.pairs
    if not pairs.valid.any():
        return np.nan
    return float(cap_ttc_s(pairs.ttc_s[pairs.valid], ctx.ttc_cap_s).mean())


@register_metric("ttc_avg_conflict_s", unit="s", higher_is_better=True)
def _ttc_avg_conflict_s(ctx: MetricContext) -> float:
    """Mean TTC over the steps and valid pairs strictly below ttc_cap_s (NaN if none); earlier column.

    ``ttc_avg_s`` with the cap excluded instead of included; the two differ only where a TTC equals
    the cap exactly. Kept so earlier runs' columns stay readable.
    """
    pairs = ctx.pairs
    ttc = pairs.ttc_s[pairs.valid]
    conflict = ttc[ttc < ctx.ttc_cap_s]
    return float(conflict.mean()) if conflict.size else np.nan


@register_metric("critical_moments", unit="count", higher_is_better=False)
def _critical_moments(ctx: MetricContext) -> float:
    """Number of steps whose minimum TTC over agents is below CRITICAL_TTC_S (3 s)."""
    return float(np.count_nonzero(ctx.step_ttc_min_s < CRITICAL_TTC_S))


@register_metric("risk_score", unit="m", higher_is_better=False)
def _risk_score(ctx: MetricContext) -> float:
    """Paper eq. (Evaluation Metrics): sum_{i=0}^{N-1} risk(t_i) * v(t_i) * dt, ground-truth risk.

    ``risk_at_ego[i]`` is the ground-truth field at the ego's position at step i
    (``risk.labels.ground_truth_risk``): the static field by default, the time slice of step i under
    ``field_kind = "time"`` (the row's ``risk_field``).
    """
    log = ctx.log
    return float(np.sum(log.risk_at_ego * log.speed_mps) * log.dt_s)


@register_metric("risk_score_static", unit="m", higher_is_better=False)
def _risk_score_static(ctx: MetricContext) -> float:
    """``risk_score`` under the static ground-truth field (summed over the horizon); secondary, NaN if not logged.

    The Risk Score of earlier runs: one (H, W) field of the logged futures, whatever the step's time.
    """
    log = ctx.log
    if log.risk_static_at_ego is None:
        return np.nan
    return float(np.sum(log.risk_static_at_ego * log.speed_mps) * log.dt_s)


@register_metric("collision", unit="bool", higher_is_better=False)
def _collision(ctx: MetricContext) -> float:
    """1 if the ego box overlapped (touched) any valid agent box at any step, else 0."""
    return float(ctx.pairs.overlap.any())


@register_metric("collision_at_fault", unit="bool", higher_is_better=False)
def _collision_at_fault(ctx: MetricContext) -> float:
    """1 if the ego's first contact with some agent counts against it (nuPlan's rule, ``at_fault_pairs``).

    Under log replay the other agents do not react: a logged follower drives into an ego that brakes
    earlier than the logged driver did, a replayed car into an ego that waits. Those are not its fault;
    a moving ego touching an agent ahead, beside it, or standing still is.
    """
    overlap = ctx.pairs.overlap  # (T, A)
    if not overlap.any():
        return 0.0
    agent = np.flatnonzero(overlap.any(axis=0))  # (C,) agents ever touched
    step = np.argmax(overlap[:, agent], axis=0)  # (C,) first contact of each (replayed agents drive on through)
    return float(ctx.at_fault[step, agent].any())


@register_metric("first_collision_s", unit="s", higher_is_better=None)
def _first_collision_s(ctx: MetricContext) -> float:
    """Time from the first step to the first overlapping step (NaN if no collision)."""
    hit_steps = np.flatnonzero(ctx.pairs.overlap.any(axis=1))
    if hit_steps.size == 0:
        return np.nan
    return float(ctx.log.t_s[hit_steps[0]] - ctx.log.t_s[0])


@register_metric("min_distance_m", unit="m", higher_is_better=True)
def _min_distance_m(ctx: MetricContext) -> float:
    """Minimum box-to-box distance over steps and valid agents (0 on contact; inf if no agent)."""
    return float(ctx.pairs.distance_m.min(initial=np.inf))


@register_metric("progress_m", unit="m", higher_is_better=True)
def _progress_m(ctx: MetricContext) -> float:
    """Arc length travelled along the reference path, last step minus first."""
    return float(ctx.log.ego_s_m[-1] - ctx.log.ego_s_m[0])


@register_metric("time_to_goal_s", unit="s", higher_is_better=False)
def _time_to_goal_s(ctx: MetricContext) -> float:
    """Time from the first step until ego_s_m first reaches goal_s_m, interpolated (NaN if never)."""
    log = ctx.log
    reached = np.flatnonzero(log.ego_s_m >= log.goal_s_m)
    if reached.size == 0:
        return np.nan
    step = int(reached[0])
    if step == 0:
        return 0.0
    s_before, s_after = log.ego_s_m[step - 1], log.ego_s_m[step]  # s_before < goal <= s_after
    frac = (log.goal_s_m - s_before) / (s_after - s_before)
    return float(log.t_s[step - 1] + frac * (log.t_s[step] - log.t_s[step - 1]) - log.t_s[0])


@register_metric("max_decel_mps2", unit="m/s^2", higher_is_better=False)
def _max_decel_mps2(ctx: MetricContext) -> float:
    """Largest deceleration (positive number; 0 if the ego never slowed down)."""
    return float(max(0.0, -float(ctx.log.accel_mps2.min())))


@register_metric("max_abs_jerk_mps3", unit="m/s^3", higher_is_better=False)
def _max_abs_jerk_mps3(ctx: MetricContext) -> float:
    """Largest absolute longitudinal jerk."""
    return float(np.abs(ctx.log.jerk_mps3).max())


@register_metric("rms_jerk_mps3", unit="m/s^3", higher_is_better=False)
def _rms_jerk_mps3(ctx: MetricContext) -> float:
    """Root mean square of the longitudinal jerk over all steps."""
    return float(np.sqrt(np.mean(np.square(ctx.log.jerk_mps3))))


@register_metric("planner_failures", unit="count", higher_is_better=False)
def _planner_failures(ctx: MetricContext) -> float:
    """Number of steps whose plan was not ok."""
    return float(np.count_nonzero(~ctx.log.planner_ok))


@register_metric("solve_time_median_ms", unit="ms", higher_is_better=False)
def _solve_time_median_ms(ctx: MetricContext) -> float:
    """Median planner solve time over the measured steps (NaN if none measured)."""
    measured = ctx.log.solve_time_s[np.isfinite(ctx.log.solve_time_s)]
    return float(np.median(measured) * 1e3) if measured.size else np.nan


@register_metric("hidden_ttc_min_s", unit="s", higher_is_better=True)
def _hidden_ttc_min_s(ctx: MetricContext) -> float:
    """Minimum raw TTC against the hidden agent(s) only (NaN if no hidden agent is ever valid)."""
    hidden = ctx.log.agent_hidden
    if not ctx.pairs.valid[:, hidden].any():
        return np.nan
    return float(ctx.pairs.ttc_s[:, hidden].min())


@register_metric("ttc_min_ahead_s", unit="s", higher_is_better=True)
def _ttc_min_ahead_s(ctx: MetricContext) -> float:
    """``ttc_min_s`` over agents ahead of the ego only.

    Under log replay, followers do not react to the ego: an ego that brakes earlier than the logged
    driver meets small TTCs from behind that say nothing about its own choices. This variant leaves
    agents behind the ego's centre out, so conservative and aggressive planners can be told apart.
    """
    return float(ctx.step_ttc_min_ahead_s.min(initial=np.inf))


@register_metric("ttc_min_at_fault_s", unit="s", higher_is_better=True)
def _ttc_min_at_fault_s(ctx: MetricContext) -> float:
    """``ttc_min_s`` over the (step, agent) pairs that count against the ego (``at_fault_pairs``)."""
    return float(ctx.step_ttc_min_at_fault_s.min(initial=np.inf))


@register_metric("ttc_avg_at_fault_s", unit="s", higher_is_better=True)
def _ttc_avg_at_fault_s(ctx: MetricContext) -> float:
    """``ttc_avg_s`` over the pairs that count against the ego: mean finite TTC <= ttc_cap_s (NaN if none)."""
    ttc = ctx.pairs.ttc_s[ctx.at_fault]
    ttc = ttc[ttc <= ctx.ttc_cap_s]
    return float(ttc.mean()) if ttc.size else np.nan


@register_metric("critical_moments_at_fault", unit="count", higher_is_better=False)
def _critical_moments_at_fault(ctx: MetricContext) -> float:
    """``critical_moments`` over the pairs that count against the ego: steps whose at-fault min TTC < 3 s."""
    return float(np.count_nonzero(ctx.step_ttc_min_at_fault_s < CRITICAL_TTC_S))


@register_metric("critical_moments_ahead", unit="count", higher_is_better=False)
def _critical_moments_ahead(ctx: MetricContext) -> float:
    """``critical_moments`` over agents ahead of the ego only (see ``ttc_min_ahead_s``)."""
    return float(np.count_nonzero(ctx.step_ttc_min_ahead_s < CRITICAL_TTC_S))


# --------------------------------------------------------------------------------------------
# Per-step table
# --------------------------------------------------------------------------------------------


def step_table(log: EpisodeLog, horizon_s: float = np.inf,
               context: MetricContext | None = None) -> dict[str, np.ndarray]:
    """Per-step columns (each (T,), unit-suffixed names) for the Parquet store.

    Columns: ``step``, ``t_s``, ``ego_x_m``, ``ego_y_m``, ``ego_yaw_rad``, ``ego_s_m``,
    ``ego_speed_mps``, ``ego_accel_mps2``, ``ego_jerk_mps3``, ``ttc_min_s`` (raw, inf allowed),
    ``ttc_min_agent_id`` (-1 if no finite TTC), ``ttc_min_at_fault_s`` (over the pairs that count against
    the ego), ``hidden_ttc_min_s``, ``min_distance_m``,
    ``collision`` (any overlap), ``critical`` (ttc_min_s < 3 s), ``critical_at_fault``, ``num_valid``, ``num_visible``,
    ``hidden_visible`` (any hidden agent perceived), ``risk_at_ego`` (time-indexed ground truth),
    ``risk_static_at_ego`` (static ground truth, NaN if not logged), ``planner_ok``,
    ``solve_time_ms``. Identity (scenario, method, protocol, seed) is left to the store.
    """
    ctx = context if context is not None and context.log is log else MetricContext(log, horizon_s=horizon_s)
    pairs = ctx.pairs
    ttc_min = ctx.step_ttc_min_s
    if log.num_agents:
        nearest = log.agent_ids[pairs.ttc_s.argmin(axis=1)]
        ttc_min_agent_id = np.where(np.isfinite(ttc_min), nearest, -1).astype(np.int64)
    else:
        ttc_min_agent_id = np.full(log.num_steps, -1, np.int64)
    hidden = log.agent_hidden
    return {
        "step": np.arange(log.num_steps, dtype=np.int64),
        "t_s": log.t_s.copy(),
        "ego_x_m": log.ego_xy_m[:, 0].copy(),
        "ego_y_m": log.ego_xy_m[:, 1].copy(),
        "ego_yaw_rad": log.ego_yaw_rad.copy(),
        "ego_s_m": log.ego_s_m.copy(),
        "ego_speed_mps": log.speed_mps.copy(),
        "ego_accel_mps2": log.accel_mps2.copy(),
        "ego_jerk_mps3": log.jerk_mps3.copy(),
        "ttc_min_s": ttc_min.copy(),
        "ttc_min_agent_id": ttc_min_agent_id,
        "ttc_min_at_fault_s": ctx.step_ttc_min_at_fault_s.copy(),
        "hidden_ttc_min_s": pairs.ttc_s[:, hidden].min(axis=1, initial=np.inf),
        "min_distance_m": pairs.distance_m.min(axis=1, initial=np.inf),
        "collision": pairs.overlap.any(axis=1),
        "critical": ttc_min < CRITICAL_TTC_S,
        "critical_at_fault": ctx.step_ttc_min_at_fault_s < CRITICAL_TTC_S,
        "num_valid": log.agent_valid.sum(axis=0).astype(np.int64),
        "num_visible": log.agent_visible.sum(axis=0).astype(np.int64),
        "hidden_visible": log.agent_visible[hidden].any(axis=0),
        "risk_at_ego": log.risk_at_ego.copy(),
        "risk_static_at_ego": (log.risk_static_at_ego.copy() if log.risk_static_at_ego is not None
                               else np.full(log.num_steps, np.nan)),
        "planner_ok": log.planner_ok.copy(),
        "solve_time_ms": log.solve_time_s * 1e3,
    }



@register_metric("stuck_standing_clear_s", unit="s", higher_is_better=False)
def _stuck_standing_clear_s(ctx: MetricContext) -> float:
    """Longest time the ego stood (< 0.3 m/s) while no agent it saw was in or entering its path (NaN: no reference)."""
    return ctx.standing_clear_s


@register_metric("nominal_progress_m", unit="m", higher_is_better=None)
def _nominal_progress_m(ctx: MetricContext) -> float:
    """Progress of the risk-ignorant driver over the episode's time, capped at the goal (NaN: no reference)."""
    return ctx.nominal_progress_m


@register_metric("progress_share_nominal", unit="-", higher_is_better=True)
def _progress_share_nominal(ctx: MetricContext) -> float:
    """Progress as a share of the nominal progress (NaN: no reference, or a nominal of 0)."""
    nominal = ctx.nominal_progress_m
    if not nominal > 0:
        return float("nan")
    return float((ctx.log.ego_s_m[-1] - ctx.log.ego_s_m[0]) / nominal)


@register_metric("stuck", unit="bool", higher_is_better=False)
def _stuck(ctx: MetricContext) -> float:
    """1 when the ego stood >= 3 s with a clear way, or ended under half its nominal progress (``results.stuck``)."""
    if ctx.reference is None:
        return float("nan")
    short = _progress_share_nominal(ctx) < SHORT_SHARE
    return float(ctx.standing_clear_s >= STUCK_STAND_S - 1e-9 or short)
