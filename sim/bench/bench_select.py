"""Selection throughput: ``riskmap select``'s per-scene work (``scenarios.critical.select_scene``), on one core.

Reads the shards given with ``--shard`` (real WOMD files: the unit cost of a WOMD scan) or, without them, a
synthetic shard of ``--records`` scenes (``sim.bench.bench_reader.build_shard``: every map family with 64
agents moving along lanes). Pinned to one core, it times per scene, ``--repeats`` times:

- baseline: reading the scene (TFRecord framing and decoding into a ``Scenario``), the floor of any scan;
- select: ``select_scene`` on the decoded scene (ego candidates, nominal progress, sight lines, ranking).

Prints one JSON object: per scene the median wall and CPU seconds of both and whether it was kept; in all,
``scenes_per_core_s`` (scenes over the CPU seconds of reading plus selecting: what one core of a cluster
does when it has the core to itself) and ``scenes_per_wall_s`` on this machine, the select/read ratio, and
the load average before and after (a load above the cores inflates the wall times, far less the CPU times).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


def _timed(fn):  # type: ignore[no-untyped-def]
    """``fn()``, its wall seconds and this process's CPU seconds."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="riskmap bench select", description=__doc__.splitlines()[0])
    parser.add_argument("--shard", nargs="+", help="WOMD shards to scan (default: a synthetic shard)")
    parser.add_argument("--records", type=int, default=20, help="scenes of the synthetic shard (default 20)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--egos", choices=("any", "sdc"), default="any", help="as riskmap select --egos")
    parser.add_argument("--json", action="store_true", help="(the output is always one JSON object)")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.records < 1:
        parser.error("--repeats and --records must be >= 1")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core: CPU time is core time
    load_before = os.getloadavg()

    from scenarios import tfrecord
    from scenarios.critical import CriticalConfig, select_scene
    from scenarios.womd import decode_scenario

    config = CriticalConfig(egos=args.egos)
    with tempfile.TemporaryDirectory(prefix="riskmap-bench-select-") as folder:
        if args.shard:
            paths = tfrecord.expand_paths(args.shard)
        else:
            from sim.bench.bench_reader import build_shard

            paths = [Path(folder) / "synthetic.tfrecord"]
            build_shard(paths[0], args.records)
        payloads = [record.data for path in paths for record in tfrecord.iter_records(path)]
    if not payloads:
        parser.error("no scene in the shards given")
    scenes = []
    for payload in payloads:
        read, select = [], []
        for _ in range(args.repeats):
            scenario, wall, cpu = _timed(lambda payload=payload: decode_scenario(payload))
            read.append((wall, cpu))
            selection, wall, cpu = _timed(lambda scenario=scenario: select_scene(scenario, config))
            select.append((wall, cpu))
        scenes.append({"scenario_id": scenario.scenario_id, "tracks": int(scenario.tracks.num_agents),
                       "lanes": len(scenario.road_map.lanes), "kept": bool(selection.kept),
                       "read_wall_s": round(statistics.median(w for w, _ in read), 4),
                       "read_cpu_s": round(statistics.median(c for _, c in read), 4),
                       "select_wall_s": round(statistics.median(w for w, _ in select), 4),
                       "select_cpu_s": round(statistics.median(c for _, c in select), 4)})
    read_cpu = sum(s["read_cpu_s"] for s in scenes)
    select_cpu = sum(s["select_cpu_s"] for s in scenes)
    wall = sum(s["read_wall_s"] + s["select_wall_s"] for s in scenes)
    result = {
        "source": [str(p) for p in paths] if args.shard else f"synthetic shard of {args.records} scenes",
        "scenes": len(scenes), "repeats": args.repeats, "egos": args.egos,
        "scenes_per_core_s": round(len(scenes) / max(read_cpu + select_cpu, 1e-9), 3),
        "scenes_per_wall_s": round(len(scenes) / max(wall, 1e-9), 3),
        "core_s_per_scene": round((read_cpu + select_cpu) / len(scenes), 4),
        "baseline": "reading the scene (framing + decoding)",
        "select_to_read_cpu_ratio": round(select_cpu / max(read_cpu, 1e-9), 1),
        "kept": sum(s["kept"] for s in scenes),
        "per_scene": scenes,
        "load_average_1min_before": round(load_before[0], 2),
        "load_average_1min_after": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
    }
    sys.stdout.write(json.dumps(result, indent=None if args.json else 1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
