"""``riskmap sweep``, ``riskmap report DIR`` and ``riskmap config show``: the sweep side of the command line.

Registered by ``sim.cli.main`` (which calls ``add_commands``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import sys
import typing
from pathlib import Path
from typing import Any

from sim.cli.common import (
    EXIT_ERROR,
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    add_engine_arguments,
    check_scene_paths,
    scene_lookup,
)

# --------------------------------------------------------------------------------------------
# sweep
# --------------------------------------------------------------------------------------------


def _default_out(spec: Any) -> str:
    from results.store import config_hash

    return str(Path("runs") / f"sweep-{spec.name}-{config_hash(spec.to_dict())[:10]}")


def _cmd_sweep(args: argparse.Namespace) -> int:
    from sim.engine import sweep
    from sim.engine.runner import PreflightError

    try:  # a missing, unreadable or wrongly typed spec, or scenes that name nothing: refused, exit 2
        spec = sweep.load_spec(args.spec)
    except ValueError as error:
        raise UsageError(str(error)) from None
    check_scene_paths(spec.scenes.paths, f"{spec.source}: scenes.paths")
    out = Path(args.out or _default_out(spec))
    if args.dry_run:
        problems = sweep.check_methods(sweep.points(spec))
        if spec.scenes.build is not None:  # nothing is built by a dry run: each point's corpus counts as n scenes
            sys.stdout.write(sweep.describe_build_points(spec) + "\n")
        else:
            try:
                planned = sweep.plan_episodes(spec, out, progress=not args.quiet)
            except PreflightError as error:  # a start_step past a scene's end, a scene id not found
                raise UsageError(str(error)) from None
            sys.stdout.write(sweep.describe_points(spec, planned) + "\n")
        for line in problems:
            sys.stderr.write(f"riskmap: refused: {line}\n")
        return EXIT_USAGE if problems else EXIT_OK
    try:
        result = sweep.run_sweep(spec, out, engine=args.engine, workers=args.workers, address=args.address,
                                 progress=not args.quiet, retry_failed=args.retry_failed,
                                 log=lambda line: sys.stderr.write(f"riskmap: {line}\n"))
    except PreflightError as error:  # refused before the first episode: a method, a start_step past a scene
        raise UsageError(str(error)) from None
    sys.stdout.write(sweep.format_summary(result) + "\n")
    if result.total and not result.done and not result.failed:
        sys.stdout.write(f"nothing to do: {result.skipped} episode(s) already done in {out}\n")
    if not args.no_report:
        page = write_report(out, animations=not args.no_animations, progress=not args.quiet)
        sys.stdout.write(f"report: {page}\n")
    sys.stdout.write(f"results in {out} (pandas: results.load_sweep(DIR))\n")
    return EXIT_ERROR if result.failures else EXIT_OK


# --------------------------------------------------------------------------------------------
# report DIR
# --------------------------------------------------------------------------------------------


def write_report(run_dir: str | Path, out: str | Path | None = None, ttc_cap_s: float | None = None,
                 animations: bool = True, scene_paths: list[str] | None = None, progress: bool = False) -> Path:
    """``results.report.write_report`` with the closed-loop animations drawn over each episode's scene."""
    from results.report import write_report as write

    run_dir = Path(run_dir)
    animate = None
    if animations:
        from sim.animate import animate_episode

        lookup = scene_lookup(run_dir, scene_paths)

        def animate(directory: Path, key: str, scenario_id: str, gif: Path) -> Path:
            return animate_episode(directory, key, gif, fps=5, every=4, scenario=lookup(scenario_id), dpi=80,
                                   width_px=640)

    return write(run_dir, out, ttc_cap_s, animate=animate, progress=progress)


def _cmd_report_html(args: argparse.Namespace) -> int:
    from sim.cli.common import print_json

    if args.json:
        from results.report import report_json

        print_json(report_json(args.dir, args.ttc_cap))
        return EXIT_OK
    page = write_report(args.dir, args.out, args.ttc_cap, animations=not args.no_animations,
                        scene_paths=args.scenes, progress=not args.quiet)
    sys.stdout.write(f"{page}\n")
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# config show
# --------------------------------------------------------------------------------------------

_UNITS = (("_mps2", "m/s^2"), ("_mps3", "m/s^3"), ("_mps", "m/s"), ("_vph_per_lane", "veh/h per lane"),
          ("_rad", "rad"), ("_deg", "deg"), ("_ms", "ms"), ("_s", "s"), ("_m", "m"), ("_hz", "Hz"))


def field_docs(cls: type) -> dict[str, str]:
    """``name -> meaning`` from the ``Attributes:`` section of a dataclass docstring (Google style)."""
    doc = cls.__doc__ or ""
    if "Attributes:" not in doc:
        return {}
    out: dict[str, str] = {}
    current: list[str] = []
    for line in doc.split("Attributes:", 1)[1].splitlines():
        match = re.match(r"^\s{4,8}([a-z_][a-z0-9_]*(?:, [a-z_][a-z0-9_]*)*)(?: \([^)]*\))?: (.*)$", line)
        if match:
            current = [n.strip() for n in match.group(1).split(",")]
            for name in current:
                out[name] = match.group(2).strip()
        elif line.strip() and current:
            for name in current:
                out[name] += " " + line.strip()
        elif not line.strip() and out:
            current = []
    return out


def _unit(name: str, meaning: str) -> str:
    match = re.match(r"^\[([^\]]+)\]", meaning)
    if match:
        return match.group(1)
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def _toml_value(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        items = [_toml_value(v) for v in value]
        return None if any(i is None for i in items) else "[" + ", ".join(items) + "]"  # type: ignore[arg-type]
    return None


def config_toml(config: Any, prefix: str = "") -> str:
    """A frozen config dataclass as TOML: every field with its value, and a comment with its unit and meaning."""
    from scenarios.bounds import field_bound
    from sim.config import RunConfig

    cls = type(config)
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    lines, tables = [], []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if cls is RunConfig and f.name == "method_configs":
            for name, method_config in value:
                tables.append((f"method_configs.{name}", method_config, f"method {name}'s own parameters"))
            continue
        meaning = docs.get(f.name, "")
        if dataclasses.is_dataclass(value):
            tables.append((f.name, value, meaning))
            continue
        unit = _unit(f.name, meaning)
        comment = f"# {f.name}" + (f" [{unit}]" if unit else "") + (f": {meaning}" if meaning else "")
        lines.append(comment)
        bound = field_bound(f)
        if bound is not None:
            lines.append(f"#   range {bound.text()}: {bound.why}")
        text = _toml_value(value)
        if text is None:
            lines.append(f"# {f.name} = (unset; type {hints.get(f.name, Any)})")
        else:
            lines.append(f"{f.name} = {text}")
    out = "\n".join(lines)
    for name, value, meaning in tables:
        full = f"{prefix}{name}"
        header = f"\n\n[{full}]" + (f"\n# {meaning}" if meaning else "")
        body = config_toml(value, f"{full}.")
        out += header + ("\n" + body if body else "")
    return out


def _cmd_config_show(args: argparse.Namespace) -> int:
    from sim.config import RunConfig, load_config
    from sim.planning.methods import PAPER_METHODS

    if args.config:
        config = load_config(RunConfig, args.config)
        head = f"# RunConfig of {args.config}"
    elif args.defaults:
        config = RunConfig()
        head = "# RunConfig defaults (the dataclass's own)"
    else:
        config = RunConfig(methods=PAPER_METHODS)
        head = "# RunConfig of `riskmap run` with no --config (the paper's five methods)"
    sys.stdout.write(f"{head}; config hash {config.hash}. Every field; a sweep's [grid] names them by dotted key.\n"
                     + config_toml(config) + "\n")
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# parser
# --------------------------------------------------------------------------------------------


def add_commands(commands: Any, report_commands: Any) -> None:
    """Add ``sweep``, ``report html`` (also ``report DIR``) and ``config show`` to the parser."""
    sweep = commands.add_parser(
        "sweep", help="the main job: methods x protocols x scenes x seeds over a grid of config knobs (a TOML spec; "
                      "none: the built-in spec), resumable, then report.html (exit status 1 if any episode failed)")
    sweep.add_argument("spec", nargs="?", metavar="SPEC.toml",
                       help="sweep spec (default: the built-in one, sim.engine.sweep.BUILTIN_SPEC; see "
                            "examples/sweep.toml)")
    sweep.add_argument("--out", metavar="DIR", help="sweep directory, resumed if it exists "
                                                    "(default runs/sweep-<name>-<spec hash>)")
    sweep.add_argument("--dry-run", action="store_true", help="print the points and the episode count; run nothing")
    add_engine_arguments(sweep)
    sweep.add_argument("--retry-failed", action="store_true", help="re-run episodes whose row says failed")
    sweep.add_argument("--no-report", action="store_true", help="do not write report.html")
    sweep.add_argument("--no-animations", action="store_true", help="report without the episode animations")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    sweep.set_defaults(handler=_cmd_sweep)

    page = report_commands.add_parser("html", help="one self-contained report.html for a run or a sweep "
                                                   "(also: riskmap report DIR)")
    page.add_argument("dir", metavar="DIR", help="a run or sweep directory")
    page.add_argument("--out", metavar="FILE.html", help="default DIR/report.html")
    page.add_argument("--ttc-cap", type=float, help="[s] TTC cap (default: the run's)")
    page.add_argument("--scenes", nargs="+", metavar="PATH", help="the run's scenes, to draw roads and occluders "
                                                                  "in the animations (a sweep knows its own)")
    page.add_argument("--no-animations", action="store_true", help="no episode animations (faster)")
    page.add_argument("--json", action="store_true", help="print the report's numbers as JSON instead")
    page.add_argument("--quiet", action="store_true", help="no progress bar")
    page.set_defaults(handler=_cmd_report_html)

    config = commands.add_parser("config", help="config files: every RunConfig field with its default, unit and "
                                                "meaning")
    config_commands = config.add_subparsers(dest="config_command", metavar="SUBCOMMAND", required=True)
    show = config_commands.add_parser("show", help="print a RunConfig as valid TOML, every field commented")
    show.add_argument("--defaults", action="store_true", help="the dataclass defaults (one method, noap)")
    show.add_argument("--config", help="a TOML file of RunConfig fields, filled with the defaults")
    show.set_defaults(handler=_cmd_config_show)


# every `report_commands` parser
REPORT_SUBCOMMANDS = ("generation", "risk-model", "opbp", "approach", "paired", "path-risk", "html", "frontier",
                      "falsify")


def route_report_dir(argv: list[str]) -> list[str]:
    """``riskmap report DIR ...`` -> ``riskmap report html DIR ...`` (a directory is not a table's name)."""
    if len(argv) >= 2 and argv[0] == "report" and argv[1] not in REPORT_SUBCOMMANDS \
            and not argv[1].startswith("-"):
        return ["report", "html", *argv[1:]]
    return argv
