"""A picture of a conversion: WOMD lanes under SUMO lanes coloured by their deviation from them.

``plot_conversion`` draws, in the WOMD frame:

- every WOMD lane centre line (thin grey; dropped lanes dotted red);
- every SUMO lane, internal lanes included, cut into 0.5 m pieces coloured by the distance of each
  piece to the nearest WOMD centre line (0 m dark .. the report's ``max_dev_max_m`` threshold and
  above bright), so a lane that leaves the data shows where;
- the lost links (red crosses at the WOMD link point), the unmatched moving tracks (dashed
  magenta) and the tracks off the WOMD lane map (dotted grey);
- labels at the worst lanes, and the report's verdict in the title.

matplotlib is imported here only, lazily (Agg backend).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from networks.fidelity import FidelityReport, read_net
from networks.frames import NetFrame
from scenarios import geometry
from scenarios.model import Scenario
from scenarios.render import save_figure


def plot_conversion(scenario: Scenario, net_path: str | os.PathLike[str] | None, report: FidelityReport,
                    out_path: str | os.PathLike[str], worst_labels: int = 8, dpi: int = 150) -> Path:
    """Write the picture of one conversion to ``out_path`` (PNG, or any format matplotlib knows).

    Args:
        scenario: the converted scene.
        net_path: its ``.net.xml`` (None: a map that gave no network; only WOMD is drawn).
        report: its fidelity report (lost links, unmatched tracks, worst lanes, thresholds).
        out_path: the image file; its directory is created.
        worst_labels: how many of the worst lanes get a label.
        dpi: resolution.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    lanes = scenario.road_map.lane_by_id
    womd_lines = [lane.xy_m for lane in scenario.road_map.lanes if len(lane.xy_m) >= 2]
    dropped = {int(d["lane_id"]) for d in report.lanes_dropped}
    limit_m = float(report.thresholds.get("max_dev_max_m", 1.0)) or 1.0

    extent = np.concatenate(womd_lines) if womd_lines else np.zeros((1, 2))
    width_m, height_m = np.ptp(extent, axis=0) + 10.0
    aspect = float(np.clip(height_m / width_m, 0.4, 2.5))
    fig, ax = plt.subplots(figsize=(12.0, 12.0 * aspect) if aspect <= 1 else (12.0 / aspect + 2.0, 12.0))
    ax.add_collection(LineCollection([lane.xy_m for lane in scenario.road_map.lanes
                                      if len(lane.xy_m) >= 2 and lane.id not in dropped],
                                     colors="0.6", linewidths=0.6, zorder=1))
    drop_lines = [lanes[i].xy_m for i in sorted(dropped) if i in lanes and len(lanes[i].xy_m) >= 2]
    if drop_lines:
        ax.add_collection(LineCollection(drop_lines, colors="red", linewidths=1.0, linestyles=":", zorder=2))
    for i in sorted(dropped):
        if i in lanes and len(lanes[i].xy_m) == 1:
            ax.plot(*lanes[i].xy_m[0], marker="o", color="red", markersize=3, zorder=2)

    mappable: Any = None
    if net_path is not None:
        view = read_net(str(net_path), NetFrame.from_net_file(net_path))
        pieces = []
        for shape in view.lane_shapes.values():
            dense = geometry.resample(shape, 0.5) if len(shape) >= 2 else shape
            if len(dense) >= 2:
                pieces.append(np.stack([dense[:-1], dense[1:]], axis=1))  # (Q-1, 2, 2)
        if pieces:
            segments = np.concatenate(pieces)  # (S, 2, 2)
            values = geometry.near_distance_to_polylines(segments.mean(axis=1), womd_lines)  # (S,)
            collection = LineCollection(list(segments), cmap="plasma", linewidths=1.6, zorder=3)
            collection.set_array(values)
            collection.set_clim(0.0, limit_m)
            ax.add_collection(collection)
            mappable = collection

    for link in report.links_lost:
        a = lanes.get(int(link["from"]))
        if a is not None:
            ax.plot(*a.xy_m[-1], marker="x", color="red", markersize=8, mew=2, zorder=5)
    tracks = scenario.tracks
    index_of = {int(t): k for k, t in enumerate(tracks.ids.tolist())}
    for item in report.tracks_unmatched:
        k = index_of.get(int(item["track_id"]))
        if k is None:
            continue
        xy = tracks.xy_m[k][tracks.valid[k]]
        style = dict(color="magenta", linestyle="--", linewidth=1.2) if item["status"] == "unmatched" \
            else dict(color="0.3", linestyle=":", linewidth=1.0)
        ax.plot(xy[:, 0], xy[:, 1], zorder=4, **style)
        ax.annotate(f"track {item['track_id']}", xy[-1], fontsize=7, color=style["color"])
    for row in report.lanes[:worst_labels]:
        lane = lanes.get(int(row["womd_id"]))
        if lane is None:
            continue
        mid = geometry.point_at(lane.xy_m, 0.5 * lane.length_m)
        ax.annotate(f"{row['womd_id']}: {row['dev_max_m']:.2f} m", mid, fontsize=7, color="black",
                    bbox={"boxstyle": "round,pad=0.2", "fc": "white", "alpha": 0.7}, zorder=6)

    verdict = "accepted" if report.accepted else "REJECTED: " + "; ".join(report.reasons)
    ax.set_title(f"{scenario.scenario_id}: {verdict}\n"
                 f"dev mean {report.lane_shape_dev_mean_m:.3f} m, max {report.lane_shape_dev_max_m:.3f} m; "
                 f"links {report.num_links_preserved}/{report.num_links}; "
                 f"tracks {report.num_tracks_matched}/{report.num_tracks} "
                 f"(+{report.num_tracks_off_map} off the lane map)", fontsize=10)
    if mappable is not None:
        fig.colorbar(mappable, ax=ax, shrink=0.6, label="SUMO lane distance to nearest WOMD lane [m]")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x [m] (WOMD frame)")
    ax.set_ylabel("y [m]")
    return save_figure(fig, out, dpi=dpi)
