"""Risk-aware speed optimizer along a fixed reference path (paper, Method, "Driving Strategy").

The planner owns the geometry; this module sees only numbers along the path's arc length ``s``.
Over K steps of ``dt_s`` it chooses the speeds ``v_1..v_K`` minimising the paper's cost

    C = w1 * sum_i (v_i - v_{i-1})^2          C_smooth (v_0 is the current speed)
      + w2 * sum_i (s_i - s_des_i)^2          C_reach: (d_i - d_desired)^2
      + w3 * sum_i R(s_i, t_i) * v_i^2        C_risk: occlusion risk along the path at step time t_i
      + w4 * sum_i exp(-d_i / L)              C_collision: d_i = obstacle_s_i - s_i - margin, nearest
                                              visible obstacle ahead at step i (none: no term)

subject to 0 <= v_i <= min(v_max, speed limit_i), a_min <= (v_i - v_{i-1}) / dt <= a_max and
s_i <= min(path end, stop line_i). Positions follow the trapezoidal rule
``s_i = s_{i-1} + dt (v_{i-1} + v_i) / 2`` (exact for piecewise-constant acceleration), so the problem in
x = [v_1..v_K, s_1..s_K] is a sparse QP except for R(s, t) and exp(-d). Those are handled by sequential
convexification: each SQP iteration evaluates R_i = R(s_i, t_i) at the linearisation point's positions
and replaces exp(-d) by its second-order expansion there (convex, since exp is convex), then solves the
QP with OSQP. Its fixed point treats R as given at the plan's positions (the slope dR/ds is not optimised
over). ``OptimizerConfig.risk_cost = "presence"`` replaces C_risk by sum_i R(s_i, t_i), linearised in s
(a diagnostic outside the paper; the default is the paper's term).

Freezing R at the linearisation point can make plain SQP oscillate: a plan that stops short of a risky
stretch sees no risk at its positions, so the next QP drives through it, which sees the risk again, and
so on. With risk in the cost the loop is therefore safeguarded by a trust region on the positions
(|s_i - s_bar_i| <= Delta, written into the position rows' bounds, so the QP's structure is unchanged):
an iterate whose exact cost C (R at its own positions, exact exp) is not below the best so far is
rejected and Delta shrinks; an accepted one becomes the new linearisation point. The returned plan is
the iterate of lowest exact cost, and in a warm-started solve that includes the previous plan shifted by
one step when it is still within every bound. Without risk the loop is plain SQP, as it always was.

The QP structure (sparsity of P and A, and how their numbers follow from a parameter vector) is built
once with CasADi; one ``osqp.OSQP`` object is set up once; each solve only evaluates the numbers into
preallocated buffers, updates OSQP and solves warm-started from the previous plan shifted by one step.
casadi and osqp are imported lazily, inside :class:`SpeedOptimizer`, so ``import sim`` stays light.

Reach target (d_desired): with ``desired_speed_mps``, ``s_des_i`` is where the ego would be if it went
from its current speed to the desired speed at ``reach_accel_mps2`` / ``reach_decel_mps2``, never above
the speed bound; any target is capped at the hard position bound (path end, stop line).

Obstacles are yielded to: the convex collision term keeps the ego behind an obstacle's arc length; it
cannot choose to pass ahead of a crossing one.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import sim.timing as timing
from scenarios.bounds import bounded, check_bounds
from scenarios.geometry import compiled_kernels

__all__ = ["PRESETS", "STATUSES", "OptimizerConfig", "QpData", "SpeedOptimizer", "SpeedProblem",
           "SpeedSolution", "braking_speeds"]

CASADI_COMPILE_ENV = "RISKMAP_CASADI_COMPILE"  # "1": the QP's CasADi Functions as gcc-compiled code (cached)
_COMPILE_FLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")  # no fused multiply-adds: the interpreter's numbers


def compiled_function(function: Any) -> Any:
    """``function`` (a CasADi Function) as C compiled by gcc, or itself.

    Under ``RISKMAP_CASADI_COMPILE=1`` where a C compiler is on the PATH: the generated C source, compiled with
    ``_COMPILE_FLAGS`` into ``$RISKMAP_CACHE_DIR/casadi/<sha256 of source, flags, compiler>.so`` once (about 3 s per
    Function, 11 s for a SpeedOptimizer's four) and loaded from there later. Its outputs are bitwise those of
    CasADi's interpreter (IEEE operations in the same order, none fused: tests/sim/test_optimizer_compiled.py);
    what it saves is the interpreter's dispatch, about 35 us of a K = 80 solve. Off by default: a cold cache
    costs seconds per optimizer configuration.
    """
    import os
    import shutil

    if os.environ.get(CASADI_COMPILE_ENV, "").strip() != "1":
        return function
    compiler = shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        return function
    return _load_compiled(function, compiler)


def _load_compiled(function: Any, compiler: str) -> Any:
    import hashlib
    import os
    import subprocess
    import tempfile
    from pathlib import Path

    import casadi as ca

    from scenarios.provenance import cache_path

    name = function.name()
    generator = ca.CodeGenerator(name + ".c")
    generator.add(function)
    source = generator.dump()
    key = hashlib.sha256("\0".join([source, *_COMPILE_FLAGS, compiler, ca.__version__]).encode()).hexdigest()[:32]
    library = cache_path("casadi") / f"{name}-{key}.so"
    if not library.exists():
        library.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=library.parent) as scratch:
            c_file, built = Path(scratch) / f"{name}.c", Path(scratch) / library.name
            c_file.write_text(source)
            done = subprocess.run([compiler, *_COMPILE_FLAGS, str(c_file), "-o", str(built), "-lm"],
                                  capture_output=True, text=True)
            if done.returncode != 0:
                return function  # a compiler that fails here: the interpreter gives the same numbers
            os.replace(built, library)  # whole or absent: workers compiling the same source race harmlessly
    return ca.external(name, str(library))


SOLVED = "solved"
SOLVED_INACCURATE = "solved_inaccurate"
FALLBACK_INFEASIBLE = "fallback_infeasible"
FALLBACK_FAILED = "fallback_failed"
FALLBACK_NONFINITE = "fallback_nonfinite"
FALLBACK_BOUNDS = "fallback_bounds"
STATUSES = (SOLVED, SOLVED_INACCURATE, FALLBACK_INFEASIBLE, FALLBACK_FAILED, FALLBACK_NONFINITE,
            FALLBACK_BOUNDS)

_FAR_M = 1.0e9  # [m] stand-in arc length for "no obstacle": exp(-d) underflows to exactly 0
_INF = 1.0e30  # OSQP_INFTY
_BRAKE_SLACK_M = 1.0e-3  # [m] room left past the hard-braking position when a bound is relaxed to it
RISK_COSTS = ("speed", "presence")  # OptimizerConfig.risk_cost: the paper's sum R v^2, or sum R (being there)
RISK_SLOPE_HALF_WIDTH_M = 0.5  # [m] half the span of the central difference dR/ds (risk grids are ~1 m)


_ACCEL_WHY = "a car brakes at about 1 g (9.8 m/s^2) on dry asphalt; 15 leaves room and refuses a sign or unit slip"


@dataclass(frozen=True)
class OptimizerConfig:
    """Speed optimizer settings: horizon, vehicle limits, cost weights (paper w1..w4), OSQP tolerances.

    The paper gives no weights. The defaults make every term of C dimensionless and put them on one
    scale at urban magnitudes (v about 10 m/s, dt = 0.1 s, K = 40 steps); per horizon step:

    - ``w_smooth`` = 50 /(m/s)^2: a speed change dv = a dt costs 50 (a dt)^2 = 0.5 a^2, so accelerating
      at 2 m/s^2 costs 2 a step and hard braking at 6 m/s^2 costs 18; smooth profiles are cheap and
      abrupt ones are not, without making braking for a real hazard too costly.
    - ``w_reach`` = 0.1 /m^2: lagging the reach target by 5 m costs 2.5 a step and by 20 m costs 40. It
      is the weakest term, so progress gives way to risk and obstacles, yet it is strong enough that,
      when nothing else costs, the ego gets within a few tenths of a metre of the target.
    - ``w_risk`` = 2 /(m/s)^2: full risk (R = 1) at 10 m/s costs 200 a step, as much as lagging the
      target by about 45 m; R = 0.05 at 10 m/s costs 10, as much as a 4.5 m/s^2 deceleration. A risk
      near 1 therefore stops the ego, one of 0.1-0.3 (what the learned maps predict near conflicts)
      takes off several m/s, and R < 0.01 barely matters (R is in [0, 1], the label normalisation).
      Chosen, not assumed (issue 18), with ``riskmap tune w-risk`` (``sim.engine.tuning``): on 40
      occlusion-critical validation scenes (seed 200, disjoint from every evaluation corpus and the
      training pool), the grid 0.25 / 0.5 / 1 / 2 / 5 / 15 for Ours with the shipped 1,000-scene
      checkpoints; criterion: the highest mean hidden-agent TTC_min (capped at 10 s) among the weights
      that keep >= 90 % of NOAP's progress; 2 won (96 % of the progress; 5 keeps 86 %). The sweep:
      ``risk/checkpoints/w_risk_selection.json``.
    - ``w_collision`` = 50 (with L = 1 m and a 2 m margin): at the margin (d = 0) it costs 50 a step, as
      much as full risk at 10 m/s, and it grows by e per metre inside it, so no reach or comfort gain
      pays for closing in; 4 m outside the margin it costs under 1, so far obstacles do not slow the ego.

    Attributes:
        horizon_steps: K, number of planned steps after now [-].
        dt_s: step length [s].
        v_max_mps: speed cap on top of the problem's speed limit [m/s].
        a_min_mps2: hardest braking, < 0 [m/s^2].
        a_max_mps2: strongest acceleration, > 0 [m/s^2].
        a_comfort_mps2: comfortable braking of the fallback profile, in [a_min, 0) [m/s^2].
        reach_accel_mps2: acceleration that builds the reach target from a desired speed, > 0 [m/s^2].
        reach_decel_mps2: deceleration that builds the reach target from a desired speed, < 0 [m/s^2].
        w_smooth: w1, weight of sum (v_{i+1} - v_i)^2 [1/(m/s)^2].
        w_reach: w2, weight of sum (d_i - d_desired)^2 [1/m^2].
        w_risk: w3, weight of sum R_i v_i^2 [1/(m/s)^2] (of sum R_i [-] with ``risk_cost`` "presence").
        risk_cost: ``speed``, the paper's C_risk = sum R_i v_i^2 (slow down where the risk is), or
            ``presence``, sum R(s_i, t_i) (do not be where the risk is, at any speed; linearised in s at
            each SQP iterate, under the same trust region). Not in the paper: a diagnostic for its
            cost's shape, since under ``speed`` a stopped ego pays nothing for standing in the risk.
        w_collision: w4, weight of sum exp(-d_t / collision_scale_m) [-].
        collision_scale_m: L, the length that d is measured in: exp(-d / L) [m].
        collision_exponent_max: cap on -d / L where the SQP expands exp(-d / L); beyond it the expansion
            at the cap is used, which keeps the QP well scaled far past an obstacle [-].
        safety_margin_m: margin subtracted from an obstacle's arc length before d is measured [m].
        sqp_iterations: maximum number of convexify-and-solve iterations per warm-started solve [-].
        sqp_iterations_cold: the same for a solve with no previous plan to start from, whose first
            linearisation point (constant speed) is usually far from the answer [-].
        sqp_tol_m: stop iterating once no position moved more than this between iterations, or once
            the trust region is smaller than this [m].
        sqp_cost_rtol: with risk, stop iterating once an iterate changes the exact cost by no more than
            this fraction of the best one: OSQP's relative tolerance, below which cost differences are
            solver noise [-].
        trust_region_m: trust-region radius Delta on |s_i - s_bar_i| for problems with risk, from the
            second QP of a solve on: about what the ego covers in 1 s at 10 m/s, and of the size of the
            features of a risk profile along the path (a 0.5 m-cell map smoothed over metres) [m].
        trust_region_shrink: after a rejected iterate Delta becomes this times the smaller of Delta and
            the rejected step, in (0, 1); 0.25 settled the band and bump cases in the fewest iterations
            of {0.25, 0.5} [-].
        eps_abs: OSQP absolute tolerance [-].
        eps_rel: OSQP relative tolerance [-].
        max_iter: OSQP iteration cap per QP [-].
        adaptive_rho_interval: OSQP iterations between step-size updates; fixed (not OSQP's timing-based
            0) so that solves are deterministic [-].
        check_dualgap: OSQP 1.x's extra duality-gap termination test; off, as in OSQP 0.6, it stops
            degenerate QPs (stopped at a bound) in about half the iterations [-].
        bound_tol_mps: speed-bound violation accepted after a solve [m/s].
        bound_tol_mps2: acceleration-bound violation accepted after a solve [m/s^2].
        bound_tol_m: position-bound violation accepted after a solve [m].
        warm_start: start each solve from the previous plan shifted by one step [-].
    """

    horizon_steps: int = bounded(40, low=1, high=400, why="at most 40 s at 0.1 s, 10x the default: the QP's "
                                 "matrices grow with K^2 and each step's risk query with K (100000 reached 2.2 GB "
                                 "without finishing a step)")
    dt_s: float = bounded(0.1, low=0.0, high=1.0, low_open=True, why="a step of the plan; above 1 s a QP step skips "
                          "whole conflicts at urban speeds")
    v_max_mps: float = bounded(25.0, low=0.0, high=70.0, low_open=True, why="70 m/s = 252 km/h, above any road's limit")
    a_min_mps2: float = bounded(-6.0, low=-15.0, high=0.0, high_open=True, why=_ACCEL_WHY)
    a_max_mps2: float = bounded(2.5, low=0.0, high=15.0, low_open=True, why=_ACCEL_WHY)
    a_comfort_mps2: float = bounded(-3.0, low=-15.0, high=0.0, high_open=True, why=_ACCEL_WHY)
    reach_accel_mps2: float = bounded(1.5, low=0.0, high=15.0, low_open=True, why=_ACCEL_WHY)
    reach_decel_mps2: float = bounded(-2.0, low=-15.0, high=0.0, high_open=True, why=_ACCEL_WHY)
    w_smooth: float = bounded(50.0, low=0.0, high=1e6, why="a cost weight; above 1e6 the QP is badly scaled at "
                              "OSQP's 1e-4 tolerances")
    w_reach: float = bounded(0.1, low=0.0, high=1e6, why="a cost weight; above 1e6 the QP is badly scaled")
    w_risk: float = bounded(2.0, low=0.0, high=1e6, why="a cost weight; above 1e6 the QP is badly scaled")
    risk_cost: str = "speed"
    w_collision: float = bounded(50.0, low=0.0, high=1e6, why="a cost weight; above 1e6 the QP is badly scaled")
    collision_scale_m: float = bounded(1.0, low=0.0, high=100.0, low_open=True, why="a length of the "
                                       "collision term; beyond 100 m every obstacle costs the same")
    collision_exponent_max: float = bounded(5.0, low=0.0, high=700.0, why="exp(700) is near float64's "
                                            "largest number (exp(709.8))")
    safety_margin_m: float = bounded(2.0, low=0.0, high=50.0, why="a gap kept to obstacles; 50 m is beyond any "
                                     "urban headway")
    sqp_iterations: int = bounded(3, low=1, high=100, why="QPs per warm solve; each is a full OSQP solve")
    sqp_iterations_cold: int = bounded(10, low=1, high=200, why="QPs per cold solve; each is a full OSQP solve")
    sqp_tol_m: float = bounded(1e-3, low=0.0, high=10.0, low_open=True, why="a position tolerance, below a car")
    sqp_cost_rtol: float = bounded(1e-4, low=0.0, high=1.0, low_open=True, why="a relative tolerance")
    trust_region_m: float = bounded(10.0, low=0.0, high=1000.0, low_open=True, why="a radius on arc length; "
                                    "1 km is beyond any 40 s plan at urban speeds")
    trust_region_shrink: float = bounded(0.25, low=0.0, high=1.0, low_open=True, high_open=True,
                                         why="a shrink factor")
    eps_abs: float = bounded(1e-4, low=0.0, high=1.0, low_open=True, why="an OSQP tolerance")
    eps_rel: float = bounded(1e-4, low=0.0, high=1.0, low_open=True, why="an OSQP tolerance")
    max_iter: int = bounded(4000, low=1, high=1_000_000, why="OSQP iterations per QP; 1e6 already takes seconds "
                            "per step")
    adaptive_rho_interval: int = bounded(25, low=1, high=1_000_000, why="OSQP iterations, at most max_iter's bound")
    check_dualgap: bool = False
    bound_tol_mps: float = bounded(0.05, low=0.0, high=10.0, low_open=True, why="a tolerance, below the bounds' "
                                   "own scale")
    bound_tol_mps2: float = bounded(0.2, low=0.0, high=10.0, low_open=True, why="a tolerance, below the bounds' "
                                    "own scale")
    bound_tol_m: float = bounded(0.05, low=0.0, high=10.0, low_open=True, why="a tolerance, below a car")
    warm_start: bool = True

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.risk_cost not in RISK_COSTS:
            raise ValueError(f"OptimizerConfig.risk_cost: expected one of {RISK_COSTS}, got {self.risk_cost!r}")
        if self.a_comfort_mps2 < self.a_min_mps2:
            raise ValueError(f"OptimizerConfig.a_comfort_mps2 ({self.a_comfort_mps2}) is harder than "
                             f"a_min_mps2 ({self.a_min_mps2})")

    @staticmethod
    def preset(name: str) -> OptimizerConfig:
        """A named configuration (see :data:`PRESETS`); unknown names raise ValueError."""
        if name not in PRESETS:
            raise ValueError(f"unknown OptimizerConfig preset {name!r}; known: {sorted(PRESETS)}")
        return PRESETS[name]


PRESETS: dict[str, OptimizerConfig] = {
    "default": OptimizerConfig(),
    "long_horizon": OptimizerConfig(horizon_steps=80),
    "no_risk": OptimizerConfig(w_risk=0.0),
    "cautious": OptimizerConfig(w_risk=1.5, safety_margin_m=3.0, a_max_mps2=1.5),
}


@dataclass(frozen=True, eq=False)
class SpeedProblem:
    """One planning instant along the reference path, as numbers (the planner builds it).

    Horizon step k = 1..K is at time ``t_k = k * dt_s`` after now; array column ``k - 1`` belongs to it.
    Exactly one of ``desired_speed_mps`` and ``s_desired_m`` gives the reach target.

    Attributes:
        s0_m: ego arc length now [m].
        v0_mps: ego speed now, >= 0 [m/s].
        path_length_m: arc length where the reference path ends; the ego never plans past it [m].
        desired_speed_mps: cruise speed that builds the reach target, >= 0 [m/s], or None.
        s_desired_m: (K,) float64 [m] absolute reach target d_desired per step, or None.
        speed_limit_mps: () or (K,) float64 [m/s] hard speed limit per step (inf: none), >= 0.
        risk_s_m: (M,) float64 [m] strictly increasing arc lengths where the risk is sampled.
        risk_values: (M,) or (K, M) float64 [-] risk >= 0 at ``risk_s_m``: (M,) is R(s), the same at every
            step; (K, M) is time-indexed, row k - 1 being R(s, t_k) at horizon step k. Linearly
            interpolated in s, held constant outside; M = 0 means no risk.
        obstacle_s_m: (O, K) float64 [m] nearest arc length obstacle o occupies on the path at step k
            (NaN: not on the path), or None. Entries behind the ego's current arc length are ignored; per
            step the nearest remaining one enters the collision term.
        stop_s_m: (K,) float64 [m] hard do-not-pass arc length per step (NaN: none), or None.
    """

    s0_m: float
    v0_mps: float
    path_length_m: float
    desired_speed_mps: float | None = None
    s_desired_m: np.ndarray | None = None
    speed_limit_mps: np.ndarray | float = np.inf
    risk_s_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    risk_values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    obstacle_s_m: np.ndarray | None = None
    stop_s_m: np.ndarray | None = None
    _horizon_steps: int | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("s0_m", "v0_mps", "path_length_m"):
            value = _scalar(getattr(self, name), f"SpeedProblem.{name}")
            object.__setattr__(self, name, value)
        if self.v0_mps < 0:
            raise ValueError(f"SpeedProblem.v0_mps: must be >= 0, got {self.v0_mps}")
        if (self.desired_speed_mps is None) == (self.s_desired_m is None):
            raise ValueError("SpeedProblem: give exactly one of desired_speed_mps and s_desired_m")
        if self.desired_speed_mps is not None:
            value = _scalar(self.desired_speed_mps, "SpeedProblem.desired_speed_mps")
            if value < 0:
                raise ValueError(f"SpeedProblem.desired_speed_mps: must be >= 0, got {value}")
            object.__setattr__(self, "desired_speed_mps", value)
        lengths = {}
        if self.s_desired_m is not None:
            lengths["s_desired_m"] = _array(self, "s_desired_m", 1).shape[0]
        limit = _array(self, "speed_limit_mps", None, allow_inf=True)
        if limit.ndim > 1:
            raise ValueError(f"SpeedProblem.speed_limit_mps: expected a scalar or shape (K,), "
                             f"got {limit.shape}")
        if limit.ndim == 1:
            lengths["speed_limit_mps"] = limit.shape[0]
        if np.any(np.isnan(limit)) or np.any(limit < 0):
            raise ValueError("SpeedProblem.speed_limit_mps: must be >= 0 (inf for none), got NaN or < 0")
        risk_s = _array(self, "risk_s_m", 1)
        risk_values = _array(self, "risk_values", None)
        if risk_values.ndim not in (1, 2) or risk_values.shape[-1] != risk_s.shape[0]:
            raise ValueError(f"SpeedProblem.risk_values: expected shape (M,) or (K, M) with M = "
                             f"{risk_s.shape[0]} (the length of risk_s_m), got {risk_values.shape}")
        if risk_values.ndim == 2:
            lengths["risk_values"] = risk_values.shape[0]
        if risk_s.size > 1 and np.any(np.diff(risk_s) <= 0):
            bad = int(np.argmax(np.diff(risk_s) <= 0))
            raise ValueError(f"SpeedProblem.risk_s_m: must be strictly increasing, but element {bad + 1} "
                             f"({risk_s[bad + 1]}) follows {risk_s[bad]}")
        if np.any(risk_values < 0):
            bad = np.unravel_index(int(np.argmin(risk_values)), risk_values.shape)
            raise ValueError(f"SpeedProblem.risk_values: must be >= 0, got {risk_values[bad]} at index "
                             f"{tuple(int(i) for i in bad)}")
        if self.obstacle_s_m is not None:
            obstacles = _array(self, "obstacle_s_m", 2, allow_nan=True)
            lengths["obstacle_s_m"] = obstacles.shape[1]
        if self.stop_s_m is not None:
            lengths["stop_s_m"] = _array(self, "stop_s_m", 1, allow_nan=True).shape[0]
        if len(set(lengths.values())) > 1:
            raise ValueError(f"SpeedProblem: horizon lengths disagree: {lengths}")
        object.__setattr__(self, "_horizon_steps", int(next(iter(lengths.values()))) if lengths else None)

    def horizon_steps(self) -> int | None:
        """K implied by the per-step arrays, or None when every per-step input is a scalar."""
        return self._horizon_steps

    def risk_at(self, s_m: np.ndarray) -> np.ndarray:
        """R(s_k, t_k) at absolute arc lengths ``s_m`` (K,) [m], one per horizon step; (K,) float64 [-].

        With (M,) risk values every step reads the same R(s) (then ``s_m`` may have any shape); with
        (K, M) step k reads row k - 1. Zeros when there is no risk.
        """
        values, grid = self.risk_values, self.risk_s_m
        if values.ndim == 1:
            return np.interp(s_m, grid, values) if grid.size else np.zeros(np.shape(s_m))
        if np.shape(s_m) != (values.shape[0],):
            raise ValueError(f"SpeedProblem.risk_at: expected s_m of shape ({values.shape[0]},), got "
                             f"{np.shape(s_m)}")
        if grid.size < 2:
            return values[:, 0].copy() if grid.size else np.zeros(values.shape[0])
        kernels = compiled_kernels()
        if kernels is not None:  # the same numbers in one call (each SQP iteration reads R once or twice)
            return kernels.risk_rows(values, grid, np.ascontiguousarray(s_m, np.float64))
        # Linear interpolation per row, held constant outside the grid (as np.interp).
        j = np.clip(np.searchsorted(grid, s_m, side="right") - 1, 0, grid.size - 2)  # (K,) left node
        x_left = grid[j]
        w = np.clip((s_m - x_left) / (grid[j + 1] - x_left), 0.0, 1.0)  # (K,) in [0, 1]
        rows = np.arange(values.shape[0])
        left = values[rows, j]
        return left + w * (values[rows, j + 1] - left)

    def risk_slope_at(self, s_m: np.ndarray, half_width_m: float = RISK_SLOPE_HALF_WIDTH_M) -> np.ndarray:
        """(K,) [1/m] dR/ds at ``s_m`` (K,): the central difference over +-``half_width_m`` (the linear
        interpolation's slope is piecewise constant; the difference spans about one grid cell)."""
        s = np.asarray(s_m, np.float64)
        return (self.risk_at(s + half_width_m) - self.risk_at(s - half_width_m)) / (2.0 * half_width_m)


@dataclass(frozen=True, eq=False)
class SpeedSolution:
    """A planned speed profile over the horizon, or the fallback braking profile.

    Attributes:
        t_s: (K,) float64 [s] time of each step after now, ``k * dt_s``.
        s_m: (K,) float64 [m] absolute arc length at each step.
        v_mps: (K,) float64 [m/s] speed at each step, >= 0.
        a_mps2: (K,) float64 [m/s^2] acceleration over the step ending at ``t_s`` (v_k - v_{k-1}) / dt.
        status: one of :data:`STATUSES`; "fallback_*" means the braking profile was returned.
        ok: True when the profile is an optimizer solution that satisfies every bound.
        solve_time_s: wall time of the whole ``solve`` call [s].
        iterations: SQP iterations whose QP solution was finite and within every bound (with risk, the
            trust region may then still reject it) [-].
        admm_iterations: OSQP iterations summed over the SQP iterations [-].
        cost: the paper's cost C of the returned profile, with the exact exp term [-].
        iterate_costs: (iterations,) float64 [-] exact cost C of each QP iterate within every bound, in
            order, accepted or rejected by the trust region.
        best_iteration: which plan was returned: 1..iterations a QP iterate, 0 the previous plan shifted
            by one step (a warm-started solve with risk, when no iterate beat it), -1 the braking
            fallback [-].
        rejected_iterations: iterates the trust region rejected for not lowering the exact cost [-].
        trust_region_m: the trust-region radius when the loop ended; inf without risk [m].
    """

    t_s: np.ndarray
    s_m: np.ndarray
    v_mps: np.ndarray
    a_mps2: np.ndarray
    status: str
    ok: bool
    solve_time_s: float
    iterations: int
    admm_iterations: int
    cost: float
    iterate_costs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    best_iteration: int = -1
    rejected_iterations: int = 0
    trust_region_m: float = np.inf

    def __post_init__(self) -> None:
        shape = _shape(self.t_s)  # the optimizer builds one per step: checks without np.shape's overhead
        for name in ("s_m", "v_mps", "a_mps2"):
            if _shape(getattr(self, name)) != shape:
                raise ValueError(f"SpeedSolution.{name}: shape {np.shape(getattr(self, name))} differs from "
                                 f"t_s shape {shape}")
        if self.status not in STATUSES:
            raise ValueError(f"SpeedSolution.status: unknown status {self.status!r}")


@dataclass(frozen=True, eq=False)
class QpData:
    """The numbers of one QP ``min 0.5 x'Px + q'x  s.t.  l <= Ax <= u`` with x = [v_1..v_K, s_1..s_K - s0].

    Attributes:
        P: (2K, 2K) scipy.sparse.csc_matrix, upper triangle, fixed sparsity.
        q: (2K,) float64.
        A: (4K, 2K) scipy.sparse.csc_matrix, fixed sparsity; rows: dynamics, acceleration, speed, position.
        l: (4K,) float64 (-1e30 for none).
        u: (4K,) float64 (1e30 for none).
    """

    P: Any
    q: np.ndarray
    A: Any
    l: np.ndarray  # noqa: E741 (OSQP's name)
    u: np.ndarray


_OSQP_ALGEBRA: list[str] = []


def _osqp_algebra() -> str:
    """OSQP's default linear-algebra backend, found once per process: ``osqp.OSQP()`` looks for it on every call,
    trying to import the backends it lacks (CUDA, MKL) each time, a few ms per solver set up."""
    if not _OSQP_ALGEBRA:
        from osqp.interface import default_algebra

        _OSQP_ALGEBRA.append(default_algebra())
    return _OSQP_ALGEBRA[0]


class SpeedOptimizer:
    """The paper's risk-aware speed QP: structure built once with CasADi, solved with one OSQP object.

    Not thread-safe: it keeps the previous solution for warm starts. ``reset()`` forgets it.
    """

    def __init__(self, config: OptimizerConfig | None = None) -> None:
        self.config = OptimizerConfig() if config is None else config
        self._structure_builds = 0
        self._osqp_setups = 0
        self._build_structure()
        self._setup_osqp()
        self.reset()

    @property
    def structure_builds(self) -> int:
        """How many times the CasADi QP structure was built (1 for the optimizer's lifetime)."""
        return self._structure_builds

    @property
    def osqp_setups(self) -> int:
        """How many times an OSQP solver was set up (1 for the optimizer's lifetime)."""
        return self._osqp_setups

    def start_over(self) -> None:
        """Forget every problem solved before, as at construction: the previous solution and the OSQP solver's own
        state (its iterates, adapted step size and loaded matrices carry into the next solve otherwise), so that an
        optimizer kept across episodes solves the next one as a new optimizer would. The CasADi structure stays."""
        if self._rho_adapted or self._p_static_loaded:  # OSQP has solved since its set-up: set it up again
            self._setup_osqp()
        self.reset()

    def reset(self) -> None:
        """Forget the previous solution: the next solve starts cold."""
        self._prev_x: np.ndarray | None = None
        self._prev_y: np.ndarray | None = None
        self._prev_s0_m = 0.0

    # ----------------------------------------------------------------------------------------------------
    # Structure, built once.

    def _build_structure(self) -> None:
        """Symbolic QP in x = [v; s - s0] and three CasADi Functions that fill preallocated buffers.

        ``problem``: raw parameters -> reach target and position bound (once per solve);
        ``qp``: parameters -> the numbers of P, q, A, l, u (once per SQP iteration);
        ``profile``: candidate speeds -> clipped profile, bound checks and the exact cost (per iterate).
        """
        import casadi as ca
        import scipy.sparse as sp

        cfg = self.config
        k, dt, scale = cfg.horizon_steps, cfg.dt_s, cfg.collision_scale_m
        t = ca.DM(dt * np.arange(1, k + 1))  # (K,) [s]
        # Raw parameters, filled by _prepare and per iteration.
        v0, v_des, explicit, s0 = (ca.SX.sym(name) for name in ("v0", "v_des", "explicit", "s0"))
        s_des_given = ca.SX.sym("s_des_given", k)  # (K,) [m] relative reach target when explicit = 1
        risk = ca.SX.sym("risk", k)  # (K,) [-] R at the linearisation point (at the iterate in profile)
        risk_slope = ca.SX.sym("risk_slope", k)  # (K,) [1/m] dR/ds there (risk_cost "presence" only)
        s_bar = ca.SX.sym("s_bar", k)  # (K,) [m] relative linearisation point
        obstacle = ca.SX.sym("obstacle", k)  # (K,) [-] o' = (nearest obstacle_s - s0 - margin) / L
        v_up = ca.SX.sym("v_up", k)  # (K,) [m/s] speed bound
        s_up_given = ca.SX.sym("s_up_given", k)  # (K,) [m] relative: path end, stop line
        p = ca.vertcat(v0, v_des, explicit, s0, s_des_given, risk, risk_slope, s_bar, obstacle, v_up, s_up_given)
        # Derived per problem by the ``problem`` Function.
        s_des = ca.SX.sym("s_des", k)  # (K,) [m] relative reach target
        s_up = ca.SX.sym("s_up", k)  # (K,) [m] relative position bound
        derived = ca.vertcat(s_des, s_up)

        def trapezoid(speeds: Any) -> Any:
            """Relative positions of speeds (K,) after v0: s_i = s_{i-1} + dt (v_{i-1} + v_i) / 2."""
            return ca.cumsum(0.5 * dt * (ca.vertcat(v0, speeds[:-1]) + speeds))

        # Step 1: the reach target. From a desired speed: ramp from v0 at reach_accel / reach_decel, never
        # above the speed bound; either way never beyond the given position bound.
        # v_des clipped to [v0 + reach_decel t, v0 + reach_accel t] is that ramp, up or down.
        v_ref = ca.fmin(ca.fmin(ca.fmax(v_des, v0 + cfg.reach_decel_mps2 * t), v0 + cfg.reach_accel_mps2 * t), v_up)
        target = ca.fmin(ca.if_else(explicit, s_des_given, trapezoid(v_ref)), s_up_given)
        # Step 2: a position bound that even the hardest braking misses by at most bound_tol_m (numerics,
        # an ego stopped on the line) would leave the QP infeasible by a sliver that OSQP can neither solve
        # nor certify; it moves to just past the hard-braking position.
        shortfall = trapezoid(ca.fmax(v0 + cfg.a_min_mps2 * t, 0)) + _BRAKE_SLACK_M - s_up_given
        near = (shortfall > 0) * (shortfall <= cfg.bound_tol_m + _BRAKE_SLACK_M)
        bound = s_up_given + near * shortfall
        problem_out = ca.vertcat(target, bound)

        # Step 3: paper cost C_total = w1 C_smooth + w2 C_reach + w3 C_risk + w4 C_collision, with R_i at
        # the iterate and C_collision = sum_t exp(-d_t / L), d_t = o_t - s_t - margin to the nearest obstacle,
        # replaced by its second-order expansion at s_bar (convex). With e = (s - o)/L = -d/L clipped to
        # e_c = min(e, collision_exponent_max) at s_c = o + e_c L:
        # exp(e_c) [1 + (s - s_c)/L + (s - s_c)^2 / (2 L^2)] = exp(e_c) [s^2/(2 L^2) + (1 - o' - e_c) s/L] + c.
        v = ca.SX.sym("v", k)  # (K,) [m/s]
        s = ca.SX.sym("s", k)  # (K,) [m] relative to s0
        x = ca.vertcat(v, s)  # (2K,)
        v_prev = ca.vertcat(v0, v[:-1])  # (K,) v_{i-1}
        s_prev = ca.vertcat(0, s[:-1])  # (K,) s_{i-1}
        e_c = ca.fmin(s_bar / scale - obstacle, cfg.collision_exponent_max)
        f = ca.exp(e_c)
        # C_risk: the paper's sum R_i v_i^2 (speed where the risk is), or with risk_cost "presence" the
        # risk of being there at all, sum R(s_i, t_i), to first order at s_bar: sum R'_i s_i + const.
        if cfg.risk_cost == "presence":
            c_risk = ca.dot(risk_slope, s)
        else:
            c_risk = ca.dot(risk, v * v)
        cost = (cfg.w_smooth * ca.sumsqr(v - v_prev)
                + cfg.w_reach * ca.sumsqr(s - s_des)
                + cfg.w_risk * c_risk
                + cfg.w_collision * (ca.dot(f, s * s) / (2 * scale**2) + ca.dot(f * (1 - obstacle - e_c), s) / scale))
        hessian, gradient = ca.hessian(cost, x)
        zeros_x = ca.DM.zeros(2 * k)
        q = ca.substitute(gradient, x, zeros_x)  # the cost is quadratic: its gradient at 0 is q
        p_upper = ca.triu(hessian)  # OSQP takes the upper triangle
        # Step 4: constraints g(x) in [lb, ub]: trapezoidal dynamics, acceleration, speed, position.
        g = ca.vertcat(s - s_prev - 0.5 * dt * (v_prev + v), v - v_prev, v, s)  # (4K,)
        ones = ca.DM.ones(k)
        lb = ca.vertcat(0 * ones, cfg.a_min_mps2 * dt * ones, 0 * ones, -_INF * ones)
        ub = ca.vertcat(0 * ones, cfg.a_max_mps2 * dt * ones, v_up, s_up)
        a_mat = ca.jacobian(g, x)  # (4K, 2K)
        if ca.depends_on(a_mat, ca.vertcat(p, derived)):
            raise RuntimeError("speed QP: the constraint matrix must not depend on parameters")
        g0 = ca.substitute(g, x, zeros_x)  # g(x) = A x + g0
        p_nz = ca.vertcat(*p_upper.nonzeros())  # CCS order, as scipy's CSC
        qp_out = ca.vertcat(p_nz, q, lb - g0, ub - g0)

        # Step 5: the profile of candidate speeds (K,): clipped to [0, v_up] (clip = 1) or at 0 only,
        # positions, accelerations, flags "finite" and "within every bound (with tolerance)", exact cost.
        clip = ca.SX.sym("clip")
        v_out = ca.fmin(ca.fmax(v, 0), v_up + (1 - clip) * _INF)
        dv_out = v_out - ca.vertcat(v0, v_out[:-1])
        a_out = dv_out / dt
        s_out = trapezoid(v_out)
        finite = ca.sum1(v) * 0 == 0  # NaN and inf make it 0; fmax above would hide NaN
        within = ((ca.mmax(-v) <= cfg.bound_tol_mps) * (ca.mmax(v - v_up) <= cfg.bound_tol_mps)
                  * (ca.mmin(a_out) >= cfg.a_min_mps2 - cfg.bound_tol_mps2)
                  * (ca.mmax(a_out) <= cfg.a_max_mps2 + cfg.bound_tol_mps2)
                  * (ca.mmax(s_out - s_up) <= cfg.bound_tol_m))
        exact_risk = ca.sum1(risk) if cfg.risk_cost == "presence" else ca.dot(risk, v_out * v_out)  # R at s_out
        exact_cost = (cfg.w_smooth * ca.sumsqr(dv_out) + cfg.w_reach * ca.sumsqr(s_out - s_des)
                      + cfg.w_risk * exact_risk
                      + cfg.w_collision * ca.sum1(ca.exp(ca.fmin(s_out / scale - obstacle, 600))))
        profile_out = ca.vertcat(v_out, s0 + s_out, a_out, finite, within, exact_cost)
        # The profile's positions alone (the same expressions, so the same numbers): where R is read before the
        # profile's cost is evaluated with it.
        positions_out = s0 + s_out

        # Functions writing into preallocated buffers (no allocation or conversion per solve).
        self._p_buf = np.zeros(p.shape[0])
        self._derived_buf = np.zeros(2 * k)
        self._qp_buf = np.zeros(qp_out.shape[0])
        self._v_in = np.zeros(k)
        self._clip_in = np.ones(1)
        self._profile_buf = np.zeros(profile_out.shape[0])
        self._positions_buf = np.zeros(k)
        functions = (("speed_problem", [p], problem_out, [self._p_buf], self._derived_buf),
                     ("speed_qp", [p, derived], qp_out, [self._p_buf, self._derived_buf], self._qp_buf),
                     ("speed_profile", [v, clip, p, derived], profile_out,
                      [self._v_in, self._clip_in, self._p_buf, self._derived_buf], self._profile_buf),
                     ("speed_positions", [v, clip, p], positions_out, [self._v_in, self._clip_in, self._p_buf],
                      self._positions_buf))
        self._functions, self._buffers, evaluators = {}, [], []
        for name, inputs, output, arrays, result in functions:
            function = compiled_function(ca.Function(name, inputs, [ca.cse(output)]))  # common subexpressions once
            buffer, evaluate = function.buffer()
            for index, array in enumerate(arrays):
                buffer.set_arg(index, memoryview(array))
            buffer.set_res(0, memoryview(result))
            self._functions[name] = function
            self._buffers.append(buffer)  # keeps the buffer (and its memory views) alive
            evaluators.append(evaluate)
        self._evaluate_problem, self._evaluate_qp, self._evaluate_profile, self._evaluate_positions = evaluators

        # Views into the buffers.
        buf = self._p_buf
        self._p_v0, self._p_v_des, self._p_explicit, self._p_s0 = (buf[i:i + 1] for i in range(4))
        (self._p_s_des, self._p_risk, self._p_risk_slope, self._p_s_bar, self._p_obstacle, self._p_v_up,
         self._p_s_up) = np.split(buf[4:], 7)
        self._p_risk_both = buf[4 + k:4 + 3 * k]  # R and dR/ds, saved and restored together
        n_p, n_x, n_g = p_nz.shape[0], 2 * k, g.shape[0]
        bounds = np.cumsum([0, n_p, n_x, n_g, n_g])
        self._px, self._q, self._l, self._u = (self._qp_buf[a:b] for a, b in itertools.pairwise(bounds))
        self._p_dynamic = bool(ca.depends_on(p_nz, ca.vertcat(p, derived)))
        self._presence = cfg.risk_cost == "presence"

        p_colind, p_row = p_upper.sparsity().get_ccs()
        a_colind, a_row = a_mat.sparsity().get_ccs()
        self._p_pattern = (np.asarray(p_row, np.int64), np.asarray(p_colind, np.int64), (n_x, n_x))
        self._a_pattern = (np.asarray(a_row, np.int64), np.asarray(a_colind, np.int64), (n_g, n_x))
        self._ax = np.asarray(ca.evalf(ca.vertcat(*a_mat.nonzeros())), dtype=np.float64).ravel()
        self._sparse = sp
        self._structure_builds += 1

    def _csc(self, values: np.ndarray, pattern: tuple) -> Any:
        row, colind, shape = pattern
        return self._sparse.csc_matrix((values.copy(), row, colind), shape=shape)

    def _setup_osqp(self) -> None:
        """One OSQP solver with the structure's sparsity, set up on a typical problem."""
        import osqp

        cfg, k = self.config, self.config.horizon_steps
        self._t_s = cfg.dt_s * np.arange(1, k + 1)  # (K,) [s]
        self._t_s.setflags(write=False)
        self._comfort_ramp = cfg.a_comfort_mps2 * self._t_s  # (K,) [m/s] the speed bound's ramp from v0
        # OSQP scales the data once, at setup: set it up on a typical problem (cruising at half the speed
        # cap, no risk, no obstacle). Structural nonzeros stay in the pattern even where they are 0 here.
        self._p_buf[:] = 0.0
        self._p_v0[0] = self._p_v_des[0] = 0.5 * cfg.v_max_mps
        self._p_v_up[:] = cfg.v_max_mps
        self._p_s_up[:] = cfg.v_max_mps * self._t_s[-1]
        self._p_obstacle[:] = _FAR_M
        self._evaluate_problem()
        self._evaluate_qp()
        self._osqp = osqp.OSQP(algebra=_osqp_algebra())
        self._osqp.setup(self._csc(self._px, self._p_pattern), self._q.copy(),
                         self._csc(self._ax, self._a_pattern), self._l.copy(), self._u.copy(),
                         eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
                         adaptive_rho_interval=cfg.adaptive_rho_interval, check_dualgap=cfg.check_dualgap,
                         polishing=False, warm_starting=True, verbose=False)
        self._status_map = {
            int(osqp.SolverStatus.OSQP_SOLVED): SOLVED,
            int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE): SOLVED_INACCURATE,
            int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE): FALLBACK_INFEASIBLE,
            int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE): FALLBACK_INFEASIBLE,
        }
        self._rho0 = float(self._osqp.settings.rho)
        # Per solve the optimizer talks to OSQP's extension object itself: the Python wrapper's update and solve
        # copy the bounds and build namespaces of every field per call (about 20 us of a 90 us solve at K = 40).
        # The numbers reaching OSQP are the same: the wrapper's only change to them, clipping l and u to
        # +-OSQP_INFTY, changes nothing here (the open bounds are exactly -_INF = -OSQP_INFTY, the others finite).
        self._ext = self._osqp._solver
        self._p_static_loaded = False  # whether OSQP holds the P of a problem without risk or obstacles
        self._rho_adapted = False
        self._no_steps, self._no_obstacles = np.zeros(0), np.zeros((0, k))  # _prepare's "none" for the kernel,
        self._no_steps.setflags(write=False)  # read-only as a problem's arrays are (one compiled version)
        self._no_obstacles.setflags(write=False)
        self._zeros_x = np.zeros(2 * k)
        self._zeros_y = np.zeros(4 * k)
        # Shift by one step: index i takes i + 1, the last one repeats (per block of K rows).
        base = np.minimum(np.arange(1, k + 1), k - 1)
        self._shift_x = np.concatenate([base, base + k])
        self._shift_y = np.concatenate([base + j * k for j in range(4)])
        self._osqp_setups += 1

    # ----------------------------------------------------------------------------------------------------
    # Per solve: numbers only.

    def qp_data(self) -> QpData:
        """Copies of the numbers of the QP evaluated last (before any solve: the setup data)."""
        return QpData(P=self._csc(self._px, self._p_pattern), q=self._q.copy(),
                      A=self._csc(self._ax, self._a_pattern), l=self._l.copy(), u=self._u.copy())

    def solve(self, problem: SpeedProblem) -> SpeedSolution:
        """Plan the speed profile for ``problem``; never raises for numerical trouble.

        Raises:
            ValueError: when ``problem`` does not match the configured horizon.
        """
        start = time.perf_counter()
        cfg, k = self.config, self.config.horizon_steps
        steps = problem.horizon_steps()
        if steps is not None and steps != k:
            raise ValueError(f"SpeedProblem has {steps} horizon steps, the optimizer {k}")
        s0 = problem.s0_m
        collision = self._prepare(problem)
        risk = problem.risk_values.size > 0 and cfg.w_risk > 0
        solver, ext, p_risk, profile_buf = self._osqp, self._ext, self._p_risk_both, self._profile_buf
        set_risk = self._set_risk

        # Step 1: the first linearisation point: the previous plan shifted by one step, or constant speed.
        warm = cfg.warm_start and self._prev_x is not None
        if warm:
            x_ws = self._prev_x[self._shift_x]
            x_ws[2 * k - 1] += x_ws[k - 1] * cfg.dt_s  # extend the last position by one step
            x_ws[k:] += self._prev_s0_m - s0  # positions relative to the new s0
            y_ws = self._prev_y[self._shift_y]
            s_bar = x_ws[k:]
        else:
            x_ws, y_ws = self._zeros_x, self._zeros_y
            s_bar = np.minimum(problem.v0_mps * self._t_s, self._p_s_up)
            if self._rho_adapted:  # OSQP adapts its step size rho: a cold solve starts from the initial one
                solver.update_settings(rho=self._rho0)
                self._rho_adapted = False
        if risk and not warm:  # a warm solve's first R is the shifted plan's (set by _shifted_plan below)
            set_risk(problem, s_bar + s0)

        best: tuple[np.ndarray, np.ndarray, str] | None = None
        profile_is_best = False
        failure = FALLBACK_FAILED
        iterations = admm_iterations = 0
        self._clip_in[0] = 1.0
        max_iterations = (cfg.sqp_iterations if warm else cfg.sqp_iterations_cold) if risk or collision else 1
        # The trust region (risk only): radius, exact costs, and the best plan's profile and R.
        radius = cfg.trust_region_m if risk else np.inf
        costs: list[float] = []
        best_cost, best_iteration, rejected = np.inf, -1, 0
        best_profile = best_risk = None
        if risk and warm:
            best = self._shifted_plan(problem, x_ws, y_ws)
            if best is not None:
                best_profile, best_cost, best_iteration = profile_buf.copy(), float(profile_buf[-1]), 0
                best_risk = p_risk.copy()
                s_bar = best[0][k:]
                profile_is_best = True
            else:  # not within the bounds now: the first QP linearises at its positions, as without risk
                set_risk(problem, s_bar + s0)
        for it in range(max_iterations):
            # Step 2: convexify at s_bar (R_i at the iterate, exp(-d/L) to second order), update, solve.
            self._p_s_bar[:] = s_bar
            self._evaluate_qp()
            # Step 2b (risk, after the first QP, which is plain SQP's): the trust region
            # |s_i - s_bar_i| <= radius around the best plan, in the position rows' bounds. That plan is
            # within every bound, so the QP stays feasible; lower <= upper even at a bound's tolerance.
            if risk and it > 0 and best is not None:
                lower, upper = self._l[3 * k:], self._u[3 * k:]
                np.maximum(lower, s_bar - radius, out=lower)
                np.minimum(lower, upper, out=lower)
                np.minimum(upper, s_bar + radius, out=upper)
            # P changes only with R and the collision expansion; without either it is the same as after the
            # last such update, and OSQP need not refactorise.
            p_static = not (risk or collision)
            timing.lap("qp_setup")
            ext.update_data_vec(self._q, self._l, self._u)
            if self._p_dynamic and not (p_static and self._p_static_loaded):
                ext.update_data_mat(self._px, None, None, None)
                self._p_static_loaded = p_static
            if it == 0:
                ext.warm_start(x_ws, y_ws)
            ext.solve()
            timing.lap("qp_solve")
            self._rho_adapted = True
            info = ext.info
            admm_iterations += info.iter
            status = self._status_map.get(info.status_val, FALLBACK_FAILED)
            if status not in (SOLVED, SOLVED_INACCURATE):
                failure = status
                break
            # Step 3: R at the new iterate (its cost now, the next linearisation); accept the iterate only
            # if its profile is finite and within every bound.
            result = ext.solution
            x = np.array(result.x)
            s_new = x[k:]
            self._v_in[:] = x[:k]
            if risk:  # R at the profile's own positions, so that the cost below is exact
                self._evaluate_positions()
                set_risk(problem, self._positions_buf)
            self._evaluate_profile()
            profile_is_best = False
            if profile_buf[3 * k] != 1.0:
                failure = FALLBACK_NONFINITE
                break
            if profile_buf[3 * k + 1] != 1.0:
                failure = FALLBACK_BOUNDS
                break
            iterations += 1
            if not risk:  # plain SQP: the iterate is the plan
                best = (x, np.array(result.y), status)
                profile_is_best = True
                best_iteration = iterations
                if it + 1 < max_iterations and np.abs(s_new - s_bar).max() <= cfg.sqp_tol_m:
                    break
                s_bar = s_new
                continue
            # Step 4 (risk): keep the iterate only if its exact cost C is below the best plan's, eq. C_total.
            cost = float(profile_buf[-1])
            costs.append(cost)
            moved_m = float(np.abs(s_new - s_bar).max())
            # A change in C below sqp_cost_rtol is at the QP's own accuracy: the loop has settled.
            settled = best is not None and abs(cost - best_cost) <= cfg.sqp_cost_rtol * abs(best_cost)
            if cost < best_cost:
                best = (x, np.array(result.y), status)
                best_profile, best_cost, best_iteration = profile_buf.copy(), cost, iterations
                best_risk = p_risk.copy()
                profile_is_best = True
                if settled or moved_m <= cfg.sqp_tol_m:
                    break
                s_bar = s_new
            else:  # the region shrinks below the rejected step (the first QP's step is unbounded)
                rejected += 1
                radius = cfg.trust_region_shrink * min(radius, moved_m)
                if best is None or settled or radius <= cfg.sqp_tol_m:
                    break
                p_risk[:] = best_risk  # linearise at the best plan again, in a smaller region

        # Step 5: the best plan, or the braking fallback.
        if best is None:
            self.reset()
            self._v_in[:] = braking_speeds(problem, cfg)
            self._clip_in[0] = 0.0
            ok, status = False, failure
            best_iteration = -1
        else:
            x, y, status = best
            self._prev_x, self._prev_y, self._prev_s0_m = x, y, s0
            self._v_in[:] = x[:k]
            ok = True
        if best_profile is not None:
            profile = best_profile
        else:
            if not profile_is_best:  # rare: fallback, or an iteration failed after an accepted one
                self._evaluate_profile()
                if risk:
                    set_risk(problem, profile_buf[k:2 * k])
                    self._evaluate_profile()
            profile = profile_buf.copy()  # (3K + 3,): v, s, a, finite, within, cost
        profile.setflags(write=False)
        solution = SpeedSolution(t_s=self._t_s, s_m=profile[k:2 * k], v_mps=profile[:k],
                                 a_mps2=profile[2 * k:3 * k], status=status, ok=ok,
                                 solve_time_s=time.perf_counter() - start, iterations=iterations,
                                 admm_iterations=int(admm_iterations), cost=float(profile[-1]),
                                 iterate_costs=np.array(costs), best_iteration=best_iteration,
                                 rejected_iterations=rejected, trust_region_m=float(radius))
        timing.lap("qp_setup")
        return solution

    def _set_risk(self, problem: SpeedProblem, s_m: np.ndarray) -> None:
        """R(s_k, t_k) at absolute positions ``s_m`` (K,), and for risk_cost "presence" its slope there."""
        if problem.risk_values.ndim == 1:  # R(s): np.interp straight into the buffer (risk_at's numbers)
            self._p_risk[:] = np.interp(s_m, problem.risk_s_m, problem.risk_values)
        else:
            self._p_risk[:] = problem.risk_at(s_m)
        if self._presence:
            self._p_risk_slope[:] = problem.risk_slope_at(s_m)

    def _shifted_plan(self, problem: SpeedProblem, x_ws: np.ndarray,
                      y_ws: np.ndarray) -> tuple[np.ndarray, np.ndarray, str] | None:
        """The previous plan shifted by one step as a candidate, if still within every bound.

        Evaluates its profile (with R at its positions) into the profile buffer. Returns (x, y, status)
        in the form of an accepted iterate, with x's positions those of the profile, or None.
        """
        k = self.config.horizon_steps
        self._v_in[:] = x_ws[:k]
        self._evaluate_positions()
        self._set_risk(problem, self._positions_buf)
        self._evaluate_profile()
        if self._profile_buf[3 * k] != 1.0 or self._profile_buf[3 * k + 1] != 1.0:
            return None
        x = np.concatenate([self._profile_buf[:k], self._profile_buf[k:2 * k] - problem.s0_m])
        return x, y_ws.copy(), SOLVED

    def _prepare(self, problem: SpeedProblem) -> bool:
        """Fill the per-problem parameters and derive the reach target and position bound.

        Returns whether a collision term is active. The obstacle parameter is, per step, the nearest
        obstacle ahead of the ego as o' = (obstacle_s - s0 - margin) / L (where d = 0, in units of L);
        steps without one get o' far ahead, where exp(-d/L) underflows to exactly 0.
        """
        cfg = self.config
        s0 = problem.s0_m
        kernels = compiled_kernels()
        if kernels is not None:  # the same numbers in one call (a dozen array operations below)
            obstacles = problem.obstacle_s_m
            if obstacles is None or obstacles.size == 0 or not cfg.w_collision > 0:
                obstacles = self._no_obstacles
            collision = kernels.speed_parameters(
                self._p_buf, cfg.horizon_steps, problem.v0_mps, s0, problem.speed_limit_mps.reshape(-1),
                cfg.v_max_mps, self._comfort_ramp, problem.path_length_m - s0,
                self._no_steps if problem.stop_s_m is None else problem.stop_s_m,
                0.0 if problem.desired_speed_mps is None else problem.desired_speed_mps,
                self._no_steps if problem.s_desired_m is None else problem.s_desired_m,
                problem.risk_values.size == 0 or cfg.w_risk == 0, obstacles, s0 + cfg.safety_margin_m,
                cfg.collision_scale_m, _FAR_M)
            self._evaluate_problem()
            return collision
        self._p_v0[0] = problem.v0_mps
        self._p_s0[0] = s0
        limit = problem.speed_limit_mps
        if limit.ndim == 0:  # one limit for every step (the usual problem): the same minimum, one fill
            self._p_v_up.fill(min(float(limit), cfg.v_max_mps))
        else:
            np.minimum(limit, cfg.v_max_mps, out=self._p_v_up)
        # An ego above the limit gets under it at comfortable braking, not at once (which no bound on
        # the deceleration allows): the bound ramps down from the current speed.
        np.maximum(self._p_v_up, problem.v0_mps + self._comfort_ramp, out=self._p_v_up)
        self._p_s_up.fill(problem.path_length_m - s0)
        if problem.stop_s_m is not None:
            np.fmin(self._p_s_up, problem.stop_s_m - s0, out=self._p_s_up)  # fmin skips NaN (no line)
        if problem.s_desired_m is None:
            self._p_explicit[0] = 0.0
            self._p_v_des[0] = problem.desired_speed_mps
        else:
            self._p_explicit[0] = 1.0
            np.subtract(problem.s_desired_m, s0, out=self._p_s_des)
        if problem.risk_values.size == 0 or cfg.w_risk == 0:
            self._p_risk_both.fill(0.0)
        obstacles = problem.obstacle_s_m
        collision = obstacles is not None and obstacles.size > 0 and cfg.w_collision > 0
        if collision:
            nearest = obstacles.min(axis=0, initial=_FAR_M, where=obstacles >= s0)  # (K,); NaN >= s0: False
            collision = bool(nearest.min() < _FAR_M)
        if collision:
            np.subtract(nearest, s0 + cfg.safety_margin_m, out=self._p_obstacle)
            self._p_obstacle /= cfg.collision_scale_m
        else:
            self._p_obstacle.fill(_FAR_M)
        self._evaluate_problem()
        return collision


def braking_speeds(problem: SpeedProblem, config: OptimizerConfig) -> np.ndarray:
    """The safe fallback profile: brake to a stop, never below zero speed; (K,) float64 [m/s].

    The deceleration is the comfortable one (``a_comfort_mps2``) unless stopping before the nearest hard
    position (path end, stop line, obstacle minus margin) or getting under the speed limit in time needs
    more; then it is what that needs, capped at the hardest braking ``a_min_mps2``.
    """
    k, dt = config.horizon_steps, config.dt_s
    t = dt * np.arange(1, k + 1)  # (K,) [s]
    v0, s0 = problem.v0_mps, problem.s0_m
    nearest_m = problem.path_length_m - s0
    if problem.stop_s_m is not None and np.any(np.isfinite(problem.stop_s_m)):
        nearest_m = min(nearest_m, float(np.nanmin(problem.stop_s_m)) - s0)
    if problem.obstacle_s_m is not None:
        ahead = problem.obstacle_s_m[problem.obstacle_s_m >= s0]  # NaN compares False
        if ahead.size:
            nearest_m = min(nearest_m, float(ahead.min()) - s0 - config.safety_margin_m)
    needed = np.inf if nearest_m <= 0 else v0 * v0 / (2.0 * nearest_m)
    cap = np.minimum(np.broadcast_to(problem.speed_limit_mps, (k,)), config.v_max_mps)  # (K,)
    cap = np.maximum(cap, v0 + config.a_comfort_mps2 * t)  # the same ramp as the QP's speed bound
    needed = max(needed, float(np.max((v0 - cap) / t)))
    decel = float(np.clip(needed, -config.a_comfort_mps2, -config.a_min_mps2))
    return np.maximum(v0 - decel * t, 0.0)




def _shape(value: Any) -> tuple[int, ...]:
    """``np.shape(value)``, read straight off an array."""
    return value.shape if isinstance(value, np.ndarray) else np.shape(value)


def _scalar(value: Any, where: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected a number, got {value!r}") from None
    if not np.isfinite(number):
        raise ValueError(f"{where}: must be finite, got {number}")
    return number


def _array(obj: Any, name: str, ndim: int | None, allow_nan: bool = False,
           allow_inf: bool = False) -> np.ndarray:
    """Freeze field ``name`` as a read-only float64 array of ``ndim`` dimensions (None: any)."""
    where = f"{type(obj).__name__}.{name}"
    try:
        array = np.array(getattr(obj, name), dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{where}: cannot be read as float64: {error}") from None
    if ndim is not None and array.ndim != ndim:
        raise ValueError(f"{where}: expected {ndim} dimension(s), got shape {array.shape}")
    if not allow_nan and np.any(np.isnan(array)):
        raise ValueError(f"{where}: holds NaN")
    if not allow_inf and np.any(np.isinf(array)):
        raise ValueError(f"{where}: holds infinite values")
    array.setflags(write=False)
    object.__setattr__(obj, name, array)
    return array
