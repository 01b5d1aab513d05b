"""Figures of the learned risk model: risk along the ego's path over time, predicted vs ground-truth field.

Paper, Fig. 5: lane anchors with their predicted risk at equal future time intervals over the
heatmap of the predicted field. Here, for one scene and step: (a) the predicted ``R(s, t)`` along the
path over the horizon; (b) the predicted 2D field (each anchor's risk at one horizon time spread by a
Gaussian of ``sigma_m``, as the paper smooths anchor risks into a field) beside (c) the ground-truth
time-indexed field at that time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter

from risk.field import RiskField


def predicted_field(anchor_xy_m: np.ndarray, anchor_risk: np.ndarray, like: RiskField, sigma_m: float = 2.0
                    ) -> np.ndarray:
    """(H, W) the anchors' risk (N,) at ``anchor_xy_m`` (N, 2) splatted on ``like``'s grid, Gaussian-smoothed,
    scaled so that its peak is the anchors' peak."""
    grid = like.grid
    values = np.zeros(grid.shape)
    cells = np.floor((anchor_xy_m - grid.origin_xy_m) / grid.resolution_m).astype(int)  # (N, 2) (col, row)
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < grid.width) & (cells[:, 1] >= 0) & (cells[:, 1] < grid.height)
    np.maximum.at(values, (cells[inside, 1], cells[inside, 0]), anchor_risk[inside])
    smooth = gaussian_filter(values, sigma_m / grid.resolution_m)
    peak = smooth.max()
    return smooth * (anchor_risk.max() / peak) if peak > 0 else smooth


RISK_GAMMA = 0.5
"""The one colour scale of every panel is a power norm (colour ~ risk ** 0.5) from 0 to the larger peak: a
learned model's risks may be an order of magnitude below the label's, and a linear shared scale would hide them."""


def risk_figure(out: str | Path, s_m: np.ndarray, t_s: np.ndarray, path_risk: np.ndarray, truth: RiskField,
                truth_slice: int, anchor_xy_m: np.ndarray, anchor_risk: np.ndarray, ego_xy_m: np.ndarray,
                lanes_xy_m: list[np.ndarray], occluders_xy_m: list[np.ndarray], hidden_xy_m: np.ndarray,
                title: str = "", horizon_s: float = 0.0) -> Path:
    """Write ``draw_risk_figure``'s three panels to ``out`` (PNG); returns the path."""
    figure = draw_risk_figure(s_m, t_s, path_risk, truth, truth_slice, anchor_xy_m, anchor_risk, ego_xy_m,
                              lanes_xy_m, occluders_xy_m, hidden_xy_m, title, horizon_s)
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        figure.savefig(out, dpi=110, bbox_inches="tight")  # constrained layout: room for the shared colour bar
    finally:
        plt.close(figure)
    return out


def draw_risk_figure(s_m: np.ndarray, t_s: np.ndarray, path_risk: np.ndarray, truth: RiskField,
                     truth_slice: int, anchor_xy_m: np.ndarray, anchor_risk: np.ndarray, ego_xy_m: np.ndarray,
                     lanes_xy_m: list[np.ndarray], occluders_xy_m: list[np.ndarray], hidden_xy_m: np.ndarray,
                     title: str = "", horizon_s: float = 0.0) -> Any:
    """Three panels: R(s, t); predicted field; ground-truth field (see the module docstring), on one colour
    scale (``RISK_GAMMA``, 0 to the largest value of the three) with one colour bar; axes labelled in metres
    and seconds. Returns the matplotlib figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import PowerNorm

    grid = truth.grid
    extent = (grid.origin_xy_m[0], grid.origin_xy_m[0] + grid.width * grid.resolution_m,
              grid.origin_xy_m[1], grid.origin_xy_m[1] + grid.height * grid.resolution_m)
    predicted = predicted_field(anchor_xy_m, anchor_risk, truth)
    true_field = truth.values[truth_slice] if truth.per_time else truth.values
    peaks = {"R(s, t)": float(np.max(path_risk)), "predicted": float(predicted.max()), "true": float(true_field.max())}
    norm = PowerNorm(RISK_GAMMA, vmin=0.0, vmax=max(max(peaks.values()), 1e-6))
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8), layout="constrained")
    image = axes[0].imshow(path_risk, origin="lower", aspect="auto", cmap="hot_r", norm=norm,
                           extent=(s_m[0], s_m[-1], t_s[0], t_s[-1]))
    axes[0].set_xlabel("arc length s along the ego path [m]")
    axes[0].set_ylabel("horizon time t [s]")
    axes[0].set_title(f"predicted R(s, t) along the ego path (peak {peaks['R(s, t)']:.3f})", fontsize=9)
    for ax, field, name in ((axes[1], predicted, f"predicted field at +{horizon_s:.1f} s"),
                            (axes[2], true_field,
                             f"ground truth at +{horizon_s:.1f} s" if truth.per_time else "ground truth (static)")):
        ax.imshow(field, origin="lower", extent=extent, cmap="hot_r", norm=norm)
        for lane in lanes_xy_m:
            ax.plot(lane[:, 0], lane[:, 1], color="0.6", lw=0.5)
        for polygon in occluders_xy_m:
            closed = np.vstack([polygon, polygon[:1]])
            ax.fill(closed[:, 0], closed[:, 1], color="0.3", alpha=0.6)
        ax.scatter(anchor_xy_m[:, 0], anchor_xy_m[:, 1], c=anchor_risk, cmap="hot_r", norm=norm, s=14,
                   edgecolors="k", linewidths=0.3, label="lane anchors (predicted risk)")
        ax.plot(*ego_xy_m, "s", color="red", ms=7, label="ego")
        if hidden_xy_m.size:
            ax.plot(hidden_xy_m[:, 0], hidden_xy_m[:, 1], "^", color="blue", ms=6, label="hidden (logged)")
        ax.set_xlim(ego_xy_m[0] - 60, ego_xy_m[0] + 60)
        ax.set_ylim(ego_xy_m[1] - 60, ego_xy_m[1] + 60)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        peak = peaks["predicted" if ax is axes[1] else "true"]
        ax.set_title(f"{name} (peak {peak:.3f})", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
    fig.colorbar(image, ax=list(axes), fraction=0.02, pad=0.01,
                 label=f"risk [0, 1], one scale for every panel (colour ~ risk^{RISK_GAMMA:g})")
    fig.suptitle(title, fontsize=9)
    return fig
