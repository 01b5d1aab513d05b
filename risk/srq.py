"""Simplified Reachability Quantification (SRQ): the reachable mass of phantom agents in occluded lane intervals.

The risk model of the SRQ-P baseline (Park et al., "Occlusion-aware risk assessment and driving
strategy for autonomous vehicles using simplified reachability quantification", RA-L 2023), written
from its description: no public code exists. Every occluded interval of a lane that leads into the
ego's path holds a set of phantom agents, and the risk at a conflict point is the measure of that
set which can reach the point within the horizon. The measure is closed form and costs constant time
per interval, with no sampling.

Equations (numbered as in the code; ``u`` is arc length along the phantom's lane, increasing in its
driving direction):

1. Phantom set of an unseen interval ``[s_s, s_e]``: initial position ``u0 ~ U[s_s, s_e]``, constant
   speed ``v ~ U[0, v_max]``, staying in the lane, so ``u(t) = u0 + v t``. The set's (unnormalised)
   measure is the area ``(s_e - s_s) v_max`` in the (u0, v) plane [m^2/s].
2. A phantom reaches the conflict point ``s`` within ``T`` iff ``u0 <= s`` and ``u0 + v T >= s``, i.e.
   ``v >= (s - u0) / T``; integrating ``v_max - (s - u0) / T`` over ``u0`` in ``[a, b]`` with
   ``a = max(s_s, s - v_max T)`` and ``b = min(s_e, s)`` gives the reachable mass
   ``g(s) = (b - a) v_max - [(s - a)^2 - (s - b)^2] / (2 T)`` if ``b > a``, else 0.
   ``g`` is additive over adjacent intervals (it is an integral over ``u0``), so an unseen run may be
   split into pieces (lane segments) and summed exactly.
3. Lateral weighting: the mass counts at an ego-path point at lateral offset ``e`` from the phantom
   lane's centre line with the normal density ``N(e; 0, sigma)``, ``sigma = w_lane / (2 * 1.645)``
   (90 % of the phantom's lateral position within the lane's width).
4. Risk of a decision: per phantom lane, the largest weighted mass over its conflict points ahead;
   summed over the lanes (and thus over their intervals and the occluders that made them).
5. Speed limit: full speed (no limit) for risk ``<= risk_low``, ``speed_min`` for risk ``>= risk_high``,
   linear from ``speed_max`` down to ``speed_min`` in between.

Defaults: v_max 10 m/s, T 4 s, lane width 3.75 m, thresholds 0.2 / 50, speed bounds 1 / 6 m/s are the
values a later public reuse of the method took (OACP: L. Zheng et al., "Occlusion-Aware Contingency
Safety-Critical Planning for Autonomous Driving", arXiv:2502.06359, 2025); Park et al.'s own values are
not public. Only numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scenarios.bounds import bounded, check_bounds

__all__ = ["SrqConfig", "lateral_weight", "reachable_mass", "speed_limit_mps", "unseen_intervals"]

NORMAL_90_Z = 1.645  # z of the two-sided 90 % interval of a standard normal


@dataclass(frozen=True)
class SrqConfig:
    """Every free parameter of SRQ (risk model) and of the SRQ-P speed-limit mapping.

    Sources: ``OACP`` = the values of Zheng et al. 2025 (arXiv:2502.06359), who reuse Park et al.'s
    method; ``project`` = this project's choice where neither paper gives one (reason given).

    Attributes:
        phantom_max_speed_mps: v_max of eq. 1, the phantoms' top speed [m/s] (OACP).
        horizon_s: T of eq. 2, the reachability horizon [s] (OACP).
        lane_width_m: w_lane of eq. 3 [m] (OACP).
        risk_low: eq. 5, risk at or below which the speed is not limited [m^2/s weighted by 1/m] (OACP).
        risk_high: eq. 5, risk at or above which the speed is ``speed_min_mps`` (OACP).
        speed_min_mps: eq. 5, the limit at ``risk_high`` and above [m/s] (OACP).
        speed_max_mps: eq. 5, the limit just above ``risk_low`` [m/s] (OACP).
        conflict_distance_m: a phantom-lane point this close to the ego path is a conflict point [m]
            (project: half a 3.75 m lane plus a 0.6 m margin, about a car's half width).
        min_conflict_angle_rad: a lane entering the corridor within this angle of the path's reverse
            heading is oncoming in the ego's own corridor (not a phantom lane) [rad] (project).
        lookahead_s: conflict points within ``lookahead_s`` times the desired speed ahead of the ego
            count (project: equal to T, where the ego would be within the horizon at its desired speed;
            the desired speed, not the current one, so the look-ahead does not shrink as SRQ-P slows).
    """

    phantom_max_speed_mps: float = bounded(10.0, low=0.0, high=70.0, low_open=True, why="a road speed; 70 m/s = "
                                           "252 km/h")
    horizon_s: float = bounded(4.0, low=0.0, high=60.0, low_open=True, why="a reachability horizon; the "
                               "reachable sets grow with it")
    lane_width_m: float = bounded(3.75, low=0.0, high=10.0, low_open=True, why="a lane's width")
    risk_low: float = bounded(0.2, low=0.0, high=1e6, why="a risk level of eq. 5")
    risk_high: float = bounded(50.0, low=0.0, high=1e6, low_open=True, why="a risk level of eq. 5")
    speed_min_mps: float = bounded(1.0, low=0.0, high=70.0, why="a road speed")
    speed_max_mps: float = bounded(6.0, low=0.0, high=70.0, low_open=True, why="a road speed")
    conflict_distance_m: float = bounded(2.5, low=0.0, high=50.0, low_open=True, why="a gap between paths")
    min_conflict_angle_rad: float = bounded(math.radians(20.0), low=0.0, high=math.pi / 2, high_open=True,
                                            why="an angle below a right angle")
    lookahead_s: float = bounded(4.0, low=0.0, high=60.0, low_open=True, why="a time ahead within a scene")

    def __post_init__(self) -> None:
        check_bounds(self)
        for name in ("phantom_max_speed_mps", "horizon_s", "lane_width_m", "risk_high", "speed_max_mps",
                     "conflict_distance_m", "lookahead_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"SrqConfig.{name}: must be finite and > 0, got {value!r}")
        for name in ("risk_low", "speed_min_mps", "min_conflict_angle_rad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise ValueError(f"SrqConfig.{name}: must be finite and >= 0, got {value!r}")
        if self.risk_low >= self.risk_high:
            raise ValueError(f"SrqConfig.risk_low ({self.risk_low}) must be below risk_high ({self.risk_high})")
        if self.speed_min_mps > self.speed_max_mps:
            raise ValueError(f"SrqConfig.speed_min_mps ({self.speed_min_mps}) must not exceed speed_max_mps "
                             f"({self.speed_max_mps})")
        if self.min_conflict_angle_rad >= math.pi / 2:
            raise ValueError(f"SrqConfig.min_conflict_angle_rad: must be below pi/2, got {self.min_conflict_angle_rad}")

    @property
    def lateral_sigma_m(self) -> float:
        """sigma of eq. 3 [m]."""
        return self.lane_width_m / (2.0 * NORMAL_90_Z)


def reachable_mass(s_m: np.ndarray | float, start_m: np.ndarray | float, end_m: np.ndarray | float,
                   max_speed_mps: float, horizon_s: float) -> np.ndarray:
    """Eq. 2: reachable mass g(s) [m^2/s] of the phantom sets on ``[start_m, end_m]`` at ``s_m``.

    Broadcasts: ``s_m`` (...,) against intervals (...,), e.g. (J, 1) points against (S,) intervals.
    """
    s = np.asarray(s_m, np.float64)
    a = np.maximum(start_m, s - max_speed_mps * horizon_s)  # (...,)
    b = np.minimum(end_m, s)  # (...,)
    mass = (b - a) * max_speed_mps - ((s - a) ** 2 - (s - b) ** 2) / (2.0 * horizon_s)
    return np.where(b > a, mass, 0.0)


def lateral_weight(offset_m: np.ndarray | float, lane_width_m: float) -> np.ndarray:
    """Eq. 3: N(offset; 0, sigma) [1/m], sigma = lane width / (2 * 1.645)."""
    sigma = lane_width_m / (2.0 * NORMAL_90_Z)
    e = np.asarray(offset_m, np.float64)
    return np.exp(-0.5 * (e / sigma) ** 2) / (sigma * math.sqrt(2.0 * math.pi))


def speed_limit_mps(risk: float, config: SrqConfig) -> float:
    """Eq. 5: the dynamic speed limit [m/s] for a decision's risk (inf: no limit)."""
    if not risk > config.risk_low:  # NaN-safe: no risk, no limit
        return math.inf
    fraction = min((risk - config.risk_low) / (config.risk_high - config.risk_low), 1.0)
    return config.speed_max_mps - fraction * (config.speed_max_mps - config.speed_min_mps)


def unseen_intervals(d_m: np.ndarray, unseen: np.ndarray, piece: np.ndarray) -> list[tuple[float, float]]:
    """Merge a phantom lane's unseen segments into intervals [s_s, s_e] in its conflict coordinate.

    Segments merge only within one piece (one lane of the upstream tree), so two predecessor branches
    that lie at the same distance stay two phantom sets; by eq. 2's additivity the intervals' masses
    sum to the segments'.

    Args:
        d_m: (S, 2) float64 [m] distance to the conflict point of each segment's far and near end.
        unseen: (S,) bool.
        piece: (S,) int64, the piece (lane of the upstream tree) each segment lies on.

    Returns:
        intervals ``(s_s, s_e)`` with ``s = -d`` (the conflict point at 0), by piece then along it.
    """
    merged: list[tuple[float, float]] = []
    last_piece = None
    for index in np.lexsort((-d_m[:, 0], piece)):
        if not unseen[index]:
            continue
        start, end = -float(d_m[index, 0]), -float(d_m[index, 1])
        if merged and piece[index] == last_piece and start <= merged[-1][1] + 1e-9:
            merged[-1] = (merged[-1][0], max(merged[-1][1], end))
        else:
            merged.append((start, end))
        last_piece = piece[index]
    return merged
