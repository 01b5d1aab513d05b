"""Figures of one episode (the velocity-distance profile, paper Fig. 3d; the risk field, paper Fig. 4) and
of a run's per-scene paired differences (a forest plot)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from results.episode import EpisodeLog


def first_hidden_visible_step(log: EpisodeLog) -> int | None:
    """First step at which any hidden agent of interest is visible to the ego (None: never)."""
    hidden = np.flatnonzero(log.agent_hidden)
    if hidden.size == 0:
        return None
    seen = log.agent_visible[hidden].any(axis=0)
    return int(np.argmax(seen)) if seen.any() else None


def episode_figure(logs: Sequence[EpisodeLog], out_path: str | os.PathLike[str], risk_values: np.ndarray | None = None,
                   risk_extent_m: tuple[float, float, float, float] | None = None,
                   lanes_xy_m: Sequence[np.ndarray] = (), occluders_xy_m: Sequence[np.ndarray] = (),
                   title: str = "") -> None:
    """Write a PNG: left, speed over distance of each method with the moment the hidden agent appears;
    right, the scene's ground-truth risk field with lanes, occluders, ego paths and hidden agents.

    Args:
        logs: one episode per method, all of the same scene.
        risk_values: (H, W) float64 in [0, 1], row 0 at the bottom (y = ymin).
        risk_extent_m: (xmin, xmax, ymin, ymax) [m] of ``risk_values``.
        lanes_xy_m: lane centre lines, each (P, 2).
        occluders_xy_m: occluder polygons, each (P, 2).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    if not logs:
        raise ValueError("episode_figure: no episode to draw")
    fig, (ax_v, ax_map) = plt.subplots(1, 2, figsize=(14, 6), gridspec_kw={"width_ratios": [1, 1.1]})
    try:
        colours = plt.get_cmap("tab10")
        for i, log in enumerate(logs):
            speed = np.linalg.norm(log.ego_vel_mps, axis=1)
            ax_v.plot(log.ego_s_m, speed, color=colours(i), label=log.method)
            step = first_hidden_visible_step(log)
            if step is not None:
                ax_v.axvline(log.ego_s_m[step], color=colours(i), linestyle=":", linewidth=1)
                ax_v.plot(log.ego_s_m[step], speed[step], marker="o", color=colours(i))
                ax_v.annotate(f"hidden agent visible\nt = {log.t_s[step]:.1f} s", (log.ego_s_m[step], speed[step]),
                              textcoords="offset points", xytext=(6, 8), fontsize=8, color=colours(i))
        ax_v.set_xlabel("distance along the reference path [m]")
        ax_v.set_ylabel("ego speed [m/s]")
        ax_v.set_title("velocity-distance profile")
        ax_v.grid(alpha=0.3)
        ax_v.legend()

        if risk_values is not None and risk_extent_m is not None:
            image = ax_map.imshow(risk_values, origin="lower", extent=risk_extent_m, cmap="inferno", vmin=0, vmax=1,
                                  interpolation="nearest", zorder=0)
            fig.colorbar(image, ax=ax_map, label="ground-truth risk [0, 1]", shrink=0.8)
        for lane in lanes_xy_m:
            ax_map.plot(lane[:, 0], lane[:, 1], color="#9a9a9a", linewidth=0.5, zorder=1)
        for polygon in occluders_xy_m:
            ax_map.add_patch(Polygon(polygon, closed=True, facecolor="#8c564b", alpha=0.7, zorder=2))
        reference = logs[0]
        for i, log in enumerate(logs):
            ax_map.plot(log.ego_xy_m[:, 0], log.ego_xy_m[:, 1], color=colours(i), linewidth=2, zorder=3,
                        label=f"ego ({log.method})")
        for a in np.flatnonzero(reference.agent_hidden):
            valid = reference.agent_valid[a]
            ax_map.plot(reference.agent_xy_m[a, valid, 0], reference.agent_xy_m[a, valid, 1], color="#17becf",
                        linewidth=2, linestyle="--", zorder=3, label=f"hidden agent {int(reference.agent_ids[a])}")
        ax_map.plot(*reference.ego_xy_m[0], marker="s", color="white", markeredgecolor="black", zorder=4)
        ax_map.set_aspect("equal")
        if risk_extent_m is not None:
            ax_map.set_xlim(risk_extent_m[0], risk_extent_m[1])
            ax_map.set_ylim(risk_extent_m[2], risk_extent_m[3])
        ax_map.set_xlabel("x [m]")
        ax_map.set_ylabel("y [m]")
        ax_map.set_title("unified risk field of the scene")
        ax_map.legend(loc="upper right", fontsize=7)
        if title:
            fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(out_path, dpi=140)
    finally:
        plt.close(fig)


TTC_LINEAR_WITHIN_S = 1.0
"""TTC axes are symmetric-log: linear within this many seconds of 0, logarithmic beyond, so a method whose
capped TTC sits at tens of seconds (SRQ-P, which barely meets anyone) does not flatten every other near 0."""


def is_ttc(metric: str) -> bool:
    """A TTC column (seconds, heavy-tailed up to the cap): its axes are symmetric-log (``ttc_axis``)."""
    return "ttc" in metric and metric.endswith("_s")


def ttc_axis(ax: Any, axis: str = "y") -> str:
    """Put a TTC axis on the symmetric-log scale; returns the words that say so, for its label."""
    (ax.set_yscale if axis == "y" else ax.set_xscale)("symlog", linthresh=TTC_LINEAR_WITHIN_S)
    return f"symlog: linear within ±{TTC_LINEAR_WITHIN_S:g} s"


UNIT_WORDS = {"bool": "share of episodes"}
"""How a metric registry unit reads on an axis of per-scene means (a bool's mean is a share)."""
FOREST_COLOURS = {"better": ("tab:green", "CI on the better side of 0"),
                  "worse": ("tab:red", "CI on the worse side of 0"),
                  "neither": ("tab:grey", "CI holds 0 (or no better side)")}


def paired_figure(table: Any, out_path: str | os.PathLike[str], title: str = "") -> Path:
    """Write ``forest_figure`` of ``table`` to ``out_path`` (PNG); returns the path."""
    import matplotlib.pyplot as plt

    figure = forest_figure(table, title)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        figure.savefig(out, dpi=120, bbox_inches="tight")
    finally:
        plt.close(figure)
    return out


def forest_figure(table: Any, title: str = "") -> Any:
    """``results.tables.paired_differences`` as a forest plot: one panel per metric, one row per pair.

    Each row (one per protocol and pair) is the mean per-scene difference (method - baseline) with its
    95 % bootstrap CI, coloured by where the CI lies (``FOREST_COLOURS``, in the figure's legend); the panel
    title says which direction is better (from the metric registry), the x label gives the unit, and the
    dashed line is no change. TTC panels are symmetric-log (``ttc_axis``) and say so.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from results.metrics import METRICS

    metrics = list(dict.fromkeys(table["metric"]))
    if "protocol" not in table:
        table = table.assign(protocol="open_loop")
    pairs = list(dict.fromkeys(zip(table["protocol"], table["method"], table["baseline"], strict=True)))
    columns = min(4, max(len(metrics), 1))
    rows = -(-len(metrics) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.4 * columns, 0.45 * len(pairs) * rows + 1.5 * rows + 0.6),
                             squeeze=False)  # the legend's 0.6 in at the bottom
    y = np.arange(len(pairs))
    for ax, name in zip(axes.ravel(), metrics, strict=False):
        part = table[table["metric"] == name].set_index(["protocol", "method", "baseline"]).reindex(pairs)
        mean = part["mean_diff"].to_numpy(np.float64)
        low, high = part["ci_low"].to_numpy(np.float64), part["ci_high"].to_numpy(np.float64)
        better = METRICS[name].higher_is_better if name in METRICS else None
        good = (low > 0) if better else (high < 0) if better is False else np.zeros(len(pairs), bool)
        bad = (high < 0) if better else (low > 0) if better is False else np.zeros(len(pairs), bool)
        kinds = np.where(good, "better", np.where(bad, "worse", "neither"))
        for row in range(len(pairs)):  # one colour per row: CI above zero in the better direction, below, across
            ax.errorbar(mean[row], y[row], xerr=[[mean[row] - low[row]], [high[row] - mean[row]]], fmt="o",
                        color=FOREST_COLOURS[str(kinds[row])][0], capsize=3, ms=4)
        ax.axvline(0.0, color="black", lw=0.8, ls="--")
        ax.set_yticks(y, [f"{m} - {b} ({str(p).removesuffix('_loop')})" for p, m, b in pairs], fontsize=7)
        ax.invert_yaxis()
        unit = UNIT_WORDS.get(METRICS[name].unit, METRICS[name].unit) if name in METRICS else ""
        label = f"method - baseline [{unit}]" if unit else "method - baseline"
        if is_ttc(name):
            label += f"\n({ttc_axis(ax, 'x')})"
            finite = np.concatenate([low[np.isfinite(low)], high[np.isfinite(high)], [0.0]])
            ax.set_xlim(1.6 * finite.min() - 0.5, 1.6 * finite.max() + 0.5)  # room for a point at the cap
        ax.set_xlabel(label, fontsize=7)
        arrow = {True: "higher is better", False: "lower is better"}.get(better, "")
        ax.set_title(f"{name}\n{arrow}", fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
    for ax in axes.ravel()[len(metrics):]:
        ax.set_visible(False)
    handles = [Line2D([], [], color=colour, marker="o", linestyle="-", label=text)
               for colour, text in FOREST_COLOURS.values()]
    height = 0.45 * len(pairs) * rows + 1.5 * rows + 0.6
    fig.tight_layout(rect=(0, 0.6 / height, 1, 1 - 0.5 / height if title else 1))
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=7, frameon=False,
               title="colour: mean difference over scenes with its 95% bootstrap CI", title_fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    return fig
