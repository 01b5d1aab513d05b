"""``riskmap falsify`` and ``riskmap report falsify``: search scene knobs for each method's failures.

Registered by ``sim.cli.main``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from sim.cli.common import CliError, add_engine_arguments

if TYPE_CHECKING:
    from sim.engine.falsify import BaseScene, FalsifySpec

EXIT_OK, EXIT_ERROR = 0, 1


def spec_from_args(args: argparse.Namespace, scenes: tuple[BaseScene, ...] | None = None) -> FalsifySpec:
    """The spec of ``args.spec`` with the command line's overrides. --budget, --methods, --samplers and --seeds
    name searches only (the spec's hash stays the same, so runs of one spec with different ones can share a
    directory); --protocol makes another spec."""
    from sim.engine.falsify import falsify_from_dict
    from sim.engine.sweep import read_toml

    data = read_toml(args.spec, "the falsification spec")
    for key, value in (("budget", args.budget), ("methods", args.methods), ("protocol", args.protocol)):
        if value is not None:
            data[key] = value
    for key, value in (("samplers", args.samplers), ("seeds", args.seeds)):
        if value is not None:
            data.setdefault("compare", {})[key] = value
    return falsify_from_dict(data, str(args.spec), scenes)


def _cmd_falsify(args: argparse.Namespace) -> int:
    from sim.engine.falsify import run_falsify, write_report

    try:
        spec = spec_from_args(args)
        out = Path(args.out or Path("runs") / f"{spec.name}-{spec.hash[:10]}")
        run_falsify(spec, out, compare=args.compare, engine=args.engine, workers=args.workers, address=args.address,
                    log=None if args.quiet else lambda line: sys.stderr.write(f"riskmap: {line}\n"))
        analysis = write_report(out)
    except ValueError as error:
        raise CliError(str(error)) from None
    if args.json:
        sys.stdout.write((out / "analysis.json").read_text() + "\n")
    else:
        sys.stdout.write((out / "falsify.txt").read_text())
        sys.stdout.write(f"falsification in {out} (falsify.html, analysis.json, error_table.parquet, "
                         f"safe_table.parquet; replay: riskmap run --scenes {out / 'counterexamples'} --method M)\n")
    return EXIT_ERROR if any(s["errors"] for s in analysis["searches"]) else EXIT_OK


def _cmd_report_falsify(args: argparse.Namespace) -> int:
    from sim.engine.falsify import write_report

    try:
        write_report(args.dir, tuple(args.seeds) if args.seeds else None, args.out)
    except ValueError as error:
        raise CliError(str(error)) from None
    name = "analysis.json" if args.json else "falsify.txt"
    sys.stdout.write((Path(args.out or args.dir) / name).read_text() + ("\n" if args.json else ""))
    return EXIT_OK


def add_commands(commands: argparse._SubParsersAction, report_commands: argparse._SubParsersAction) -> None:
    """Add ``falsify`` and ``report falsify``."""
    from sim.engine.falsify import SAMPLERS

    falsify = commands.add_parser(
        "falsify", help="search the critical families' scene knobs for each method's failures (a TOML spec; "
                        "sim.engine.falsify): error and safe tables, failure rates, boundary plots, replayable "
                        "counterexamples",
        description="samplers: " + "; ".join(f"{name}: {cls.description}" for name, cls in SAMPLERS.items()))
    falsify.add_argument("spec", metavar="SPEC.toml", help="falsification spec (see examples/falsify.toml)")
    falsify.add_argument("--out", metavar="DIR", help="falsification directory, resumed if it exists")
    falsify.add_argument("--compare", action="store_true",
                         help="run every [compare] sampler at every [compare] seed and compare each against random")
    falsify.add_argument("--budget", type=int, help="simulations per search (default: the spec's budget)")
    falsify.add_argument("--methods", nargs="+", metavar="METHOD", help="the methods searched (default: the spec's)")
    falsify.add_argument("--protocol", help="the protocol (default: the spec's)")
    falsify.add_argument("--samplers", nargs="+", metavar="SAMPLER",
                         help="with --compare: the samplers (default: the spec's [compare] samplers; random is "
                              "always one)")
    falsify.add_argument("--seeds", nargs="+", type=int, metavar="SEED",
                         help="with --compare: the search seeds (default: the spec's [compare] seeds)")
    add_engine_arguments(falsify)
    falsify.add_argument("--json", action="store_true", help="print the analysis as JSON")
    falsify.add_argument("--quiet", action="store_true", help="no progress lines")
    falsify.set_defaults(handler=_cmd_falsify)

    page = report_commands.add_parser("falsify", help="the analysis of a falsification directory, again")
    page.add_argument("dir", metavar="DIR", help="a riskmap falsify directory")
    page.add_argument("--seeds", nargs="+", type=int, metavar="SEED",
                      help="only the searches of these search seeds (e.g. seeds a sampler's design never saw)")
    page.add_argument("--out", metavar="REPORT_DIR",
                      help="write the report here (default: DIR; give one with --seeds to keep DIR's whole report)")
    page.add_argument("--json", action="store_true", help="print the analysis as JSON")
    page.set_defaults(handler=_cmd_report_falsify)

