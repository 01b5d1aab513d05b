"""The speed QP's CasADi Functions compiled with gcc (RISKMAP_CASADI_COMPILE=1) give the interpreter's plans bit
for bit, and are compiled once per source: a second optimizer of the same structure loads the cached libraries."""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest

from sim.planning.optimizer import CASADI_COMPILE_ENV, OptimizerConfig, SpeedOptimizer, SpeedProblem

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None and shutil.which("cc") is None, reason="no C compiler")

CONFIG = OptimizerConfig(w_risk=0.5, horizon_steps=20)
RISK_S_M = np.arange(0.0, 201.0)
RISK_BUMP = 0.8 * np.exp(-0.5 * ((RISK_S_M - 30.0) / 8.0) ** 2)


def plans(optimizer: SpeedOptimizer) -> list[tuple]:
    """A closed loop through a risk bump and a crossing obstacle: every solution's arrays and numbers."""
    k = CONFIG.horizon_steps
    s_m, v_mps, out = 0.0, 8.0, []
    for step in range(40):
        t_s = (step + np.arange(1, k + 1)) * CONFIG.dt_s
        obstacle = np.where((t_s >= 1.5) & (t_s <= 3.0), 25.0, np.nan)[None, :]
        problem = SpeedProblem(s0_m=s_m, v0_mps=v_mps, path_length_m=500.0, desired_speed_mps=12.0,
                               speed_limit_mps=13.0, risk_s_m=RISK_S_M, risk_values=RISK_BUMP, obstacle_s_m=obstacle)
        solution = optimizer.solve(problem)
        out.append((solution.s_m.tobytes(), solution.v_mps.tobytes(), solution.a_mps2.tobytes(), solution.status,
                    solution.iterations, solution.admm_iterations, np.float64(solution.cost).tobytes(),
                    solution.iterate_costs.tobytes(), solution.best_iteration))
        s_m, v_mps = float(solution.s_m[0]), float(solution.v_mps[0])
    return out


def test_compiled_functions_plan_bitwise_like_the_interpreter(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("RISKMAP_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv(CASADI_COMPILE_ENV, raising=False)
    interpreted = SpeedOptimizer(CONFIG)
    monkeypatch.setenv(CASADI_COMPILE_ENV, "1")
    start = time.perf_counter()
    compiled = SpeedOptimizer(CONFIG)
    cold_s = time.perf_counter() - start
    libraries = sorted((tmp_path / "casadi").glob("*.so"))
    assert len(libraries) == 4  # problem, qp, profile, positions
    assert all(f.is_a("External") for f in compiled._functions.values())
    assert not any(f.is_a("External") for f in interpreted._functions.values())
    reference = plans(interpreted)
    assert any(entry[4] > 1 for entry in reference)  # SQP iterations with risk: every Function is exercised
    assert plans(compiled) == reference
    # Warm: the same sources load the cached libraries, nothing is rebuilt.
    stamps = [f.stat().st_mtime_ns for f in libraries]
    start = time.perf_counter()
    again = SpeedOptimizer(CONFIG)
    warm_s = time.perf_counter() - start
    assert [f.stat().st_mtime_ns for f in libraries] == stamps
    assert warm_s < cold_s
    assert plans(again) == reference
