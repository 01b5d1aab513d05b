"""Calibration of a risk predictor on held-out scenes: reliability, rank correlation, hidden-agent hits,
and whether it reads occlusion (the all-rays-clear ablation).

Issue 11, Training: "do high predicted risks coincide with where hidden agents actually appeared? Use a
reliability plot and the rank correlation with held-out labels." Three views of the same predictions
(the validation scenes of a ``risk.dataset.RiskDataset``, each labelled entry (sample, anchor, step)
once):

1. reliability: labelled entries binned by predicted risk; per bin the mean prediction against the
   mean label (a calibrated model lies on the diagonal);
2. Spearman's rank correlation between prediction and label;
3. hidden-agent hits: an entry is a *hit* when an occluded-interaction agent of the scene
   (``scenarios.selection.stored_choice``; the logged vehicle the ego could not see on its approach)
   is, at the entry's future time ``step + h``, within ``hit_radius_m`` of the anchor, and was not
   visible from the ego at the sample's step. The predicted risk of hits against the others (means
   and the AUROC of the prediction as a hit detector: 0.5 is chance) says whether the model puts
   risk where hidden agents really came from. For the static field (one risk per anchor) an anchor
   is a hit when such an agent comes within the radius at any step of the sample's label window;
4. the all-rays-clear ablation (``occluded_conflict_zones``, ``rays_clear_ablation``): the same
   samples with every ray clear to the sensor's range; a model that reads occlusion lowers its risk
   in occluded conflict zones when the occluders are gone.

numpy and scipy only; the predictions come from ``risk.training.predict_dataset``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from risk.dataset import RiskDataset
from scenarios.model import Scenario
from scenarios.render import save_figure


@dataclass(frozen=True, eq=False)
class Reliability:
    """Predicted vs label risk per bin of predicted risk.

    Attributes:
        edges: (Q + 1,) float64 [-] bin edges of the prediction in [0, 1].
        mean_predicted: (Q,) float64 [-] mean prediction per bin (NaN where empty).
        mean_label: (Q,) float64 [-] mean label per bin (NaN where empty).
        count: (Q,) int64 labelled entries per bin.
    """

    edges: np.ndarray
    mean_predicted: np.ndarray
    mean_label: np.ndarray
    count: np.ndarray

    def expected_calibration_error(self) -> float:
        """Count-weighted mean |mean prediction - mean label| over the non-empty bins."""
        full = self.count > 0
        if not full.any():
            return float("nan")
        gap = np.abs(self.mean_predicted[full] - self.mean_label[full])
        return float(np.sum(gap * self.count[full]) / np.sum(self.count[full]))


def reliability(predicted: np.ndarray, label: np.ndarray, num_bins: int = 10,
                max_risk: float | None = None) -> Reliability:
    """Bins of equal width over [0, ``max_risk``] (default: the largest prediction, at least 0.05)."""
    p = np.asarray(predicted, np.float64).ravel()
    y = np.asarray(label, np.float64).ravel()
    if p.shape != y.shape:
        raise ValueError(f"reliability: {p.shape} predictions, {y.shape} labels")
    if num_bins < 1:
        raise ValueError(f"reliability: num_bins must be >= 1, got {num_bins}")
    top = float(max_risk) if max_risk is not None else max(float(p.max(initial=0.0)), 0.05)
    edges = np.linspace(0.0, top, num_bins + 1)
    index = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, num_bins - 1)  # (E,)
    count = np.bincount(index, minlength=num_bins)
    with np.errstate(invalid="ignore"):
        mean_p = np.bincount(index, weights=p, minlength=num_bins) / count
        mean_y = np.bincount(index, weights=y, minlength=num_bins) / count
    return Reliability(edges, mean_p, mean_y, count.astype(np.int64))


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for ``positive`` (Mann-Whitney U, ties averaged); NaN if one class."""
    from scipy.stats import rankdata

    s = np.asarray(score, np.float64).ravel()
    pos = np.asarray(positive, bool).ravel()
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(s)
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def hidden_agent_hits(dataset: RiskDataset, scenes: list[Scenario], indices: np.ndarray,
                      hit_radius_m: float = 4.0) -> np.ndarray:
    """(B', N, F) bool: for the samples ``indices``, whether a hidden interaction agent is at the anchor then.

    ``scenes`` are the dataset's scenes in its order (``dataset.scene_ids``). The anchors' world
    positions follow from their ego-frame features and the ego's logged pose at the sample's step.
    """
    from scenarios.selection import choose_ego, stored_choice
    from scenarios.visibility import agent_boxes, visibility_from_pose

    by_id = {s.scenario_id: s for s in scenes}
    missing = [i for i in dataset.scene_ids if i not in by_id]
    if missing:
        raise ValueError(f"hidden_agent_hits: the dataset's scenes {missing[:3]} are not among the given scenes")
    features = dataset.config.features
    # (F, H') scene-step offsets each label entry looks at: its own step, or (static) the whole window
    if features.static:
        offsets = np.arange(1, features.label_horizon_steps + 1, dtype=np.int64)[None, :]
    else:
        offsets = np.asarray(features.future_steps, np.int64)[:, None]
    hits = np.zeros((indices.size, features.num_anchors, features.num_future), bool)
    cache: dict[int, tuple[Scenario, int, np.ndarray]] = {}
    for row, sample in enumerate(indices):
        scene_index = int(dataset.scene[sample])
        if scene_index not in cache:
            scenario = by_id[dataset.scene_ids[scene_index]]
            choice = stored_choice(scenario) or choose_ego(scenario, require_occlusion=False)
            others = np.array(sorted({c.other_index for c in (choice.interactions if choice else ())}), np.int64)
            cache[scene_index] = (scenario, choice.ego_index if choice else -1, others)
        scenario, ego, hidden = cache[scene_index]
        if ego < 0 or hidden.size == 0:
            continue
        tracks = scenario.tracks
        step = int(dataset.step[sample])
        xy, yaw = tracks.xy_m[ego, step], float(tracks.yaw_rad[ego, step])
        rest = np.array([a for a in range(tracks.num_agents) if a != ego], np.int64)
        seen = visibility_from_pose(xy, yaw, agent_boxes(scenario, step)[rest], tracks.valid[rest, step],
                                    scenario.road_map.occluders, dataset.config.fov)
        visible = dict(zip(rest.tolist(), np.asarray(seen.visible).tolist(), strict=True))
        unseen = np.array([a for a in hidden if not visible.get(int(a), False)], np.int64)
        if unseen.size == 0:
            continue
        local = dataset.anchors[sample, :, :2].astype(np.float64) * features.position_scale_m  # (N, 2) ego frame
        c, s = np.cos(yaw), np.sin(yaw)
        anchor_xy = xy + local @ np.array([[c, s], [-s, c]])  # (N, 2) world
        for f in range(offsets.shape[0]):
            for h in offsets[f]:
                t = step + int(h)
                if t >= scenario.num_steps:
                    break
                ok = tracks.valid[unseen, t]
                if not ok.any():
                    continue
                gap = np.linalg.norm(anchor_xy[:, None] - tracks.xy_m[unseen[ok], t][None], axis=-1)  # (N, A')
                hits[row, :, f] |= (gap <= hit_radius_m).any(axis=1)
    return hits


def occluded_conflict_zones(dataset: RiskDataset, indices: np.ndarray, conflict_radius_m: float = 3.0,
                            shadow_radius_m: float = 15.0, min_heading_rad: float = 0.35,
                            blocked_margin_m: float = 1.0, batch: int = 256) -> np.ndarray:
    """(B', N) bool: anchors inside an occluded conflict zone, from the samples' own inputs alone.

    An anchor is in one when (1) a vehicle lane that is not parallel to the ego's path there (heading
    difference > ``min_heading_rad``: crossing, merging or oncoming) passes within ``conflict_radius_m``
    of it, and (2) a point of such a lane within ``shadow_radius_m`` of it is blocked from the ego's
    view: farther than its ray's first hit (plus ``blocked_margin_m``), on a ray that hit something
    inside the sensor's range. So the conflict is there, and a car on its way to it could be hidden.
    """
    features = dataset.config.features
    scale = features.position_scale_m
    zones = np.zeros((indices.size, features.num_anchors), bool)
    for start in range(0, indices.size, batch):
        rows = indices[start:start + batch]
        anchor = dataset.anchors[rows, :, :2].astype(np.float64) * scale  # (b, N, 2) ego frame [m]
        path_heading = np.arctan2(dataset.anchors[rows, :, 3], dataset.anchors[rows, :, 2])  # (b, N)
        lanes = (dataset.polyline_kind[rows] < 3) & dataset.polyline_mask[rows]  # (b, L) vehicle lanes
        points = dataset.polylines[rows, :, :, :2].astype(np.float64) * scale  # (b, L, P, 2)
        direction = dataset.polylines[rows, :, :, 2:4].astype(np.float64)  # (b, L, P, 2)
        b, length, p, _ = points.shape
        points = points.reshape(b, length * p, 2)  # (b, Q, 2)
        heading = np.arctan2(direction[..., 1], direction[..., 0]).reshape(b, length * p)  # (b, Q)
        on_lane = np.repeat(lanes, p, axis=1)  # (b, Q)
        # blocked: beyond the first hit of the ray towards the point, on a ray that hit inside its range
        angle = np.arctan2(points[..., 1], points[..., 0])  # (b, Q) relative to the heading
        # the ray whose bin holds the point (FovConfig's rays: bins of fov_rad / R from -fov_rad / 2)
        ray = np.clip(np.floor((angle + 0.5 * features.fov_rad) / features.fov_rad * features.num_rays),
                      0, features.num_rays - 1).astype(np.int64)  # (b, Q)
        ray_m = np.take_along_axis(dataset.fov[rows].astype(np.float64), ray, axis=1) * features.fov_range_m
        blocked = (np.hypot(points[..., 0], points[..., 1]) > ray_m + blocked_margin_m) & (
            ray_m < features.fov_range_m - 1e-6)  # (b, Q)
        gap = np.linalg.norm(anchor[:, :, None] - points[:, None], axis=-1)  # (b, N, Q)
        turn = np.abs(np.angle(np.exp(1j * (heading[:, None, :] - path_heading[:, :, None]))))  # (b, N, Q)
        crossing = on_lane[:, None, :] & (turn > min_heading_rad)  # (b, N, Q)
        conflict = (crossing & (gap <= conflict_radius_m)).any(axis=2)  # (b, N)
        shadow = (crossing & blocked[:, None, :] & (gap <= shadow_radius_m)).any(axis=2)  # (b, N)
        zones[start:start + rows.size] = conflict & shadow
    return zones


def rays_clear_ablation(predicted: np.ndarray, predicted_clear: np.ndarray, zones: np.ndarray,
                        labels: np.ndarray | None = None) -> dict[str, Any]:
    """Mean predicted risk at the anchors of occluded conflict zones with the real rays and with every ray
    clear to the sensor's range, and the relative change (issue 18's target: at most -1/3).

    Args:
        predicted, predicted_clear: (B', N, F) predictions with the real and the cleared rays.
        zones: (B', N) anchors in occluded conflict zones (``occluded_conflict_zones``).
        labels: (B', N, F) the samples' labels, whose means in and outside the zones are reported beside.
    """
    inside = np.broadcast_to(zones[..., None], predicted.shape)
    real, clear = predicted[inside].astype(np.float64), predicted_clear[inside].astype(np.float64)
    outside = ~inside
    mean_real = float(real.mean()) if real.size else float("nan")
    mean_clear = float(clear.mean()) if clear.size else float("nan")
    extra = {}
    if labels is not None:
        extra = {"label_mean_zone": float(labels[inside].mean()) if real.size else float("nan"),
                 "label_mean_elsewhere": float(labels[outside].mean()) if outside.any() else float("nan")}
    return {**extra, "zone_entries": int(real.size), "zone_share": float(zones.mean()) if zones.size else float("nan"),
            "predicted_mean_zone": mean_real, "predicted_mean_zone_clear": mean_clear,
            "relative_change_zone": (mean_clear - mean_real) / mean_real if real.size and mean_real > 0
            else float("nan"),
            "predicted_mean_elsewhere": float(predicted[outside].mean()) if outside.any() else float("nan"),
            "predicted_mean_elsewhere_clear": float(predicted_clear[outside].mean()) if outside.any()
            else float("nan")}


def calibration_summary(predicted: np.ndarray, dataset: RiskDataset, indices: np.ndarray,
                        scenes: list[Scenario] | None = None, num_bins: int = 10,
                        hit_radius_m: float = 4.0) -> tuple[dict[str, Any], Reliability]:
    """Numbers of the three views for predictions (B', N, F) of the samples ``indices``.

    Returns a JSON-ready dict (``spearman``, ``mse``, ``mse_constant``, ``ece``, ``reliability``, and
    with ``scenes`` the ``hidden_hits`` block) and the reliability bins.
    """
    from scipy.stats import spearmanr

    mask = dataset.label_mask[indices]
    labels = dataset.labels[indices]
    p, y = predicted[mask].astype(np.float64), labels[mask].astype(np.float64)
    bins = reliability(p, y, num_bins)
    summary: dict[str, Any] = {
        "entries": int(p.size), "samples": int(indices.size),
        "spearman": float(spearmanr(p, y)[0]) if p.size > 1 else float("nan"),
        "mse": float(np.mean((p - y) ** 2)), "mse_constant": float(np.mean((y - y.mean()) ** 2)),
        "predicted_mean": float(p.mean()), "label_mean": float(y.mean()),
        "predicted_p99": float(np.quantile(p, 0.99)), "label_p99": float(np.quantile(y, 0.99)),
        "ece": bins.expected_calibration_error(),
        "reliability": {"edges": bins.edges.tolist(), "mean_predicted": bins.mean_predicted.tolist(),
                        "mean_label": bins.mean_label.tolist(), "count": bins.count.tolist()},
    }
    if scenes is not None:
        hits = hidden_agent_hits(dataset, scenes, indices, hit_radius_m)[mask]
        summary["hidden_hits"] = {
            "radius_m": hit_radius_m, "hit_entries": int(hits.sum()),
            "predicted_mean_hit": float(p[hits].mean()) if hits.any() else float("nan"),
            "predicted_mean_other": float(p[~hits].mean()) if (~hits).any() else float("nan"),
            "label_mean_hit": float(y[hits].mean()) if hits.any() else float("nan"),
            "label_mean_other": float(y[~hits].mean()) if (~hits).any() else float("nan"),
            "auroc_predicted": auroc(p, hits), "auroc_label": auroc(y, hits),
        }
    return summary, bins


def reliability_png(curves: dict[str, Reliability], path: str | os.PathLike[str], title: str = "") -> Path:
    """Reliability diagram: mean label against mean prediction per bin, one line per model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 4.0))
    top = max(float(np.nanmax(np.r_[c.mean_predicted, c.mean_label, c.edges[-1]])) for c in curves.values())
    ax.plot([0, top], [0, top], color="grey", ls=":", label="calibrated")
    for name, c in curves.items():
        full = c.count > 0
        ax.plot(c.mean_predicted[full], c.mean_label[full], marker="o", ms=3, label=name)
    ax.set_xlabel("mean predicted risk (bin)")
    ax.set_ylabel("mean held-out label risk")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
