"""Scenario map -> SUMO network (``.net.xml`` + ``.sumocfg``), lane map and fidelity report.

``convert_scenario`` plans the network (``networks.topology``), derives signal programs from the
log (``networks.signals``), writes plain XML (``networks.plainxml``), runs the eclipse-sumo wheel's
``netconvert`` with the explicit options of ``ConvertOptions.netconvert_args`` (recorded in the
report), reads the result back with sumolib and measures it (``networks.fidelity``). Built
networks are cached by content (``networks.cache``); the report is recomputed on every call
because it depends on the scenario's tracks.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from networks import cache
from networks.fidelity import FidelityReport, FidelityThresholds, build_lane_map, empty_report, measure, read_net
from networks.frames import NetFrame
from networks.lanemap import LaneMap
from networks.plainxml import write_plain_xml
from networks.signals import build_programs, program_source
from networks.topology import PlanOptions, plan_network
from scenarios import geometry
from scenarios.limits import check_limits
from scenarios.model import Scenario
from scenarios.provenance import write_text_atomic

NET_STEM = "net"


class ConversionError(RuntimeError):
    """A conversion that could not run (netconvert failed, unreadable output); not a rejection."""


@dataclass(frozen=True)
class ConvertOptions:
    """How a map is converted.

    Attributes:
        plan: geometry tolerances of the plan.
        thresholds: acceptance thresholds of the fidelity report (not part of the cache key).
        disable_offset_normalization: keep WOMD coordinates in the ``.net.xml`` (netOffset 0,0).
            When False, netconvert shifts the network to the origin and the offset is read back.
        default_signal_state: SUMO state of signalised links the log never reports.
        netconvert_timeout_s: [s].
        extra_netconvert_args: appended to the explicit options.
        tiny_outline_where_cut: where netconvert reports that its junction outline cut the WOMD
            shape of a connection, give those junctions a tiny outline of their own and run it again
            (False keeps netconvert's outlines and its cut shapes, for comparison).
    """

    plan: PlanOptions = field(default_factory=PlanOptions)
    thresholds: FidelityThresholds = field(default_factory=FidelityThresholds)
    disable_offset_normalization: bool = True
    default_signal_state: str = "g"
    netconvert_timeout_s: float = 120.0
    extra_netconvert_args: tuple[str, ...] = ()
    tiny_outline_where_cut: bool = True

    def __post_init__(self) -> None:
        if self.default_signal_state not in ("g", "G", "r", "o", "O", "s"):
            raise ValueError(f"ConvertOptions.default_signal_state {self.default_signal_state!r} is not "
                             "one of g, G, r, o, O, s")
        if not math.isfinite(self.netconvert_timeout_s) or self.netconvert_timeout_s <= 0:
            raise ValueError("ConvertOptions.netconvert_timeout_s must be > 0")

    def netconvert_args(self) -> tuple[str, ...]:
        """The netconvert options (file arguments excluded), every one explicit."""
        return (
            "--offset.disable-normalization", str(self.disable_offset_normalization).lower(),
            "--no-turnarounds", "true",
            "--junctions.join", "false",
            "--geometry.remove", "false",
            "--no-internal-links", "false",
            "--lefthand", "false",
            "--junctions.corner-detail", "5",
            "--junctions.endpoint-shape", "true",  # junction outlines from lane ends: lanes stay uncut
            "--default.junctions.radius", "0.1",
            "--precision", "3",
            *self.extra_netconvert_args,
        )

    def cache_options(self) -> dict[str, Any]:
        return {"plan": dataclasses.asdict(self.plan), "netconvert": list(self.netconvert_args()),
                "default_signal_state": self.default_signal_state,
                "tiny_outline_where_cut": self.tiny_outline_where_cut}


@dataclass(frozen=True, eq=False)
class SumoNet:
    """A converted network.

    Attributes:
        scenario_id: the scenario it came from.
        net_path: the ``.net.xml`` (None when the map gave no network at all).
        sumocfg_path: a ``.sumocfg`` loading it (opens in sumo-gui and netedit).
        lane_map: WOMD lane id <-> SUMO (edge, lane index, offset).
        offset_xy_m: (2,) float64 [m], SUMO = WOMD + offset.
        report: the fidelity report.
        from_cache: whether netconvert was skipped because the cache held this network.
    """

    scenario_id: str
    net_path: Path | None
    sumocfg_path: Path | None
    lane_map: LaneMap
    offset_xy_m: np.ndarray
    report: FidelityReport
    from_cache: bool = False

    @property
    def frame(self) -> NetFrame:
        return NetFrame(self.offset_xy_m)


def sumo_binary(name: str) -> str | None:
    """The SUMO program ``name`` (``netconvert``, ``sumo``) of the eclipse-sumo wheel, else one on PATH, else None."""
    try:
        import sumo

        path = os.path.join(sumo.SUMO_HOME, "bin", name)
        if os.path.isfile(path):
            return path
    except ImportError:
        pass
    return shutil.which(name)


def netconvert_binary() -> str:
    """The netconvert of the eclipse-sumo wheel (else one on PATH)."""
    found = sumo_binary("netconvert")
    if not found:
        raise ConversionError("netconvert not found: install the eclipse-sumo wheel")
    return found


def _sumo_env() -> dict[str, str]:
    env = dict(os.environ)
    try:
        import sumo

        env["SUMO_HOME"] = sumo.SUMO_HOME
    except ImportError:
        pass
    return env


def _run_netconvert(plain: Any, net_path: Path, options: ConvertOptions) -> list[str]:
    cmd = [netconvert_binary(), "--node-files", str(plain.nodes), "--edge-files", str(plain.edges),
           "--connection-files", str(plain.connections), "--tllogic-files", str(plain.tllogics),
           "--output-file", str(net_path), *options.netconvert_args()]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=options.netconvert_timeout_s,
                              env=_sumo_env(), check=False)
    except subprocess.TimeoutExpired as error:
        stderr = error.stderr.decode(errors="replace") if isinstance(error.stderr, bytes) else (error.stderr or "")
        raise ConversionError(f"{net_path.parent}: netconvert ran longer than {options.netconvert_timeout_s} s:\n"
                              f"{stderr[-4000:]}") from None
    if done.returncode != 0 or not net_path.is_file():
        raise ConversionError(f"{net_path.parent}: netconvert failed (exit {done.returncode}):\n"
                              f"{done.stderr.strip()[-4000:]}")
    return [line.strip() for line in done.stderr.splitlines() if line.startswith(("Warning", "Error"))]


_CUT_SHAPE = re.compile(r"(?:Custom shape has distance [0-9.]+ to (?:incoming|outgoing) lane|"
                        r"Could not use custom shape) for connection (\S+?)_(\d+)->(\S+?)_(\d+)\.")


def cut_shape_junctions(messages: list[str], connections: tuple[Any, ...]) -> set[str]:
    """The junctions where netconvert cut or dropped the WOMD shape of a connection, from its messages."""
    node_of = {(c.from_edge, c.from_lane, c.to_edge, c.to_lane): c.node_id for c in connections}
    found = set()
    for message in messages:
        match = _CUT_SHAPE.search(message)
        if match:
            key = (match[1], int(match[2]), match[3], int(match[4]))
            if key in node_of:
                found.add(node_of[key])
    return found


TURN_BACK_REACH_M = 25.0  # [m] sideways reach of a junction border across a road (both directions)


def turning_back_junctions(connections: tuple[Any, ...]) -> set[str]:
    """Junctions with a connection whose WOMD shape turns back across the cross-section at its start
    or end (U-turns, loops): netconvert's junction border there would cut it, so they get a tiny
    outline from the start."""
    return {c.node_id for c in connections
            if len(c.shape_m) >= 3 and geometry.turns_back_across_an_end(c.shape_m, TURN_BACK_REACH_M)}


def _build(scenario: Scenario, options: ConvertOptions, staging: Path) -> dict[str, Any]:
    """Plan, write plain XML, run netconvert into ``staging``; returns the build record.

    Junction outlines come from netconvert (``--junctions.endpoint-shape``), except at junctions
    with a connection that turns back across its own start or end (a U-turn, a loop): netconvert's
    border along that cross-section would cut its WOMD shape, so those junctions get a tiny outline
    of their own (``plainxml.write_plain_xml``). Where netconvert still reports a cut shape, those
    junctions get one too and netconvert runs once more.
    """
    plan = plan_network(scenario, options.plan)
    connections, programs = build_programs(plan, scenario.signals, scenario.dt_s, options.default_signal_state)
    record: dict[str, Any] = {
        "links": [list(link) for link in plan.links],
        "connections": [{"from_edge": c.from_edge, "from_lane": c.from_lane, "to_edge": c.to_edge,
                         "to_lane": c.to_lane, "path": list(c.path), "node": c.node_id} for c in connections],
        "lane_to_edge": {str(k): list(v) for k, v in plan.lane_to_edge.items()},
        "connector_ids": sorted(plan.connector_ids),
        "junction_ids": [n.node_id for n in plan.nodes if n.connector_ids],
        "dropped": [{"lane_id": d.lane_id, "reason": d.reason} for d in plan.dropped],
        "warnings": list(plan.warnings),
        "link_losses": [list(x) for x in plan.link_losses],
        "bridges": [list(x) for x in plan.bridges],
        "signal_programs": {p.node_id: p.source for p in programs},
        "signal_program_source": program_source(programs),
        "netconvert_options": list(options.netconvert_args()),
        "has_network": bool(plan.edges),
    }
    record["tiny_outline_junctions"] = []
    if plan.edges:
        outlines: dict[str, np.ndarray] = {}
        tiny = turning_back_junctions(connections) if options.tiny_outline_where_cut else set()
        plain = write_plain_xml(plan, connections, programs, staging, NET_STEM, outline_cache=outlines,
                                tiny_junction_outlines=frozenset(tiny))
        messages = _run_netconvert(plain, staging / f"{NET_STEM}.net.xml", options)
        retry = cut_shape_junctions(messages, connections) - tiny if options.tiny_outline_where_cut else set()
        if retry:
            tiny |= retry
            plain = write_plain_xml(plan, connections, programs, staging, NET_STEM,
                                    tiny_junction_outlines=frozenset(tiny), nodes_only=True,
                                    outline_cache=outlines)
            messages = _run_netconvert(plain, staging / f"{NET_STEM}.net.xml", options)
        record["tiny_outline_junctions"] = sorted(tiny)
        if retry:
            still = cut_shape_junctions(messages, connections)
            for node_id in sorted(still):
                record["warnings"].append(f"junction {node_id}: netconvert cut a WOMD connection shape "
                                          "even with a tiny outline (see the per-lane deviations)")
        record["warnings"] += [f"netconvert: {m}" for m in messages[:20]]
        if len(messages) > 20:
            record["warnings"].append(f"netconvert: {len(messages) - 20} more messages")
    (staging / cache.COMPLETE_MARKER).write_text(json.dumps(record, indent=1))
    return record


def _write_sumocfg(out_dir: Path, net_name: str, step_length_s: float) -> Path:
    path = out_dir / f"{NET_STEM}.sumocfg"
    path.write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n<configuration>\n'
        f'    <input>\n        <net-file value="{net_name}"/>\n    </input>\n'
        f'    <time>\n        <step-length value="{step_length_s:g}"/>\n    </time>\n</configuration>\n')
    return path


def convert_scenario(scenario: Scenario, out_dir: str | os.PathLike[str],
                     options: ConvertOptions = ConvertOptions(),
                     cache_dir: str | os.PathLike[str] | None = None, use_cache: bool = True) -> SumoNet:
    """Convert a scenario's map into a SUMO network in ``out_dir`` and measure its fidelity.

    Writes ``net.net.xml``, the plain XML inputs, ``net.sumocfg``, ``report.json`` and
    ``lane_map.json`` into ``out_dir``. A conversion that fails the thresholds returns normally
    with ``report.accepted == False``.

    Args:
        scenario: the scene (its map, signal log and, for the track metric, its tracks).
        out_dir: created if missing.
        options: conversion options.
        cache_dir: network cache (default ``networks.cache.default_cache_dir()``).
        use_cache: False builds afresh and leaves the cache alone.

    Raises:
        ConversionError: netconvert failed (its stderr is in the message) or its output is unreadable.
        SceneLimitError: the scene is beyond ``scenarios.limits.DEFAULT_LIMITS`` (naming the element).
    """
    check_limits(scenario)  # a corrupt scene is refused before netconvert or any 0.5 m resampling
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    key = cache.cache_key(scenario, options.cache_options())
    root = Path(cache_dir) if cache_dir is not None else cache.default_cache_dir()
    entry = cache.lookup(root, key) if use_cache else None
    from_cache = entry is not None
    if entry is None:
        staging = cache.new_staging_dir(root, key) if use_cache else out / f".build-{key}"
        staging.mkdir(parents=True, exist_ok=True)
        try:
            _build(scenario, options, staging)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        entry = cache.commit(staging, root, key) if use_cache else staging
    record = json.loads((entry / cache.COMPLETE_MARKER).read_text())
    for item in entry.iterdir():
        if item.is_file():
            shutil.copyfile(item, out / ("build.json" if item.name == cache.COMPLETE_MARKER else item.name))
    if not use_cache:
        shutil.rmtree(entry, ignore_errors=True)

    if record["has_network"]:
        net_path = out / f"{NET_STEM}.net.xml"
        sumocfg = _write_sumocfg(out, net_path.name, scenario.dt_s)
        measured_key = cache.measure_key(key, scenario, options.thresholds) if use_cache else None
        measured = cache.load_measured(root, measured_key) if measured_key is not None else None
        try:
            frame = NetFrame.from_net_file(net_path)
            view = read_net(str(net_path), frame) if measured is None else None
        except Exception as error:  # sumolib raises assorted errors on broken files
            raise ConversionError(f"{net_path}: netconvert output unreadable: {error}") from error
        if measured is not None:  # measured before on this network and scene (networks.cache)
            lane_map, report = measured
        else:
            lane_map = build_lane_map(scenario, record, view)
            report = measure(scenario, record, view, lane_map, options.thresholds)
            if measured_key is not None:
                cache.store_measured(root, measured_key, (lane_map, report))
    else:
        net_path = sumocfg = None
        frame = NetFrame.identity()
        lane_map = LaneMap({})
        report = empty_report(scenario, record, "the map has no lane SUMO can use", options.thresholds)
    write_text_atomic(out / "report.json", json.dumps(report.to_dict(), indent=1))
    lane_map.write(out / "lane_map.json")
    return SumoNet(scenario_id=scenario.scenario_id, net_path=net_path, sumocfg_path=sumocfg,
                   lane_map=lane_map, offset_xy_m=frame.offset_xy_m, report=report, from_cache=from_cache)


def convert_to_dir(scenario: Scenario, out_dir: str | os.PathLike[str],
                   options: ConvertOptions = ConvertOptions(),
                   cache_dir: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """``convert_scenario`` for the CLI: returns the report as a JSON-ready dict."""
    return convert_scenario(scenario, out_dir, options, cache_dir).report.to_dict()
