"""Speed of a sweep: episodes per core-minute, 1 -> 2 workers, Ray against the local pool, fixed cost vs stepping.

One sweep (the built-in corpus's first ``--scenes`` scenes, default 16: NOAP and Ours, both protocols, one
point, 64 episodes, about 27 s on one worker of the project's quiet machine, so that start-up is a small share)
runs side by side in this process: once on the local pool with 1 worker, once with 2, once on a local Ray with 2
CPUs. A warm-up sweep first (the closed loop, 2 steps per episode) fills the network cache, so that no run pays
for conversions, and starts the pool's forkserver with the same preload. Then one scene's episode is run in
this process with 1 step and with its full length, per protocol: the difference is the stepping, the rest is the
per-episode fixed cost (scene set-up, SUMO's start and the network load, the ground-truth labels); the model load
is ``make_planner("ours")``.

Prints one JSON object:

- ``wall_s`` per run, ``speedup_1_to_2_workers`` (wall over wall; target >= 1.85) and ``ray_overhead`` (Ray's
  wall over the pool's on the same sweep, minus 1, without and with ``ray.init``; target <= 0.10). The pool's
  forkserver has imported the sweep's modules since the warm-up sweep, so Ray's workers import them before the
  timed part too (``ray_worker_warm_up``, counted with ``ray_init``); ``ray_system_cpu_share``: the CPU that Ray's
  own processes (raylet, GCS, agents) took during its sweep, as a share of one core;
- ``phases`` per run, from the chunks' start and end in their workers (``SweepResult.chunk_log``): ``plan_s``
  (the driver's planning before the first dispatch), ``startup_s`` (dispatch to a worker's first chunk: its start,
  imports and warm-up; mean over workers), ``first_chunk_s`` (that chunk's length, which pays the first
  episode's set-up of each planner and scene), ``steady_episodes_per_s`` (the sum over workers of their
  episodes after their first chunk over the time they took: the rate a long sweep runs at), ``tail_idle_s``
  (mean time a worker idled at the end waiting for the last one), ``end_s`` (dispatch to the last chunk's
  end), ``after_last_s`` (the last chunk's end to ``run_sweep``'s return: the last rows, the sweep's index, the
  pool's shutdown), the workers' CPU time per episode in their first chunk and after it
  (``first_chunk_cpu_s_per_episode``, ``steady_cpu_s_per_episode``: what a busy machine moves less) and the
  driver's CPU time in planning and after the last chunk (``plan_cpu_s``, ``after_last_cpu_s``);
  ``speedup_1_to_2_workers_steady`` and ``ray_overhead.steady_state`` compare the steady rates;
- ``episodes_per_core_minute`` per protocol (1 worker: busy time of the worker per episode),
  ``driver_cpu_share`` (the driver's CPU time while the episodes ran, over the wall time: the share of one core
  that writing the rows takes);
- ``fixed_cost_s`` (an episode after the first of its scene in a worker, which keeps its planner, network and
  libsumo; ``fixed_cost_cpu_s`` the same in CPU time, which a busy machine moves less) and
  ``fixed_cost_first_episode_s`` (nothing kept yet), ``step_ms`` per protocol, ``model_load_s``, and the closed
  loop's ``closed_step_median_ms`` without a model (target <= 2 ms on a quiet machine).

The numbers are only as quiet as the machine: the load average before and after is printed beside them.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

DEFAULT_SCENES = 16  # 64 episodes: about 27 s on one worker of the project's quiet machine, start-up a few per cent


def _spec(corpus: Path, scenes: int, methods: list[str], protocols: tuple[str, ...] = ("open_loop", "closed_loop"),
          config: dict | None = None) -> dict:
    return {"name": "bench", "methods": methods, "protocols": list(protocols),
            "scenes": {"paths": [str(corpus)], "limit": scenes}, "grid": {}, "config": config or {}}


def _timed_sweep(spec, out: Path, **options) -> tuple[float, float, object]:
    """``run_sweep``'s wall time, this process's CPU time in it, and its result."""
    from sim.engine import sweep

    start, cpu = time.perf_counter(), time.process_time()
    result = sweep.run_sweep(spec, out, progress=False, **options)
    return time.perf_counter() - start, time.process_time() - cpu, result


def _driver_share(result, wall_s: float) -> float:
    """The driver's CPU time while the episodes ran, as a share of one core over the sweep's wall time."""
    return round(float(result.driver_cpu_s) / wall_s, 4)


def phases(result, wall_s: float | None = None, cpu_s: float | None = None) -> dict[str, float]:
    """Where a sweep's wall time went, from its chunks' start and end in their workers (the module's docstring);
    with ``run_sweep``'s wall and CPU time (``_timed_sweep``), also what came after the last chunk's end."""
    chunks = defaultdict(list)
    for chunk in result.chunk_log:
        chunks[chunk.worker].append(chunk)
    end = max(chunk.finished_s for chunk in result.chunk_log)
    startup, first, first_cpu, rate, later_cpu, idle = [], [], [], 0.0, [], []
    for worker in chunks.values():
        worker.sort(key=lambda chunk: chunk.started_s)
        startup.append(worker[0].started_s)
        first.append(worker[0].finished_s - worker[0].started_s)
        first_cpu.append(worker[0].cpu_s / worker[0].episodes)
        if len(worker) > 1:
            rate += sum(chunk.episodes for chunk in worker[1:]) / (worker[-1].finished_s - worker[0].finished_s)
            later_cpu += [chunk.cpu_s / chunk.episodes for chunk in worker[1:] for _ in range(chunk.episodes)]
        idle.append(end - worker[-1].finished_s)
    out = {"plan_s": round(result.dispatch_s, 3), "startup_s": round(float(np.mean(startup)), 3),
           "first_chunk_s": round(float(np.mean(first)), 3), "steady_episodes_per_s": round(rate, 3),
           "tail_idle_s": round(float(np.mean(idle)), 3), "end_s": round(end, 3), "workers_seen": len(chunks),
           "first_chunk_cpu_s_per_episode": round(float(np.mean(first_cpu)), 4),
           "steady_cpu_s_per_episode": round(float(np.mean(later_cpu)), 4) if later_cpu else float("nan"),
           "plan_cpu_s": round(result.dispatch_cpu_s, 3)}
    if wall_s is not None:
        # the last chunk's end (a worker's clock) to run_sweep's return: the last rows written, the index, the pool shut
        out["after_last_s"] = round(wall_s - result.dispatch_s - end, 3)
    if cpu_s is not None:
        out["after_last_cpu_s"] = round(cpu_s - result.dispatch_cpu_s - result.driver_cpu_s, 3)
    return out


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
    parser.add_argument("--scenes", type=int, default=DEFAULT_SCENES,
                        help=f"scenes of the built-in corpus, 4 episodes each (default {DEFAULT_SCENES})")
    parser.add_argument("--methods", nargs="+", default=["noap", "ours"], help="methods (default noap ours)")
    parser.add_argument("--no-ray", action="store_true", help="leave Ray out")
    args = parser.parse_args(argv)
    corpus = default_corpus(progress=False)
    spec = sweep.spec_from_dict(_spec(corpus, args.scenes, args.methods), "bench")
    root = Path(tempfile.mkdtemp(prefix="riskmap-bench-sweep-"))
    import os

    out: dict[str, object] = {"scenes": args.scenes, "methods": args.methods, "cpus": os.cpu_count(),
                              "load_average_1min_before": round(os.getloadavg()[0], 2)}
    # network conversions cached, the forkserver started with the sweep's preload: 2 steps per closed-loop episode
    warm = sweep.spec_from_dict(_spec(corpus, args.scenes, args.methods, ("closed_loop",),
                                      {"closed_loop": {"max_steps": 2}}), "bench warm-up")
    _timed_sweep(warm, root / "warmup", workers=2)
    runs = {"local_1_worker": {"workers": 1}, "local_2_workers": {"workers": 2}}
    results_of, walls, cpus = {}, {}, {}
    for name, options in runs.items():
        walls[name], cpus[name], results_of[name] = _timed_sweep(spec, root / name, **options)
    one, two = results_of["local_1_worker"], results_of["local_2_workers"]
    wall_1, wall_2 = walls["local_1_worker"], walls["local_2_workers"]
    out["episodes"] = one.total
    out["failed"] = one.failed + two.failed
    out["wall_s"] = {"local_1_worker": round(wall_1, 2), "local_2_workers": round(wall_2, 2)}
    out["speedup_1_to_2_workers"] = round(wall_1 / wall_2, 3)
    out["phases"] = {name: phases(result, walls[name], cpus[name]) for name, result in results_of.items()}
    out["speedup_1_to_2_workers_steady"] = round(out["phases"]["local_2_workers"]["steady_episodes_per_s"]
                                                 / out["phases"]["local_1_worker"]["steady_episodes_per_s"], 3)
    out["driver_cpu_share"] = {"local_1_worker": _driver_share(one, wall_1),
                               "local_2_workers": _driver_share(two, wall_2)}
    rows = results.load_sweep(root / "local_1_worker")
    out["episodes_per_core_minute"] = {
        protocol: round(60.0 * len(group) / float(group["wall_time_s"].sum()), 2)
        for protocol, group in rows.groupby("protocol")}
    out["episodes_per_core_minute_whole_run"] = round(60.0 * one.total / wall_1, 2)
    out["rows_equal_1_vs_2_workers"] = _same_rows(root / "local_1_worker", root / "local_2_workers")
    if not args.no_ray:
        from sim.engine.ray import RayExecutor

        executor = RayExecutor(2)
        start = time.perf_counter()
        executor.start()
        init_s = time.perf_counter() - start
        try:
            # Ray's workers import the sweep's modules before the timed part, as the pool's forkserver has since the
            # warm-up sweep (a sweep's own warm-up overlaps this with its planning; here it is timed on its own)
            start = time.perf_counter()
            executor.warm_up(sweep.warm_worker, sweep.warm_up_for(spec), wait=True)
            warm_s = time.perf_counter() - start
            guard = executor.local.guard.pid
            before = _tree_cpu_s(guard)
            wall_ray, cpu_ray, on_ray = _timed_sweep(spec, root / "ray_2_workers", engine="ray", workers=2,
                                                     executor=executor)
            after = _tree_cpu_s(guard)
        finally:
            executor.close()
        out["failed"] = int(out["failed"]) + on_ray.failed
        out["wall_s"] |= {"ray_2_workers": round(wall_ray, 2), "ray_init": round(init_s, 2),
                          "ray_worker_warm_up": round(warm_s, 2)}
        out["phases"]["ray_2_workers"] = phases(on_ray, wall_ray, cpu_ray)
        out["driver_cpu_share"]["ray_2_workers"] = _driver_share(on_ray, wall_ray)
        # Ray's own processes (raylet, GCS, agents) during the sweep, as a share of one core: what they take from the
        # workers on a machine with as many cores as workers
        out["ray_system_cpu_share"] = round((after[0] - before[0]) / wall_ray, 4)
        out["ray_workers_cpu_s"] = round(after[1] - before[1], 2)
        out["ray_overhead"] = {"without_init": round(wall_ray / wall_2 - 1.0, 3),
                               "with_init": round((wall_ray + init_s + warm_s) / wall_2 - 1.0, 3),
                               "steady_state": round(out["phases"]["local_2_workers"]["steady_episodes_per_s"]
                                                     / out["phases"]["ray_2_workers"]["steady_episodes_per_s"]
                                                     - 1.0, 3)}
        out["ray_rows_equal_local"] = _same_rows(root / "local_2_workers", root / "ray_2_workers")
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
    import shutil

    shutil.rmtree(root, ignore_errors=True)  # 120 episodes x 4 sweeps: tens of MB
    print(json.dumps(out))
    return 0


def _tree_cpu_s(root_pid: int) -> tuple[float, float]:
    """CPU time [s] of the processes under ``root_pid`` (Linux ``/proc``): Ray's own (raylet, GCS, its agents) and its
    workers' (``ray::`` processes), the ones alive now."""
    import os

    tick = os.sysconf("SC_CLK_TCK")
    parents, cpu, worker = {}, {}, {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{entry}/cmdline", "rb") as cmdline:
                worker[int(entry)] = cmdline.read().startswith(b"ray::")
        except OSError:
            continue
        parents[int(entry)] = int(fields[1])
        cpu[int(entry)] = (int(fields[11]) + int(fields[12])) / tick  # utime + stime
    def under(pid: int) -> bool:
        while pid > 1:
            if pid == root_pid:
                return True
            pid = parents.get(pid, 0)
        return False
    mine = [pid for pid in cpu if under(pid)]
    return (sum(cpu[pid] for pid in mine if not worker[pid]), sum(cpu[pid] for pid in mine if worker[pid]))


def _same_rows(a: Path, b: Path) -> bool:
    """Whether two sweeps of the same spec wrote the same rows, timing columns aside (rows land in completion order)."""
    import results
    from sim.engine import sweep

    left, right = results.load_sweep(a), results.load_sweep(b)
    columns = [c for c in left.columns if c not in sweep.TIMING_COLUMNS and c != "step_median_ms"]
    keys = ["point_id", "scenario_id", "method", "protocol", "seed"]
    left, right = (frame[columns].sort_values(keys).reset_index(drop=True) for frame in (left, right))
    return bool(left.equals(right))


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
