"""Behaviour of the speed optimizer: closed-loop drives along a straight path, with tolerances."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sim.planning.optimizer import (
    FALLBACK_INFEASIBLE,
    OptimizerConfig,
    SpeedOptimizer,
    SpeedProblem,
    SpeedSolution,
    braking_speeds,
)

# The mechanics tests run at w_risk = 0.5, where the risk bump below (peak 0.8) slows the ego through it; the
# shipped weight is chosen by `riskmap tune w-risk` for the shipped nets, whose risk is far below 0.8, and can
# change with them (test_the_shipped_weight_solves_the_bump_and_slows_more_than_the_mechanics_weight).
CONFIG = OptimizerConfig(w_risk=0.5)
K = CONFIG.horizon_steps
TOL_MPS = CONFIG.bound_tol_mps
TOL_MPS2 = CONFIG.bound_tol_mps2
TOL_M = CONFIG.bound_tol_m
RISK_S_M = np.arange(0.0, 301.0)  # (M,) [m]
RISK_BUMP = 0.8 * np.exp(-0.5 * ((RISK_S_M - 60.0) / 10.0) ** 2)  # (M,) [-], peak at 60 m


def drive(optimizer: SpeedOptimizer, make_problem, steps: int, s0_m: float = 0.0, v0_mps: float = 10.0):
    """Closed loop: the ego follows each plan's first step. Returns positions, speeds, solutions, problems."""
    s_m, v_mps = s0_m, v0_mps
    positions, speeds, solutions, problems = [], [], [], []
    for step in range(steps):
        problem = make_problem(s_m, v_mps, step)
        solution = optimizer.solve(problem)
        s_m, v_mps = float(solution.s_m[0]), float(solution.v_mps[0])
        positions.append(s_m)
        speeds.append(v_mps)
        solutions.append(solution)
        problems.append(problem)
    return np.array(positions), np.array(speeds), solutions, problems


def assert_within_bounds(solution: SpeedSolution, problem: SpeedProblem, config: OptimizerConfig = CONFIG):
    v_up = np.minimum(np.broadcast_to(problem.speed_limit_mps, (config.horizon_steps,)), config.v_max_mps)
    assert np.all(solution.v_mps >= 0.0)
    assert np.all(solution.v_mps <= v_up + config.bound_tol_mps)
    assert np.all(solution.a_mps2 >= config.a_min_mps2 - config.bound_tol_mps2)
    assert np.all(solution.a_mps2 <= config.a_max_mps2 + config.bound_tol_mps2)
    assert np.all(solution.s_m <= problem.path_length_m + config.bound_tol_m)
    if problem.stop_s_m is not None:
        stop = np.where(np.isnan(problem.stop_s_m), np.inf, problem.stop_s_m)
        assert np.all(solution.s_m <= stop + config.bound_tol_m)
    # The profile is self-consistent: trapezoidal positions and finite-difference accelerations.
    v_prev = np.concatenate(([problem.v0_mps], solution.v_mps[:-1]))
    np.testing.assert_allclose(solution.a_mps2, (solution.v_mps - v_prev) / config.dt_s, atol=1e-9)
    np.testing.assert_allclose(solution.s_m, problem.s0_m + np.cumsum(0.5 * config.dt_s * (v_prev + solution.v_mps)),
                               atol=1e-9)


@pytest.fixture(scope="module")
def optimizer() -> SpeedOptimizer:
    return SpeedOptimizer(CONFIG)


def test_free_road_accelerates_to_desired_speed_within_bounds(optimizer):
    def free(s_m, v_mps, step):
        return SpeedProblem(s0_m=s_m, v0_mps=v_mps, path_length_m=1000.0, desired_speed_mps=12.0,
                            speed_limit_mps=15.0)

    optimizer.reset()
    first = optimizer.solve(free(0.0, 5.0, 0))
    assert first.ok and first.status == "solved"
    assert first.v_mps[-1] > 7.0  # speeds up over the horizon
    assert np.all(np.diff(first.v_mps) >= -1e-3)  # never slows down on a free road
    _, speeds, solutions, problems = drive(optimizer, free, steps=100, v0_mps=5.0)
    assert all(solution.ok for solution in solutions)
    np.testing.assert_allclose(speeds[-1], 12.0, atol=0.3)
    assert speeds.max() <= 15.0 + TOL_MPS
    for solution, problem in zip(solutions, problems, strict=True):
        assert_within_bounds(solution, problem)


def test_stops_before_stationary_obstacle(optimizer):
    obstacle_m = 50.0

    def blocked(s_m, v_mps, step):
        return SpeedProblem(s0_m=s_m, v0_mps=v_mps, path_length_m=1000.0, desired_speed_mps=12.0,
                            obstacle_s_m=np.full((1, K), obstacle_m))

    optimizer.reset()
    positions, speeds, solutions, _ = drive(optimizer, blocked, steps=150)
    assert all(solution.ok for solution in solutions)
    assert positions.max() < obstacle_m - CONFIG.safety_margin_m
    assert positions[-1] > obstacle_m - CONFIG.safety_margin_m - 8.0  # stops near it, not far away
    np.testing.assert_allclose(speeds[-1], 0.0, atol=0.05)


def test_the_shipped_weight_solves_the_bump_and_slows_more_than_the_mechanics_weight():
    def risky(s_m, v_mps, step):
        return SpeedProblem(s0_m=s_m, v0_mps=v_mps, path_length_m=1000.0, desired_speed_mps=12.0,
                            speed_limit_mps=12.0, risk_s_m=RISK_S_M, risk_values=0.25 * RISK_BUMP)  # peak 0.2

    shipped, mechanics = OptimizerConfig(), CONFIG
    _, speeds, solutions, _ = drive(SpeedOptimizer(shipped), risky, steps=100)
    _, speeds_mechanics, _, _ = drive(SpeedOptimizer(mechanics), risky, steps=100)
    assert all(solution.ok for solution in solutions)
    if shipped.w_risk > mechanics.w_risk:
        assert speeds.min() < speeds_mechanics.min() - 1.0  # a risk of 0.2 (what the nets predict near conflicts) acts


def test_yields_to_obstacle_crossing_the_path(optimizer):
    crossing_m, t_in_s, t_out_s = 40.0, 2.0, 5.0

    def crossing(s_m, v_mps, step):
        t_s = (step + np.arange(1, K + 1)) * CONFIG.dt_s
        obstacle = np.where((t_s >= t_in_s) & (t_s <= t_out_s), crossing_m, np.nan)[None, :]  # (1, K)
        return SpeedProblem(s0_m=s_m, v0_mps=v_mps, path_length_m=1000.0, desired_speed_mps=12.0,
                            speed_limit_mps=13.0, obstacle_s_m=obstacle)

    optimizer.reset()
    positions, speeds, _, _ = drive(optimizer, crossing, steps=100)
    t_s = CONFIG.dt_s * np.arange(1, 101)
    on_path = (t_s >= t_in_s) & (t_s <= t_out_s)
    assert positions[on_path].max() < crossing_m - CONFIG.safety_margin_m
    assert positions[-1] > crossing_m + 20.0  # and drives on once it has passed
    assert speeds[-1] > 9.0


def test_slows_down_in_high_risk_region():
    def risky(s_m, v_mps, step):
        return SpeedProblem(s0_m=s_m, v0_mps=v_mps, path_length_m=1000.0, desired_speed_mps=12.0,
                            speed_limit_mps=12.0, risk_s_m=RISK_S_M, risk_values=RISK_BUMP)

    with_risk = SpeedOptimizer(CONFIG)
    without_risk = SpeedOptimizer(replace(CONFIG, w_risk=0.0))
    positions, speeds, _, _ = drive(with_risk, risky, steps=100)
    positions_0, speeds_0, _, _ = drive(without_risk, risky, steps=100)
    in_bump = (positions > 50.0) & (positions < 70.0)
    in_bump_0 = (positions_0 > 50.0) & (positions_0 < 70.0)
    assert in_bump.any() and in_bump_0.any()
    np.testing.assert_allclose(speeds_0[in_bump_0], 12.0, atol=0.1)
    assert speeds[in_bump].mean() < speeds_0[in_bump_0].mean() - 2.0
    assert speeds[-1] > speeds[in_bump].min() + 1.0  # speeds up again past the bump


def test_bounds_hold_on_varied_problems(optimizer):
    rng = np.random.default_rng(7)
    for _ in range(25):
        s0 = float(rng.uniform(0.0, 100.0))
        limit = np.full(K, float(rng.uniform(8.0, 20.0)))
        limit[int(rng.integers(10, K)):] = float(rng.uniform(5.0, 8.0))  # a lower limit ahead
        obstacle = np.full((2, K), np.nan)
        obstacle[0, int(rng.integers(0, K)):] = s0 + float(rng.uniform(15.0, 60.0))
        problem = SpeedProblem(s0_m=s0, v0_mps=float(rng.uniform(0.0, 8.0)), path_length_m=s0 + 45.0,
                               desired_speed_mps=float(rng.uniform(5.0, 20.0)), speed_limit_mps=limit,
                               risk_s_m=RISK_S_M + s0 - 40.0, risk_values=RISK_BUMP, obstacle_s_m=obstacle)
        optimizer.reset()
        solution = optimizer.solve(problem)
        assert solution.ok, solution.status
        assert_within_bounds(solution, problem)


def test_respects_hard_stop_line(optimizer):
    stop_m = 40.0

    def stop_line(s_m, v_mps, step):
        return SpeedProblem(s0_m=s_m, v0_mps=v_mps, path_length_m=1000.0, desired_speed_mps=12.0,
                            stop_s_m=np.full(K, stop_m))

    optimizer.reset()
    positions, speeds, solutions, problems = drive(optimizer, stop_line, steps=150)
    assert all(solution.ok for solution in solutions)
    assert positions.max() <= stop_m + TOL_M
    for solution, problem in zip(solutions, problems, strict=True):
        assert_within_bounds(solution, problem)
    assert positions[-1] > stop_m - 0.5
    np.testing.assert_allclose(speeds[-1], 0.0, atol=1e-3)


def test_stops_at_path_end(optimizer):
    def short_path(s_m, v_mps, step):
        return SpeedProblem(s0_m=s_m, v0_mps=v_mps, path_length_m=25.0, desired_speed_mps=12.0)

    optimizer.reset()
    positions, speeds, solutions, problems = drive(optimizer, short_path, steps=100, v0_mps=8.0)
    assert all(solution.ok for solution in solutions)
    for solution, problem in zip(solutions, problems, strict=True):
        assert_within_bounds(solution, problem)
    np.testing.assert_allclose(positions[-1], 25.0, atol=TOL_M)
    np.testing.assert_allclose(speeds[-1], 0.0, atol=1e-3)


def test_impossible_problem_falls_back_to_braking(optimizer):
    # 20 m/s with a hard stop line 10 m ahead: even the hardest braking (6 m/s^2) needs 33 m.
    problem = SpeedProblem(s0_m=0.0, v0_mps=20.0, path_length_m=1000.0, desired_speed_mps=10.0,
                           stop_s_m=np.full(CONFIG.horizon_steps, 10.0))
    optimizer.reset()
    solution = optimizer.solve(problem)
    assert not solution.ok
    assert solution.status == FALLBACK_INFEASIBLE
    assert solution.iterations == 0
    assert np.all(solution.v_mps >= 0.0)
    assert np.all(np.diff(np.concatenate(([20.0], solution.v_mps))) <= 0.0)
    # Stopping before the line needs more than comfortable braking: the fallback brakes hardest, to a stop.
    np.testing.assert_allclose(solution.a_mps2[:5], CONFIG.a_min_mps2)
    np.testing.assert_allclose(solution.v_mps[-1], 0.0, atol=1e-12)
    assert np.all(solution.a_mps2 >= CONFIG.a_min_mps2 - 1e-9)
    assert np.isfinite(solution.cost)
    # The failure does not poison the next solve.
    recovered = optimizer.solve(replace(problem, v0_mps=4.0))
    assert recovered.ok


def test_an_ego_above_the_limit_slows_at_comfortable_braking(optimizer):
    """A speed limit below the current speed is met by braking, not by an infeasible QP."""
    problem = SpeedProblem(s0_m=0.0, v0_mps=20.0, path_length_m=1000.0, desired_speed_mps=10.0,
                           speed_limit_mps=5.0)
    optimizer.reset()
    solution = optimizer.solve(problem)
    assert solution.ok
    t = CONFIG.dt_s * np.arange(1, CONFIG.horizon_steps + 1)
    assert np.all(solution.v_mps <= np.maximum(5.0, 20.0 + CONFIG.a_comfort_mps2 * t) + 0.06)
    assert np.all(solution.a_mps2 >= CONFIG.a_min_mps2 - 1e-6)


def test_braking_profile_is_comfortable_when_there_is_room():
    roomy = SpeedProblem(s0_m=0.0, v0_mps=10.0, path_length_m=1000.0, desired_speed_mps=10.0)
    speeds = braking_speeds(roomy, CONFIG)
    np.testing.assert_allclose(np.diff(np.concatenate(([10.0], speeds)))[:10] / CONFIG.dt_s,
                               CONFIG.a_comfort_mps2)
    tight = replace(roomy, stop_s_m=np.full(K, 10.0))  # 10 m to stop from 10 m/s: 5 m/s^2 needed
    speeds = braking_speeds(tight, CONFIG)
    np.testing.assert_allclose(np.diff(np.concatenate(([10.0], speeds)))[:10] / CONFIG.dt_s, -5.0)


def test_explicit_reach_target_is_followed(optimizer):
    t_s = CONFIG.dt_s * np.arange(1, K + 1)
    problem = SpeedProblem(s0_m=5.0, v0_mps=8.0, path_length_m=1000.0, s_desired_m=5.0 + 8.0 * t_s)
    optimizer.reset()
    solution = optimizer.solve(problem)
    assert solution.ok
    np.testing.assert_allclose(solution.v_mps, 8.0, atol=0.05)
    np.testing.assert_allclose(solution.s_m, 5.0 + 8.0 * t_s, atol=0.05)


def crossing_drive_problem(s_m: float, v_mps: float, step: int) -> SpeedProblem:
    t_s = (step + np.arange(1, K + 1)) * CONFIG.dt_s
    obstacle = np.where((t_s >= 3.0) & (t_s <= 6.0), 60.0, np.nan)[None, :]  # (1, K)
    return SpeedProblem(s0_m=s_m, v0_mps=v_mps, path_length_m=1000.0, desired_speed_mps=12.0,
                        speed_limit_mps=14.0, risk_s_m=RISK_S_M, risk_values=RISK_BUMP, obstacle_s_m=obstacle)


def no_risk_crossing_drive_problem(s_m: float, v_mps: float, step: int) -> SpeedProblem:
    return replace(crossing_drive_problem(s_m, v_mps, step), risk_s_m=np.zeros(0), risk_values=np.zeros(0))


def test_warm_start_gives_the_same_answer_as_a_cold_start():
    # Without risk the loop is plain SQP, whose fixed point does not depend on where it starts.
    warm = SpeedOptimizer(CONFIG)
    positions, speeds, solutions, _ = drive(warm, no_risk_crossing_drive_problem, steps=25)
    assert solutions[-1].ok
    problem = no_risk_crossing_drive_problem(positions[-1], speeds[-1], 25)
    warm_solution = warm.solve(problem)
    cold_solution = SpeedOptimizer(CONFIG).solve(problem)
    assert warm_solution.ok and cold_solution.ok
    np.testing.assert_allclose(warm_solution.v_mps, cold_solution.v_mps, atol=0.05)
    np.testing.assert_allclose(warm_solution.s_m, cold_solution.s_m, atol=0.1)
    np.testing.assert_allclose(warm_solution.cost, cold_solution.cost, rtol=1e-3)


def test_warm_start_with_risk_is_never_worse_than_a_cold_start():
    # With risk the trust region keeps only plans that lower the exact cost, so a warm-started chain may
    # end below the cold solve's SQP fixed point (which freezes R), but it must not end above it.
    warm = SpeedOptimizer(CONFIG)
    positions, speeds, solutions, _ = drive(warm, crossing_drive_problem, steps=25)
    assert solutions[-1].ok
    problem = crossing_drive_problem(positions[-1], speeds[-1], 25)
    warm_solution = warm.solve(problem)
    cold_solution = SpeedOptimizer(CONFIG).solve(problem)
    assert warm_solution.ok and cold_solution.ok
    assert warm_solution.cost <= cold_solution.cost * (1.0 + 1e-3)
    np.testing.assert_allclose(warm_solution.v_mps, cold_solution.v_mps, atol=0.5)


def test_structure_is_built_once():
    optimizer = SpeedOptimizer(CONFIG)
    assert optimizer.structure_builds == 1 and optimizer.osqp_setups == 1
    drive(optimizer, crossing_drive_problem, steps=20)
    optimizer.reset()
    optimizer.solve(crossing_drive_problem(0.0, 30.0, 0))
    assert optimizer.structure_builds == 1 and optimizer.osqp_setups == 1


def test_deterministic():
    runs = []
    for _ in range(2):
        runs.append(drive(SpeedOptimizer(CONFIG), crossing_drive_problem, steps=15)[2])
    for first, second in zip(*runs, strict=True):
        np.testing.assert_array_equal(first.v_mps, second.v_mps)
        np.testing.assert_array_equal(first.s_m, second.s_m)
        assert first.status == second.status and first.admm_iterations == second.admm_iterations
    optimizer = SpeedOptimizer(CONFIG)
    problem = crossing_drive_problem(10.0, 9.0, 12)
    once = optimizer.solve(problem)
    optimizer.reset()  # forgets the plan and OSQP's adapted step size; refactorisation may round differently
    np.testing.assert_allclose(optimizer.solve(problem).v_mps, once.v_mps, rtol=1e-9, atol=1e-9)


def test_cost_is_the_paper_cost_of_the_returned_profile(optimizer):
    problem = crossing_drive_problem(20.0, 11.0, 20)
    optimizer.reset()
    solution = optimizer.solve(problem)
    assert solution.ok
    v_prev = np.concatenate(([problem.v0_mps], solution.v_mps[:-1]))
    t_s = CONFIG.dt_s * np.arange(1, K + 1)
    ramp = np.minimum(problem.v0_mps + CONFIG.reach_accel_mps2 * t_s, 12.0)  # desired 12 <= limit 14
    s_desired = problem.s0_m + np.cumsum(0.5 * CONFIG.dt_s * (np.concatenate(([problem.v0_mps], ramp[:-1])) + ramp))
    risk = np.interp(solution.s_m, RISK_S_M, RISK_BUMP)
    d_m = problem.obstacle_s_m[0] - solution.s_m - CONFIG.safety_margin_m  # NaN: no obstacle at that step
    expected = (CONFIG.w_smooth * np.sum((solution.v_mps - v_prev) ** 2)
                + CONFIG.w_reach * np.sum((solution.s_m - s_desired) ** 2)
                + CONFIG.w_risk * np.sum(risk * solution.v_mps**2)
                + CONFIG.w_collision * np.nansum(np.exp(-d_m / CONFIG.collision_scale_m)))
    np.testing.assert_allclose(solution.cost, expected, rtol=1e-3)


def test_qp_data_is_the_qp_that_was_solved():
    import osqp

    config = replace(CONFIG, sqp_iterations=1, sqp_iterations_cold=1, eps_abs=1e-9, eps_rel=1e-9,
                     max_iter=100000)
    optimizer = SpeedOptimizer(config)
    solution = optimizer.solve(crossing_drive_problem(30.0, 10.0, 25))
    qp = optimizer.qp_data()
    assert qp.P.shape == (2 * K, 2 * K) and qp.A.shape == (4 * K, 2 * K)
    solver = osqp.OSQP()
    solver.setup(qp.P, qp.q, qp.A, qp.l, qp.u, eps_abs=1e-9, eps_rel=1e-9, max_iter=100000, verbose=False)
    result = solver.solve(raise_error=False)
    assert result.info.status == "solved"
    np.testing.assert_allclose(solution.v_mps, np.maximum(result.x[:K], 0.0), atol=1e-5)


def test_horizon_mismatch_and_malformed_inputs_raise():
    optimizer = SpeedOptimizer(replace(CONFIG, horizon_steps=10))
    with pytest.raises(ValueError, match="horizon steps"):
        optimizer.solve(SpeedProblem(s0_m=0.0, v0_mps=1.0, path_length_m=50.0, desired_speed_mps=5.0,
                                     stop_s_m=np.full(12, 30.0)))
    with pytest.raises(ValueError, match="v0_mps"):
        SpeedProblem(s0_m=0.0, v0_mps=-1.0, path_length_m=50.0, desired_speed_mps=5.0)
    with pytest.raises(ValueError, match="exactly one"):
        SpeedProblem(s0_m=0.0, v0_mps=1.0, path_length_m=50.0)
    with pytest.raises(ValueError, match="exactly one"):
        SpeedProblem(s0_m=0.0, v0_mps=1.0, path_length_m=50.0, desired_speed_mps=5.0, s_desired_m=np.ones(10))
    with pytest.raises(ValueError, match="strictly increasing"):
        SpeedProblem(s0_m=0.0, v0_mps=1.0, path_length_m=50.0, desired_speed_mps=5.0,
                     risk_s_m=np.array([0.0, 2.0, 1.0]), risk_values=np.zeros(3))
    with pytest.raises(ValueError, match="horizon lengths disagree"):
        SpeedProblem(s0_m=0.0, v0_mps=1.0, path_length_m=50.0, desired_speed_mps=5.0,
                     stop_s_m=np.full(10, 30.0), obstacle_s_m=np.full((1, 11), np.nan))
    with pytest.raises(ValueError, match="s0_m"):
        SpeedProblem(s0_m=np.nan, v0_mps=1.0, path_length_m=50.0, desired_speed_mps=5.0)
    with pytest.raises(ValueError, match="a_min_mps2"):
        OptimizerConfig(a_min_mps2=1.0)
    with pytest.raises(ValueError, match="horizon_steps"):
        OptimizerConfig(horizon_steps=0)
    with pytest.raises(ValueError, match="unknown OptimizerConfig preset"):
        OptimizerConfig.preset("nope")
    assert OptimizerConfig.preset("long_horizon").horizon_steps == 80


def test_importing_the_module_does_not_import_casadi_or_osqp():
    code = "import sys, sim.planning.optimizer; sys.exit(int('casadi' in sys.modules or 'osqp' in sys.modules))"
    root = Path(__file__).resolve().parents[2]
    assert subprocess.run([sys.executable, "-c", code], cwd=root, check=False).returncode == 0


def test_problem_without_risk_after_one_with_risk_matches_a_fresh_optimizer():
    free = SpeedProblem(s0_m=0.0, v0_mps=6.0, path_length_m=1000.0, desired_speed_mps=12.0, speed_limit_mps=14.0)
    used = SpeedOptimizer(CONFIG)
    used.solve(SpeedProblem(s0_m=0.0, v0_mps=6.0, path_length_m=1000.0, desired_speed_mps=12.0,
                            risk_s_m=RISK_S_M, risk_values=RISK_BUMP + 0.5))
    used.reset()
    np.testing.assert_allclose(used.solve(free).v_mps, SpeedOptimizer(CONFIG).solve(free).v_mps, atol=1e-6)


def test_obstacles_behind_the_ego_or_off_the_path_are_ignored(optimizer):
    base = SpeedProblem(s0_m=20.0, v0_mps=8.0, path_length_m=1000.0, desired_speed_mps=12.0)
    obstacles = np.full((2, K), np.nan)
    obstacles[0, :] = 15.0  # behind the ego
    optimizer.reset()
    plain = optimizer.solve(base)
    optimizer.reset()
    ignored = optimizer.solve(replace(base, obstacle_s_m=obstacles))
    np.testing.assert_allclose(ignored.v_mps, plain.v_mps, atol=1e-9)
    obstacles[1, 20:] = 45.0  # on the path ahead from step 21: now it matters
    optimizer.reset()
    assert optimizer.solve(replace(base, obstacle_s_m=obstacles)).v_mps[-1] < plain.v_mps[-1] - 1.0


# ------------------------------------------------------------------------------------------------------
# The safeguarded SQP (trust region, lowest exact cost) and the time-indexed risk R(s, t).

FINE_S_M = np.round(np.arange(0.0, 300.01, 0.1), 6)  # (M,) [m] a 0.1 m grid, so a band has sharp edges
RISK_CASES = {
    "band": ((FINE_S_M >= 30.0) & (FINE_S_M <= 45.0)).astype(float),  # (M,) [-] R = 1 on [30, 45] m
    "bump": np.exp(-0.5 * ((FINE_S_M - 37.5) / 4.0) ** 2),  # (M,) [-] Gaussian, sigma 4 m
}
# Issue 8's cases: w_risk = 5, v0 = 10 m/s, cold start. Plain SQP alternated there between about 500-600
# and 9,200 (band) and ended at 1,039 against 459 at 3 iterations (bump), returning its last iterate.
RISK_CASE_CONFIG = replace(CONFIG, w_risk=5.0)


def risk_case_problem(values: np.ndarray) -> SpeedProblem:
    return SpeedProblem(s0_m=0.0, v0_mps=10.0, path_length_m=1000.0, desired_speed_mps=12.0,
                        risk_s_m=FINE_S_M, risk_values=values)


@pytest.mark.parametrize("case", sorted(RISK_CASES))
def test_risk_case_returns_its_lowest_cost_iterate_and_settles(case):
    problem = risk_case_problem(RISK_CASES[case])
    solution = SpeedOptimizer(RISK_CASE_CONFIG).solve(problem)  # cold: sqp_iterations_cold = 10
    assert solution.ok and solution.iterations >= 2
    costs = solution.iterate_costs
    assert costs.shape == (solution.iterations,)
    assert np.all(solution.cost <= costs)  # never above any iterate, the best one included
    assert solution.best_iteration == int(np.argmin(costs)) + 1
    assert solution.cost == costs[solution.best_iteration - 1]
    assert solution.cost < 0.8 * costs[0]  # and the loop improved on plain SQP's first plan
    # The exact cost of the returned profile (R at its own positions).
    v_prev = np.concatenate(([problem.v0_mps], solution.v_mps[:-1]))
    assert_within_bounds(solution, problem, RISK_CASE_CONFIG)
    risk_cost = RISK_CASE_CONFIG.w_risk * np.sum(problem.risk_at(solution.s_m) * solution.v_mps**2)
    assert risk_cost <= solution.cost
    assert RISK_CASE_CONFIG.w_smooth * np.sum((solution.v_mps - v_prev) ** 2) <= solution.cost
    # Settled within the budget: a six times larger budget stops by itself and gains under 1 %.
    long = SpeedOptimizer(replace(RISK_CASE_CONFIG, sqp_iterations_cold=60)).solve(problem)
    assert long.iterations < 60
    assert long.cost <= solution.cost
    assert solution.cost <= 1.01 * long.cost
    # The accepted iterates' costs only go down (no oscillation).
    accepted = [costs[0]]
    for cost in long.iterate_costs[1:]:
        if cost < accepted[-1]:
            accepted.append(cost)
    assert long.cost == accepted[-1]


def test_band_is_approached_not_driven_through():
    solution = SpeedOptimizer(RISK_CASE_CONFIG).solve(risk_case_problem(RISK_CASES["band"]))
    in_band = (solution.s_m >= 30.0) & (solution.s_m <= 45.0)
    assert not np.any(in_band & (solution.v_mps > 2.0))  # plain SQP's last iterate crossed at ~12 m/s


def test_warm_started_drive_with_risk_never_returns_worse_than_its_iterates():
    optimizer = SpeedOptimizer(CONFIG)
    _, _, solutions, _ = drive(optimizer, crossing_drive_problem, steps=40)
    for solution in solutions:
        assert solution.ok
        assert np.all(solution.cost <= solution.iterate_costs)
        assert 0 <= solution.best_iteration <= solution.iterations
        assert solution.rejected_iterations <= solution.iterations


def test_time_indexed_risk_only_late_in_the_horizon_slows_the_ego_less_early():
    # Risk on [5, 25] m, which the ego passes in the first 2 s at 10 m/s.
    near = ((FINE_S_M >= 5.0) & (FINE_S_M <= 25.0)).astype(float)  # (M,) [-]
    t_s = CONFIG.dt_s * np.arange(1, K + 1)  # (K,) [s]
    always = np.tile(near, (K, 1))  # (K, M)
    late = np.where((t_s >= 3.0)[:, None], near[None, :], 0.0)  # (K, M): only from t = 3 s, when passed

    def plan(values):
        problem = SpeedProblem(s0_m=0.0, v0_mps=10.0, path_length_m=1000.0, desired_speed_mps=10.0,
                               risk_s_m=FINE_S_M, risk_values=values)
        solution = SpeedOptimizer(CONFIG).solve(problem)
        assert solution.ok
        return solution

    no_risk, with_always, with_late = plan(np.zeros_like(near)), plan(always), plan(late)
    early = t_s <= 2.0
    assert with_always.v_mps[early].mean() < no_risk.v_mps[early].mean() - 1.0  # the risk slows it
    assert with_late.v_mps[early].mean() > with_always.v_mps[early].mean() + 1.0
    np.testing.assert_allclose(with_late.v_mps, no_risk.v_mps, atol=0.1)  # passed before the risk is there


def test_identical_rows_match_the_one_dimensional_risk():
    problem = crossing_drive_problem(20.0, 11.0, 20)
    tiled = replace(problem, risk_values=np.tile(RISK_BUMP, (K, 1)))
    s_m = np.linspace(-5.0, 320.0, K)  # (K,) [m], past both ends of the grid
    np.testing.assert_allclose(tiled.risk_at(s_m), problem.risk_at(s_m), rtol=0, atol=1e-12)
    np.testing.assert_allclose(problem.risk_at(s_m), np.interp(s_m, RISK_S_M, RISK_BUMP))
    one_d, two_d = SpeedOptimizer(CONFIG).solve(problem), SpeedOptimizer(CONFIG).solve(tiled)
    np.testing.assert_allclose(two_d.v_mps, one_d.v_mps, atol=1e-6)
    np.testing.assert_allclose(two_d.cost, one_d.cost, rtol=1e-9)


def test_time_indexed_risk_reads_one_row_per_step():
    rows = np.arange(K, dtype=float)[:, None] * np.array([[1.0, 2.0]])  # (K, 2): row k - 1 is [k-1, 2(k-1)]
    problem = SpeedProblem(s0_m=0.0, v0_mps=1.0, path_length_m=50.0, desired_speed_mps=5.0,
                           risk_s_m=np.array([0.0, 10.0]), risk_values=rows)
    assert problem.horizon_steps() == K
    np.testing.assert_allclose(problem.risk_at(np.full(K, 5.0)), 1.5 * np.arange(K))
    with pytest.raises(ValueError, match=r"risk_at: expected s_m of shape \(40,\)"):
        problem.risk_at(np.zeros(3))


def test_time_indexed_risk_reads_the_same_numbers_compiled():
    """SpeedProblem.risk_at's compiled kernel (scenarios.kernels.risk_rows) against its numpy code, byte for byte."""
    pytest.importorskip("numba")
    from scenarios import geometry

    rng = np.random.default_rng(4)
    was = geometry.compiled_kernels() is not None
    try:
        for grid in (np.array([0.0, 10.0]), np.cumsum(rng.uniform(0.1, 2.0, 60)) - 5.0, RISK_S_M):
            problem = SpeedProblem(s0_m=0.0, v0_mps=1.0, path_length_m=50.0, desired_speed_mps=5.0, risk_s_m=grid,
                                   risk_values=rng.random((K, grid.size)))
            s_m = rng.uniform(grid[0] - 5.0, grid[-1] + 5.0, K)  # beyond both ends too
            s_m[:5] = grid[[0, -1, 1, 0, -1]]  # on nodes
            s_m[5] = np.nan
            geometry.use_kernels(False)
            reference = problem.risk_at(s_m)
            assert geometry.use_kernels(True) is not None
            assert problem.risk_at(s_m).tobytes() == reference.tobytes()
    finally:
        geometry.use_kernels(was)


def _varied_problems(rng: np.random.Generator) -> list[SpeedProblem]:
    """Every kind of input ``_prepare`` reads: limits (one, per step, infinite), stop lines (NaN: none), explicit
    reach targets, obstacles (behind the ego, off the path, several per step), time-indexed risk or none."""
    problems = []
    for case in range(24):
        s0, v0 = float(rng.uniform(0.0, 50.0)), float(rng.uniform(0.0, 16.0))
        fields = dict(s0_m=s0, v0_mps=v0, path_length_m=s0 + float(rng.uniform(5.0, 300.0)))
        if case % 3 == 2:
            fields["s_desired_m"] = s0 + np.cumsum(rng.uniform(0.0, 1.5, K))
        else:
            fields["desired_speed_mps"] = float(rng.uniform(0.0, 15.0))
        fields["speed_limit_mps"] = (rng.uniform(3.0, 15.0, K) if case % 4 == 1 else
                                     np.inf if case % 4 == 2 else float(rng.uniform(3.0, 15.0)))
        if case % 2:
            fields["stop_s_m"] = np.where(rng.random(K) < 0.5, np.nan, s0 + rng.uniform(-5.0, 60.0, K))
        if case % 5:
            obstacles = s0 + rng.uniform(-10.0, 80.0, (1 + case % 3, K))
            obstacles[rng.random(obstacles.shape) < 0.4] = np.nan
            obstacles[0, :2] = s0 if case % 5 == 1 else obstacles[0, :2]  # at the ego's own arc length: counted
            fields["obstacle_s_m"] = obstacles
        if case % 6 < 4:
            fields.update(risk_s_m=RISK_S_M, risk_values=rng.random((K, RISK_S_M.size)) * 0.3)
        problems.append(SpeedProblem(**fields))
    return problems


def test_parameters_and_plans_are_the_same_compiled():
    """_prepare's kernel (scenarios.kernels.speed_parameters) fills the parameters byte for byte as its numpy code,
    so the plans are the same; under each config that changes what it reads (no collision term, no risk)."""
    pytest.importorskip("numba")
    from scenarios import geometry

    was = geometry.compiled_kernels() is not None
    problems = _varied_problems(np.random.default_rng(5))
    try:
        for config in (CONFIG, replace(CONFIG, w_collision=0.0), replace(CONFIG, w_risk=0.0)):
            runs = []
            for enabled in (False, True):
                geometry.use_kernels(enabled)
                optimizer, out = SpeedOptimizer(config), []
                for problem in problems:
                    collision = optimizer._prepare(problem)
                    out.append((collision, optimizer._p_buf.tobytes()))
                    solution = optimizer.solve(problem)
                    out.append((solution.status, solution.v_mps.tobytes(), solution.s_m.tobytes(),
                                np.float64(solution.cost).tobytes(), solution.admm_iterations))
                runs.append(out)
            assert runs[0] == runs[1]
            collisions = {item[0] for item in runs[0][::2]}
            assert collisions == ({True, False} if config.w_collision > 0 else {False})
    finally:
        geometry.use_kernels(was)


def test_risk_shapes_are_validated():
    base = {"s0_m": 0.0, "v0_mps": 1.0, "path_length_m": 50.0, "desired_speed_mps": 5.0}
    grid = np.array([0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match=r"risk_values: expected shape \(M,\) or \(K, M\) with M = 3"):
        SpeedProblem(**base, risk_s_m=grid, risk_values=np.zeros(4))
    with pytest.raises(ValueError, match=r"got \(10, 4\)"):
        SpeedProblem(**base, risk_s_m=grid, risk_values=np.zeros((10, 4)))
    with pytest.raises(ValueError, match=r"got \(2, 10, 3\)"):
        SpeedProblem(**base, risk_s_m=grid, risk_values=np.zeros((2, 10, 3)))
    with pytest.raises(ValueError, match="horizon lengths disagree"):
        SpeedProblem(**base, risk_s_m=grid, risk_values=np.zeros((12, 3)), stop_s_m=np.full(10, 30.0))
    with pytest.raises(ValueError, match=r"must be >= 0, got -0.5 at index \(4, 2\)"):
        values = np.zeros((10, 3))
        values[4, 2] = -0.5
        SpeedProblem(**base, risk_s_m=grid, risk_values=values)
    with pytest.raises(ValueError, match=r"risk_values: holds NaN"):
        SpeedProblem(**base, risk_s_m=grid, risk_values=np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match=r"element 2 \(1.0\) follows 2.0"):
        SpeedProblem(**base, risk_s_m=np.array([0.0, 2.0, 1.0]), risk_values=np.zeros(3))
    with pytest.raises(ValueError, match="12 horizon steps, the optimizer 10"):
        SpeedOptimizer(replace(CONFIG, horizon_steps=10)).solve(
            SpeedProblem(**base, risk_s_m=grid, risk_values=np.zeros((12, 3))))
    with pytest.raises(ValueError, match="trust_region_shrink"):
        OptimizerConfig(trust_region_shrink=1.0)
    with pytest.raises(ValueError, match="trust_region_m"):
        OptimizerConfig(trust_region_m=0.0)


# Stored run of the optimizer before the trust region and R(s, t) (commit 47ab574): without risk the
# loop must give the same plans. (cost, v_1, v_K, s_K, SQP iterations, ADMM iterations), cold solves.
NO_RISK_BEFORE = {
    "free": (23.614649384300446, 5.1764016136308095, 8.148619919675173, 28.85159711198543, 1, 75),
    "blocked": (126.22817065954868, 10.038555561568254, 7.713939743681012, 46.54338785923213, 7, 250),
    "crossing": (126.2281702552608, 10.038555563998633, 7.7139397309164925, 36.543387861649, 7, 250),
    "stop_line": (91.75973238042465, 11.865657157277864, 6.124451146549732, 34.99881243773399, 1, 475),
    "warm_drive": (172.53701646075945, 11.051294197620107, 6.933635101584915, 56.683809657743765, 3, 75),
}


def no_risk_problems() -> dict[str, SpeedProblem]:
    t_s = CONFIG.dt_s * np.arange(1, K + 1)  # (K,) [s]
    crossing = np.where((t_s >= 2.0) & (t_s <= 5.0), 40.0, np.nan)[None, :]  # (1, K)
    return {
        "free": SpeedProblem(s0_m=0.0, v0_mps=5.0, path_length_m=1000.0, desired_speed_mps=12.0,
                             speed_limit_mps=15.0),
        "blocked": SpeedProblem(s0_m=10.0, v0_mps=10.0, path_length_m=1000.0, desired_speed_mps=12.0,
                                obstacle_s_m=np.full((1, K), 50.0)),
        "crossing": SpeedProblem(s0_m=0.0, v0_mps=10.0, path_length_m=1000.0, desired_speed_mps=12.0,
                                 speed_limit_mps=13.0, obstacle_s_m=crossing),
        "stop_line": SpeedProblem(s0_m=0.0, v0_mps=12.0, path_length_m=1000.0, desired_speed_mps=12.0,
                                  stop_s_m=np.full(K, 35.0)),
    }


def warm_drive_last_solution() -> SpeedSolution:
    """The 20th warm-started plan of the crossing drive without risk."""
    return drive(SpeedOptimizer(CONFIG), no_risk_crossing_drive_problem, steps=20)[2][-1]


def test_without_risk_the_plans_are_those_of_the_optimizer_before_the_trust_region():
    optimizer = SpeedOptimizer(CONFIG)
    solutions = {}
    for name, problem in no_risk_problems().items():
        optimizer.reset()
        solutions[name] = optimizer.solve(problem)
    solutions["warm_drive"] = warm_drive_last_solution()
    for name, solution in solutions.items():
        cost, v_first, v_last, s_last, iterations, admm = NO_RISK_BEFORE[name]
        got = (solution.cost, solution.v_mps[0], solution.v_mps[-1], solution.s_m[-1])
        np.testing.assert_allclose(got, (cost, v_first, v_last, s_last), rtol=1e-12, atol=0, err_msg=name)
        assert (solution.iterations, solution.admm_iterations) == (iterations, admm), name
        assert solution.best_iteration == solution.iterations and solution.rejected_iterations == 0
        assert solution.trust_region_m == np.inf and solution.iterate_costs.size == 0


def test_solution_still_builds_from_its_original_fields():
    t_s = np.arange(1, 4) * 0.1
    solution = SpeedSolution(t_s, t_s, t_s, t_s, "solved", True, 0.0, 1, 10, 1.0)
    assert solution.best_iteration == -1 and solution.iterate_costs.size == 0


def test_presence_risk_cost_spends_less_time_in_the_risk_where_the_papers_cost_slows_inside_it():
    # A crossing: risk on [20, 30] m while an agent passes (t in [2, 3.5] s); the ego comes at 8 m/s.
    s_grid = np.arange(0.0, 200.0, 0.5)  # (M,) [m]
    t_s = CONFIG.dt_s * np.arange(1, K + 1)  # (K,) [s]
    band = ((s_grid >= 20.0) & (s_grid <= 30.0)).astype(float)
    values = np.where(((t_s >= 2.0) & (t_s <= 3.5))[:, None], band[None, :], 0.0)  # (K, M)
    problem = SpeedProblem(s0_m=0.0, v0_mps=8.0, path_length_m=1000.0, desired_speed_mps=10.0,
                           risk_s_m=s_grid, risk_values=values)

    def exposure(config: OptimizerConfig) -> float:
        solution = SpeedOptimizer(config).solve(problem)
        assert solution.ok
        assert_within_bounds(solution, problem, config)
        return float(problem.risk_at(solution.s_m).sum())  # steps spent in the band while it is there

    paper = exposure(CONFIG)
    ignored = exposure(replace(CONFIG, w_risk=0.0))
    presence = exposure(replace(CONFIG, risk_cost="presence", w_risk=20.0))
    assert presence < ignored - 0.5 < paper - 1.0


def test_risk_slope_is_the_derivative_of_the_interpolated_risk():
    s_grid = np.arange(0.0, 50.0)
    problem = SpeedProblem(s0_m=0.0, v0_mps=5.0, path_length_m=100.0, desired_speed_mps=5.0, risk_s_m=s_grid,
                           risk_values=np.tile(0.02 * s_grid, (K, 1)))  # (K, M): R = 0.02 s
    np.testing.assert_allclose(problem.risk_slope_at(np.linspace(5.0, 40.0, K)), 0.02, atol=1e-12)
    with pytest.raises(ValueError, match="risk_cost"):
        OptimizerConfig(risk_cost="exposure")
