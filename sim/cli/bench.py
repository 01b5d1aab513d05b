"""``riskmap bench NAME``: the benchmarks of ``sim.bench`` (medians, ratios to a baseline in the same process)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from sim.cli.common import (
    EXIT_OK,
    CliError,
)


def bench_scripts() -> dict[str, str]:
    """Benchmark name -> module: every ``sim.bench.bench_<name>`` module."""
    import pkgutil

    import sim.bench

    return {info.name.removeprefix("bench_").replace("_", "-"): f"sim.bench.{info.name}"
            for info in sorted(pkgutil.iter_modules(sim.bench.__path__), key=lambda i: i.name)
            if info.name.startswith("bench_")}


def _cmd_bench(args: argparse.Namespace) -> int:
    import importlib

    from sim.bench import baseline

    scripts = bench_scripts()
    if args.name not in scripts:
        raise CliError(f"unknown benchmark {args.name!r}; known: {', '.join(scripts) or 'none'}")
    try:
        bench_args, ref, rounds = baseline.split_baseline_args(args.bench_args)
    except ValueError as error:
        raise CliError(str(error)) from error
    if ref is not None:  # the same bench on REF's code, interleaved with this tree's: medians and ratios
        try:
            report = baseline.compare(args.name, bench_args, ref, rounds)
        except (ValueError, RuntimeError) as error:
            raise CliError(str(error)) from error
        print(json.dumps(report))
        return EXIT_OK
    result = importlib.import_module(scripts[args.name]).main(bench_args)
    return result if isinstance(result, int) else EXIT_OK


def add_commands(commands: Any) -> None:
    """bench."""
    bench = commands.add_parser("bench", help="run a benchmark (medians, ratio to a baseline in the same process)")
    bench.add_argument("name", help="benchmark name: " + ", ".join(bench_scripts()))
    bench.add_argument("bench_args", nargs=argparse.REMAINDER,
                       help="arguments for the benchmark; --baseline REF [--baseline-rounds N] runs it also on git "
                            "ref REF's code (a cached worktree), alternating rounds, and prints both medians and "
                            "their ratios (sim.bench.baseline)")
    bench.set_defaults(handler=_cmd_bench)
