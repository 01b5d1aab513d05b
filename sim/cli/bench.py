"""``riskmap bench NAME``: the benchmarks of ``sim.bench`` (medians, ratios to a baseline in the same process)."""

from __future__ import annotations

import argparse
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

    scripts = bench_scripts()
    if args.name not in scripts:
        raise CliError(f"unknown benchmark {args.name!r}; known: {', '.join(scripts) or 'none'}")
    result = importlib.import_module(scripts[args.name]).main(list(args.bench_args))
    return result if isinstance(result, int) else EXIT_OK


def add_commands(commands: Any) -> None:
    """bench."""
    bench = commands.add_parser("bench", help="run a benchmark (medians, ratio to a baseline in the same process)")
    bench.add_argument("name", help="benchmark name: " + ", ".join(bench_scripts()))
    bench.add_argument("bench_args", nargs=argparse.REMAINDER, help="arguments for the benchmark")
    bench.set_defaults(handler=_cmd_bench)
