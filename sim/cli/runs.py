"""``riskmap run | animate | list | figure | figure-risk``: runs of methods on scenes, and what they show."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

from sim.cli.bench import bench_scripts
from sim.cli.common import (
    EXIT_ERROR,
    EXIT_OK,
    EXIT_STATUS_HELP,
    CliError,
    UsageError,
    check_scene_paths,
    one_scenario,
    positive_int,
    print_json,
    read_report_line,
    seed_arg,
)


def _cmd_run(args: argparse.Namespace) -> int:

    from results.tables import format_table_one, table_one
    from scenarios.registry import did_you_mean
    from scenarios.womd import ReadReport
    from sim import corpora
    from sim.config import RunConfig, load_config
    from sim.engine import runner
    from sim.planning.methods import PLANNERS, TABLE_METHODS
    from sim.protocols import get_protocol

    try:
        config = load_config(RunConfig, args.config) if args.config else RunConfig(methods=TABLE_METHODS)
        changes: dict[str, object] = {}
        if args.protocol:
            changes["protocols"] = tuple(get_protocol(p).name for p in args.protocol)
        if args.method:
            unknown = [m for m in args.method if m.lower() not in PLANNERS]
            if unknown:
                raise UsageError(f"unknown method(s) {unknown}{did_you_mean(unknown[0], PLANNERS)}; "
                                 f"known: {', '.join(sorted(PLANNERS))}")
            changes["methods"] = tuple(m.lower() for m in args.method)
        if args.seeds:
            changes["seeds"] = tuple(args.seeds)
        if args.accept_rejected_networks:
            changes["closed_loop"] = dataclasses.replace(config.closed_loop, accept_rejected_networks=True)
        config = dataclasses.replace(config, **changes)
        out = args.out or str(Path("runs") / f"default-{config.hash}")
        runner.preflight(config, out, args.workers)  # before the corpus is built or any scene is read
    except (ValueError, KeyError) as error:
        raise UsageError(str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)) from None
    scenes = args.scenes
    if scenes:
        check_scene_paths(scenes)  # a missing file is refused now (exit 2), not skipped after the set-up
    if not scenes:
        corpus_dir = corpora.default_corpus(progress=not args.quiet)
        scenes = [str(corpus_dir)]
        sys.stderr.write(f"riskmap: scenes: the built-in corpus at {corpus_dir}\n")
    report = ReadReport()
    from results.store import ResultStore

    before = ResultStore(out).completed_keys()
    try:
        episodes = runner.run(scenes, out, config, progress=not args.quiet, report=report,
                              retry_failed=args.retry_failed, workers=args.workers)
    except runner.PreflightError as error:  # refused before the first episode (a start_step past a scene's end)
        raise UsageError(str(error)) from None
    finally:
        read_report_line(report)
    from results.store import MANIFEST_NAME, RunManifest
    from sim.engine.overlap import overlap_warnings

    for line in overlap_warnings(RunManifest.from_json((Path(out) / MANIFEST_NAME).read_text()).model_overlap):
        sys.stderr.write(f"riskmap: warning: {line}\n")
    failed = episodes[episodes["status"] != "ok"]
    for _, row in failed.iterrows():
        first = str(row["error"]).strip().splitlines()[0] if str(row["error"]).strip() else "no message"
        sys.stderr.write(f"riskmap: episode {row['scenario_id']} {row['method']} seed {row['seed']} failed: "
                         f"{first}\n")
    table = table_one(episodes, config.ttc_cap_s)
    status = EXIT_ERROR if len(failed) or report.skipped else EXIT_OK
    if args.json:
        print_json({"run_dir": out, "episodes": len(episodes), "failed": len(failed),
                     "skipped_inputs": len(report.skipped), "ttc_cap_s": config.ttc_cap_s,
                     "table_one": table.to_dict("records")})
        return status
    sys.stdout.write(format_table_one(table, config.ttc_cap_s, explain=args.explain) + "\n")
    if "noap" in config.methods:
        from results import load_steps
        from results.hazard import format_hazard, hazard_measures

        try:
            sys.stdout.write(format_hazard(hazard_measures(load_steps(out))))
        except ValueError as error:
            sys.stderr.write(f"riskmap: hazard measures: {error}\n")
    skipped = f", {len(report.skipped)} input(s) skipped" if report.skipped else ""
    if not args.retry_failed and len(episodes) and not ResultStore(out).completed_keys() - before:
        sys.stdout.write(f"nothing to do: {len(episodes)} episode(s) already done in {out}\n")
    sys.stdout.write(f"{len(episodes)} episode(s), {len(failed)} failed{skipped}; results in {out} "
                     "(pandas: results.load(RUN_DIR))\n")
    return status


def _cmd_animate(args: argparse.Namespace) -> int:
    from sim.animate import animate_episode

    scenario = None
    if args.scenes:  # roads, occluders and the ground-truth field under the episode
        from sim.cli.sweep import scene_lookup

        scenario = scene_lookup(Path(args.run_dir), args.scenes)(args.episode.split("__")[0])
    try:
        out = animate_episode(args.run_dir, args.episode, args.out, fps=args.fps, every=args.every,
                              scenario=scenario)
    except ValueError as error:
        raise CliError(str(error)) from None
    sys.stdout.write(f"{out}\n")
    return EXIT_OK


def _cmd_figure(args: argparse.Namespace) -> int:
    from results.plots import episode_figure
    from risk.labels import scene_risk_field
    from sim.config import RunConfig, load_config
    from sim.planning.methods import make_planner
    from sim.protocols.open_loop import run_open_loop

    config = load_config(RunConfig, args.config) if args.config else RunConfig()
    scenario = one_scenario(args.scenes, args.scenario)
    logs, setup = [], None
    for method in args.method:
        try:
            planner = make_planner(method, config.optimizer)
        except KeyError as error:
            raise CliError(str(error.args[0])) from None
        log, setup = run_open_loop(scenario, planner, seed=args.seed, config=config.open_loop, fov=config.fov)
        logs.append(log)
    steps = slice(config.open_loop.start_step, config.open_loop.start_step + logs[0].t_s.shape[0])
    field = scene_risk_field(scenario, setup.ego_index, steps, config.open_loop.risk.field)
    grid = field.grid
    extent = (grid.origin_xy_m[0], grid.origin_xy_m[0] + grid.width * grid.resolution_m,
              grid.origin_xy_m[1], grid.origin_xy_m[1] + grid.height * grid.resolution_m)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    episode_figure(logs, args.out, field.values, extent, [lane.xy_m for lane in scenario.road_map.lanes],
                   [o.polygon_m for o in scenario.road_map.occluders],
                   title=f"{scenario.scenario_id}: ego track {int(scenario.tracks.ids[setup.ego_index])} "
                         f"({setup.reason})")
    sys.stderr.write(f"wrote {args.out}\n")
    return EXIT_OK


def _cmd_figure_risk(args: argparse.Namespace) -> int:
    import numpy as np

    from risk.dataset import DatasetConfig, scene_label_field
    from risk.figures import risk_figure
    from risk.models import make_risk_model
    from scenarios.visibility import FovConfig
    from sim import corpora
    from sim.config import OpenLoopConfig
    from sim.protocols.episode import setup_ego
    from sim.protocols.open_loop import logged_planner_input

    paths = args.scenes or [str(corpora.default_corpus(progress=False))]
    scenario = one_scenario(paths, args.scenario)
    model = make_risk_model(args.model)
    ego = setup_ego(scenario, OpenLoopConfig())
    tracks, step = scenario.tracks, args.step
    planner_input = logged_planner_input(scenario, ego, step, FovConfig(), 40, 0.1)
    xy = planner_input.ego_xy_m
    query = planner_input.risk_query(0.1 * np.arange(1, 41))
    path_risk = model.predict(query)
    anchor_risk, sample = model.anchor_risk(query)  # (F, N)
    f = min(args.horizon_index, anchor_risk.shape[0] - 1)
    horizon_s = float(model.features.future_t_s[f])
    kind = "augmented" if args.model.endswith("augmented") else "raw"
    # the label of the training sample at this step (augmented: hidden agents from this step's view)
    data_config = DatasetConfig(kind=kind, features=model.features)
    truth = scene_label_field(scenario, ego.ego_index, data_config, np.random.default_rng(args.seed), step)
    target = min(int(model.features.future_steps[f]), truth.values.shape[0] - 1) if truth.per_time else 0
    hidden = np.array([tracks.xy_m[i, step] for i in ego.hidden_indices if tracks.valid[i, step]]).reshape(-1, 2)
    out = risk_figure(args.out, path_risk.s_m, path_risk.t_s, path_risk.values, truth, target,
                      sample.anchor_xy_m, anchor_risk[f], xy, [lane.xy_m for lane in scenario.road_map.lanes],
                      [o.polygon_m for o in scenario.road_map.occluders], hidden,
                      title=f"{scenario.scenario_id} step {step}: {args.model} (labels: {kind})", horizon_s=horizon_s)
    sys.stderr.write(f"wrote {out}\n")
    return EXIT_OK


def _cmd_list(args: argparse.Namespace) -> int:
    entries: dict[str, str] = {}  # name -> one line
    width = 10
    if args.what == "methods":
        from sim.planning.methods import PLANNERS

        entries = {name: (cls.__doc__ or "").strip().splitlines()[0] for name, cls in PLANNERS.items()}
    elif args.what == "protocols":
        from sim.protocols import PROTOCOLS, known_protocols

        known_protocols()  # loads the built-in ones
        width = 12
        entries = {name: protocol.description + (f" (also: {', '.join(protocol.aliases)})" if protocol.aliases else "")
                   for name, protocol in PROTOCOLS.items()}
    elif args.what == "risk-models":
        from risk.models import RISK_MODELS, make_risk_model

        make_risk_model("none")  # loads the built-in ones
        entries = {name: (cls.__doc__ or "").strip().splitlines()[0] for name, cls in RISK_MODELS.items()}
    elif args.what == "metrics":
        from results.metrics import METRICS

        width = 22
        better = {True: "higher is better", False: "lower is better", None: ""}
        entries = {name: f"[{entry.unit}] {better[entry.higher_is_better]}".rstrip()
                   for name, entry in METRICS.items()}
    elif args.what == "families":
        from scenarios.critical_scenes import CRITICAL_FAMILIES
        from scenarios.synthetic import FAMILIES

        entries = {name: "" for name in FAMILIES}
        entries.update({name: f"(occlusion-critical, on {base} maps)" for name, base in CRITICAL_FAMILIES.items()})
    elif args.what == "samplers":
        from sim.engine.falsify import SAMPLERS

        entries = {name: cls.description for name, cls in SAMPLERS.items()}
    elif args.what == "knobs":
        from scenarios.critical_scenes import CRITICAL_KNOBS

        width = 24
        entries = {name: knob.describe().split(": ", 1)[1] for name, knob in CRITICAL_KNOBS.items()}
    else:
        entries = {name: module for name, module in bench_scripts().items()}
    if getattr(args, "json", False):
        print_json(entries)
    elif args.what == "benchmarks":
        sys.stdout.write("\n".join(entries) + "\n")
    else:
        sys.stdout.write("".join(f"{name:<{width}} {text}\n" for name, text in entries.items()))
    return EXIT_OK


def add_commands(commands: Any) -> None:
    """run, animate, list, figure-risk, figure."""
    run = commands.add_parser("run", help="run methods on scenes under protocols into a results directory",
                              epilog=EXIT_STATUS_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    run.add_argument("--protocol", nargs="+", help="protocol name(s) (default: open, the paper's log replay; "
                                                   "riskmap list protocols)")
    run.add_argument("--method", nargs="+", help="method name(s) (default: the paper's five, noap o-risk srq-p opbp "
                                                 "ours, and the full-observability bound full-obs; riskmap list "
                                                 "methods)")
    run.add_argument("--scenes", nargs="+", metavar="PATH",
                     help="WOMD TFRecord shards (default: the built-in corpus, built on first use)")
    run.add_argument("--out", metavar="RUN_DIR",
                     help="results directory, resumed if it exists (default: runs/default-<config hash>)")
    run.add_argument("--seeds", nargs="+", type=seed_arg, help="episode seeds, >= 0 (default 0)")
    run.add_argument("--config", help="TOML file of RunConfig fields (unknown keys are refused)")
    run.add_argument("--retry-failed", action="store_true", help="re-run episodes whose row says failed")
    run.add_argument("--accept-rejected-networks", action="store_true",
                     help="closed loop: run scenes whose SUMO network failed the fidelity thresholds; their rows "
                          "say network_accepted false and hold the fidelity summary (network_fidelity_json)")
    run.add_argument("--workers", type=positive_int, default=min(2, os.cpu_count() or 1),
                     help="worker processes (1: in this process, but closed-loop episodes in one worker "
                          "process, so that a libsumo crash costs one row); numbers do not depend on it")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--json", action="store_true", help="print Table I and the counts as JSON instead of text")
    run.add_argument("--explain", action="store_true", help="print the rules behind each column of Table I (also "
                                                            "in riskmap report RUN_DIR)")
    run.set_defaults(handler=_cmd_run)

    animate = commands.add_parser("animate", help="a closed-loop episode frame by frame (ego, traffic, hidden agents, "
                                                  "field of view, risk) as a GIF or MP4")
    animate.add_argument("run_dir", metavar="RUN_DIR")
    animate.add_argument("--episode", required=True, metavar="KEY",
                         help="episode key, e.g. SCENE__noap__closed_loop__s0 (the folder under RUN_DIR/sumo)")
    animate.add_argument("--out", required=True, metavar="FILE", help=".gif (pillow) or .mp4 (ffmpeg)")
    animate.add_argument("--fps", type=int, default=10)
    animate.add_argument("--every", type=int, default=1, help="draw every n-th step")
    animate.add_argument("--scenes", nargs="+", metavar="PATH", help="the run's scenes: draws the episode's roads, "
                                                                     "occluders and ground-truth risk field too")
    animate.set_defaults(handler=_cmd_animate)

    listing = commands.add_parser("list", help="what the registries hold: methods, protocols, risk models, metrics, "
                                               "families, benchmarks, samplers (riskmap falsify), knobs (the critical "
                                               "families' scene knobs)")
    listing.add_argument("what", choices=("methods", "protocols", "risk-models", "metrics", "families", "benchmarks",
                                         "samplers", "knobs"))
    listing.add_argument("--json", action="store_true", help="print {name: description} as JSON")
    listing.set_defaults(handler=_cmd_list)

    figure_risk = commands.add_parser("figure-risk", help="predicted risk along the path over time, predicted vs "
                                                          "ground-truth field (paper Fig. 5) at one scene step")
    figure_risk.add_argument("--scenes", nargs="+", metavar="PATH", help="WOMD TFRecord shards (default: the "
                                                                        "built-in corpus)")
    figure_risk.add_argument("--seed", type=int, default=0, help="seeds the ground truth's hidden agents (augmented)")
    figure_risk.add_argument("--scenario", help="scenario id (default: the first)")
    figure_risk.add_argument("--step", type=int, default=10, help="scene step")
    figure_risk.add_argument("--model", default="learned-augmented", help="learned-raw or learned-augmented")
    figure_risk.add_argument("--horizon-index", type=int, default=3, help="which predicted step the fields show")
    figure_risk.add_argument("--out", required=True, help="output .png")
    figure_risk.set_defaults(handler=_cmd_figure_risk)

    figure = commands.add_parser("figure", help="velocity-distance profile and risk field of one open-loop episode")
    figure.add_argument("--scenes", nargs="+", required=True, metavar="PATH")
    figure.add_argument("--scenario", help="scenario id (default: the first)")
    figure.add_argument("--method", nargs="+", default=["noap"], help="methods to overlay")
    figure.add_argument("--seed", type=int, default=0)
    figure.add_argument("--config", help="TOML file of RunConfig fields")
    figure.add_argument("--out", required=True, help="output .png")
    figure.set_defaults(handler=_cmd_figure)
