"""Speed-optimizer latency: ``SpeedOptimizer.solve`` against OSQP called directly on the same QPs.

A representative closed-loop drive (risk bumps ahead, obstacles crossing the path, a speed limit) is
planned step by step; every step's QP is recorded. The baseline sets one ``osqp.OSQP`` up once with the
same settings and setup data and, per step, only updates the recorded numbers, warm-starts from its
previous solution shifted by one step (as the optimizer does) and solves. Both run in this process,
interleaved over several rounds; medians are over all rounds. ``ratio`` is of wall-time medians; ``cpu_ratio``
of this thread's CPU-time medians (``time.thread_time``), which a busy machine disturbs less. The full SQP
solve is also timed on the same problems without their risk (obstacles and speed limit only, as the methods
without a risk term plan), where the loop is plain SQP with no trust region.

    riskmap bench planner [--json] [--steps 300] [--rounds 3] [--horizons 40 80]
"""

from __future__ import annotations

import argparse
import gc
import time
from dataclasses import replace

import numpy as np

from sim.bench import print_report
from sim.planning.optimizer import OptimizerConfig, QpData, SpeedOptimizer, SpeedProblem

PATH_LENGTH_M = 800.0  # [m]
DESIRED_SPEED_MPS = 12.0  # [m/s]
SPEED_LIMIT_MPS = 14.0  # [m/s]
RISK_S_M = np.arange(0.0, PATH_LENGTH_M + 1.0, 1.0)  # (M,) [m]
# (M,) [-]: two occlusion-risk bumps ahead (peak 0.8 and 0.6, 10 m wide).
RISK_VALUES = (0.8 * np.exp(-0.5 * ((RISK_S_M - 60.0) / 10.0) ** 2)
               + 0.6 * np.exp(-0.5 * ((RISK_S_M - 190.0) / 10.0) ** 2))
# Obstacles crossing the path: (arc length [m], first and last time on the path [s]).
CROSSINGS = ((90.0, 6.0, 9.5), (230.0, 17.0, 21.0))


def make_problem(s0_m: float, v0_mps: float, step: int, config: OptimizerConfig) -> SpeedProblem:
    """The drive's planning problem at closed-loop ``step`` (time ``step * dt_s``)."""
    k = config.horizon_steps
    t_s = (step + np.arange(1, k + 1)) * config.dt_s  # (K,) absolute time of each horizon step
    obstacle_s_m = np.full((len(CROSSINGS), k), np.nan)  # (O, K)
    for row, (s_m, t_in_s, t_out_s) in enumerate(CROSSINGS):
        obstacle_s_m[row, (t_s >= t_in_s) & (t_s <= t_out_s)] = s_m
    return SpeedProblem(s0_m=s0_m, v0_mps=v0_mps, path_length_m=PATH_LENGTH_M,
                        desired_speed_mps=DESIRED_SPEED_MPS, speed_limit_mps=SPEED_LIMIT_MPS,
                        risk_s_m=RISK_S_M, risk_values=RISK_VALUES, obstacle_s_m=obstacle_s_m)


def drive(optimizer: SpeedOptimizer, steps: int) -> tuple[list[SpeedProblem], list[QpData]]:
    """Plan the drive closed loop (the ego follows each plan's first step); the problems and their QPs."""
    problems, qps = [], []
    s_m, v_mps = 0.0, 8.0
    optimizer.reset()
    for step in range(steps):
        problem = make_problem(s_m, v_mps, step, optimizer.config)
        solution = optimizer.solve(problem)
        problems.append(problem)
        qps.append(optimizer.qp_data())
        s_m, v_mps = float(solution.s_m[0]), float(solution.v_mps[0])
    return problems, qps


def time_optimizer(optimizer: SpeedOptimizer, problems: list[SpeedProblem],
                   cpu: list[float] | None = None) -> tuple[list[float], list[int]]:
    """Per-solve wall time [s] and OSQP iterations of ``optimizer.solve`` over the recorded problems; the
    per-solve CPU time of this thread [s] is appended to ``cpu`` where given."""
    optimizer.reset()
    times, iterations = [], []
    for problem in problems:
        cpu_start = time.thread_time()
        start = time.perf_counter()
        solution = optimizer.solve(problem)
        times.append(time.perf_counter() - start)
        if cpu is not None:
            cpu.append(time.thread_time() - cpu_start)
        iterations.append(solution.admm_iterations)
    return times, iterations


class DirectOsqp:
    """The baseline: one OSQP object, set up once, fed recorded QP numbers, warm-started shifted."""

    def __init__(self, setup: QpData, config: OptimizerConfig) -> None:
        import osqp

        k = config.horizon_steps
        self.k, self.dt_s = k, config.dt_s
        self.solver = osqp.OSQP()
        self.solver.setup(setup.P, setup.q, setup.A, setup.l, setup.u, eps_abs=config.eps_abs,
                          eps_rel=config.eps_rel, max_iter=config.max_iter,
                          adaptive_rho_interval=config.adaptive_rho_interval,
                          check_dualgap=config.check_dualgap, polishing=False, warm_starting=True,
                          verbose=False)
        base = np.minimum(np.arange(1, k + 1), k - 1)
        self.shift_x = np.concatenate([base, base + k])
        self.shift_y = np.concatenate([base + j * k for j in range(4)])

    def run(self, qps: list[QpData], problems: list[SpeedProblem],
            cpu: list[float] | None = None) -> tuple[list[float], list[int]]:
        k = self.k
        x_prev = y_prev = None
        s0_prev = 0.0
        times, iterations = [], []
        for qp, problem in zip(qps, problems, strict=True):
            px = qp.P.data
            cpu_start = time.thread_time()
            start = time.perf_counter()
            self.solver.update(Px=px, q=qp.q, l=qp.l, u=qp.u)  # A is constant, as in the optimizer
            if x_prev is None:
                self.solver.warm_start(x=np.zeros(2 * k), y=np.zeros(4 * k))
            else:
                x_ws = x_prev[self.shift_x]
                x_ws[2 * k - 1] += x_ws[k - 1] * self.dt_s
                x_ws[k:] += s0_prev - problem.s0_m
                self.solver.warm_start(x=x_ws, y=y_prev[self.shift_y])
            result = self.solver.solve(raise_error=False)
            x_prev, y_prev = np.array(result.x), np.array(result.y)
            times.append(time.perf_counter() - start)
            if cpu is not None:
                cpu.append(time.thread_time() - cpu_start)
            iterations.append(int(result.info.iter))
            s0_prev = problem.s0_m
        return times, iterations


def bench_horizon(horizon_steps: int, steps: int, rounds: int) -> dict[str, float]:
    """Medians for one horizon: one SQP iteration vs direct OSQP, and the full SQP solve."""
    config = replace(OptimizerConfig(), horizon_steps=horizon_steps, sqp_iterations=1, sqp_iterations_cold=1)
    optimizer = SpeedOptimizer(config)
    setup = optimizer.qp_data()  # before any solve: the data OSQP was set up (and scaled) with
    problems, qps = drive(optimizer, steps)
    baseline = DirectOsqp(setup, config)
    default = OptimizerConfig()
    full = SpeedOptimizer(replace(config, sqp_iterations=default.sqp_iterations,
                                  sqp_iterations_cold=default.sqp_iterations_cold))
    no_risk = [replace(problem, risk_s_m=np.zeros(0), risk_values=np.zeros(0)) for problem in problems]
    ours, theirs, full_times, no_risk_times = [], [], [], []
    ours_cpu, theirs_cpu = [], []
    ours_iter, theirs_iter = [], []
    gc.collect()
    gc.disable()
    try:
        for _ in range(rounds):
            times, iterations = time_optimizer(optimizer, problems, ours_cpu)
            ours += times
            ours_iter += iterations
            times, iterations = baseline.run(qps, problems, theirs_cpu)
            theirs += times
            theirs_iter += iterations
            full_times += time_optimizer(full, problems)[0]
            no_risk_times += time_optimizer(full, no_risk)[0]
    finally:
        gc.enable()
    median_us = 1e6 * float(np.median(ours))
    baseline_us = 1e6 * float(np.median(theirs))
    return {
        "median_us": median_us,
        "baseline_median_us": baseline_us,
        "ratio": median_us / baseline_us,
        "cpu_median_us": 1e6 * float(np.median(ours_cpu)),
        "baseline_cpu_median_us": 1e6 * float(np.median(theirs_cpu)),
        "cpu_ratio": float(np.median(ours_cpu) / np.median(theirs_cpu)),
        "p90_us": 1e6 * float(np.percentile(ours, 90)),
        "baseline_p90_us": 1e6 * float(np.percentile(theirs, 90)),
        "sqp_median_us": 1e6 * float(np.median(full_times)),
        "sqp_no_risk_median_us": 1e6 * float(np.median(no_risk_times)),
        "sqp_iterations": full.config.sqp_iterations,
        "admm_iterations_median": float(np.median(ours_iter)),
        "baseline_admm_iterations_median": float(np.median(theirs_iter)),
        "solves": len(ours),
        "horizon_steps": horizon_steps,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--steps", type=int, default=300, help="closed-loop steps per round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds")
    parser.add_argument("--horizons", type=int, nargs="+", default=[40, 80], help="K values; first unsuffixed")
    args = parser.parse_args(argv)
    report: dict[str, float] = {}
    for index, horizon in enumerate(args.horizons):
        figures = bench_horizon(horizon, args.steps, args.rounds)
        suffix = "" if index == 0 else f"_k{horizon}"
        report.update({f"{key}{suffix}": value for key, value in figures.items()})
    print_report(report, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
