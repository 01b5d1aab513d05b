"""``riskmap tune w-risk``: choose the optimizer's risk weight on validation scenes (``sim.engine.tuning``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from sim.cli.common import UsageError, positive_int, seed_arg


def _cmd_tune_w_risk(args: argparse.Namespace) -> int:
    from sim.config import RunConfig, load_config
    from sim.engine import tuning
    from sim.protocols import get_protocol

    try:
        base = load_config(RunConfig, args.config) if args.config else None
        protocol = get_protocol(args.protocol).name
    except (ValueError, KeyError) as error:
        raise UsageError(str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)) from None
    selection = tuning.tune_w_risk(args.scenes, args.out, grid=args.grid, method=args.method, also=args.also,
                                   protocol=protocol, seeds=args.seeds, base=base, workers=args.workers,
                                   progress=not args.quiet, log=lambda line: sys.stderr.write(f"riskmap: {line}\n"))
    if args.json:
        sys.stdout.write(json.dumps(selection.to_dict(), indent=1, sort_keys=True) + "\n")
    else:
        sys.stdout.write(tuning.format_selection(selection) + "\n")
        sys.stdout.write(f"selection in {args.out}/{tuning.SELECTION_FILE}; set it with [optimizer] w_risk = "
                         f"{selection.chosen_w_risk} in a run config\n")
    return 0 if selection.chosen_w_risk is not None else 1


def add_commands(commands: Any) -> None:
    """Add ``tune w-risk`` to the parser."""
    from sim.engine.tuning import DEFAULT_GRID

    tune = commands.add_parser("tune", help="choose a planner weight on validation scenes by a stated criterion")
    tune_commands = tune.add_subparsers(dest="tune_command", metavar="KNOB", required=True)
    w_risk = tune_commands.add_parser(
        "w-risk", help="sweep optimizer.w_risk for the learned methods against NOAP on validation scenes and pick "
                       "the weight with the highest hidden-agent TTC_min that keeps 90 %% of NOAP's progress "
                       "(exit status 1 if none does)")
    w_risk.add_argument("--scenes", nargs="+", required=True, metavar="PATH",
                        help="validation scenes (riskmap scenes build ...); refused if any is in a built-in "
                             "evaluation corpus")
    w_risk.add_argument("--out", required=True, metavar="DIR", help="sweep directory (resumed if it exists); "
                                                                    "the choice goes to DIR/selection.json")
    w_risk.add_argument("--grid", nargs="+", type=float, default=list(DEFAULT_GRID), metavar="W",
                        help=f"weights to try (default {' '.join(f'{w:g}' for w in DEFAULT_GRID)})")
    w_risk.add_argument("--method", default="ours", help="the method the choice is made on (default ours)")
    w_risk.add_argument("--also", nargs="*", default=["o-risk"], metavar="METHOD",
                        help="methods swept and reported beside it (default o-risk; they share the weight)")
    w_risk.add_argument("--protocol", default="open", help="protocol (default open, the paper's)")
    w_risk.add_argument("--seeds", nargs="+", type=seed_arg, default=[0], metavar="SEED")
    w_risk.add_argument("--config", help="TOML file of RunConfig fields for everything but the weight")
    w_risk.add_argument("--workers", type=positive_int, default=min(2, os.cpu_count() or 1))
    w_risk.add_argument("--json", action="store_true", help="print the selection record as JSON")
    w_risk.add_argument("--quiet", action="store_true", help="no progress bar")
    w_risk.set_defaults(handler=_cmd_tune_w_risk)
