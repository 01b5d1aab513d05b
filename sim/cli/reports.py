"""``riskmap report approach | paired | path-risk``: a run's methods compared scene by scene, and where the risk
maps put risk on the ego's path."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from sim.cli.common import (
    EXIT_OK,
    CliError,
    UsageError,
    print_json,
)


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


def _cmd_report_path_risk(args: argparse.Namespace) -> int:
    """Each risk map's R(s) near the ego and at the conflict ahead, before hidden agents appear (NOAP's drive)."""
    from sim.engine.path_risk import format_profile, path_risk_profile

    profile = path_risk_profile(args.scenes, models=args.models, window_s=args.window_s)  # ValueError: exit 1
    if args.json:
        print_json(profile)
    else:
        sys.stdout.write(format_profile(profile) + "\n")
    return EXIT_OK


SAME_EPISODE_COLUMNS = ("status", "scenario_hash", "ttc_min_s", "critical_moments", "progress_m")
"""Columns an episode run twice (in two runs of one ``report paired``) must agree on."""


def _load_runs(run_dirs: list[str]) -> Any:
    """The episodes of one or more runs as one table. Runs that differ in more than their methods (and those
    methods' configs) and protocols are refused, and so is an episode that two runs hold with different
    outcomes; one both hold alike (NOAP in each, say) is kept once."""
    import json

    import pandas as pd

    import results
    from results.store import EPISODE_KEY_COLUMNS, MANIFEST_NAME

    frames, configs = [], []
    for run_dir in run_dirs:
        frame = results.load(run_dir)
        if len(run_dirs) > 1:
            config = dict(json.loads((Path(run_dir) / MANIFEST_NAME).read_text())["config"])
            for key in ("methods", "method_configs", "protocols"):  # each row names its method and protocol
                config.pop(key, None)
            configs.append(config)
        frames.append(frame)
    if len(frames) == 1:
        return frames[0]
    if any(c != configs[0] for c in configs[1:]):
        differ = sorted({k for c in configs[1:] for k in set(c) | set(configs[0]) if c.get(k) != configs[0].get(k)})
        raise UsageError(f"runs {' '.join(run_dirs)} differ in more than their methods and protocols: "
                         f"{', '.join(differ)}")
    episodes = pd.concat([f for f in frames if len(f)], ignore_index=True)
    if not len(episodes):
        return episodes
    keys = list(EPISODE_KEY_COLUMNS)
    twice = episodes[episodes.duplicated(keys, keep=False)]
    columns = [c for c in SAME_EPISODE_COLUMNS if c in episodes]
    if len(twice):
        spread = twice.groupby(keys)[columns].nunique(dropna=False)
        if (spread > 1).any(axis=None):
            bad = spread[(spread > 1).any(axis=1)].index[0]
            raise UsageError(f"episode {tuple(str(k) for k in bad)} differs between the runs {' '.join(run_dirs)}")
    return episodes.drop_duplicates(keys, keep="first").sort_values(keys, kind="stable").reset_index(drop=True)


def _cmd_report_paired(args: argparse.Namespace) -> int:
    """Per-scene paired differences of a run's methods, per protocol (``results.tables.paired_differences``).

    Exit status 0 with the table; 1 (``EXIT_ERROR``) with a message naming the baselines when
    ``--hidden-critical`` leaves no scene under any protocol, or when a method has no finished episode.
    """
    from results.tables import format_gap_closed, format_paired, gap_closed, paired_differences, paired_records
    from sim.planning.methods import TABLE_METHODS

    episodes = _load_runs(args.run)
    args.run = " + ".join(args.run)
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
        print_json({"paired": paired_records(table), "gap_closed": shares.to_dict(orient="records")})
    else:
        sys.stdout.write(note + format_paired(table, cap) + "\n" + format_gap_closed(shares) + "\n")
    return EXIT_OK


def add_commands(report_commands: Any) -> None:
    """report approach, report paired, report path-risk."""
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
                                        "method, or --hidden-critical left no scene; 2 usage (also: runs that differ "
                                        "in more than their methods, or in a shared episode)")
    paired.add_argument("run", metavar="RUN_DIR", nargs="+",
                        help="a riskmap run directory; several: runs of one config with different methods or "
                             "protocols (an episode they share, NOAP's say, must agree and counts once)")
    paired.add_argument("--pairs", nargs="+", metavar="METHOD:BASELINE",
                        help="pairs to compare (default: every method of the run against noap, and ours:o-risk)")
    paired.add_argument("--ttc-cap", type=float, help="[s] TTC cap (default: the run's)")
    paired.add_argument("--hidden-critical", action="store_true",
                        help="only scenes where a baseline came within TTC 3 s of a hidden agent")
    paired.add_argument("--plot", metavar="FILE.png", help="also draw the differences as a forest plot")
    paired.add_argument("--json", action="store_true")
    paired.set_defaults(handler=_cmd_report_paired)
    path_risk = report_commands.add_parser(
        "path-risk", help="each risk map's R(s) on the ego's path, 0-15 m and 15-40 m ahead, in the 2 s before "
                          "each hidden agent is first seen against other steps (NOAP's open-loop drive)")
    path_risk.add_argument("--scenes", nargs="+", required=True, metavar="PATH",
                           help="scenes with hidden agents (riskmap scenes build --family critical)")
    path_risk.add_argument("--models", nargs="+", default=["learned-raw", "learned-augmented"], metavar="MODEL")
    path_risk.add_argument("--window-s", type=float, default=2.0)
    path_risk.add_argument("--json", action="store_true")
    path_risk.set_defaults(handler=_cmd_report_path_risk)
