"""The episode log: what one (scenario, method, protocol, seed) run did, step by step.

Both protocols fill the same ``EpisodeLog`` (DESIGN.md sections 5 and 6): the open-loop log replay
and the SUMO closed loop. Metrics (``results.metrics``) are pure functions of it, so both protocols
are scored by the same code.

Dimension letters (DESIGN.md section 3): T time steps, A other agents. Positions are box centres in
metres in the scenario frame, yaw is radians counter-clockwise from +x, velocities are vectors in
the scenario frame. Agent states where ``agent_valid`` is False are ignored and may hold NaN.

Construction validates and raises ``ValueError`` that names the bad field (and agent / step).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

PROTOCOLS = ("open_loop", "closed_loop")
"""Known protocol names: the paper's log replay and the libsumo closed loop."""

DT_REL_TOL = 1e-6  # [-] allowed relative deviation of a step from the mean step (float clock noise)


def _array(obj: Any, name: str, dtype: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """Converts field ``name`` to a read-only array of ``dtype`` and checks its shape."""
    value = getattr(obj, name)
    try:
        array = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as error:
        raise ValueError(f"EpisodeLog.{name}: cannot convert to {np.dtype(dtype).name}: {error}") from None
    if np.dtype(dtype) == np.bool_ and np.asarray(value).dtype.kind not in "bui":
        raise ValueError(f"EpisodeLog.{name}: expected a bool array, got dtype {np.asarray(value).dtype}")
    if array.ndim != len(shape) or any(
            want is not None and want != got for want, got in zip(shape, array.shape, strict=True)):
        want = "(" + ", ".join("?" if w is None else str(w) for w in shape) + ")"
        raise ValueError(f"EpisodeLog.{name}: expected shape {want}, got {array.shape}")
    array.setflags(write=False)
    object.__setattr__(obj, name, array)
    return array


def _require_finite(name: str, array: np.ndarray) -> None:
    bad = ~np.isfinite(array)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"EpisodeLog.{name}: non-finite value {array[index]} at index {index}")


def _scalar(obj: Any, name: str, positive: bool) -> float:
    value = getattr(obj, name)
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"EpisodeLog.{name}: expected a number, got {value!r}") from None
    if not np.isfinite(number) or (positive and number <= 0):
        raise ValueError(f"EpisodeLog.{name}: expected a finite{' positive' if positive else ''} number, "
                         f"got {number}")
    object.__setattr__(obj, name, number)
    return number


@dataclass(frozen=True, eq=False)
class EpisodeLog:
    """One episode, step by step: ego, other agents, planner and ground-truth risk.

    Attributes:
        scenario_id: id of the scene (WOMD scenario id or synthetic scene name).
        method: planner name (``NOAP``, ``O-Risk``, ``SRQ-P``, ``OPBP``, ``Ours``, ...).
        protocol: one of ``PROTOCOLS`` (``open_loop`` log replay, ``closed_loop`` SUMO).
        seed: random seed of the episode.
        t_s: (T,) float64 [s], step times, strictly increasing with a uniform step (T >= 2).
        ego_xy_m: (T, 2) float64 [m], ego box centre.
        ego_yaw_rad: (T,) float64 [rad], ego heading, CCW from +x.
        ego_vel_mps: (T, 2) float64 [m/s], ego velocity vector.
        ego_s_m: (T,) float64 [m], ego arc length along its fixed reference path.
        ego_length_m: [m] ego box length (> 0).
        ego_width_m: [m] ego box width (> 0).
        goal_s_m: [m] arc length of the goal along the reference path.
        agent_ids: (A,) int64, ids of the other agents (unique).
        agent_xy_m: (A, T, 2) float64 [m], agent box centres (any value where not valid).
        agent_yaw_rad: (A, T) float64 [rad], agent headings, CCW from +x.
        agent_vel_mps: (A, T, 2) float64 [m/s], agent velocity vectors.
        agent_length_m: (A,) float64 [m], agent box lengths (> 0).
        agent_width_m: (A,) float64 [m], agent box widths (> 0).
        agent_valid: (A, T) bool, agent exists (in the log / in SUMO) at that step.
        agent_visible: (A, T) bool, agent perceived by the ego at that step (implies valid).
        agent_hidden: (A,) bool, the occluded agent(s) of interest (logged or generated hidden agents).
        planner_ok: (T,) bool, the planner returned a feasible plan at that step.
        solve_time_s: (T,) float64 [s], planner wall time per step (>= 0; NaN where not measured).
        risk_at_ego: (T,) float64 [-], ground-truth unified risk at the ego position, in [0, 1]: the
            static field, or the time slice of that step under ``field_kind = "time"``
            (``risk.labels.ground_truth_risk``).
        risk_static_at_ego: None, or (T,) float64 [-], the static ground-truth field (one (H, W) map
            over the horizon) at the ego position, in [0, 1]; the secondary Risk Score reads it.
    """

    scenario_id: str
    method: str
    protocol: str
    seed: int
    t_s: np.ndarray
    ego_xy_m: np.ndarray
    ego_yaw_rad: np.ndarray
    ego_vel_mps: np.ndarray
    ego_s_m: np.ndarray
    ego_length_m: float
    ego_width_m: float
    goal_s_m: float
    agent_ids: np.ndarray
    agent_xy_m: np.ndarray
    agent_yaw_rad: np.ndarray
    agent_vel_mps: np.ndarray
    agent_length_m: np.ndarray
    agent_width_m: np.ndarray
    agent_valid: np.ndarray
    agent_visible: np.ndarray
    agent_hidden: np.ndarray
    planner_ok: np.ndarray
    solve_time_s: np.ndarray
    risk_at_ego: np.ndarray
    risk_static_at_ego: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("scenario_id", "method", "protocol"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ValueError(f"EpisodeLog.{name}: expected a non-empty string, got {value!r}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"EpisodeLog.protocol: unknown protocol {self.protocol!r}, known: {PROTOCOLS}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ValueError(f"EpisodeLog.seed: expected an int, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))

        # 1. Time axis: strictly increasing, uniform step.
        t_s = _array(self, "t_s", np.float64, (None,))
        num_steps = t_s.shape[0]
        if num_steps < 2:
            raise ValueError(f"EpisodeLog.t_s: needs at least 2 steps, got {num_steps}")
        _require_finite("t_s", t_s)
        steps_s = np.diff(t_s)
        if (steps_s <= 0).any():
            step = int(np.flatnonzero(steps_s <= 0)[0])
            raise ValueError(f"EpisodeLog.t_s: not strictly increasing at step {step + 1} "
                             f"({t_s[step]} -> {t_s[step + 1]})")
        mean_step_s = (t_s[-1] - t_s[0]) / (num_steps - 1)
        off = np.abs(steps_s - mean_step_s) > DT_REL_TOL * mean_step_s
        if off.any():
            step = int(np.flatnonzero(off)[0])
            raise ValueError(f"EpisodeLog.t_s: non-uniform step {steps_s[step]} s at step {step + 1} "
                             f"(mean step {mean_step_s} s)")

        # 2. Ego.
        for name, shape in (("ego_xy_m", (num_steps, 2)), ("ego_yaw_rad", (num_steps,)),
                            ("ego_vel_mps", (num_steps, 2)), ("ego_s_m", (num_steps,))):
            _require_finite(name, _array(self, name, np.float64, shape))
        _scalar(self, "ego_length_m", positive=True)
        _scalar(self, "ego_width_m", positive=True)
        _scalar(self, "goal_s_m", positive=False)

        # 3. Other agents: finite states wherever valid.
        ids = _array(self, "agent_ids", np.int64, (None,))
        num_agents = ids.shape[0]
        if len(np.unique(ids)) != num_agents:
            values, counts = np.unique(ids, return_counts=True)
            raise ValueError(f"EpisodeLog.agent_ids: duplicate id(s) {values[counts > 1].tolist()}")
        valid = _array(self, "agent_valid", np.bool_, (num_agents, num_steps))
        visible = _array(self, "agent_visible", np.bool_, (num_agents, num_steps))
        _array(self, "agent_hidden", np.bool_, (num_agents,))
        for name, shape in (("agent_xy_m", (num_agents, num_steps, 2)),
                            ("agent_yaw_rad", (num_agents, num_steps)),
                            ("agent_vel_mps", (num_agents, num_steps, 2))):
            array = _array(self, name, np.float64, shape)
            finite = np.isfinite(array) if array.ndim == 2 else np.isfinite(array).all(axis=-1)
            bad = valid & ~finite
            if bad.any():
                agent, step = (int(v) for v in np.argwhere(bad)[0])
                raise ValueError(f"EpisodeLog.{name}: agent {int(ids[agent])} step {step}: "
                                 "non-finite value where agent_valid is True")
        for name in ("agent_length_m", "agent_width_m"):
            size = _array(self, name, np.float64, (num_agents,))
            bad = ~(np.isfinite(size) & (size > 0))
            if bad.any():
                agent = int(np.flatnonzero(bad)[0])
                raise ValueError(f"EpisodeLog.{name}: agent {int(ids[agent])}: expected a finite positive "
                                 f"size, got {size[agent]}")
        seen_not_valid = visible & ~valid
        if seen_not_valid.any():
            agent, step = (int(v) for v in np.argwhere(seen_not_valid)[0])
            raise ValueError(f"EpisodeLog.agent_visible: agent {int(ids[agent])} step {step}: visible but "
                             "not valid")

        # 4. Planner and risk.
        _array(self, "planner_ok", np.bool_, (num_steps,))
        solve_time_s = _array(self, "solve_time_s", np.float64, (num_steps,))
        bad = np.isinf(solve_time_s) | (solve_time_s < 0)
        if bad.any():
            step = int(np.flatnonzero(bad)[0])
            raise ValueError(f"EpisodeLog.solve_time_s: step {step}: expected >= 0 or NaN, "
                             f"got {solve_time_s[step]}")
        for name in ("risk_at_ego", "risk_static_at_ego"):
            if getattr(self, name) is None and name == "risk_static_at_ego":
                continue
            risk = _array(self, name, np.float64, (num_steps,))
            bad = ~(np.isfinite(risk) & (risk >= 0) & (risk <= 1))
            if bad.any():
                step = int(np.flatnonzero(bad)[0])
                raise ValueError(f"EpisodeLog.{name}: step {step}: expected a value in [0, 1], "
                                 f"got {risk[step]}")

    @property
    def num_steps(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.agent_ids.shape[0])

    @property
    def dt_s(self) -> float:
        """[s] the uniform step of ``t_s``."""
        return float((self.t_s[-1] - self.t_s[0]) / (self.num_steps - 1))

    @property
    def duration_s(self) -> float:
        """[s] time from the first to the last step."""
        return float(self.t_s[-1] - self.t_s[0])

    @cached_property
    def speed_mps(self) -> np.ndarray:
        """(T,) float64 [m/s], ego speed (norm of ``ego_vel_mps``)."""
        return _read_only(np.hypot(self.ego_vel_mps[:, 0], self.ego_vel_mps[:, 1]))

    @cached_property
    def accel_mps2(self) -> np.ndarray:
        """(T,) float64 [m/s^2], ego longitudinal acceleration, d speed / dt.

        Second-order finite differences (``np.gradient``, one-sided second order at the ends when
        T >= 3), so a quadratic speed profile gives its exact linear acceleration.
        """
        return _read_only(_derivative(self.speed_mps, self.dt_s))

    @cached_property
    def jerk_mps3(self) -> np.ndarray:
        """(T,) float64 [m/s^3], ego longitudinal jerk, d accel / dt (same differences as ``accel_mps2``)."""
        return _read_only(_derivative(self.accel_mps2, self.dt_s))


def _derivative(values: np.ndarray, dt_s: float) -> np.ndarray:
    """(T,) time derivative of (T,) uniformly sampled values."""
    edge_order = 2 if values.shape[0] >= 3 else 1
    return np.gradient(values, dt_s, edge_order=edge_order)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array
