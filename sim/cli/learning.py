"""``riskmap dataset risk | train risk | train opbp | report risk-model | report opbp``: the learned models'
data, training and calibration."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from sim.cli.common import (
    EXIT_OK,
    CliError,
    given,
    positive_int,
    print_json,
    refuse_evaluation_scenes,
)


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


def _on_one_thread(fn, task):  # type: ignore[no-untyped-def]
    """``fn(task)`` in a worker with torch on one thread, as ``train risk`` runs it in-process (the generator's
    floats then do not depend on the worker count)."""
    import torch

    torch.set_num_threads(1)
    return fn(task)


def _map_tasks(workers: int, quiet: bool):  # type: ignore[no-untyped-def]
    """``build_dataset``'s ``map_tasks`` on ``workers`` processes (None: in this process)."""
    if workers <= 1:
        return None

    def map_tasks(fn, tasks):  # type: ignore[no-untyped-def]
        import functools

        from sim.engine.executor import TaskFailure, run_tasks

        done = run_tasks(functools.partial(_on_one_thread, fn), {task[0]: task for task in tasks}, workers=workers,
                         progress=not quiet, desc="risk dataset", unit="scene")
        failed = [result for result in done.values() if isinstance(result, TaskFailure)]
        if failed:
            raise ValueError(f"{len(failed)} scene(s) failed: {failed[0].error}")
        return [done[task[0]] for task in tasks]

    return map_tasks


def _dataset_config(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from risk.dataset import LABEL_HIDDEN, DatasetConfig
    from risk.features import FeatureConfig

    hidden = dataclasses.replace(LABEL_HIDDEN, **given(args, generator="generator", checkpoint="generator_checkpoint"))
    return DatasetConfig(kind=args.data, hidden=hidden, features=FeatureConfig(**given(args, field_kind="field")),
                         **given(args, step_stride="step_stride"))


def _cmd_dataset_risk(args: argparse.Namespace) -> int:
    from risk.dataset import build_dataset, default_cache_dir

    config = _dataset_config(args)
    scenes = _risk_scenes(args.scenes, args.quiet)
    out = Path(args.out) if args.out else default_cache_dir()
    dataset = build_dataset(scenes, config, progress=not args.quiet, cache_dir=out,
                            map_tasks=_map_tasks(args.workers, args.quiet))
    train, val = dataset.split_indices()
    labelled = dataset.labels[dataset.label_mask]
    summary = {"path": str(out / f"risk-{config.kind}-{dataset.hash}.npz"), "hash": dataset.hash,
               "kind": config.kind, "scenes": len(dataset.scene_ids), "val_scenes": int(dataset.val_scenes.size),
               "samples": dataset.num_samples, "train_samples": int(train.size), "val_samples": int(val.size),
               "label_mean": float(labelled.mean()), "label_max": float(labelled.max())}
    print_json(summary)
    return EXIT_OK


def _cmd_train_risk(args: argparse.Namespace) -> int:
    import shutil

    import torch

    from risk.dataset import build_dataset, default_cache_dir
    from risk.learned import CHECKPOINT_DIR
    from risk.predictor import PREDICTOR_PRESETS
    from risk.training import evaluate_mse, loss_curve_png, save_checkpoint, train_preset, train_risk_model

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
                            cache_dir=args.dataset_dir or default_cache_dir(),
                            map_tasks=_map_tasks(args.workers, args.quiet))
    train_scenes = len(dataset.scene_ids) - int(dataset.val_scenes.size)
    if config.max_train_scenes and train_scenes < config.max_train_scenes:
        sys.stderr.write(f"riskmap: preset {args.preset} asks for {config.max_train_scenes} training scenes; "
                         f"the data has {train_scenes}\n")

    result = train_risk_model(dataset, config, progress=not args.quiet)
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
              "generator": dataset_config.hidden.generator if dataset_config.kind == "augmented" else None,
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
        from risk.training import dataset_tensors, zero_predictor_mse

        tensors = dataset_tensors(dataset, val)
        summary["val_mse_zero_predictor"] = zero_predictor_mse(tensors)
        summary["val_mse_recomputed"] = evaluate_mse(result.model, tensors)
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
                                cache_dir=args.dataset_dir or default_cache_dir(),
                                map_tasks=_map_tasks(args.workers, args.quiet))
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


def _cmd_train_opbp(args: argparse.Namespace) -> int:
    from risk.occlusion_data import OcclusionDatasetConfig
    from risk.scene_informer import DEFAULT_CHECKPOINT, ModelConfig, PredictorTrainConfig, train_and_save
    from scenarios.womd import iter_scenarios

    scenes = args.scenes  # required: the built-in corpus is for evaluation, never for training
    scenarios = list(iter_scenarios(scenes))
    refuse_evaluation_scenes(scenarios, args.quiet)
    train_config = PredictorTrainConfig(**given(args, epochs="epochs", seed="seed"))
    dataset_config = OcclusionDatasetConfig(**given(args, val_fraction="val_fraction"))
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


def _cmd_report_opbp(args: argparse.Namespace) -> int:
    import torch

    from risk.occlusion_eval import ApproachConfig, validate_opbp
    from risk.scene_informer import load_checkpoint
    from scenarios.provenance import cache_path, seen_scene_hashes
    from scenarios.womd import read_scenarios
    from sim.engine.overlap import scene_hash
    from sim.planning.methods.opbp import OpbpConfig

    torch.set_num_threads(1)
    scenes = read_scenarios(args.scenes)
    if not scenes:
        raise CliError(f"no scenario in {' '.join(args.scenes)}")
    predictor = load_checkpoint(args.checkpoint)
    seen = seen_scene_hashes(predictor.provenance.get("scene_hashes")) or {}
    trained_on = sorted(s.scenario_id for s in scenes if scene_hash(s) in seen)
    planner = OpbpConfig()
    result, _ = validate_opbp(scenes, predictor, planner.occupancy_threshold, planner.min_weight,
                                      approach=ApproachConfig(), cache_dir=args.cache_dir or
                                      str(cache_path("occlusion_data")))
    report = {"checkpoint": str(predictor.path), "scenes": len(scenes), "training_scenes_among_them": len(trained_on),
              **result.to_dict()}
    if args.json:
        print_json(report)
        return EXIT_OK
    if trained_on:
        sys.stderr.write(f"riskmap: warning: {len(trained_on)} of these scenes trained the predictor: "
                         f"{', '.join(trained_on[:5])}{' ...' if len(trained_on) > 5 else ''}\n")
    r = result
    sys.stdout.write(
        f"OPBP predictor {predictor.path.name} on {len(scenes)} scene(s) ({len(trained_on)} of them training "
        f"scenes)\n"
        f"  occupancy AUROC at anchors with a hidden agent: {r.auroc:.3f} (base rate {r.positive_rate:.3f}, "
        f"{r.num_occupied} occupied of {r.num_anchors} anchors, {r.num_samples} samples)\n"
        f"  occluded agents' modes: minADE {r.min_ade_m:.2f} m, minFDE {r.min_fde_m:.2f} m\n"
        f"  approach decisions (hidden interactor first seen within 2 s): {r.approach_decisions} in "
        f"{r.approach_scenes} scene(s)\n"
        f"    a kept mode within 2 m of the path in the horizon: {100 * r.approach_reached:.1f} %\n"
        f"    an anchor at the hidden interactor: {100 * r.approach_covered:.1f} %, a kept one: "
        f"{100 * r.approach_flagged:.1f} %, any kept mode: {100 * r.approach_any_kept:.1f} %, nearest kept mode "
        f"to the path (median): {r.nearest_mode_median_m:.1f} m\n")
    return EXIT_OK


def risk_data_arguments(sub: argparse.ArgumentParser) -> None:
    """The data arguments of every command that builds or reads risk training data."""
    sub.add_argument("--data", choices=("raw", "augmented"), required=True,
                     help="raw: logged futures only (O-Risk); augmented: several futures + hidden agents (Ours)")
    sub.add_argument("--scenes", nargs="+", metavar="PATH", help="WOMD TFRecord shards (default: the built-in "
                                                                 "corpus)")
    sub.add_argument("--generator",
                     help="hidden-agent generator of the augmented data: diffusion (default), rule, occluded_lane")
    sub.add_argument("--generator-checkpoint", help="the generator's checkpoint (its digest keys the cache)")
    sub.add_argument("--step-stride", type=int, help="every this many ego steps is a sample (default: DatasetConfig's)")
    sub.add_argument("--field", choices=("static", "time"),
                     help="static: the paper's field, one risk per anchor (default); time: R(s, t) per step")
    sub.add_argument("--workers", type=positive_int, default=1,
                     help="worker processes building the data (1: in this process); the data is the same")
    sub.add_argument("--quiet", action="store_true", help="no progress bar")


def add_commands(commands: Any) -> Any:
    """dataset risk, train risk, train opbp; returns the ``train`` group (others add to it)."""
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
    train_opbp.add_argument("--epochs", type=int, help="training epochs (default: PredictorTrainConfig's)")
    train_opbp.add_argument("--seed", type=int, help="seed (default: PredictorTrainConfig's)")
    train_opbp.add_argument("--val-fraction", type=float, help="share of the scenes held out, by a hash of their id "
                                                               "(default: OcclusionDatasetConfig's; 0: train on every "
                                                               "scene and validate with riskmap report opbp)")
    train_opbp.add_argument("--cache-dir", help="dataset cache (default $RISKMAP_CACHE_DIR/occlusion_data)")
    train_opbp.add_argument("--json", action="store_true", help="print the evaluation as JSON")
    train_opbp.add_argument("--quiet", action="store_true", help="no progress bar")
    train_opbp.set_defaults(handler=_cmd_train_opbp)

    return train_commands


def add_report_commands(report_commands: Any) -> None:
    """report risk-model."""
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
    opbp_report = report_commands.add_parser(
        "opbp", help="OPBP's occluded-agent predictor on held-out scenes: occupancy AUROC, minADE/minFDE, and the "
                     "share of approach decisions where a kept mode reaches the ego's path")
    opbp_report.add_argument("--scenes", nargs="+", metavar="PATH", required=True,
                             help="validation scenes (WOMD shards; none should be a training scene)")
    opbp_report.add_argument("--checkpoint", help="predictor (default: the shipped risk/checkpoints/scene_informer.pt)")
    opbp_report.add_argument("--cache-dir", help="dataset cache (default $RISKMAP_CACHE_DIR/occlusion_data)")
    opbp_report.add_argument("--json", action="store_true")
    opbp_report.set_defaults(handler=_cmd_report_opbp)
