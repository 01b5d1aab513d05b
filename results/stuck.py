"""The stuck rate: an ego that stands while its way is clear, or ends far short of its nominal progress.

Phantom-agent planners are known to deadlock at stop lines, and a risk map can freeze an ego at an occluded
junction with nothing coming: that is a failure a safety column cannot show, since a standing ego meets no one.
An episode is **stuck** when either holds (thresholds fixed from physics and driving practice before any
result was looked at; DESIGN.md section 6):

1. **Standing while clear**: for at least ``STUCK_STAND_S`` in a row the ego is slower than
   ``STANDING_SPEED_MPS`` while no agent it perceives is in, or within ``CLEAR_LOOKAHEAD_S`` (at its current
   velocity) enters, its path's corridor over the next ``CLEAR_AHEAD_M``.
2. **Short**: its progress is below ``SHORT_SHARE`` of the *nominal progress* over the same time: the
   risk-ignorant driver that goes from the episode's first speed to its desired speed at ``NOMINAL_ACCEL_MPS2``
   and brakes for nothing (``scenarios.critical.nominal_progress``'s rule), capped at the goal.

The metrics (``stuck``, ``stuck_standing_clear_s``, ``nominal_progress_m``, ``progress_share_nominal`` in
``results.metrics``) read the episode's reference (``EgoReference``: its path and desired speed), which the
runner hands to ``results.metrics.MetricContext``; without one they are NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from results.episode import EpisodeLog

STANDING_SPEED_MPS = 0.3  # [m/s] about 1 km/h: a crawl to a stop line still counts as moving
STUCK_STAND_S = 3.0  # [s] a full stop at a stop line and a look both ways takes about 2 s; 3 s more with a
# clear way is a deadlock, not caution
CLEAR_AHEAD_M = 30.0  # [m] a reaction (1.5 s) plus a comfortable stop (3.4 m/s^2) from 11 m/s: 34 m; 30 m of
# path is what the ego needs clear to go
CLEAR_LOOKAHEAD_S = 3.0  # [s] the critical-moment TTC: an agent entering the corridor sooner is a reason to wait
CLEAR_MARGIN_M = 1.0  # [m] lateral room beyond both half-widths (a car passing a lane over is not in the way)
SHORT_SHARE = 0.5  # [-] under half the risk-ignorant distance: more than caution (the logged careful driver of
# the critical families, who slows to 1-2 m/s and lets the interactor pass, covers 0.59-1.13 of it, median
# 0.79, over the 100 logs of builtin:mixed)
NOMINAL_ACCEL_MPS2 = 1.5  # [m/s^2] scenarios.critical.CriticalConfig.nominal_accel_mps2, the open loop's reach rate
_PREDICTION_STEP_S = 0.5  # [s] constant-velocity positions checked within CLEAR_LOOKAHEAD_S


@dataclass(frozen=True, eq=False)
class EgoReference:
    """What the episode asked of the ego: its path and desired speed (the stuck metrics' reference).

    Attributes:
        path_xy_m: (M, 2) float64 [m], the reference path.
        path_s_m: (M,) float64 [m], its arc length (the log's ``ego_s_m`` is along it).
        desired_speed_mps: [m/s] the cruise speed the planner is given.
    """

    path_xy_m: np.ndarray
    path_s_m: np.ndarray
    desired_speed_mps: float

    def __post_init__(self) -> None:
        xy, s = np.asarray(self.path_xy_m, np.float64), np.asarray(self.path_s_m, np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or s.shape != (xy.shape[0],) or xy.shape[0] < 2:
            raise ValueError(f"EgoReference: expected path_xy_m (M>=2, 2) and path_s_m (M,), got {xy.shape}, {s.shape}")
        if not (np.isfinite(self.desired_speed_mps) and self.desired_speed_mps > 0):
            raise ValueError(f"EgoReference.desired_speed_mps: expected > 0, got {self.desired_speed_mps}")
        object.__setattr__(self, "path_xy_m", xy)
        object.__setattr__(self, "path_s_m", s)


def nominal_progress_m(v0_mps: float, desired_mps: float, t_s: np.ndarray, goal_m: float) -> np.ndarray:
    """(T,) [m] the risk-ignorant driver's distance at each of the log's times: v -> desired at
    ``NOMINAL_ACCEL_MPS2`` (up or down), trapezoidal, capped at ``goal_m``."""
    dt = np.diff(t_s)
    s, v = np.zeros(t_s.shape[0]), float(v0_mps)
    for k, step in enumerate(dt, start=1):
        v_next = v + float(np.clip(desired_mps - v, -NOMINAL_ACCEL_MPS2 * step, NOMINAL_ACCEL_MPS2 * step))
        s[k] = s[k - 1] + 0.5 * (v + v_next) * step
        v = v_next
    return np.minimum(s, goal_m)


def standing_clear(log: EpisodeLog, ref: EgoReference) -> np.ndarray:
    """(T,) bool: the ego stands (speed < ``STANDING_SPEED_MPS``) and its way is clear of every agent it sees."""
    speed = np.linalg.norm(log.ego_vel_mps, axis=1)  # (T,)
    standing = speed < STANDING_SPEED_MPS
    out = np.zeros(log.num_steps, bool)
    taus = np.arange(0.0, CLEAR_LOOKAHEAD_S + 1e-9, _PREDICTION_STEP_S)  # (K,)
    reach = 0.5 * log.ego_width_m + 0.5 * np.hypot(log.agent_length_m, log.agent_width_m) + CLEAR_MARGIN_M  # (A,)
    for t in np.flatnonzero(standing):
        seen = log.agent_visible[:, t]  # (A,)
        window = (ref.path_s_m >= log.ego_s_m[t]) & (ref.path_s_m <= log.ego_s_m[t] + CLEAR_AHEAD_M)
        corridor = ref.path_xy_m[window]  # (W, 2)
        if not seen.any() or corridor.shape[0] == 0:
            out[t] = True
            continue
        future = (log.agent_xy_m[seen, t][:, None, :]
                  + taus[None, :, None] * log.agent_vel_mps[seen, t][:, None, :])  # (a, K, 2)
        gap = np.linalg.norm(future[:, :, None, :] - corridor[None, None], axis=-1).min(axis=(1, 2))  # (a,)
        out[t] = bool(np.all(gap > reach[seen]))
    return standing & out


def longest_run_s(flags: np.ndarray, dt_s: float) -> float:
    """[s] the longest run of True steps."""
    best = run = 0
    for flag in flags:
        run = run + 1 if flag else 0
        best = max(best, run)
    return best * dt_s


def episode_nominal_progress_m(log: EpisodeLog, ref: EgoReference) -> float:
    """[m] the nominal progress over the episode's time (``nominal_progress_m`` from its first speed)."""
    goal = max(log.goal_s_m - float(log.ego_s_m[0]), 0.0)
    v0 = float(np.linalg.norm(log.ego_vel_mps[0]))
    return float(nominal_progress_m(v0, ref.desired_speed_mps, log.t_s, goal)[-1])
