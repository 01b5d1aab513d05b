"""Speed of a sweep: episodes per core-minute, 1 -> 2 workers, Ray against the local pool, fixed cost vs stepping.

One small sweep (the built-in corpus's first ``--scenes`` scenes, NOAP and Ours, both protocols, one
point) runs side by side in this process: once on the local pool with 1 worker, once with 2, once
on a local Ray with 2 CPUs (after a warm-up run that fills the network cache, so no run pays for
conversions). Then one scene's episode is run in this process with 1 step and with its full length,
per protocol: the difference is the stepping, the rest is the per-episode fixed cost (scene set-up,
SUMO's start and the network load, the ground-truth labels); the model load is ``make_planner("ours")``.

Prints one JSON object: ``episodes_per_core_minute`` per protocol (1 worker: busy time of the worker
per episode), ``speedup_1_to_2_workers`` (target >= 1.85), ``driver_cpu_share`` (the driver's CPU time
while the episodes ran, over the wall time: the share of one core that writing the rows takes),
``ray_overhead`` (Ray's wall time over the pool's on the same sweep, minus 1, without and with
``ray.init``; target <= 0.10), ``fixed_cost_s`` (an episode after the first of its scene in a worker,
which keeps its planner, network and libsumo; ``fixed_cost_cpu_s`` the same in CPU time, which a busy machine
moves less) and ``fixed_cost_first_episode_s`` (nothing kept yet),
``step_ms`` per protocol, ``model_load_s``, and the closed loop's ``closed_step_median_ms``
without a model (target <= 2 ms on a quiet machine). The numbers are only as quiet as the machine:
the load average before and after is printed beside them.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np


def _spec(corpus: Path, scenes: int, methods: list[str]) -> dict:
    return {"name": "bench", "methods": methods, "protocols": ["open_loop", "closed_loop"],
            "scenes": {"paths": [str(corpus)], "limit": scenes}, "grid": {}}


def _timed_sweep(spec, out: Path, **options) -> tuple[float, object]:
    from sim.engine import sweep

    start = time.perf_counter()
    result = sweep.run_sweep(spec, out, progress=False, **options)
    return time.perf_counter() - start, result


def _driver_share(result, wall_s: float) -> float:
    """The driver's CPU time while the episodes ran, as a share of one core over the sweep's wall time."""
    return round(float(getattr(result, "driver_cpu_s", float("nan"))) / wall_s, 4)


def main(argv: list[str] | None = None) -> int:
    import argparse

    import results
    from sim.config import RunConfig
    from sim.corpora import default_corpus
    from sim.engine import sweep
    from sim.engine.runner import run_episode
    from sim.planning.methods import make_planner

    parser = argparse.ArgumentParser(prog="riskmap bench sweep", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="(the output is always one JSON object)")
    parser.add_argument("--scenes", type=int, default=2, help="scenes of the built-in corpus (default 2)")
    parser.add_argument("--methods", nargs="+", default=["noap", "ours"], help="methods (default noap ours)")
    parser.add_argument("--no-ray", action="store_true", help="leave Ray out")
    args = parser.parse_args(argv)
    corpus = default_corpus(progress=False)
    spec = sweep.spec_from_dict(_spec(corpus, args.scenes, args.methods), "bench")
    root = Path(tempfile.mkdtemp(prefix="riskmap-bench-sweep-"))
    import os

    out: dict[str, object] = {"scenes": args.scenes, "methods": args.methods, "cpus": os.cpu_count(),
                              "load_average_1min_before": round(os.getloadavg()[0], 2)}
    _timed_sweep(spec, root / "warmup", workers=1)  # network conversions cached; imports warm
    wall_1, one = _timed_sweep(spec, root / "local-1", workers=1)
    wall_2, two = _timed_sweep(spec, root / "local-2", workers=2)
    out["episodes"] = one.total
    out["failed"] = one.failed + two.failed
    out["wall_s"] = {"local_1_worker": round(wall_1, 2), "local_2_workers": round(wall_2, 2)}
    out["speedup_1_to_2_workers"] = round(wall_1 / wall_2, 3)
    out["driver_cpu_share"] = {"local_1_worker": _driver_share(one, wall_1),
                               "local_2_workers": _driver_share(two, wall_2)}
    rows = results.load_sweep(root / "local-1")
    out["episodes_per_core_minute"] = {
        protocol: round(60.0 * len(group) / float(group["wall_time_s"].sum()), 2)
        for protocol, group in rows.groupby("protocol")}
    out["episodes_per_core_minute_whole_run"] = round(60.0 * one.total / wall_1, 2)
    if not args.no_ray:
        from sim.engine.ray import RayExecutor

        executor = RayExecutor(2)
        start = time.perf_counter()
        executor.start()
        init_s = time.perf_counter() - start
        try:
            wall_ray, on_ray = _timed_sweep(spec, root / "ray-2", engine="ray", workers=2, executor=executor)
        finally:
            executor.close()
        out["failed"] = int(out["failed"]) + on_ray.failed
        out["wall_s"] |= {"ray_2_workers": round(wall_ray, 2), "ray_init": round(init_s, 2)}
        out["driver_cpu_share"]["ray_2_workers"] = _driver_share(on_ray, wall_ray)
        out["ray_overhead"] = {"without_init": round(wall_ray / wall_2 - 1.0, 3),
                               "with_init": round((wall_ray + init_s) / wall_2 - 1.0, 3)}
        a, b = results.load_sweep(root / "local-2"), results.load_sweep(root / "ray-2")
        columns = [c for c in a.columns if c not in sweep.TIMING_COLUMNS and c != "step_median_ms"]
        keys = ["point_id", "scenario_id", "method", "protocol", "seed"]  # rows land in completion order
        a, b = (frame[columns].sort_values(keys).reset_index(drop=True) for frame in (a, b))
        out["ray_rows_equal_local"] = bool(a.equals(b))
    # per-episode fixed cost against stepping, in this process
    from scenarios.womd import iter_scenarios

    scene = next(iter(iter_scenarios(corpus)))
    start = time.perf_counter()
    make_planner("ours")
    out["model_load_s"] = round(time.perf_counter() - start, 3)
    fixed, fresh, step, fixed_cpu = {}, {}, {}, {}
    for protocol in ("open_loop", "closed_loop"):
        walls, walls_fresh, cpus = {}, {}, {}
        for steps in (1, 80):
            config = RunConfig(protocols=(protocol,), open_loop=_open(steps),
                               closed_loop=_closed(steps))
            best = best_fresh = best_cpu = np.inf
            for _ in range(2):
                _forget()  # the first episode of a worker: nothing kept yet
                row, _ = run_episode(scene, "noap", 0, config, protocol=protocol)
                best_fresh = min(best_fresh, row["wall_time_s"])
                for _ in range(2):  # the episodes after it, in the same worker (planner, network, libsumo kept)
                    cpu = time.process_time()
                    row, _ = run_episode(scene, "noap", 0, config, protocol=protocol)
                    best_cpu = min(best_cpu, time.process_time() - cpu)  # CPU time: less at the mercy of the load
                    best = min(best, row["wall_time_s"])
            walls[steps], walls_fresh[steps] = (best, row["num_steps"]), (best_fresh, row["num_steps"])
            cpus[steps] = best_cpu
        (w1, n1), (w80, n80) = walls[1], walls[80]
        per_step = (w80 - w1) / max(n80 - n1, 1)
        step[protocol] = round(per_step * 1e3, 2)
        fixed[protocol] = round(w1 - per_step * n1, 3)
        fresh[protocol] = round(walls_fresh[1][0] - per_step * walls_fresh[1][1], 3)
        fixed_cpu[protocol] = round(cpus[1] - (cpus[80] - cpus[1]) / max(n80 - n1, 1) * n1, 4)
        if protocol == "closed_loop":
            out["closed_step_median_ms"] = round(float(row.get("step_median_ms", np.nan)), 3)
    out["fixed_cost_s"] = fixed  # what a worker pays per episode once it has run one of the scene
    out["fixed_cost_first_episode_s"] = fresh  # a worker's first episode (nothing kept)
    out["fixed_cost_cpu_s"] = fixed_cpu  # the same as fixed_cost_s, in CPU time of this process (libsumo included)
    out["step_ms"] = step
    out["fixed_share_of_episode"] = {p: round(fixed[p] / (fixed[p] + step[p] * 80e-3), 3) for p in fixed}
    out["load_average_1min_after"] = round(os.getloadavg()[0], 2)  # a load above the CPUs: the figures are noise
    print(json.dumps(out))
    return 0


def _forget() -> None:
    from sim.engine import runner

    forget = getattr(runner, "forget_reused", None)  # absent from code that keeps nothing between episodes
    if forget is not None:
        forget()


def _open(steps: int):
    from sim.config import OpenLoopConfig

    return OpenLoopConfig(plan_steps=steps)


def _closed(steps: int):
    from sim.config import ClosedLoopConfig

    return ClosedLoopConfig(max_steps=steps, write_outputs=False)


if __name__ == "__main__":
    raise SystemExit(main())
