"""Benchmark of ``sim.corpus.build_corpus``: a corpus on a worker pool vs an in-process baseline.

Builds ``--n`` scenes (default 1000, family ``all``) with ``--workers`` forkserver workers (default 2)
into a temporary directory with a cold network cache (every map runs netconvert), then the first
``--baseline-n`` scenes of the same corpus in this process (one worker, no pool, its own cold cache), and
prints one JSON object: scenes/min, wall time and rejections of both, their ratio, and whether the
baseline's scenes are byte-identical to the first scenes of the pooled corpus. ``--profile`` adds
the top functions of a cProfile of the baseline (stderr).

    riskmap bench corpus --n 1000
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import io
import json
import os
import pstats
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from scenarios import tfrecord
from sim.corpus import CorpusConfig, CorpusSummary, build_corpus


def _figures(summary: CorpusSummary) -> dict[str, object]:
    return {"scenes": summary.num_scenes, "wall_time_s": round(summary.wall_time_s, 2),
            "scenes_per_min": round(summary.scenes_per_min, 1), "rejected": summary.num_rejected,
            "rejection_counts": summary.rejection_counts, "maps_built": summary.maps_built,
            "attempts": summary.attempts, "pool_restarts": summary.pool_restarts}


def _payloads(summary: CorpusSummary) -> list[bytes]:
    return [record.data for path in summary.shards for record in tfrecord.iter_records(path)]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--family", default="all")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenes-per-map", type=int, default=10)
    parser.add_argument("--baseline-n", type=int, default=40)
    parser.add_argument("--profile", action="store_true", help="cProfile the baseline (top 25 to stderr)")
    parser.add_argument("--progress", action="store_true")
    parser.add_argument("--json", action="store_true", help="(the output is always one JSON object)")
    args = parser.parse_args(argv)

    config = CorpusConfig(family=args.family, n=args.n, seed=args.seed, scenes_per_map=args.scenes_per_map,
                          workers=args.workers)
    with tempfile.TemporaryDirectory(prefix="bench-corpus-") as tmp:
        root = Path(tmp)
        pooled = build_corpus(config, root / "pooled", progress=args.progress, cache_dir=root / "cache-pooled")
        baseline_config = dataclasses.replace(config, n=min(args.baseline_n, args.n), workers=0)
        profiler = cProfile.Profile() if args.profile else None
        if profiler is not None:
            profiler.enable()
        baseline = build_corpus(baseline_config, root / "baseline", progress=False, cache_dir=root / "cache-baseline")
        if profiler is not None:
            profiler.disable()
            text = io.StringIO()
            pstats.Stats(profiler, stream=text).sort_stats("cumulative").print_stats(25)
            sys.stderr.write(text.getvalue())
        first = _payloads(pooled)[:baseline.num_scenes]
        result = {
            "config": {"n": args.n, "family": args.family, "seed": args.seed, "workers": args.workers,
                       "scenes_per_map": args.scenes_per_map, "warmup_s": config.warmup_s,
                       "max_attempts": config.max_attempts},
            "cpu_count": os.cpu_count(),
            "pooled": _figures(pooled),
            "baseline_in_process": _figures(baseline),
            "speedup_scenes_per_min": round(pooled.scenes_per_min / baseline.scenes_per_min, 2)
            if baseline.scenes_per_min > 0 else None,
            "baseline_matches_pooled_bytes": first == _payloads(baseline),
            "under_10_min_for_1000": pooled.wall_time_s * 1000 / max(pooled.num_scenes, 1) <= 600.0,
            "corpus_bytes": sum(p.stat().st_size for p in pooled.shards),
        }
    sys.stdout.write(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
