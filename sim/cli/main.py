"""The ``riskmap`` command line: the parser of every command group and ``main``, which maps the errors library
code raises to messages and exit codes.

Each group keeps its arguments beside its handlers: ``scenes`` (inspect, render, scenes, select, convert),
``runs`` (run, animate, list, figure, figure-risk), ``learning`` (dataset, train risk/opbp, report
risk-model), ``reports`` (report approach/paired), ``generation`` (generate, train generator, report
generation), ``sweep`` (sweep, report html, config show) and ``bench``.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import warnings
from collections.abc import Sequence

from results.store import RunLockedError
from sim.cli.bench import add_commands as add_bench_commands
from sim.cli.common import (
    EXIT_ERROR,
    EXIT_INTERRUPTED,
    EXIT_STATUS_HELP,
    EXIT_TERMINATED,
    EXIT_USAGE,
    CliError,
    UsageError,
)
from sim.cli.learning import add_commands as add_learning_commands
from sim.cli.learning import add_report_commands as add_learning_reports
from sim.cli.reports import add_commands as add_report_commands
from sim.cli.runs import add_commands as add_run_commands
from sim.cli.scenes import add_commands as add_scene_commands
from sim.cli.tune import add_commands as add_tune_commands


class Terminated(BaseException):
    """SIGTERM arrived: unwind like an interrupt (finished work is kept), then exit 143.

    A ``BaseException``, as ``KeyboardInterrupt`` is: the sweep's ``except Exception`` turns an episode's error
    into a failed row and goes on, and a SIGTERM caught there would be recorded as a failure and ignored."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise Terminated()


def _version() -> str:
    from scenarios.provenance import code_version

    return code_version()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="riskmap", epilog=EXIT_STATUS_HELP, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Occlusion-aware unified risk maps: WOMD scenes, SUMO networks, planners, results.")
    parser.add_argument("--version", action="version", version=f"riskmap {_version()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    add_scene_commands(commands)
    add_run_commands(commands)
    train_commands = add_learning_commands(commands)
    add_bench_commands(commands)
    add_tune_commands(commands)
    report = commands.add_parser("report", help="result tables (riskmap report generation: Table II)")
    report_commands = report.add_subparsers(dest="report_command", metavar="TABLE", required=True)

    from sim.cli.generation import add_commands as add_generation_commands

    add_generation_commands(commands, report_commands, train_commands)  # generate, report/train generator
    from sim.cli.sweep import add_commands as add_sweep_commands

    add_sweep_commands(commands, report_commands)  # sweep, report html (report DIR), config show
    from sim.cli.frontier import add_commands as add_frontier_commands

    add_frontier_commands(commands, report_commands)  # frontier, report frontier
    from sim.cli.falsify import add_commands as add_falsify_commands

    add_falsify_commands(commands, report_commands)  # falsify, report falsify
    add_learning_reports(report_commands)
    add_report_commands(report_commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from sim.cli.sweep import report_subcommands, route_report_dir

    parser = build_parser()
    args = parser.parse_args(route_report_dir(list(sys.argv[1:] if argv is None else argv),
                                               report_subcommands(parser)))
    if getattr(args, "handler", None) is None:
        parser.print_help()
        return EXIT_USAGE
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="riskmap: %(message)s")
    warnings.showwarning = lambda message, category, *_: sys.stderr.write(
        f"riskmap: {category.__name__}: {message}\n")
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if _main_thread() else None
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        sys.stderr.write("riskmap: interrupted (SIGINT); finished work is kept, run again to resume\n")
        return EXIT_INTERRUPTED
    except Terminated:
        sys.stderr.write("riskmap: terminated (SIGTERM); finished work is kept, run again to resume\n")
        return EXIT_TERMINATED
    except UsageError as error:
        sys.stderr.write(f"riskmap: error: {error}\n")
        return EXIT_USAGE
    except RunLockedError as error:  # another process writes --out: refused before any episode
        sys.stderr.write(f"riskmap: error: {error}\n")
        return EXIT_USAGE
    except (CliError, ValueError, OSError) as error:
        sys.stderr.write(f"riskmap: error: {error}\n")
        return EXIT_USAGE if _refused_output(error) else EXIT_ERROR
    except KeyError as error:  # registries name the known entries in their KeyError
        sys.stderr.write(f"riskmap: error: {error.args[0] if error.args else error}\n")
        return EXIT_ERROR
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _refused_output(error: BaseException) -> bool:
    """An output directory refused before any episode ran (``results.store.OutputRefusedError``: in use by
    another run or sweep, or holding the other's results)."""
    if "results.store" not in sys.modules:  # nothing that raises one has run
        return False
    from results.store import OutputRefusedError

    return isinstance(error, OutputRefusedError)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()

