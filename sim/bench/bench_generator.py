"""Hidden-agent generation speed: initial states + generator futures per scene (``riskmap bench generator``).

Reports trajectories (futures) per second and seconds per scene for each generator on the same scenes,
and the projected time for 100 scenes (the target: <= 2 min on 2 cores, default preset).
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="riskmap bench generator")
    parser.add_argument("--scenes", nargs="+", metavar="PATH", help="WOMD shards (default: the built-in corpus)")
    parser.add_argument("--n", type=int, default=20, help="scenes timed")
    parser.add_argument("--samples", type=int, default=4, help="futures per hidden agent")
    parser.add_argument("--generator", nargs="+", default=["rule", "diffusion"])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: no oversubscription)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    import torch

    from scenarios.generated_scenes import generate_hidden
    from scenarios.generators import make_generator
    from scenarios.womd import iter_scenarios
    from sim.corpora import default_corpus

    torch.set_num_threads(args.threads)
    paths = args.scenes or [str(default_corpus(progress=False))]
    scenes = [s for _, s in zip(range(args.n), iter_scenarios(paths), strict=False)]
    out = {"scenes": len(scenes), "samples": args.samples, "threads": args.threads, "generators": {}}
    for name in args.generator:
        generator = make_generator(name, threads=args.threads) if name == "diffusion" else make_generator(name)
        start = time.perf_counter()
        trajectories = agents = 0
        for scenario in scenes:
            hidden = generate_hidden(scenario, generator, args.samples, 0)
            if hidden is None:
                continue
            agents += len(hidden.agents)
            trajectories += sum(a.num_samples for a in hidden.agents)
        elapsed = time.perf_counter() - start
        out["generators"][name] = {
            "seconds": round(elapsed, 3), "hidden_agents": agents, "trajectories": trajectories,
            "trajectories_per_s": round(trajectories / elapsed, 2) if elapsed else None,
            "seconds_per_scene": round(elapsed / max(len(scenes), 1), 4),
            "projected_100_scenes_s": round(100 * elapsed / max(len(scenes), 1), 1)}
    if args.json:
        sys.stdout.write(json.dumps(out, indent=2) + "\n")
    else:
        for name, row in out["generators"].items():
            sys.stdout.write(f"{name}: {row['trajectories_per_s']} trajectories/s, {row['seconds_per_scene']} s/scene, "
                             f"100 scenes in {row['projected_100_scenes_s']} s ({row['trajectories']} trajectories)\n")
    return 0
