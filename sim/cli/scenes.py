"""``riskmap inspect | render | scenes map | scenes build | select | convert``: scenes and their networks."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from sim.cli.common import (
    EXIT_ERROR,
    EXIT_OK,
    CliError,
    given,
    one_scenario,
    print_json,
    read_report_line,
)


def _cmd_inspect(args: argparse.Namespace) -> int:
    from scenarios.summary import summarize
    from scenarios.womd import ReadReport, iter_scenarios

    report = ReadReport()
    summaries = [summarize(s) for s in iter_scenarios(args.paths, on_error=args.on_error, report=report)]
    if args.json:
        print_json(summaries)
    else:
        for s in summaries:
            tracks = ", ".join(f"{k} {v}" for k, v in s["tracks_by_type"].items() if v)
            features = ", ".join(f"{k} {v}" for k, v in s["map_features_by_type"].items() if v)
            sys.stdout.write(
                f"{s['scenario_id']}: {s['num_steps']} steps, {s['num_tracks']} tracks ({tracks or 'none'}), "
                f"sdc {s['sdc_index']}, {s['num_signal_lanes']} signal lanes, "
                f"intersection {'yes' if s['has_intersection'] else 'no'}\n    map: {features or 'empty'}\n")
        sys.stdout.write(f"{len(summaries)} scenario(s)\n")
    read_report_line(report)
    return EXIT_OK


def _cmd_render(args: argparse.Namespace) -> int:
    from scenarios.render import render_scenario

    scenario = one_scenario(args.path, args.scenario)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    render_scenario(scenario, args.out, step=args.step)
    sys.stderr.write(f"wrote {args.out} ({scenario.scenario_id})\n")
    return EXIT_OK


def _cmd_scenes_map(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from scenarios import synthetic
    from scenarios.womd import write_scenarios

    if args.family not in synthetic.FAMILIES:
        raise CliError(f"unknown family {args.family!r}; known: {', '.join(synthetic.FAMILIES)}")
    if args.n < 1:
        raise CliError("--n must be at least 1")
    scenes = tqdm(synthetic.build_maps(args.family, args.n, args.seed), total=args.n,
                  desc=f"{args.family} maps", unit="scene", file=sys.stderr, disable=args.quiet)
    count = write_scenarios(args.out, scenes)
    sys.stderr.write(f"wrote {count} {args.family} scene(s) to {args.out}\n")
    return EXIT_OK


def _cmd_scenes_build(args: argparse.Namespace) -> int:
    from scenarios.critical_scenes import CriticalKnobs
    from sim.corpus import CorpusConfig, build_corpus, format_type_mix

    try:
        knobs = CriticalKnobs.from_dict(_knob_values(args.knob or []))
        config = CorpusConfig(n=args.n, compress=not args.no_compress, knobs=knobs,
                              **given(args, family="family", seed="seed", scenes_per_map="scenes_per_map",
                                      max_attempts="max_attempts", preferred_attempts="preferred_attempts",
                                      warmup_s="warmup_s", workers="workers", shard_size="shard_size",
                                      pool="pool", hazard_prevalence="hazard_prevalence",
                                      benign_twin="benign_twin", interaction_share="interaction_share"))
    except ValueError as error:
        raise CliError(str(error)) from None
    summary = build_corpus(config, args.out, progress=not args.quiet, cache_dir=args.cache_dir)
    report = summary.to_dict()
    if args.json:
        print_json(report)
    else:
        sys.stdout.write(f"{summary.num_scenes} scene(s) in {len(summary.shards)} shard(s) at {args.out}; "
                         f"{summary.num_rejected} slot(s) rejected {dict(summary.rejection_counts)}; "
                         f"{summary.wall_time_s:.1f} s ({summary.scenes_per_min:.1f} scenes/min)\n"
                         f"index: {summary.index_path}\n")
        sys.stdout.write(format_type_mix(summary.type_mix))
    hazard = args.hazard if args.hazard is not None else (["open"] if config.scripted else [])
    if hazard and summary.num_scenes:
        from results import load_steps
        from results.hazard import HAZARD_TARGET, format_hazard, hazard_measures
        from sim.config import RunConfig
        from sim.engine import runner
        from sim.protocols import get_protocol

        run_config = dataclasses.replace(RunConfig(), methods=("noap",),
                                         protocols=tuple(get_protocol(p).name for p in hazard))
        run_dir = Path(args.out) / "hazard-noap"
        runner.run([str(Path(args.out))], run_dir, run_config, progress=not args.quiet,
                   workers=max(config.workers, 1))
        measures = hazard_measures(load_steps(run_dir))
        sys.stdout.write(format_hazard(measures))
        low = [p for p, m in measures.items() if not m["unseen_critical_share"] >= HAZARD_TARGET]
        if low and config.scripted and config.knobs.twin == "critical" and config.hazard_prevalence is None:
            shares = ", ".join(f"{p} {100 * measures[p]['unseen_critical_share']:.0f} %" for p in low)
            if not args.accept_low_hazard:
                sys.stderr.write(f"riskmap: the corpus at {args.out} falls below the hazard target "
                                 f"(>= {100 * HAZARD_TARGET:.0f} % of NOAP's episodes meet a hidden agent unseen): "
                                 f"{shares}; pass --accept-low-hazard to keep it as it is\n")
                return EXIT_ERROR
            sys.stderr.write(f"riskmap: kept below the hazard target (--accept-low-hazard): {shares}\n")
    if summary.num_scenes < args.n:
        wanted = "an occluded interaction" if config.pool == "occluded_interaction" else "a blocked view into the path"
        sys.stderr.write(f"riskmap: only {summary.num_scenes} of {args.n} scenes had {wanted}\n")
        return EXIT_ERROR
    return EXIT_OK


def _knob_values(items: list[str]) -> dict[str, object]:
    """``NAME=VALUE`` pairs as knob values (numbers where they parse as one)."""
    out: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--knob {item!r}: expected NAME=VALUE")
        try:
            out[name.strip()] = float(text)
        except ValueError:
            out[name.strip()] = text.strip()
    return out


def _cmd_select(args: argparse.Namespace) -> int:
    from scenarios.critical import SELECTED_SHARD, TABLE_NAME, CriticalConfig, select_shards

    try:
        table = select_shards(args.paths, args.out, CriticalConfig(egos=args.egos))
    except (ValueError, OSError) as error:
        raise CliError(str(error)) from None
    for _, row in table.iterrows():
        sys.stdout.write(f"{row['scenario_id']}: {'KEPT' if row['kept'] else 'left out'}: {row['reason']}\n")
    sys.stdout.write(f"{int(table['kept'].sum())} of {len(table)} scene(s) kept -> {Path(args.out) / SELECTED_SHARD}; "
                     f"table {Path(args.out) / TABLE_NAME}\n")
    return EXIT_OK


def _cmd_convert(args: argparse.Namespace) -> int:
    from networks import batch

    out = Path(args.out)
    tasks, failures = batch.list_tasks(args.paths, out, scenario_ids=args.scenario, cache_dir=args.cache_dir,
                                       plot_path=args.plot, replay=args.replay)
    from sim.engine.executor import run_tasks

    results = run_tasks(batch.convert_task, tasks, workers=args.workers, progress=not (args.quiet or args.json),
                        desc="convert", unit="scene", preload=("networks.batch",))
    rows = list(failures)
    for key, result in results.items():
        if isinstance(result, dict):
            rows.append(result)
        else:
            task = tasks[key]
            rows.append(batch.failure_row(key, task.source, result.error, task.scenario_id, result.traceback))
    if not rows:
        raise CliError(" ".join(args.paths) + ": no scenario" + (" with the ids given" if args.scenario else ""))
    summary = batch.summary_rows(rows)
    summary_path = batch.write_summary(summary, out / "summary.parquet")
    if args.json:
        print_json(rows)
    else:
        sys.stdout.write(_summary_table(summary))
        sys.stdout.write(f"summary: {summary_path}\n")
    return EXIT_ERROR if any(row["status"] == "failed" for row in summary) else EXIT_OK


def _summary_table(summary: list[dict[str, Any]]) -> str:
    def num(value: Any, digits: int) -> str:
        return "-" if value is None else f"{value:.{digits}f}"

    lines = [f"{'scenario':<18} {'status':<9} {'dev mean':>8} {'dev max':>8} {'links':>6} {'tracks':>6}  reasons"]
    for row in summary:
        why = row["error"] if row["status"] == "failed" else row["reasons"]
        lines.append(f"{row['scenario_id'] or '?':<18} {row['status']:<9} {num(row['lane_shape_dev_mean_m'], 3):>8} "
                     f"{num(row['lane_shape_dev_max_m'], 3):>8} {num(row['links_preserved_frac'], 3):>6} "
                     f"{num(row['tracks_matched_frac'], 3):>6}  {why or ''}"
                     + (f" [{row['source']}]" if row["status"] == "failed" and row["source"] else ""))
    replayed = [r for r in summary if r["replay_pos_err_median_m"] is not None or r["replay_collisions"] is not None]
    if replayed:
        lines.append(f"{'replay':<18} {'inserted':>8} {'failed':>6} {'teleports':>9} {'collisions':>10} "
                     f"{'err median':>10}")
        for row in replayed:
            lines.append(f"{row['scenario_id']:<18} {row['replay_vehicles'] - row['replay_insertion_failures']:>8} "
                         f"{row['replay_insertion_failures']:>6} {row['replay_teleports']:>9} "
                         f"{row['replay_collisions']:>10} {num(row['replay_pos_err_median_m'], 2):>9}m")
    counts = {status: sum(r["status"] == status for r in summary) for status in ("accepted", "rejected", "failed")}
    lines.append(f"{len(summary)} scene(s): " + ", ".join(f"{n} {status}" for status, n in counts.items()))
    return "\n".join(lines) + "\n"


def add_commands(commands: Any) -> None:
    """inspect, render, scenes (map, build), select, convert."""
    inspect = commands.add_parser("inspect", help="summarise the scenarios of WOMD TFRecord shards")
    inspect.add_argument("paths", nargs="+", metavar="PATH", help="files, directories or glob patterns")
    inspect.add_argument("--json", action="store_true", help="print one JSON list on stdout")
    inspect.add_argument("--on-error", choices=("raise", "skip"), default="raise",
                         help="stop at the first bad record (default) or skip bad records and report them")
    inspect.set_defaults(handler=_cmd_inspect)

    render = commands.add_parser("render", help="draw one scenario to a PNG")
    render.add_argument("path", metavar="PATH")
    render.add_argument("--scenario", help="scenario id (default: the first)")
    render.add_argument("--step", type=int, help="time step to draw (default: the current index)")
    render.add_argument("--out", required=True, help="output .png")
    render.set_defaults(handler=_cmd_render)

    scenes = commands.add_parser("scenes", help="build synthetic WOMD-style scenes")
    scene_commands = scenes.add_subparsers(dest="scenes_command", metavar="SUBCOMMAND", required=True)
    scene_map = scene_commands.add_parser("map", help="synthetic maps of a scene family as a TFRecord shard")
    scene_map.add_argument("--family", required=True, help="left_turn, t_junction, narrow_road, consecutive")
    scene_map.add_argument("--n", type=int, default=10, help="number of scenes")
    scene_map.add_argument("--seed", type=int, default=0)
    scene_map.add_argument("--out", required=True, help="output .tfrecord (.gz to compress)")
    scene_map.add_argument("--quiet", action="store_true", help="no progress bar")
    scene_map.set_defaults(handler=_cmd_scenes_map)
    build = scene_commands.add_parser(
        "build", help="a corpus of WOMD-format scenes with SUMO traffic and an ego with an occluded interaction")
    # Options left out keep sim.corpus.CorpusConfig's defaults (`--n` is the built-in corpus's 100, not the pool's).
    build.add_argument("--family",
                       help="a scene family, all (the four map families, SUMO traffic; the default) or critical "
                            "(the four occlusion-critical families, scripted traffic)")
    build.add_argument("--n", type=int, default=100, help="number of scenes (default 100, the built-in corpus's)")
    build.add_argument("--seed", type=int, help="corpus seed (default: CorpusConfig's)")
    build.add_argument("--out", required=True, metavar="DIR", help="shards, index.jsonl and manifest.json")
    build.add_argument("--workers", type=int, help="worker processes (0: in this process; default: CorpusConfig's)")
    build.add_argument("--scenes-per-map", type=int, help="traffic seeds per map (one network each)")
    build.add_argument("--pool", choices=("occluded_interaction", "view_uncertainty"),
                       help="occluded_interaction (default): the ego has a logged occluded conflict (evaluation "
                            "corpora); view_uncertainty: its view is blocked where lanes lead into its path (risk "
                            "training pool, no interaction required)")
    build.add_argument("--max-attempts", type=int, help="traffic seeds tried per scene slot")
    build.add_argument("--preferred-attempts", type=int,
                       help="seeds tried per slot for the family's own interaction type (left_turn: "
                            "oncoming_left_turn) before any occluded interaction is taken")
    build.add_argument("--warmup-s", type=float, help="[s] simulated before recording")
    build.add_argument("--shard-size", type=int, help="scenes per shard")
    build.add_argument("--no-compress", action="store_true", help="plain .tfrecord shards instead of gzip")
    build.add_argument("--cache-dir", help="network cache directory")
    build.add_argument("--hazard", nargs="*", metavar="PROTOCOL",
                       help="run NOAP on the corpus in these protocols (open, closed) into DIR/hazard-noap and "
                            "print the hazard measures (default: open for the critical families, none otherwise)")
    build.add_argument("--accept-low-hazard", action="store_true",
                       help="keep a critical corpus whose --hazard check falls below the target (exit 0, not 1)")
    build.add_argument("--knob", action="append", metavar="NAME=VALUE",
                       help="fix a scene knob of the critical families (repeatable; riskmap list knobs), e.g. "
                            "twin=removed or interactor_delay_s=1.5")
    build.add_argument("--hazard-prevalence", type=float, metavar="P",
                       help="a mixed corpus: each slot stays critical with probability P, else a benign twin")
    build.add_argument("--interaction-share", type=float, metavar="P",
                       help="a view_uncertainty pool whose share P of scenes hold a logged occluded interaction "
                            "(default: as the traffic makes them)")
    build.add_argument("--benign-twin", choices=("removed", "shifted", "any"),
                       help="the twin of a mixed corpus's benign slots (default any: each slot draws one)")
    build.add_argument("--json", action="store_true", help="print the build summary as JSON")
    build.add_argument("--quiet", action="store_true", help="no progress bar")
    build.set_defaults(handler=_cmd_scenes_build)

    select = commands.add_parser(
        "select", help="the occlusion-critical selection (scenarios.critical) over WOMD shards: kept scenes and a "
                       "Parquet table of every scene with the reason")
    select.add_argument("paths", nargs="+", metavar="SHARD", help="TFRecord files (gzip or not), directories, globs")
    select.add_argument("--out", required=True, metavar="DIR", help="DIR/selected.tfrecord and DIR/selection.parquet")
    select.add_argument("--egos", choices=("any", "sdc"), default="any",
                        help="ego candidates: the SDC first, then any moving vehicle (default), or the SDC only")
    select.set_defaults(handler=_cmd_select)

    convert = commands.add_parser(
        "convert", help="convert every scenario of WOMD shards to SUMO networks with fidelity reports "
                        "(exit status 1 when a scene could not be converted; rejected scenes are results)")
    convert.add_argument("paths", nargs="+", metavar="PATH", help="TFRecord files (gzip or not), directories, globs")
    convert.add_argument("--scenario", nargs="+", help="only these scenario ids (default: every record)")
    convert.add_argument("--out", required=True, metavar="DIR",
                         help="writes DIR/<scenario_id>/ (.net.xml, .sumocfg, lane map, report.json) and "
                              "DIR/summary.parquet")
    convert.add_argument("--cache-dir", help="network cache (default $RISKMAP_CACHE_DIR or ~/.cache/riskmap/networks)")
    convert.add_argument("--plot", metavar="FILE.png",
                         help="picture of WOMD and SUMO lanes coloured by deviation (several scenes: FILE-<id>.png)")
    convert.add_argument("--replay", action="store_true",
                         help="also replay the logged vehicles on their matched routes in SUMO and report it")
    convert.add_argument("--workers", type=int, default=1,
                         help="worker processes (1: in this process); every scene converts the same either way")
    convert.add_argument("--json", action="store_true", help="print a JSON list of the reports (one per scene)")
    convert.add_argument("--quiet", action="store_true", help="no progress bar")
    convert.set_defaults(handler=_cmd_convert)
