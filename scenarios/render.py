"""A top-down figure of one scenario: map, occluders, signals, tracks coloured by type."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.model import ObjectType, RoadLineType, Scenario, SignalState
from scenarios.visibility import box_corners

TRACK_COLOURS = {ObjectType.VEHICLE: "#1f77b4", ObjectType.PEDESTRIAN: "#2ca02c",
                 ObjectType.CYCLIST: "#9467bd", ObjectType.OTHER: "#7f7f7f", ObjectType.UNSET: "#bcbd22"}
SIGNAL_COLOURS = {SignalState.GO: "#2ca02c", SignalState.ARROW_GO: "#2ca02c",
                  SignalState.CAUTION: "#ffbf00", SignalState.ARROW_CAUTION: "#ffbf00",
                  SignalState.FLASHING_CAUTION: "#ffbf00", SignalState.STOP: "#d62728",
                  SignalState.ARROW_STOP: "#d62728", SignalState.FLASHING_STOP: "#d62728",
                  SignalState.UNKNOWN: "#7f7f7f"}
_YELLOW_LINES = {RoadLineType.BROKEN_SINGLE_YELLOW, RoadLineType.BROKEN_DOUBLE_YELLOW,
                 RoadLineType.SOLID_SINGLE_YELLOW, RoadLineType.SOLID_DOUBLE_YELLOW,
                 RoadLineType.PASSING_DOUBLE_YELLOW}


def draw_scenario(ax: Any, scenario: Scenario, step: int | None = None) -> None:
    """Draw ``scenario`` at ``step`` (default: its current index) on a matplotlib axes."""
    from matplotlib.patches import Polygon

    step = scenario.current_index if step is None else step
    road_map = scenario.road_map
    for polygon_feature in (*road_map.crosswalks, *road_map.speed_bumps, *road_map.driveways):
        ax.add_patch(Polygon(polygon_feature.polygon_m[:, :2], closed=True, facecolor="#e8e8e8",
                             edgecolor="#b0b0b0", hatch="///", linewidth=0.5, zorder=1))
    for lane in road_map.lanes:
        ax.plot(*lane.xy_m.T, color="#c8c8c8", linewidth=0.8, zorder=2)
    for edge in road_map.road_edges:
        ax.plot(*edge.xyz_m[:, :2].T, color="black", linewidth=1.2, zorder=3)
    for line in road_map.road_lines:
        colour = "#e0b000" if line.line_type in _YELLOW_LINES else "#909090"
        dashed = line.line_type in (RoadLineType.BROKEN_SINGLE_WHITE, RoadLineType.BROKEN_SINGLE_YELLOW,
                                    RoadLineType.BROKEN_DOUBLE_YELLOW)
        ax.plot(*line.xyz_m[:, :2].T, color=colour, linewidth=0.8, linestyle="--" if dashed else "-",
                zorder=3)
    for occluder in road_map.occluders:
        ax.add_patch(Polygon(occluder.polygon_m, closed=True, facecolor="#8c564b", alpha=0.6,
                             edgecolor="#5a3a30", zorder=4))
    for sign in road_map.stop_signs:
        ax.plot(sign.position_m[0], sign.position_m[1], marker="8", color="#d62728", markersize=7,
                zorder=6)
    signals = scenario.signals
    if signals.lane_ids.size and 0 <= step < signals.num_steps:
        for column in np.flatnonzero(signals.reported[step]):
            state = SignalState(int(signals.state[step, column]))
            ax.plot(*signals.stop_point_m[column, :2], marker="o", markersize=5,
                    color=SIGNAL_COLOURS[state], markeredgecolor="black", zorder=7)
    tracks = scenario.tracks
    for a in range(tracks.num_agents):
        colour = TRACK_COLOURS.get(ObjectType(int(tracks.object_type[a])), "#7f7f7f")
        valid = tracks.valid[a]
        if valid.any():
            ax.plot(*tracks.xy_m[a, valid].T, color=colour, linewidth=0.6, alpha=0.5, zorder=5)
        if step < tracks.num_steps and valid[step]:
            box = box_corners(np.array([[*tracks.xy_m[a, step], tracks.yaw_rad[a, step],
                                         max(tracks.length_m[a, step], 0.5), max(tracks.width_m[a, step], 0.5)]]))[0]
            is_sdc = a == scenario.sdc_index
            ax.add_patch(Polygon(box, closed=True, facecolor="#ff7f0e" if is_sdc else colour,
                                 edgecolor="black", linewidth=0.5, zorder=8))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 120) -> Path:
    """Lay out ``fig``, write it to ``path`` (parent folders made), close it; returns the path."""
    import matplotlib.pyplot as plt

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.tight_layout()
        fig.savefig(out, dpi=dpi)
    finally:
        plt.close(fig)
    return out


def render_scenario(scenario: Scenario, out_path: str | os.PathLike[str], step: int | None = None,
                    dpi: int = 150) -> None:
    """Write a PNG of ``scenario`` (see ``draw_scenario``) with a legend of what the colours mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(figsize=(9, 9))
    try:
        draw_scenario(ax, scenario, step)
        step_shown = scenario.current_index if step is None else step
        ax.set_title(f"{scenario.scenario_id}  step {step_shown}  "
                     f"({scenario.tracks.num_agents} tracks, {len(scenario.road_map.lanes)} lanes)")
        legend = [Line2D([], [], color=TRACK_COLOURS[t], linewidth=3, label=t.name.lower())
                  for t in (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST)]
        legend += [Line2D([], [], color="#ff7f0e", linewidth=3, label="sdc"),
                   Line2D([], [], color="#8c564b", linewidth=6, alpha=0.6, label="occluder"),
                   Line2D([], [], color="#c8c8c8", label="lane centre"),
                   Line2D([], [], color="black", label="road edge"),
                   Line2D([], [], marker="8", color="#d62728", linestyle="", label="stop sign"),
                   Line2D([], [], marker="o", color="#2ca02c", markeredgecolor="black", linestyle="",
                          label="signal (go/caution/stop)")]
        ax.legend(handles=legend, loc="upper right", fontsize=7, framealpha=0.8)
        fig.tight_layout()
        fig.savefig(out_path, dpi=dpi)
    finally:
        plt.close(fig)
