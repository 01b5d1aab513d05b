"""``riskmap generate``, ``riskmap train generator`` and ``riskmap report generation``: hidden agents for
scenes, the diffusion generator's training, and Table II.

Registered by ``sim.cli.main``; the generator code and its options sit together here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from sim.cli.common import given

GENERATOR_ORDER = ("log", "rule", "diffusion")


def _progress(items: Any, total: int | None, desc: str, quiet: bool) -> Any:
    if quiet:
        return items
    from tqdm import tqdm

    return tqdm(items, total=total, desc=desc, unit="scene", file=sys.stderr)


def _scene_paths(args: argparse.Namespace) -> list[str]:
    if args.scenes:
        return list(args.scenes)
    from sim.corpora import default_corpus

    return [str(default_corpus(progress=not args.quiet))]


def _cmd_generate(args: argparse.Namespace) -> int:
    from scenarios.generated_scenes import generate_hidden, with_hidden_tracks, without_generated_tracks
    from scenarios.generators import make_generator
    from scenarios.hidden import HiddenAgentConfig
    from scenarios.womd import iter_scenarios, write_scenarios

    if args.samples < 1:
        raise ValueError(f"--samples must be >= 1, got {args.samples}")
    generator = make_generator(args.generator)
    config = HiddenAgentConfig(generator=args.generator, futures=args.samples, **given(args, num_agents="agents"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    written, skipped, agents, tracks = [], [], 0, 0
    for scenario in _progress(iter_scenarios(_scene_paths(args)), None, f"generate {args.generator}", args.quiet):
        scenario = without_generated_tracks(scenario)
        hidden = generate_hidden(scenario, generator, args.samples, args.seed, config, step=args.step)
        if hidden is None:
            skipped.append(scenario.scenario_id)
            continue
        agents += len(hidden.agents)
        tracks += sum(a.num_samples for a in hidden.agents)
        written.append(with_hidden_tracks(scenario, hidden, args.generator, args.seed))
    path = out / f"scenes-{args.generator}-s{args.seed}.tfrecord.gz"
    count = write_scenarios(path, written)
    sys.stdout.write(f"wrote {count} scene(s) with {agents} {args.generator} hidden agent(s) "
                     f"({tracks} track(s)) to {path}" + (f"; skipped {len(skipped)} without an ego" if skipped else "")
                     + "\n")
    return 0


def generation_table(scene_paths: list[str], generators: tuple[str, ...], num_samples: int, seed: int,
                     step: int = 0, num_agents: int | None = None, quiet: bool = True,
                     guidance: str = "denoiser") -> dict[str, dict[str, Any]]:
    """Table II rows keyed by generator, computed on the same scenes and initial states.

    ``guidance``: the diffusion generator's guidance, ``denoiser`` (the paper's gradient through the
    denoiser) or ``shortcut`` (the step on the clean estimate, ``GuidanceConfig.through_denoiser``).
    """
    from results.generation import GenerationStats
    from scenarios.drivable import build_drivable_area
    from scenarios.generated_scenes import generate_hidden, pick_ego, without_generated_tracks
    from scenarios.generators import make_generator
    from scenarios.hidden import HiddenAgentConfig
    from scenarios.womd import iter_scenarios

    config = HiddenAgentConfig() if num_agents is None else HiddenAgentConfig(num_agents=num_agents)
    rows: dict[str, dict[str, Any]] = {}
    made: dict[str, Any] = {}
    for name in generators:
        try:
            if name == "diffusion":
                from scenarios.diffusion import GuidanceConfig

                made[name] = make_generator(name, guidance=GuidanceConfig(through_denoiser=guidance == "denoiser"))
            else:
                made[name] = make_generator(name)
        except (ImportError, ValueError, OSError) as error:
            rows[name] = {"error": str(error)}
    stats = {name: GenerationStats() for name in made}
    for scenario in _progress(iter_scenarios(scene_paths), None, "table II", quiet):
        scenario = without_generated_tracks(scenario)
        ego = pick_ego(scenario)
        if ego is None:
            continue
        drivable = build_drivable_area(scenario.road_map)
        for name, generator in made.items():
            hidden = generate_hidden(scenario, generator, num_samples, seed, config, step=step, ego_index=ego)
            stats[name].add_scene(scenario, ego, hidden.agents, drivable, add_to_logged=name != "log")
    return {name: stats[name].summary() if name in stats else rows[name] for name in generators}


def _cmd_report_generation(args: argparse.Namespace) -> int:
    from results.generation import format_table_two
    from sim.cli.common import print_json

    rows = generation_table(_scene_paths(args), tuple(args.generator), args.samples, args.seed, args.step,
                            args.agents, args.quiet, args.guidance)
    if args.json:
        print_json(rows)
    else:
        sys.stdout.write(format_table_two(rows) + "\n")
    return 0


def _cmd_train_generator(args: argparse.Namespace) -> int:
    import dataclasses

    import torch

    from scenarios.diffusion import DEFAULT_CHECKPOINT, PRESETS, provenance_json, save_checkpoint, train_generator
    from scenarios.womd import read_scenarios

    torch.set_num_threads(args.threads)
    config = PRESETS[args.preset]
    if args.epochs is not None:
        config = dataclasses.replace(config, epochs=args.epochs)
    config = dataclasses.replace(config, seed=args.seed)
    from sim.cli.common import refuse_evaluation_scenes

    scenes = read_scenarios(args.scenes)  # required: the built-in corpus is for evaluation, never for training
    refuse_evaluation_scenes(scenes, args.quiet)
    out = Path(args.out) if args.out else DEFAULT_CHECKPOINT
    png = out.with_suffix(".loss.png") if args.loss_png is None else Path(args.loss_png)
    model, provenance = train_generator(scenes, config, progress=not args.quiet, out_png=png)
    provenance["preset"] = args.preset
    save_checkpoint(out, model, provenance)
    size_mb = out.stat().st_size / 2**20
    sys.stdout.write(f"wrote {out} ({size_mb:.2f} MB), loss curve {png}\n"
                     f"final train loss {provenance['train_loss'][-1]:.4f}, "
                     f"validation loss {provenance['val_loss'][-1]:.4f}\n")
    if args.json:
        sys.stdout.write(provenance_json(provenance) + "\n")
    return 0


def add_commands(commands: Any, report_commands: Any, train_commands: Any) -> None:
    """Register ``generate`` on the ``riskmap`` subparsers, ``generation`` on ``riskmap report``'s and
    ``generator`` on ``riskmap train``'s."""
    from scenarios.generators import known_generators

    generate = commands.add_parser("generate", help="add generated hidden agents to scenes as flagged WOMD tracks")
    generate.add_argument("--generator", required=True, choices=known_generators())
    generate.add_argument("--scenes", nargs="+", metavar="PATH",
                          help="WOMD TFRecord shards (default: the built-in corpus)")
    generate.add_argument("--out", required=True, metavar="DIR", help="writes scenes-<generator>-s<seed>.tfrecord.gz")
    generate.add_argument("--samples", type=int, default=1, help="futures per hidden agent (S; rule and log give 1)")
    generate.add_argument("--seed", type=int, default=0)
    generate.add_argument("--step", type=int, default=0, help="scene step the hidden agents start at")
    generate.add_argument("--agents", type=int, help="hidden agents wanted per scene (default: HiddenAgentConfig's)")
    generate.add_argument("--quiet", action="store_true", help="no progress bar")
    generate.set_defaults(handler=_cmd_generate)

    generation = report_commands.add_parser(
        "generation", help="Table II: TTC, OnRoad, OffRoad distance, interacting agents per generator")
    generation.add_argument("--scenes", nargs="+", metavar="PATH",
                            help="WOMD TFRecord shards (default: the built-in corpus)")
    generation.add_argument("--generator", nargs="+", default=list(GENERATOR_ORDER), choices=known_generators())
    generation.add_argument("--samples", type=int, default=4, help="futures per hidden agent")
    generation.add_argument("--seed", type=int, default=0)
    generation.add_argument("--step", type=int, default=0)
    generation.add_argument("--agents", type=int, help="hidden agents wanted per scene (default: HiddenAgentConfig's)")
    generation.add_argument("--guidance", choices=("denoiser", "shortcut"), default="denoiser",
                            help="diffusion guidance: the paper's gradient through the denoiser, or the step on "
                                 "the clean estimate")
    generation.add_argument("--json", action="store_true",
                            help="a dict keyed by generator: ttc_s, onroad_rate_pct, offroad_dist_m, "
                                 "interacting_agents")
    generation.add_argument("--quiet", action="store_true", help="no progress bar")
    generation.set_defaults(handler=_cmd_report_generation)

    generator = train_commands.add_parser("generator", help="the diffusion generator of hidden agents (torch)")
    generator.add_argument("--preset", choices=("default", "paper"), default="default",
                           help="default: CPU minutes; paper: lr 2e-4, batch 6, 16 epochs, MSE")
    generator.add_argument("--scenes", nargs="+", metavar="PATH", required=True,
                           help="WOMD TFRecord shards to train on (scenes of a built-in evaluation corpus are "
                                "refused)")
    generator.add_argument("--epochs", type=int, help="override the preset's epochs")
    generator.add_argument("--seed", type=int, default=0)
    generator.add_argument("--out", help="checkpoint path (default: the shipped "
                                         "scenarios/checkpoints/diffusion_default.pt)")
    generator.add_argument("--loss-png", help="loss-curve PNG (default: beside the checkpoint)")
    generator.add_argument("--threads", type=int, default=1, help="torch threads")
    generator.add_argument("--json", action="store_true", help="print the provenance as JSON")
    generator.add_argument("--quiet", action="store_true", help="no progress bar")
    generator.set_defaults(handler=_cmd_train_generator)
