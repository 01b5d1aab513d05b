"""What every command group of the CLI shares: its errors, argument types, JSON output, scene lookups and
the refusal to train on evaluation scenes."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from results.store import json_ready

EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2
EXIT_INTERRUPTED, EXIT_TERMINATED = 130, 143  # 128 + SIGINT, 128 + SIGTERM
EXIT_STATUS_HELP = """exit status:
  0    all done
  1    some episodes failed or some inputs were skipped (the summary lists them), or an error while running
  2    usage error, refused before the first episode: bad arguments, a missing file (--scenes, --config, a
       sweep spec), a bad config or spec (an unknown or wrongly typed key, a number outside its range),
       seeds, workers, a missing or corrupt checkpoint, a sensor the checkpoint was not trained for, an
       output that cannot be written, an --out in use by another run or sweep or holding the other's results
  130  interrupted (SIGINT), 143 terminated (SIGTERM): finished episodes are kept; run again to resume"""


class CliError(Exception):
    """An error to print as one line, without a traceback."""


class UsageError(CliError):
    """A wrong invocation (exit status 2): nothing was run."""


def _int_at_least(text: str, minimum: int, too_small: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"{too_small}, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (``--workers 0`` and ``-1`` are usage errors, not one worker)."""
    return _int_at_least(text, 1, "expected an integer >= 1")


def seed_arg(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0, "seeds must be >= 0")




def given(args: argparse.Namespace, **fields: str) -> dict[str, Any]:
    """``{field: args.<name>}`` for each ``field=name`` the user gave (not None): the rest keep the config
    dataclass's default, so the CLI never restates one."""
    return {field: getattr(args, name) for field, name in fields.items() if getattr(args, name) is not None}


def print_json(value: object) -> None:
    sys.stdout.write(json.dumps(json_ready(value), indent=2, allow_nan=False, default=str) + "\n")


def one_scenario(paths, scenario_id: str | None):  # type: ignore[no-untyped-def]
    """The scenario ``scenario_id`` of ``paths`` (default: the first one)."""
    from scenarios.womd import iter_scenarios

    scenario = next(iter(iter_scenarios(paths, scenario_ids=[scenario_id] if scenario_id else None)), None)
    if scenario is None:
        where = paths if isinstance(paths, str) else " ".join(paths)
        raise CliError(f"{where}: no scenario" + (f" with id {scenario_id!r}" if scenario_id else ""))
    return scenario


def check_scene_paths(paths: list[str] | tuple[str, ...], what: str = "--scenes") -> None:
    """Refuse (``UsageError``, exit 2, before anything runs) a scene path that names nothing to read: a missing
    file, a pattern that matches none, a directory without shards. ``builtin:NAME`` is built on demand."""
    from scenarios import tfrecord
    from sim.corpora import BUILTIN_PREFIX

    problems = []
    for path in paths:
        if str(path).startswith(BUILTIN_PREFIX):
            continue
        try:
            tfrecord.expand_paths([path])
        except tfrecord.RecordError as error:
            problems.append(str(error))
    if problems:
        raise UsageError(f"{what}: " + "; ".join(problems))


def refuse_evaluation_scenes(scenarios: list, quiet: bool = True) -> None:  # type: ignore[type-arg]
    """A training set that holds a scene of a built-in evaluation corpus is refused (CliError naming them)."""
    from sim.engine.overlap import evaluation_scenes_among, scene_hash

    seen = evaluation_scenes_among((scene_hash(s) for s in scenarios), progress=not quiet)
    if seen:
        raise CliError(f"{len(seen)} training scene(s) belong to a built-in evaluation corpus: "
                       f"{', '.join(seen[:8])}{' ...' if len(seen) > 8 else ''}; build training scenes with "
                       "another seed (riskmap scenes build --seed N)")


def scene_lookup(run_dir: Path, scene_paths: list[str] | None) -> Any:
    """scenario id -> Scenario, from ``scene_paths`` or the sweep's own scenes; None when unknown."""
    from results.store import is_sweep, sweep_info

    paths = list(scene_paths or [])
    if not paths and is_sweep(run_dir):
        scenes = sweep_info(run_dir)["spec"]["scenes"]
        if scenes["paths"]:
            paths = scenes["paths"]
        elif scenes["builtin"]:
            from sim.engine.sweep import builtin_corpus

            paths = [str(builtin_corpus(scenes["builtin"], progress=False))]
        else:
            paths = [str(p) for p in sorted((run_dir / "corpora").glob("*")) if p.is_dir()]
    if not paths:
        return lambda _scenario_id: None
    cache: dict[str, Any] = {}

    def lookup(scenario_id: str) -> Any:
        if scenario_id not in cache:
            from scenarios.womd import iter_scenarios

            try:
                cache[scenario_id] = next(iter(iter_scenarios(paths, scenario_ids=[scenario_id])), None)
            except (OSError, ValueError):
                cache[scenario_id] = None
        return cache[scenario_id]

    return lookup


def read_report_line(report) -> None:  # type: ignore[no-untyped-def]
    """The reader's skipped records, one line each, on stderr."""
    if report.skipped:
        sys.stderr.write(f"riskmap: {report.summary()}\n")
        for error in report.skipped:
            sys.stderr.write(f"  skipped {error}\n")


def add_engine_arguments(parser: argparse.ArgumentParser) -> None:
    """``--engine``, ``--address`` and ``--workers``: where a sweep-like command runs its episodes."""
    import os

    parser.add_argument("--engine", choices=("local", "ray"), default="local",
                        help="local: this machine's worker processes (default); ray: a Ray cluster")
    parser.add_argument("--address",
                        help="Ray cluster address (HOST:PORT, auto, ray://HOST:10001); default: a local Ray")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                        help="parallel episodes (local: processes; ray: CPUs of a local Ray; with --address, "
                             "2x this many in flight, 0: 2x the cluster's CPUs)")
