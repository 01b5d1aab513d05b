"""Figures of the learned risk model: risk along the ego's path over time, predicted vs ground-truth field.

Paper, Fig. 5: lane anchors with their predicted risk at equal future time intervals over the
heatmap of the predicted field. Here, for one scene and step: (a) the predicted ``R(s, t)`` along the
path over the horizon; (b) the predicted 2D field (each anchor's risk at one horizon time spread by a
Gaussian of ``sigma_m``, as the paper smooths anchor risks into a field) beside (c) the ground-truth
time-indexed field at that time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter

from risk.field import RiskField
from scenarios.render import save_figure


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


def risk_figure(out: str | Path, s_m: np.ndarray, t_s: np.ndarray, path_risk: np.ndarray, truth: RiskField,
                truth_slice: int, anchor_xy_m: np.ndarray, anchor_risk: np.ndarray, ego_xy_m: np.ndarray,
                lanes_xy_m: list[np.ndarray], occluders_xy_m: list[np.ndarray], hidden_xy_m: np.ndarray,
                title: str = "", horizon_s: float = 0.0) -> Path:
    """Three panels: R(s, t); predicted field; ground-truth field (see the module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = truth.grid
    extent = (grid.origin_xy_m[0], grid.origin_xy_m[0] + grid.width * grid.resolution_m,
              grid.origin_xy_m[1], grid.origin_xy_m[1] + grid.height * grid.resolution_m)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    image = axes[0].imshow(path_risk, origin="lower", aspect="auto", cmap="hot_r",
                           extent=(s_m[0], s_m[-1], t_s[0], t_s[-1]), vmin=0)
    axes[0].set_xlabel("arc length s [m]")
    axes[0].set_ylabel("horizon time t [s]")
    axes[0].set_title("predicted R(s, t) along the ego path")
    fig.colorbar(image, ax=axes[0])
    predicted = predicted_field(anchor_xy_m, anchor_risk, truth)
    # Each field on its own colour scale (a learned model's risks may be an order of magnitude below the
    # label's peak, and a shared scale would hide them); the peaks are in the titles.
    for ax, field, name in ((axes[1], predicted, f"predicted field at +{horizon_s:.1f} s"),
                            (axes[2], truth.values[truth_slice] if truth.per_time else truth.values,
                             f"ground truth at +{horizon_s:.1f} s" if truth.per_time else "ground truth (static)")):
        vmax = max(float(field.max()), 1e-6)
        shown = ax.imshow(field, origin="lower", extent=extent, cmap="hot_r", vmin=0, vmax=vmax)
        fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02)
        name = f"{name} (peak {vmax:.3f})"
        for lane in lanes_xy_m:
            ax.plot(lane[:, 0], lane[:, 1], color="0.6", lw=0.5)
        for polygon in occluders_xy_m:
            closed = np.vstack([polygon, polygon[:1]])
            ax.fill(closed[:, 0], closed[:, 1], color="0.3", alpha=0.6)
        ax.scatter(anchor_xy_m[:, 0], anchor_xy_m[:, 1], c=anchor_risk, cmap="YlOrRd", s=14, edgecolors="k",
                   linewidths=0.3, vmin=0, vmax=max(float(anchor_risk.max()), 1e-6))
        ax.plot(*ego_xy_m, "s", color="red", ms=7, label="ego")
        if hidden_xy_m.size:
            ax.plot(hidden_xy_m[:, 0], hidden_xy_m[:, 1], "^", color="blue", ms=6, label="hidden (logged)")
        ax.set_xlim(ego_xy_m[0] - 60, ego_xy_m[0] + 60)
        ax.set_ylim(ego_xy_m[1] - 60, ego_xy_m[1] + 60)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(title, fontsize=9)
    return save_figure(fig, out, dpi=110)
