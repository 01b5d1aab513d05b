"""The ``riskmap`` command line. Library code raises; this module maps errors to messages and exit codes."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import signal
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sim.cli.common import (
    CliError,
    UsageError,
    one_scenario,
    positive_int,
    print_json,
    refuse_evaluation_scenes,
    seed_arg,
)

EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2
EXIT_INTERRUPTED, EXIT_TERMINATED = 130, 143  # 128 + SIGINT, 128 + SIGTERM
EXIT_STATUS_HELP = """exit status:
  0    all done
  1    some episodes failed or some inputs were skipped (the summary lists them), or an error while running
  2    usage error: bad arguments, config, seeds, workers, a missing or corrupt checkpoint, a sensor the
       checkpoint was not trained for, an output that cannot be written (checked before the first episode)
  130  interrupted (SIGINT), 143 terminated (SIGTERM): finished episodes are kept; run again to resume"""


class Terminated(Exception):
    """SIGTERM arrived: unwind like an interrupt (finished work is kept), then exit 143."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise Terminated()


def _read_report_line(report) -> None:  # type: ignore[no-untyped-def]
    if report.skipped:
        sys.stderr.write(f"riskmap: {report.summary()}\n")
        for error in report.skipped:
            sys.stderr.write(f"  skipped {error}\n")


# --------------------------------------------------------------------------------------------
# inspect / render
# --------------------------------------------------------------------------------------------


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
    _read_report_line(report)
    return EXIT_OK


def _cmd_render(args: argparse.Namespace) -> int:
    from scenarios.render import render_scenario

    scenario = one_scenario(args.path, args.scenario)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    render_scenario(scenario, args.out, step=args.step)
    sys.stderr.write(f"wrote {args.out} ({scenario.scenario_id})\n")
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------------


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
    from sim.corpus import CorpusConfig, build_corpus, format_type_mix

    try:
        config = CorpusConfig(family=args.family, n=args.n, seed=args.seed, scenes_per_map=args.scenes_per_map,
                              max_attempts=args.max_attempts, preferred_attempts=args.preferred_attempts,
                              warmup_s=args.warmup_s, workers=args.workers,
                              shard_size=args.shard_size, compress=not args.no_compress, pool=args.pool)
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
        from results.hazard import format_hazard, hazard_measures
        from sim.config import RunConfig
        from sim.engine import runner
        from sim.protocols import get_protocol

        run_config = dataclasses.replace(RunConfig(), methods=("noap",),
                                         protocols=tuple(get_protocol(p).name for p in hazard))
        run_dir = Path(args.out) / "hazard-noap"
        runner.run([str(Path(args.out))], run_dir, run_config, progress=not args.quiet,
                   workers=max(args.workers, 1))
        sys.stdout.write(format_hazard(hazard_measures(load_steps(run_dir))))
    if summary.num_scenes < args.n:
        wanted = "an occluded interaction" if args.pool == "occluded_interaction" else "a blocked view into the path"
        sys.stderr.write(f"riskmap: only {summary.num_scenes} of {args.n} scenes had {wanted}\n")
        return EXIT_ERROR
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# convert
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# run
# --------------------------------------------------------------------------------------------


def _cmd_run(args: argparse.Namespace) -> int:
    import dataclasses

    from results.tables import format_table_one, table_one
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
                raise UsageError(f"unknown method(s) {unknown}; known: {', '.join(sorted(PLANNERS))}")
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
    if not scenes:
        corpus_dir = corpora.default_corpus(progress=not args.quiet)
        scenes = [str(corpus_dir)]
        sys.stderr.write(f"riskmap: scenes: the built-in corpus at {corpus_dir}\n")
    report = ReadReport()
    try:
        episodes = runner.run(scenes, out, config, progress=not args.quiet, report=report,
                              retry_failed=args.retry_failed, workers=args.workers)
    finally:
        _read_report_line(report)
    from results.store import MANIFEST_NAME, RunManifest
    from sim.engine.overlap import overlap_warnings

    for line in overlap_warnings(RunManifest.from_json((Path(out) / MANIFEST_NAME).read_text()).model_overlap):
        sys.stderr.write(f"riskmap: warning: {line}\n")
    failed = episodes[episodes["status"] != "ok"]
    for _, row in failed.iterrows():
        sys.stderr.write(f"riskmap: episode {row['scenario_id']} {row['method']} seed {row['seed']} failed: "
                         f"{row['error']}\n")
    table = table_one(episodes, config.ttc_cap_s)
    status = EXIT_ERROR if len(failed) or report.skipped else EXIT_OK
    if args.json:
        print_json({"run_dir": out, "episodes": len(episodes), "failed": len(failed),
                     "skipped_inputs": len(report.skipped), "ttc_cap_s": config.ttc_cap_s,
                     "table_one": table.to_dict("records")})
        return status
    sys.stdout.write(format_table_one(table, config.ttc_cap_s) + "\n")
    if "noap" in config.methods:
        from results import load_steps
        from results.hazard import format_hazard, hazard_measures

        try:
            sys.stdout.write(format_hazard(hazard_measures(load_steps(out))))
        except ValueError as error:
            sys.stderr.write(f"riskmap: hazard measures: {error}\n")
    skipped = f", {len(report.skipped)} input(s) skipped" if report.skipped else ""
    sys.stdout.write(f"{len(episodes)} episode(s), {len(failed)} failed{skipped}; results in {out} "
                     "(pandas: results.load(RUN_DIR))\n")
    return status


def _cmd_animate(args: argparse.Namespace) -> int:
    from sim.animate import animate_episode

    scenario = None
    if args.scenes:  # roads and occluders under the episode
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
    from scenarios.visibility import FovConfig, agent_boxes
    from sim import corpora
    from sim.config import OpenLoopConfig
    from sim.planning.perception import EgoState, EgoTask, WorldState, perceive
    from sim.protocols.episode import setup_ego

    paths = args.scenes or [str(corpora.default_corpus(progress=False))]
    scenario = one_scenario(paths, args.scenario)
    model = make_risk_model(args.model)
    ego = setup_ego(scenario, OpenLoopConfig())
    tracks, step = scenario.tracks, args.step
    others = np.array([a for a in range(tracks.num_agents) if a != ego.ego_index], np.int64)
    s_m = float(np.clip(ego.path.project(tracks.xy_m[ego.ego_index, step][None])[0][0], 0, ego.path.length_m))
    xy, yaw = ego.path.pose_at(s_m)
    size = tracks.box_size_m(step)[ego.ego_index]
    task = EgoTask(scenario.scenario_id, ego.path, ego.desired_speed_mps, ego.path.length_m, scenario.road_map)
    world = WorldState(step, float(scenario.timestamps_s[step]), tracks.ids[others],
                       agent_boxes(scenario, step)[others], tracks.vel_mps[others, step], tracks.valid[others, step])
    planner_input, _ = perceive(world, EgoState(xy, float(yaw), s_m, float(tracks.speed_mps[ego.ego_index, step]),
                                                float(size[0]), float(size[1])), task, FovConfig(), 40, 0.1)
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
        from scenarios.synthetic import CRITICAL_FAMILIES, FAMILIES

        entries = {name: "" for name in FAMILIES}
        entries.update({name: f"(occlusion-critical, on {base} maps)" for name, base in CRITICAL_FAMILIES.items()})
    else:
        entries = {name: module for name, module in _bench_scripts().items()}
    if getattr(args, "json", False):
        print_json(entries)
    elif args.what == "benchmarks":
        sys.stdout.write("\n".join(entries) + "\n")
    else:
        sys.stdout.write("".join(f"{name:<{width}} {text}\n" for name, text in entries.items()))
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# dataset / train: the learned risk predictor
# --------------------------------------------------------------------------------------------


def _risk_scenes(paths: list[str] | None, quiet: bool) -> list:  # type: ignore[type-arg]
    from scenarios.womd import read_scenarios
    from sim import corpora

    if not paths:
        paths = [str(corpora.default_corpus(progress=not quiet))]
        sys.stderr.write(f"riskmap: scenes: the built-in corpus at {paths[0]}\n")
    scenes = read_scenarios(paths)
    if not scenes:
        raise CliError(f"no scenario in {' '.join(paths)}")
    return scenes


def _dataset_config(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    import dataclasses

    from risk.dataset import DatasetConfig, HiddenConfig
    from risk.features import FeatureConfig

    hidden = HiddenConfig(generator=args.generator, checkpoint=args.generator_checkpoint or "")
    config = DatasetConfig(kind=args.data, hidden=hidden, features=FeatureConfig(field_kind=args.field))
    if args.step_stride:
        config = dataclasses.replace(config, step_stride=args.step_stride)
    return config


def _cmd_dataset_risk(args: argparse.Namespace) -> int:
    from risk.dataset import build_dataset, default_cache_dir

    config = _dataset_config(args)
    scenes = _risk_scenes(args.scenes, args.quiet)
    out = Path(args.out) if args.out else default_cache_dir()
    dataset = build_dataset(scenes, config, progress=not args.quiet, cache_dir=out)
    train, val = dataset.split_indices()
    labelled = dataset.labels[dataset.label_mask]
    summary = {"path": str(out / f"risk-{config.kind}-{dataset.hash}.npz"), "hash": dataset.hash,
               "kind": config.kind, "scenes": len(dataset.scene_ids), "val_scenes": int(dataset.val_scenes.size),
               "samples": dataset.num_samples, "train_samples": int(train.size), "val_samples": int(val.size),
               "label_mean": float(labelled.mean()), "label_max": float(labelled.max())}
    print_json(summary)
    return EXIT_OK


def _cmd_train_risk(args: argparse.Namespace) -> int:
    import dataclasses
    import shutil

    import torch

    from risk.dataset import build_dataset, default_cache_dir
    from risk.learned import CHECKPOINT_DIR
    from risk.predictor import PREDICTOR_PRESETS
    from risk.training import evaluate_mse, loss_curve_png, save_checkpoint, train, train_preset

    torch.set_num_threads(args.threads)
    config = train_preset(args.preset)
    changes = {k: v for k, v in (("epochs", args.epochs), ("lr", args.lr), ("batch_size", args.batch_size),
                                 ("seed", args.seed), ("patience", args.patience)) if v is not None}
    if args.model is not None:  # the network's size apart from the recipe: a paper-sized net trained the default way
        changes["model"] = PREDICTOR_PRESETS[args.model]
    config = dataclasses.replace(config, **changes)
    dataset_config = _dataset_config(args)
    scenes = _risk_scenes(args.scenes, args.quiet)
    dataset = build_dataset(scenes, dataset_config, progress=not args.quiet,
                            cache_dir=args.dataset_dir or default_cache_dir())
    train_scenes = len(dataset.scene_ids) - int(dataset.val_scenes.size)
    if config.max_train_scenes and train_scenes < config.max_train_scenes:
        sys.stderr.write(f"riskmap: preset {args.preset} asks for {config.max_train_scenes} training scenes; "
                         f"the data has {train_scenes}\n")

    result = train(dataset, config, progress=not args.quiet)
    # a paper-sized network is the bench's reference (risk/checkpoints/paper-sized-<kind>.pt), not a planner's model
    paper_sized = config.model == PREDICTOR_PRESETS["paper"]
    name = f"{'paper-sized' if paper_sized else 'learned'}-{dataset_config.kind}"
    out = Path(args.out or Path("runs") / f"train-risk-{dataset_config.kind}-{args.preset}")
    from scenarios.provenance import scenes_record

    val_ids = {dataset.scene_ids[i] for i in dataset.val_scenes.tolist()}
    used = [s for s in scenes if s.scenario_id in set(dataset.scene_ids)]
    record = scenes_record([s for s in used if s.scenario_id not in val_ids],
                           [s for s in used if s.scenario_id in val_ids])
    recipe = {"scenes": [str(p) for p in (args.scenes or ["built-in corpus"])], "data": dataset_config.kind,
              "field": dataset_config.features.field_kind, "step_stride": dataset_config.step_stride,
              "generator": args.generator if dataset_config.kind == "augmented" else None,
              "preset": args.preset, "model": args.model or args.preset, "note": args.recipe_note or ""}
    checkpoint = save_checkpoint(out / f"{name}.pt", result, dataset, config, preset=args.preset,
                                 weights_dtype="float16",  # halves the file; val_mse is the stored weights'
                                 scene_hashes=record, recipe=recipe)
    curve = loss_curve_png(result, out / "loss.png", title=f"{name} ({args.preset}), data {dataset.hash}")
    _, val = dataset.split_indices()
    summary = {"checkpoint": str(checkpoint), "loss_curve": str(curve), "data_hash": dataset.hash,
               "train_samples": result.num_train_samples, "val_samples": result.num_val_samples,
               "epochs_run": len(result.train_mse), "best_epoch": result.best_epoch + 1,
               "val_mse": result.val_mse, "train_mse_last": result.train_mse[-1], "seconds": result.seconds,
               "size_bytes": checkpoint.stat().st_size}
    if val.size:
        from risk.training import dataset_tensors

        zero = dataset_tensors(dataset, val)
        summary["val_mse_zero_predictor"] = float((zero["labels"] ** 2 * zero["label_mask"]).sum()
                                                  / zero["label_mask"].sum())
        summary["val_mse_recomputed"] = evaluate_mse(result.model, zero)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if args.install:
        shutil.copyfile(checkpoint, CHECKPOINT_DIR / checkpoint.name)
        summary["installed"] = str(CHECKPOINT_DIR / checkpoint.name)
    print_json(summary)
    return EXIT_OK


def _cmd_report_risk_model(args: argparse.Namespace) -> int:
    """Calibration of the learned risk models on held-out scenes (``risk.calibration``)."""
    import numpy as np
    import torch

    from risk.calibration import calibration_summary, occluded_conflict_zones, rays_clear_ablation, reliability_png
    from risk.dataset import build_dataset, default_cache_dir
    from risk.learned import checkpoint_path
    from risk.training import load_checkpoint, predict_dataset

    torch.set_num_threads(args.threads)
    scenes = _risk_scenes(args.scenes, args.quiet)
    report: dict[str, object] = {}
    curves = {}
    for kind in args.data:
        args.data = kind  # _dataset_config reads one kind
        dataset = build_dataset(scenes, _dataset_config(args), progress=not args.quiet,
                                cache_dir=args.dataset_dir or default_cache_dir())
        path = Path(args.checkpoint_dir) / f"learned-{kind}.pt" if args.checkpoint_dir else checkpoint_path(
            f"learned-{kind}")
        model, meta = load_checkpoint(path, expect_kind=kind, features=dataset.config.features)
        _, val_idx = dataset.split_indices()
        indices = val_idx if args.split == "val" else np.arange(dataset.num_samples)
        if indices.size == 0:
            raise CliError(f"report risk-model: no {args.split} sample in the {kind} data")
        predicted = predict_dataset(model, dataset, indices)
        summary, bins = calibration_summary(predicted, dataset, indices, scenes, hit_radius_m=args.hit_radius)
        zones = occluded_conflict_zones(dataset, indices)
        summary["rays_clear"] = rays_clear_ablation(predicted, predict_dataset(model, dataset, indices,
                                                                               clear_rays=True), zones,
                                                    dataset.labels[indices])
        summary.update(checkpoint=str(path), data_hash=dataset.hash, split=args.split,
                       checkpoint_data_hash=meta.get("data_hash"), checkpoint_val_mse=meta.get("val_mse"))
        report[f"learned-{kind}"] = summary
        curves[f"learned-{kind} ({kind} labels)"] = bins
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        report["reliability_png"] = str(reliability_png(curves, out / "reliability.png",
                                                        title=f"risk predictor calibration ({args.split} samples)"))
        (out / "calibration.json").write_text(json.dumps(report, indent=1, default=float))
    if args.json:
        print_json(report)
    else:
        for name, r in report.items():
            if not isinstance(r, dict):
                continue
            hits = r.get("hidden_hits", {})
            nan = float("nan")
            sys.stdout.write(
                f"{name}: {r['samples']} samples, Spearman {r['spearman']:.3f}, MSE {r['mse']:.5f} (constant "
                f"{r['mse_constant']:.5f}), ECE {r['ece']:.4f}, predicted mean {r['predicted_mean']:.3f} / label "
                f"{r['label_mean']:.3f}; hidden-agent hits {hits.get('hit_entries', 0)}: predicted "
                f"{hits.get('predicted_mean_hit', nan):.3f} vs {hits.get('predicted_mean_other', nan):.3f}"
                f" elsewhere, AUROC {hits.get('auroc_predicted', nan):.3f} (labels' "
                f"{hits.get('auroc_label', nan):.3f}); rays clear: occluded-conflict-zone risk "
                f"{r['rays_clear']['predicted_mean_zone']:.4f} -> {r['rays_clear']['predicted_mean_zone_clear']:.4f}"
                f" ({100 * r['rays_clear']['relative_change_zone']:+.1f} %, {r['rays_clear']['zone_entries']} "
                f"entries)\n")
    return EXIT_OK


def _cmd_report_approach(args: argparse.Namespace) -> int:
    """Mean ego speed over the window before each hidden agent is first seen, a method minus a baseline."""
    import results
    from results.approach import approach_speed_difference, velocity_distance_png

    episodes, steps = results.load(args.run), results.load_steps(args.run)
    report = approach_speed_difference(episodes, steps, args.method, args.baseline, args.window_s)
    if args.figure:
        report["figure"] = str(velocity_distance_png(steps, episodes, args.figure, [args.baseline, args.method],
                                                     args.out or "velocity_distance.png"))
    print_json(report)
    return EXIT_OK


def _cmd_report_paired(args: argparse.Namespace) -> int:
    """Per-scene paired differences of a run's methods, per protocol (``results.tables.paired_differences``).

    Exit status 0 with the table; 1 (``EXIT_ERROR``) with a message naming the baselines when
    ``--hidden-critical`` leaves no scene under any protocol, or when a method has no finished episode.
    """
    import results
    from results.tables import format_gap_closed, format_paired, gap_closed, paired_differences
    from sim.planning.methods import TABLE_METHODS

    episodes = results.load(args.run)
    if len(episodes) == 0:  # a run killed before its first episode: a manifest and nothing else
        raise CliError(f"{args.run}: the run has no episode yet")
    if "protocol" not in episodes:
        episodes = episodes.assign(protocol="open_loop")
    cap = float(args.ttc_cap) if args.ttc_cap else float(episodes["ttc_cap_s"].iloc[0])
    pairs = []
    if not args.pairs:  # every method of the run against noap, the paper's order first; ours against o-risk
        ran = set(episodes["method"])
        order = [*TABLE_METHODS, *sorted(ran - set(TABLE_METHODS))]
        defaults = [f"{m}:noap" for m in order if m != "noap"] + ["ours:o-risk"]
        args.pairs = [p for p in defaults if set(p.split(":")) <= ran]
    for text in args.pairs:
        method, _, baseline = text.partition(":")
        if not method or not baseline:
            raise CliError(f"--pairs: expected METHOD:BASELINE, got {text!r}")
        pairs.append((method, baseline))
    note = ""
    if args.hidden_critical:  # only the scenes where occlusion mattered to the baseline, protocol by protocol
        from results.metrics import CRITICAL_TTC_S
        from results.tables import hidden_critical_scenes

        baselines = sorted({b for _, b in pairs})
        keep = {protocol: set().union(*(hidden_critical_scenes(episodes, b, CRITICAL_TTC_S, protocol)
                                        for b in baselines))
                for protocol in sorted(set(episodes["protocol"]))}
        selected = [(p, s) for p, scenes in keep.items() for s in scenes]
        if not selected:
            raise CliError(f"--hidden-critical: no scene of {args.run} where {' or '.join(baselines)} came within "
                           f"TTC {CRITICAL_TTC_S:g} s of a hidden agent, under any protocol "
                           f"({', '.join(keep)}); nothing to pair")
        chosen = {(p, s) for p, s in selected}
        episodes = episodes[[(p, s) in chosen for p, s in zip(episodes["protocol"], episodes["scenario_id"],
                                                              strict=True)]]
        note = "".join(f"{p}: scenes where {' or '.join(baselines)} had a hidden agent within TTC "
                       f"{CRITICAL_TTC_S:g} s: {len(scenes)}\n" for p, scenes in keep.items())
    try:
        table = paired_differences(episodes, pairs, cap)
    except ValueError as error:
        raise CliError(str(error)) from None
    shares = gap_closed(episodes, cap)
    if args.plot:
        from results.plots import paired_figure

        paired_figure(table, args.plot, title=f"{args.run}: per-scene paired differences, 95% CI (TTC cap {cap:g} s)"
                      + (" - hidden-critical scenes" if args.hidden_critical else ""))
    if args.json:
        print_json({"paired": table.to_dict(orient="records"), "gap_closed": shares.to_dict(orient="records")})
    else:
        sys.stdout.write(note + format_paired(table, cap) + "\n" + format_gap_closed(shares) + "\n")
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# train opbp: the Scene-Informer-style predictor of the OPBP baseline
# --------------------------------------------------------------------------------------------


def _cmd_train_opbp(args: argparse.Namespace) -> int:
    import dataclasses

    from risk.occlusion_data import DatasetConfig
    from risk.scene_informer import DEFAULT_CHECKPOINT, ModelConfig, TrainConfig, train_and_save
    from scenarios.womd import iter_scenarios

    scenes = args.scenes  # required: the built-in corpus is for evaluation, never for training
    scenarios = list(iter_scenarios(scenes))
    refuse_evaluation_scenes(scenarios, args.quiet)
    train_config = dataclasses.replace(TrainConfig(), **{k: v for k, v in (("epochs", args.epochs),
                                                                           ("seed", args.seed)) if v is not None})
    dataset_config = DatasetConfig()
    from scenarios.provenance import cache_path

    cache = args.cache_dir or str(cache_path("occlusion_data"))
    out = args.out or str(DEFAULT_CHECKPOINT)
    path, _, provenance = train_and_save(
        scenarios, out, dataset_config, ModelConfig(features=dataset_config.features), train_config,
        cache_dir=cache, progress=not args.quiet, corpus=" ".join(scenes))
    report = {"checkpoint": str(path), "size_bytes": path.stat().st_size, "val": provenance["val"],
              "train": provenance["train"], "data_hash": provenance["data_hash"],
              "wall_time_s": provenance["wall_time_s"], "epochs": provenance["epochs"]}
    if args.json:
        print_json(report)
    else:
        sys.stdout.write(f"wrote {path} ({report['size_bytes'] / 1e6:.2f} MB, {provenance['epochs']} epochs, "
                         f"{provenance['wall_time_s']:.0f} s)\n")
        for split in ("train", "val"):
            ev = provenance[split]
            if ev:
                sys.stdout.write(f"  {split}: occupancy AUROC {ev['auroc']:.3f} (base rate {ev['positive_rate']:.3f}), "
                                 f"minADE {ev['min_ade_m']:.2f} m, minFDE {ev['min_fde_m']:.2f} m over "
                                 f"{ev['num_occupied']} occupied of {ev['num_anchors']} anchors, "
                                 f"{ev['num_samples']} samples, {ev['num_scenes']} scenes\n")
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# bench: the modules of sim.bench (installed with the package)
# --------------------------------------------------------------------------------------------


def _bench_scripts() -> dict[str, str]:
    """Benchmark name -> module: every ``sim.bench.bench_<name>`` module."""
    import pkgutil

    import sim.bench

    return {info.name.removeprefix("bench_").replace("_", "-"): f"sim.bench.{info.name}"
            for info in sorted(pkgutil.iter_modules(sim.bench.__path__), key=lambda i: i.name)
            if info.name.startswith("bench_")}


def _cmd_bench(args: argparse.Namespace) -> int:
    import importlib

    scripts = _bench_scripts()
    if args.name not in scripts:
        raise CliError(f"unknown benchmark {args.name!r}; known: {', '.join(scripts) or 'none'}")
    result = importlib.import_module(scripts[args.name]).main(list(args.bench_args))
    return result if isinstance(result, int) else EXIT_OK


# --------------------------------------------------------------------------------------------
# parser
# --------------------------------------------------------------------------------------------


def _version() -> str:
    from results.store import code_version

    return code_version()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="riskmap", epilog=EXIT_STATUS_HELP, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Occlusion-aware unified risk maps: WOMD scenes, SUMO networks, planners, results.")
    parser.add_argument("--version", action="version", version=f"riskmap {_version()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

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
    build.add_argument("--family", default="all",
                       help="a scene family, all (the four map families, SUMO traffic; the default) or critical "
                            "(the four occlusion-critical families, scripted traffic)")
    build.add_argument("--n", type=int, default=100, help="number of scenes")
    build.add_argument("--seed", type=int, default=0)
    build.add_argument("--out", required=True, metavar="DIR", help="shards, index.jsonl and manifest.json")
    build.add_argument("--workers", type=int, default=2, help="worker processes (0: in this process)")
    build.add_argument("--scenes-per-map", type=int, default=10, help="traffic seeds per map (one network each)")
    build.add_argument("--pool", choices=("occluded_interaction", "view_uncertainty"), default="occluded_interaction",
                       help="occluded_interaction: the ego has a logged occluded conflict (evaluation corpora); "
                            "view_uncertainty: its view is blocked where lanes lead into its path (risk training "
                            "pool, no interaction required)")
    build.add_argument("--max-attempts", type=int, default=6, help="traffic seeds tried per scene slot")
    build.add_argument("--preferred-attempts", type=int, default=3,
                       help="seeds tried per slot for the family's own interaction type (left_turn: "
                            "oncoming_left_turn) before any occluded interaction is taken")
    build.add_argument("--warmup-s", type=float, default=30.0, help="[s] simulated before recording")
    build.add_argument("--shard-size", type=int, default=100, help="scenes per shard")
    build.add_argument("--no-compress", action="store_true", help="plain .tfrecord shards instead of gzip")
    build.add_argument("--cache-dir", help="network cache directory")
    build.add_argument("--hazard", nargs="*", metavar="PROTOCOL",
                       help="run NOAP on the corpus in these protocols (open, closed) into DIR/hazard-noap and "
                            "print the hazard measures (default: open for the critical families, none otherwise)")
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
    run.set_defaults(handler=_cmd_run)

    animate = commands.add_parser("animate", help="a closed-loop episode frame by frame (ego, traffic, hidden agents, "
                                                  "field of view, risk) as a GIF or MP4")
    animate.add_argument("run_dir", metavar="RUN_DIR")
    animate.add_argument("--episode", required=True, metavar="KEY",
                         help="episode key, e.g. SCENE__noap__closed_loop__s0 (the folder under RUN_DIR/sumo)")
    animate.add_argument("--out", required=True, metavar="FILE", help=".gif (pillow) or .mp4 (ffmpeg)")
    animate.add_argument("--fps", type=int, default=10)
    animate.add_argument("--every", type=int, default=1, help="draw every n-th step")
    animate.add_argument("--scenes", nargs="+", metavar="PATH", help="the run's scenes: draws the episode's roads "
                                                                     "and occluders too")
    animate.set_defaults(handler=_cmd_animate)

    listing = commands.add_parser("list", help="what the registries hold: methods, protocols, risk models, metrics, "
                                               "families, benchmarks")
    listing.add_argument("what", choices=("methods", "protocols", "risk-models", "metrics", "families", "benchmarks"))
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

    def risk_data_arguments(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("--data", choices=("raw", "augmented"), required=True,
                         help="raw: logged futures only (O-Risk); augmented: several futures + hidden agents (Ours)")
        sub.add_argument("--scenes", nargs="+", metavar="PATH", help="WOMD TFRecord shards (default: the built-in "
                                                                     "corpus)")
        sub.add_argument("--generator", default="diffusion",
                         help="hidden-agent generator of the augmented data: diffusion (default), rule, occluded_lane")
        sub.add_argument("--generator-checkpoint", help="the generator's checkpoint (its digest keys the cache)")
        sub.add_argument("--step-stride", type=int, help="every this many ego steps is a sample (default 2)")
        sub.add_argument("--field", choices=("static", "time"), default="static",
                         help="static: the paper's field, one risk per anchor (default); time: R(s, t) per step")
        sub.add_argument("--quiet", action="store_true", help="no progress bar")

    dataset = commands.add_parser("dataset", help="build training data")
    dataset_commands = dataset.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND", required=True)
    dataset_risk = dataset_commands.add_parser("risk", help="anchor risk labels for the risk predictor (cached)")
    risk_data_arguments(dataset_risk)
    dataset_risk.add_argument("--out", metavar="DIR",
                              help="dataset directory (default $RISKMAP_CACHE_DIR/risk-datasets)")
    dataset_risk.set_defaults(handler=_cmd_dataset_risk)

    training = commands.add_parser("train", help="train a learned model")
    train_commands = training.add_subparsers(dest="train_command", metavar="SUBCOMMAND", required=True)
    train_risk = train_commands.add_parser("risk", help="train the risk predictor on CPU (checkpoint, loss curve)")
    risk_data_arguments(train_risk)
    train_risk.add_argument("--preset", choices=("default", "paper"), default="default",
                            help="default: small model, minutes; paper: lr 1e-5, batch 4, 100 epochs, paper-sized")
    train_risk.add_argument("--model", choices=("default", "paper"),
                            help="network size, overriding the preset's (paper: the paper-sized network)")
    train_risk.add_argument("--recipe-note", help="how the scenes were made (stored in the checkpoint's recipe)")
    train_risk.add_argument("--epochs", type=int)
    train_risk.add_argument("--lr", type=float)
    train_risk.add_argument("--batch-size", type=int)
    train_risk.add_argument("--patience", type=int, help="early-stopping patience in epochs (0: none)")
    train_risk.add_argument("--seed", type=int)
    train_risk.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    train_risk.add_argument("--dataset-dir", metavar="DIR", help="dataset cache directory")
    train_risk.add_argument("--out", metavar="DIR", help="checkpoint, loss.png, summary.json "
                                                         "(default runs/train-risk-<data>-<preset>)")
    train_risk.add_argument("--install", action="store_true",
                            help="also copy the checkpoint over the shipped one in risk/checkpoints/")
    train_risk.set_defaults(handler=_cmd_train_risk)
    train_opbp = train_commands.add_parser("opbp", help="the Scene-Informer-style occluded-agent predictor of the "
                                                        "OPBP baseline (checkpoint, AUROC, minADE/minFDE)")
    train_opbp.add_argument("--scenes", nargs="+", metavar="PATH", required=True,
                            help="WOMD TFRecord shards to train on (scenes of a built-in evaluation corpus are "
                                 "refused)")
    train_opbp.add_argument("--out", help="checkpoint path (default: the shipped risk/checkpoints/scene_informer.pt)")
    train_opbp.add_argument("--epochs", type=int, help="training epochs (default 60)")
    train_opbp.add_argument("--seed", type=int, help="seed (default 0)")
    train_opbp.add_argument("--cache-dir", help="dataset cache (default $RISKMAP_CACHE_DIR/occlusion_data)")
    train_opbp.add_argument("--json", action="store_true", help="print the evaluation as JSON")
    train_opbp.add_argument("--quiet", action="store_true", help="no progress bar")
    train_opbp.set_defaults(handler=_cmd_train_opbp)

    bench = commands.add_parser("bench", help="run a benchmark (medians, ratio to a baseline in the same process)")
    bench.add_argument("name", help="benchmark name: " + ", ".join(_bench_scripts()))
    bench.add_argument("bench_args", nargs=argparse.REMAINDER, help="arguments for the benchmark")
    bench.set_defaults(handler=_cmd_bench)

    report = commands.add_parser("report", help="result tables (riskmap report generation: Table II)")
    report_commands = report.add_subparsers(dest="report_command", metavar="TABLE", required=True)

    from sim.cli.generation import add_commands as add_generation_commands

    add_generation_commands(commands, report_commands, train_commands)  # generate, report/train generator
    from sim.cli.sweep import add_commands as add_sweep_commands

    add_sweep_commands(commands, report_commands)  # sweep, report html (report DIR), config show
    risk_report = report_commands.add_parser(
        "risk-model", help="calibration of the learned risk models: reliability, Spearman, hidden-agent hits, "
                           "all-rays-clear ablation")
    risk_data_arguments(risk_report)
    risk_report.set_defaults(data=["raw", "augmented"])
    for action in risk_report._actions:
        if action.dest == "data":  # one or both kinds here
            action.nargs, action.required, action.default = "+", False, ["raw", "augmented"]
    risk_report.add_argument("--checkpoint-dir", metavar="DIR", help="learned-<data>.pt there (default: the "
                                                                      "shipped or $RISKMAP_RISK_CHECKPOINT_DIR)")
    risk_report.add_argument("--split", choices=("val", "all"), default="val",
                             help="val: the held-out scenes of the data's split; all: every sample (unseen scenes)")
    risk_report.add_argument("--hit-radius", type=float, default=4.0, help="[m] anchor-to-hidden-agent hit distance")
    risk_report.add_argument("--dataset-dir", metavar="DIR", help="dataset cache directory")
    risk_report.add_argument("--threads", type=int, default=1)
    risk_report.add_argument("--out", metavar="DIR", help="writes calibration.json and reliability.png")
    risk_report.add_argument("--json", action="store_true")
    risk_report.set_defaults(handler=_cmd_report_risk_model)
    approach = report_commands.add_parser("approach", help="ego speed over the 2 s before each hidden agent is "
                                                           "seen, a method minus a baseline (+ Fig. 4d)")
    approach.add_argument("run", metavar="RUN_DIR")
    approach.add_argument("--method", default="ours")
    approach.add_argument("--baseline", default="noap")
    approach.add_argument("--window-s", type=float, default=2.0)
    approach.add_argument("--figure", metavar="SCENARIO_ID", help="velocity-distance figure of this scene")
    approach.add_argument("--out", metavar="PNG")
    approach.set_defaults(handler=_cmd_report_approach)
    paired = report_commands.add_parser("paired", help="per-scene paired differences of a run's methods, with CIs, "
                                        "per protocol; and each method's share of the noap -> full-obs gap",
                                        epilog="exit status: 0 table printed; 1 no finished episode of a named "
                                        "method, or --hidden-critical left no scene; 2 usage")
    paired.add_argument("run", metavar="RUN_DIR", help="a riskmap run directory")
    paired.add_argument("--pairs", nargs="+", metavar="METHOD:BASELINE",
                        help="pairs to compare (default: every method of the run against noap, and ours:o-risk)")
    paired.add_argument("--ttc-cap", type=float, help="[s] TTC cap (default: the run's)")
    paired.add_argument("--hidden-critical", action="store_true",
                        help="only scenes where a baseline came within TTC 3 s of a hidden agent")
    paired.add_argument("--plot", metavar="FILE.png", help="also draw the differences as a forest plot")
    paired.add_argument("--json", action="store_true")
    paired.set_defaults(handler=_cmd_report_paired)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from sim.cli.sweep import route_report_dir

    parser = build_parser()
    args = parser.parse_args(route_report_dir(list(sys.argv[1:] if argv is None else argv)))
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
    except (CliError, ValueError, OSError) as error:
        sys.stderr.write(f"riskmap: error: {error}\n")
        return EXIT_ERROR
    except KeyError as error:  # registries name the known entries in their KeyError
        sys.stderr.write(f"riskmap: error: {error.args[0] if error.args else error}\n")
        return EXIT_ERROR
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()

