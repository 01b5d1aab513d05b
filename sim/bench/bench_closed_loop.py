"""Closed-loop step time: one SUMO episode (libsumo) on a T-junction scene with recorded traffic, NOAP driving.

A step is everything the loop does per 0.1 s: read every vehicle from SUMO, perceive (field-of-view
rays, visibility), plan (the method's risk model, then the speed QP), set the ego's speed, insert or
move hidden agents, step SUMO, read its collisions and check new placements. The scene's network
conversion, SUMO's start, the traffic set-up and the ground-truth labels are outside it.

Prints ``{"step_median_ms", "real_time_factor", "with_model", ...}``; ``real_time_factor`` is simulated
time per wall time over the loop (> 1: faster than real time). ``with_model`` is true when the method
runs a learned risk model every step (``--with-model``: Ours, ``learned-augmented``, by default; O-Risk
is ``--method orisk``), on one torch thread (``LearnedConfig.threads``). Targets (issue 12): at most
2 ms per step median without a learned model, 10 ms with it, one core each.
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
    print(json.dumps({"step_median_ms": round(float(np.median(wall)) * 1e3, 3),
                      "step_p90_ms": round(float(np.percentile(wall, 90)) * 1e3, 3),
                      "real_time_factor": round(DT_S * wall.size / float(wall.sum()), 2),
                      "with_model": with_model, "method": method, "steps": int(wall.size),
                      "vehicles": int(scene.tracks.num_agents), "scene": scene.scenario_id}))
    return 0
