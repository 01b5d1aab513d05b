"""Risk models behind one registry: what fills the time-indexed risk ``R(s, t)`` along the ego's path.

A planner names the risk model it uses (``none`` for NOAP, SRQ-P and OPBP; a learned predictor for
O-Risk and Ours); the protocols ask it once per planning step, after perception and before planning
(observe -> estimate risk -> plan). A model sees only what the ego perceives (``RiskQuery``), never
hidden agents' true tracks.

To add a model: subclass ``RiskModel`` in a module of ``risk/``, decorate it with
``@register_risk_model("name")`` and add the module to ``BUILTIN_RISK_MODELS``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from scenarios.model import RoadMap
from scenarios.registry import Registry
from scenarios.visibility import FovConfig


@dataclass(frozen=True, eq=False)
class PathRisk:
    """Risk along the ego's path over the planning horizon, ``R(s, t)``.

    Attributes:
        s_m: (M,) float64 [m] strictly increasing arc lengths along the path.
        t_s: (K,) float64 [s] horizon times after now (step k at ``t_s[k - 1]``).
        values: (K, M) float64 [-] risk >= 0; row k - 1 is ``R(s, t_k)``.
    """

    s_m: np.ndarray
    t_s: np.ndarray
    values: np.ndarray

    def __post_init__(self) -> None:
        s = np.array(self.s_m, np.float64)
        t = np.array(self.t_s, np.float64)
        values = np.array(self.values, np.float64)
        if s.ndim != 1 or (s.size > 1 and np.any(np.diff(s) <= 0)):
            raise ValueError(f"PathRisk.s_m: expected strictly increasing (M,), got shape {s.shape}")
        if t.ndim != 1:
            raise ValueError(f"PathRisk.t_s: expected (K,), got shape {t.shape}")
        if values.shape != (t.size, s.size):
            raise ValueError(f"PathRisk.values: expected (K={t.size}, M={s.size}), got {values.shape}")
        if not np.all(np.isfinite(values)) or np.any(values < 0):
            raise ValueError("PathRisk.values: must be finite and >= 0")
        for name, array in (("s_m", s), ("t_s", t), ("values", values)):
            array.flags.writeable = False
            object.__setattr__(self, name, array)

    @property
    def num_steps(self) -> int:
        return int(self.t_s.shape[0])

    def at(self, s_m: np.ndarray) -> np.ndarray:
        """(K, N) risk at arc lengths ``s_m`` (N,) for every horizon step (linear in s, held outside)."""
        s = np.asarray(s_m, np.float64)
        return np.stack([np.interp(s, self.s_m, row) for row in self.values])


@dataclass(frozen=True, eq=False)
class RiskQuery:
    """What a risk model may use at one planning instant (all in world coordinates).

    Attributes:
        scenario_id: for error messages.
        t_s: [s] time of the step.
        path_xy_m: (P, 2) float64 [m] the ego's reference path; ``path_s_m`` (P,) its arc lengths.
        s_now_m: [m] ego arc length now; ``speed_mps`` [m/s] its speed.
        ego_xy_m: (2,) float64 [m]; ``ego_yaw_rad`` [rad].
        horizon_t_s: (K,) float64 [s] horizon times the risk is wanted at.
        fov_angles_rad: (R,) float64 [rad] absolute ray angles; ``fov_distance_m`` (R,) first hits.
        road_map: the static map.
        fov_config: the sensor model the rays come from (a learned model refuses one it was not trained for).
    """

    scenario_id: str
    t_s: float
    path_xy_m: np.ndarray
    path_s_m: np.ndarray
    s_now_m: float
    speed_mps: float
    ego_xy_m: np.ndarray
    ego_yaw_rad: float
    horizon_t_s: np.ndarray
    fov_angles_rad: np.ndarray
    fov_distance_m: np.ndarray
    road_map: RoadMap
    fov_config: FovConfig | None = None


class RiskModel(ABC):
    """A source of ``R(s, t)``; ``reset`` forgets a previous episode (e.g. a cached map encoding)."""

    name: str = ""

    def reset(self) -> None:  # noqa: B027 (most models keep nothing between episodes)
        """Forget the previous episode."""

    def check_run_config(self, run_config: Any) -> None:  # noqa: B027 (most models take every config)
        """Raise ValueError when the model cannot serve under ``run_config`` (``sim.config.RunConfig``),
        e.g. a sensor a learned model was not trained for; checked before a sweep runs anything."""

    @abstractmethod
    def predict(self, query: RiskQuery) -> PathRisk | None:
        """The risk along the path, or None when the model adds no risk term."""


# modules of risk/ that register models: the learned predictors and the diagnostic oracles
BUILTIN_RISK_MODELS: tuple[str, ...] = ("risk.learned", "risk.oracle")
RISK_MODELS: Registry[Callable[[], RiskModel]] = Registry("risk model", modules=BUILTIN_RISK_MODELS, casefold=True)


def _named(key: str, cls: type[RiskModel]) -> type[RiskModel]:
    cls.name = key
    return cls


def register_risk_model(name: str) -> Callable[[type[RiskModel]], type[RiskModel]]:
    """Class decorator: make a risk model available under ``name`` (refuses duplicates)."""
    return RISK_MODELS.decorator(name, _named)


def make_risk_model(name: str) -> RiskModel:
    """A new risk model ``name``; unknown names raise KeyError listing the known ones."""
    return RISK_MODELS.lookup(name)()


@register_risk_model("none")
class NoRisk(RiskModel):
    """No risk term: the planner relies on what it sees (NOAP) or on its own reasoning (SRQ-P, OPBP)."""

    def predict(self, query: RiskQuery) -> PathRisk | None:
        return None
