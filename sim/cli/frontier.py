"""``riskmap frontier`` and ``riskmap report frontier``: safety against progress over the risk weight.

Registered by ``sim.cli.main``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sim.cli.common import CliError, add_engine_arguments, json_ready

EXIT_OK, EXIT_ERROR = 0, 1


def _load(spec_path: str | None):  # -> FrontierSpec
    from sim.engine.frontier import load_frontier_spec

    try:
        return load_frontier_spec(spec_path)
    except ValueError as error:
        raise CliError(str(error)) from None


def _cmd_frontier(args: argparse.Namespace) -> int:
    from results.store import config_hash
    from sim.engine.frontier import run_frontier, write_frontier
    from sim.engine.sweep import check_methods, describe_build_points, describe_points, plan_episodes, points

    spec = _load(args.spec)
    out = Path(args.out or Path("runs") / f"{spec.risk.name}-{config_hash(spec.risk.to_dict())[:10]}")
    if args.dry_run:
        problems = check_methods(points(spec.risk)) + check_methods(points(spec.baselines))
        for part, name in ((spec.risk, "risk"), (spec.baselines, "baselines")):
            if part.scenes.build is not None:  # nothing is built by a dry run: each point's corpus counts as n scenes
                sys.stdout.write(describe_build_points(part) + "\n")
            else:
                planned = plan_episodes(part, out / name, progress=not args.quiet)
                sys.stdout.write(describe_points(part, planned) + "\n")
        for line in problems:
            sys.stderr.write(f"riskmap: refused: {line}\n")
        return EXIT_ERROR if problems else EXIT_OK
    results = run_frontier(spec, out, engine=args.engine, workers=args.workers, address=args.address,
                           progress=not args.quiet, retry_failed=args.retry_failed,
                           log=lambda line: sys.stderr.write(f"riskmap: {line}\n"))
    analysis = write_frontier(spec, out)
    if args.json:
        sys.stdout.write(json.dumps(json_ready(analysis), indent=2, allow_nan=False) + "\n")
    else:
        sys.stdout.write((out / "frontier.txt").read_text())
        sys.stdout.write(f"frontier in {out} (frontier.html, frontier.json; rows: riskmap report frontier {out})\n")
    return EXIT_ERROR if any(r.failures for r in results) else EXIT_OK


def _cmd_report_frontier(args: argparse.Namespace) -> int:
    from sim.engine.frontier import write_frontier

    spec = _load(args.spec)
    if not (Path(args.dir) / "risk").is_dir():
        raise CliError(f"{args.dir}: not a frontier directory (no risk/ sweep in it)")
    analysis = write_frontier(spec, args.dir)
    if args.json:
        sys.stdout.write(json.dumps(json_ready(analysis), indent=2, allow_nan=False) + "\n")
    else:
        sys.stdout.write((Path(args.dir) / "frontier.txt").read_text())
    return EXIT_OK


def add_commands(commands: argparse._SubParsersAction, report_commands: argparse._SubParsersAction) -> None:
    """Add ``frontier`` and ``report frontier``."""
    frontier = commands.add_parser(
        "frontier", help="safety against progress: each risk-aware method over its risk weight, the baselines once, "
                         "compared at matched shares of NOAP's progress (a TOML spec; sim.engine.frontier)")
    frontier.add_argument("spec", nargs="?", metavar="SPEC.toml",
                          help="frontier spec (default: the built-in one, sim.engine.frontier.BUILTIN_FRONTIER; "
                               "see examples/frontier.toml)")
    frontier.add_argument("--out", metavar="DIR", help="frontier directory, resumed if it exists")
    frontier.add_argument("--dry-run", action="store_true", help="print both sweeps' points; run nothing")
    add_engine_arguments(frontier)
    frontier.add_argument("--retry-failed", action="store_true", help="re-run episodes whose row says failed")
    frontier.add_argument("--json", action="store_true", help="print the analysis as JSON")
    frontier.add_argument("--quiet", action="store_true", help="no progress bar")
    frontier.set_defaults(handler=_cmd_frontier)

    page = report_commands.add_parser("frontier", help="the frontier analysis of a frontier directory, again")
    page.add_argument("dir", metavar="DIR", help="a riskmap frontier directory")
    page.add_argument("--spec", metavar="SPEC.toml", help="its spec (default: the built-in one)")
    page.add_argument("--json", action="store_true", help="print the analysis as JSON")
    page.set_defaults(handler=_cmd_report_frontier)
