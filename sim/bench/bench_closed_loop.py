"""Closed-loop step time: one SUMO episode (libsumo) on a T-junction scene with recorded traffic, NOAP driving.

A step is everything the loop does per 0.1 s: read every vehicle from SUMO, perceive (field-of-view
rays, visibility), plan (the method's risk model, then the speed QP), set the ego's speed, insert or
move hidden agents, step SUMO, read its collisions and check new placements. The scene's network
conversion, SUMO's start, the traffic set-up and the ground-truth labels are outside it.

Prints ``{"step_median_ms", "real_time_factor", "with_model", ...}``; ``real_time_factor`` is simulated
time per wall time over the loop (> 1: faster than real time). The same episodes are then run again with the
lap timers of ``sim.timing`` on, for where the time goes:

- ``split_ms``: per phase (``sim.timing.PHASES``: SUMO's step, the other libsumo calls, perception, the risk
  model, the obstacles on the path, the QP's set-up and OSQP's solve, the glue), the mean milliseconds per step.
  The phases sum to ``split_step_mean_ms``, the mean step of the timed episodes (timers included, a few
  microseconds a step); means, so that they add up, where ``step_median_ms`` is a median of untimed steps.
- ``split_median_ms``: the same phases' medians per step (they do not add up).
- ``planning_step_mean_ms``: the ego's own software per step, perception + risk + obstacles + QP set-up +
  solve, without the simulator and the loop's glue.
- ``split_cpu_ms``, ``split_step_cpu_mean_ms``, ``step_cpu_median_ms``, ``planning_step_cpu_median_ms``: the same
  from this thread's CPU time (SUMO and the one-thread torch run in it), which leaves out the waits for a core
  that a busy machine adds to the wall times. On a quiet machine the two agree.
- ``setup_ms``: per episode phase (``sim.timing.EPISODE_PHASES``), the mean milliseconds per episode
  (``loop`` is the stepping itself), and ``setup_share``: the episode's time outside its loop over its whole.

``with_model`` is true when the method runs a learned risk model every step (``--with-model``: Ours,
``learned-augmented``, by default; O-Risk is ``--method orisk``), on one torch thread (``LearnedConfig.threads``).
Targets (issue 32): at most 1 ms per step median without a learned model, 3 ms for the planning step with it, one
core each.
"""

from __future__ import annotations

import json
import tempfile

import numpy as np

TRAFFIC_SEED = 14  # the corpus's t_junction map 1 scene t14 (config of the built-in corpus)
REPEATS = 2


def main(argv: list[str] | None = None) -> int:
    import argparse

    from networks.convert import convert_scenario
    from risk.learned import LearnedRiskModel
    from scenarios.synthetic import build_map
    from sim import timing
    from sim.config import RunConfig
    from sim.corpora import DEFAULT_CORPUS_SCENES
    from sim.corpus import CorpusConfig, build_scene
    from sim.planning.methods import make_planner
    from sim.protocols.closed_loop import DT_S, run_closed_loop

    parser = argparse.ArgumentParser(prog="riskmap bench closed-loop", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="(the output is always one JSON object)")
    parser.add_argument("--method", default=None, help="method driving the ego (default noap; ours with --with-model)")
    parser.add_argument("--with-model", action="store_true",
                        help="time a method with a learned risk model (refuses one without)")
    parser.add_argument("--repeats", type=int, default=REPEATS, help=f"episodes (seeds 0..N-1; default {REPEATS})")
    args = parser.parse_args(argv)
    method = args.method or ("ours" if args.with_model else "noap")
    with_model = isinstance(make_planner(method).risk_model, LearnedRiskModel)
    if args.with_model and not with_model:
        parser.error(f"--with-model: method {method!r} runs no learned risk model")
    if args.repeats < 1:
        parser.error(f"--repeats: expected >= 1, got {args.repeats}")
    map_scenario = build_map("t_junction", 0, 1)
    net = convert_scenario(map_scenario, tempfile.mkdtemp(prefix="riskmap-bench-"))
    scene = build_scene(map_scenario, TRAFFIC_SEED, CorpusConfig(family="all", n=DEFAULT_CORPUS_SCENES, seed=0,
                                                                 scenes_per_map=5), net)
    config = RunConfig(protocols=("closed",))
    steps = []
    for seed in range(args.repeats):
        _, _, result = run_closed_loop(scene, make_planner(method), seed, config)
        steps.append(result.row["_step_wall_s"])
    wall = np.concatenate(steps)
    timing.enable()
    try:
        for seed in range(args.repeats):
            run_closed_loop(scene, make_planner(method), seed, config)
    finally:
        split, episodes = timing.disable()
    per_step = {phase: 1e3 * np.array([step[phase] for step in split]) for phase in timing.PHASES}  # [ms] (N,)
    per_step_cpu = {phase: 1e3 * np.array([step["cpu:" + phase] for step in split]) for phase in timing.PHASES}
    per_episode = {phase: 1e3 * np.array([e[phase] for e in episodes]) for phase in timing.EPISODE_PHASES}
    planning = ("perception", "risk", "obstacles", "qp_setup", "qp_solve")
    episode_ms = sum(per_episode.values())  # (E,)
    print(json.dumps({"step_median_ms": round(float(np.median(wall)) * 1e3, 3),
                      "step_p90_ms": round(float(np.percentile(wall, 90)) * 1e3, 3),
                      "real_time_factor": round(DT_S * wall.size / float(wall.sum()), 2),
                      "split_ms": {phase: round(float(v.mean()), 4) for phase, v in per_step.items()},
                      "split_median_ms": {phase: round(float(np.median(v)), 4) for phase, v in per_step.items()},
                      "split_step_mean_ms": round(float(sum(per_step.values()).mean()), 4),
                      "planning_step_mean_ms": round(float(sum(per_step[p] for p in planning).mean()), 4),
                      "split_cpu_ms": {phase: round(float(v.mean()), 4) for phase, v in per_step_cpu.items()},
                      "step_cpu_median_ms": round(float(np.median(sum(per_step_cpu.values()))), 4),
                      "split_step_cpu_mean_ms": round(float(sum(per_step_cpu.values()).mean()), 4),
                      "planning_step_cpu_median_ms": round(float(np.median(sum(per_step_cpu[p] for p in planning))),
                                                           4),
                      "setup_ms": {phase: round(float(v.mean()), 3) for phase, v in per_episode.items()},
                      "setup_share": round(float(np.mean(1 - per_episode["loop"] / episode_ms)), 4),
                      "with_model": with_model, "method": method, "steps": int(wall.size),
                      "vehicles": int(scene.tracks.num_agents), "scene": scene.scenario_id}))
    return 0
