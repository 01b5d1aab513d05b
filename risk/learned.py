"""The learned risk models of O-Risk and Ours: the predictor's anchor risks turned into ``R(s, t)``.

Paper, Occlusion Risk Decoding: "In inference, risk scores along planned trajectories are smoothed
into continuous 2D risk fields via Gaussian filtering"; Implementation Details: "The network's anchor
point risk outputs are interpolated to reconstruct complete inference risk fields for planning".

Per planning step (``LearnedRiskModel.predict``):

1. inputs from what the ego perceives (``risk.features``): its FOV rays, the map chunks near it (the
   scene's map is cut into chunks once per map and cached), the anchors along its path;
2. the predictor's risk per anchor and predicted step, (F, N), one forward pass in inference mode;
3. linear interpolation along the path onto a 1 m grid of arc lengths and in time onto the planner's
   horizon times (held before the first and after the last predicted step);
4. a Gaussian filter along s and t (``LearnedConfig``) -> ``PathRisk`` (K, M).

Registered models: ``learned-raw`` (the shipped checkpoint trained on raw data: O-Risk) and
``learned-augmented`` (trained on augmented data: Ours). ``RISKMAP_RISK_CHECKPOINT_DIR`` names a
directory whose ``learned-raw.pt`` / ``learned-augmented.pt`` replace the shipped ones (a retrained
model runs through every protocol unchanged); a checkpoint trained on the other data kind, or for
another feature config than the run's sensor, is refused. Importing this module (which the registry
does for every planner) does not import torch: a learned model imports it when it is built.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter1d

from risk.features import FeatureConfig, MapChunks, map_chunks, step_features
from risk.models import PathRisk, RiskModel, RiskQuery, register_risk_model
from scenarios.model import RoadMap

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
CHECKPOINT_ENV = "RISKMAP_RISK_CHECKPOINT_DIR"


@dataclass(frozen=True)
class LearnedConfig:
    """How anchor risks become ``R(s, t)``.

    Attributes:
        grid_step_m: [m] spacing of the arc-length grid of ``PathRisk``.
        behind_m: [m] the grid starts this far behind the ego (the optimizer linearises around it).
        sigma_s_m: [m] Gaussian filter along the path (the anchors are 2.6 m apart).
        sigma_t_s: [s] Gaussian filter across horizon steps.
        threads: torch threads at inference (1: the planner's budget is one CPU thread).
    """

    grid_step_m: float = 1.0
    behind_m: float = 5.0
    sigma_s_m: float = 2.0
    sigma_t_s: float = 0.2
    threads: int = 1


def checkpoint_path(name: str) -> Path:
    """``$RISKMAP_RISK_CHECKPOINT_DIR/<name>.pt`` when that exists, else the shipped ``risk/checkpoints/<name>.pt``."""
    override = os.environ.get(CHECKPOINT_ENV)
    if override and (Path(override) / f"{name}.pt").is_file():
        return Path(override) / f"{name}.pt"
    return CHECKPOINT_DIR / f"{name}.pt"


def anchors_to_path_risk(risk_fn: np.ndarray, anchor_s_m: np.ndarray, future_t_s: np.ndarray, s_now_m: float,
                         horizon_t_s: np.ndarray, config: LearnedConfig) -> PathRisk:
    """Steps 3-4: (F, N) anchor risks at arc lengths (N,) and times (F,) -> ``PathRisk`` on the horizon.

    Args:
        risk_fn: (F, N) risk in [0, 1] of anchor n at predicted step f.
        anchor_s_m: (N,) [m] non-decreasing anchor arc lengths (clipped anchors repeat the path's end).
        future_t_s: (F,) [s] increasing times of the predicted steps after now.
        s_now_m: [m] the ego's arc length.
        horizon_t_s: (K,) [s] the planner's horizon times.
    """
    keep = np.concatenate([[True], np.diff(anchor_s_m) > 1e-6])  # drop repeats at the path's end
    s_anchor, values = anchor_s_m[keep], risk_fn[:, keep]  # (N',), (F, N')
    start = s_now_m - config.behind_m
    end = max(float(s_anchor[-1]), s_now_m + config.grid_step_m)
    s_grid = np.arange(start, end + 0.5 * config.grid_step_m, config.grid_step_m)  # (M,)
    along = np.stack([np.interp(s_grid, s_anchor, row) for row in values])  # (F, M)
    in_time = np.stack([np.interp(horizon_t_s, future_t_s, along[:, m]) for m in range(s_grid.size)], axis=1)  # (K, M)
    if config.sigma_s_m > 0:
        in_time = gaussian_filter1d(in_time, config.sigma_s_m / config.grid_step_m, axis=1, mode="nearest")
    dt = float(horizon_t_s[1] - horizon_t_s[0]) if horizon_t_s.size > 1 else 0.0
    if config.sigma_t_s > 0 and dt > 0:
        in_time = gaussian_filter1d(in_time, config.sigma_t_s / dt, axis=0, mode="nearest")
    return PathRisk(s_m=s_grid, t_s=np.asarray(horizon_t_s, np.float64), values=np.clip(in_time, 0.0, None))


class LearnedRiskModel(RiskModel):
    """The risk predictor of a checkpoint as a risk model (subclasses name the checkpoint)."""

    checkpoint_name: str = ""
    data_kind: str = ""

    def __init__(self, checkpoint: str | os.PathLike[str] | None = None, config: LearnedConfig | None = None) -> None:
        self.config = config or LearnedConfig()
        from risk.training import load_checkpoint  # torch, only when a learned model is built

        path = Path(checkpoint) if checkpoint is not None else checkpoint_path(self.checkpoint_name)
        if not path.is_file():
            raise ValueError(f"risk model {self.name or self.checkpoint_name}: no checkpoint at {path} (train one "
                             f"with `riskmap train risk --data {self.data_kind}`)")
        self.model, self.meta = load_checkpoint(path, expect_kind=self.data_kind or None)
        self.features: FeatureConfig = self.model.features
        self.checkpoint = path
        self._chunks: tuple[RoadMap, MapChunks] | None = None

    @classmethod
    def from_predictor(cls, predictor: Any, meta: dict[str, Any] | None = None,
                       config: LearnedConfig | None = None) -> LearnedRiskModel:
        """A risk model around an in-memory ``risk.predictor.RiskPredictor`` (tests, benchmarks, notebooks)."""
        model = cls.__new__(cls)
        model.config = config or LearnedConfig()
        model.model, model.meta = predictor.eval(), dict(meta or {})
        model.features = predictor.features
        model.checkpoint = None
        model._chunks = None
        return model

    def reset(self) -> None:
        self._chunks = None

    def _map_chunks(self, road_map: RoadMap) -> MapChunks:
        """The map cut into chunks once per map (the static map of an episode)."""
        if self._chunks is None or self._chunks[0] is not road_map:
            self._chunks = (road_map, map_chunks(road_map, self.features))
        return self._chunks[1]

    def anchor_risk(self, query: RiskQuery) -> tuple[np.ndarray, Any]:
        """Steps 1-2: (F, N) predicted anchor risk and the step's features."""
        sample = step_features(self._map_chunks(query.road_map), query.fov_distance_m, query.path_xy_m,
                               query.path_s_m, query.s_now_m, query.speed_mps, query.ego_xy_m, query.ego_yaw_rad,
                               self.features)
        import torch

        previous = torch.get_num_threads()
        torch.set_num_threads(self.config.threads)
        try:
            with torch.inference_mode():
                risk = self.model(torch.from_numpy(sample.fov)[None], torch.from_numpy(sample.polylines)[None],
                                  torch.from_numpy(sample.polyline_kind)[None],
                                  torch.from_numpy(sample.polyline_mask)[None],
                                  torch.from_numpy(sample.anchors)[None])  # (1, N, F)
        finally:
            torch.set_num_threads(previous)
        return risk[0].numpy().astype(np.float64).T, sample  # (F, N)

    def predict(self, query: RiskQuery) -> PathRisk:
        risk_fn, sample = self.anchor_risk(query)
        return anchors_to_path_risk(risk_fn, sample.anchor_s_m, self.features.future_t_s, query.s_now_m,
                                    np.asarray(query.horizon_t_s, np.float64), self.config)


@register_risk_model("learned-raw")
class LearnedRawRisk(LearnedRiskModel):
    """The risk predictor trained on raw logs only (O-Risk's risk model)."""

    checkpoint_name = "learned-raw"
    data_kind = "raw"


@register_risk_model("learned-augmented")
class LearnedAugmentedRisk(LearnedRiskModel):
    """The risk predictor trained with generated hidden agents and several futures (Ours' risk model)."""

    checkpoint_name = "learned-augmented"
    data_kind = "augmented"
