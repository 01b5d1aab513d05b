"""The learned risk models of O-Risk and Ours: the predictor's anchor risks turned into ``R(s, t)``.

Paper, Occlusion Risk Decoding: "In inference, risk scores along planned trajectories are smoothed
into continuous 2D risk fields via Gaussian filtering"; Implementation Details: "The network's anchor
point risk outputs are interpolated to reconstruct complete inference risk fields for planning".

Per planning step (``LearnedRiskModel.predict``):

0. the sensor is checked against the checkpoint's (``check_sensor``: ray count, range, sector);
1. inputs from what the ego perceives (``risk.features``): its FOV rays, the map chunks near it (the
   scene's map is cut into chunks once per map and cached), the anchors along its path;
2. the predictor's risk per anchor and predicted step, (F, N), one forward pass in inference mode
   (a frozen TorchScript trace of the network, built at the first step);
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

import functools
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter1d

from risk.features import FeatureConfig, MapChunks, map_chunks, step_features
from risk.models import PathRisk, RiskModel, RiskQuery, register_risk_model
from scenarios.geometry import compiled_kernels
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
        trace: run the network as a frozen TorchScript trace (built at the first step, checked
            against the eager network on that step's inputs; eager where tracing fails). It removes
            the per-module Python overhead that dominates a small model's forward pass on one thread.
    """

    grid_step_m: float = 1.0
    behind_m: float = 5.0
    sigma_s_m: float = 2.0
    sigma_t_s: float = 0.2
    threads: int = 1
    trace: bool = True


@dataclass
class _Loaded:
    """A checkpoint as this process loaded it: the network, its metadata and (after a first step) its trace."""

    model: Any
    meta: dict[str, Any]
    traced: Any = None


_LOADED: dict[tuple[Any, ...], _Loaded] = {}  # this process's loaded checkpoints, by file identity
_KEPT_CHECKPOINTS = 4


def forget_loaded() -> None:
    """Drop this process's loaded checkpoints (the next learned model loads and traces its own)."""
    _LOADED.clear()


def checkpoint_path(name: str) -> Path:
    """``$RISKMAP_RISK_CHECKPOINT_DIR/<name>.pt`` when that exists, else the shipped ``risk/checkpoints/<name>.pt``."""
    override = os.environ.get(CHECKPOINT_ENV)
    if override and (Path(override) / f"{name}.pt").is_file():
        return Path(override) / f"{name}.pt"
    return CHECKPOINT_DIR / f"{name}.pt"


def _interp_matrix(x: np.ndarray, x_new: np.ndarray) -> np.ndarray:
    """(Q, X) weights W such that ``W @ y`` equals ``np.interp(x_new, x, y)`` for any y (X,).

    ``x`` (X,) increasing; values outside its range are held at the ends, as ``np.interp`` holds them.
    """
    weights = np.zeros((x_new.size, x.size))
    if x.size == 1:
        weights[:, 0] = 1.0
        return weights
    clipped = np.clip(x_new, x[0], x[-1])  # (Q,)
    right = np.clip(np.searchsorted(x, clipped, side="right"), 1, x.size - 1)  # (Q,)
    left = right - 1
    u = (clipped - x[left]) / (x[right] - x[left])  # (Q,) in [0, 1]
    rows = np.arange(x_new.size)
    weights[rows, left] = 1.0 - u
    weights[rows, right] += u
    return weights


@functools.lru_cache(maxsize=16)
def _time_matrix(future_t_s: bytes, horizon_t_s: bytes) -> np.ndarray:
    """``_interp_matrix`` from the predicted steps' times onto the horizon's (float64 bytes of each): fixed by the
    feature config and the planner, so computed once for both."""
    weights = _interp_matrix(np.frombuffer(future_t_s), np.frombuffer(horizon_t_s))
    weights.flags.writeable = False
    return weights


@functools.lru_cache(maxsize=16)
def _gaussian_taps(sigma: float) -> np.ndarray:
    """The weights ``gaussian_filter1d`` correlates with, by distance from the centre ((r + 1,), symmetric).

    Read off the filter itself (its response to a unit impulse, zero outside): each output there is one weight
    times 1 plus zeros, so exact, and scipy's own rounding of the kernel is what the compiled filter applies.
    """
    radius = int(4.0 * float(sigma) + 0.5)  # gaussian_filter1d's truncate=4.0
    impulse = np.zeros(2 * radius + 1)
    impulse[radius] = 1.0
    taps = np.ascontiguousarray(gaussian_filter1d(impulse, sigma, mode="constant")[radius:])
    taps.flags.writeable = False
    return taps


_NO_TAPS = np.ones(1)  # the weights of a filter not applied (the compiled filter's argument), read-only as
_NO_TAPS.flags.writeable = False  # the taps are (numba compiles one version per kind of array)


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
    horizon = np.asarray(horizon_t_s, np.float64)
    kernels = compiled_kernels()
    if kernels is None:
        along = values @ _interp_matrix(s_anchor, s_grid).T  # (F, N') @ (N', M) -> (F, M)
    else:
        along = values @ kernels.interp_weights(np.ascontiguousarray(s_anchor, np.float64), s_grid).T
    times = np.ascontiguousarray(future_t_s, np.float64)
    in_time = _time_matrix(times.tobytes(), np.ascontiguousarray(horizon).tobytes()) @ along  # (K, M)
    sigma_s = config.sigma_s_m / config.grid_step_m
    dt = float(horizon_t_s[1] - horizon_t_s[0]) if horizon_t_s.size > 1 else 0.0
    smooth_t = config.sigma_t_s > 0 and dt > 0
    sigma_t = config.sigma_t_s / dt if smooth_t else 0.0
    smooth_s = config.sigma_s_m > 0
    if kernels is not None and (smooth_s or smooth_t):  # the two filters in one call, the same numbers
        in_time = kernels.gaussian_nearest(in_time, _gaussian_taps(sigma_s) if smooth_s else _NO_TAPS,
                                           _gaussian_taps(sigma_t) if smooth_t else _NO_TAPS, smooth_s, smooth_t)
    else:
        if smooth_s:
            in_time = gaussian_filter1d(in_time, sigma_s, axis=1, mode="nearest")
        if smooth_t:
            in_time = gaussian_filter1d(in_time, sigma_t, axis=0, mode="nearest")
    return PathRisk(s_m=s_grid, t_s=horizon, values=np.clip(in_time, 0.0, None))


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
        # A checkpoint file is loaded (and its network traced) once per process: every planner built on it after
        # the first shares the network, which no step changes (eval mode, inference only). The key holds the file's
        # identity and modification, so a checkpoint written anew at the same path is loaded anew.
        stat = path.resolve().stat()
        key = (str(path.resolve()), stat.st_ino, stat.st_size, stat.st_mtime_ns, self.data_kind)
        shared = _LOADED.get(key)
        if shared is None:
            while len(_LOADED) >= _KEPT_CHECKPOINTS:
                _LOADED.pop(next(iter(_LOADED)))
            shared = _LOADED[key] = _Loaded(*load_checkpoint(path, expect_kind=self.data_kind or None))
        self.model, self.meta = shared.model, dict(shared.meta)
        self.features: FeatureConfig = self.model.features
        self.checkpoint = path
        self._chunks: tuple[RoadMap, MapChunks] | None = None
        self._network: Any = None
        self._shared: _Loaded | None = shared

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
        model._network = None
        model._shared = None
        return model

    def reset(self) -> None:
        """Forget the episode's map (its chunks); the traced network is kept (it depends on no scene)."""
        self._chunks = None

    def _forward(self, inputs: tuple[Any, ...]) -> Any:
        """The network on batch-1 tensors: traced (``LearnedConfig.trace``) or eager; (1, N, F)."""
        import torch

        if self._network is None and self._shared is not None and self.config.trace:
            self._network = self._shared.traced  # traced by an earlier planner on this checkpoint, or None
        if self._network is None:
            self._network = self.model
            if self.config.trace:
                try:
                    with warnings.catch_warnings():  # torch >= 2.9 marks TorchScript deprecated; the
                        # tracer's shape branches are safe: every input shape is fixed by the feature config
                        warnings.simplefilter("ignore", DeprecationWarning)
                        warnings.simplefilter("ignore", torch.jit.TracerWarning)
                        traced = torch.jit.freeze(torch.jit.trace(self.model, inputs, check_trace=False))
                    if torch.allclose(traced(*inputs), self.model(*inputs), atol=1e-5):
                        self._network = traced
                except (RuntimeError, torch.jit.Error):  # an op torch cannot trace: stay eager
                    self._network = self.model
                if self._shared is not None:
                    self._shared.traced = self._network
        return self._network.forward(*inputs)  # no hooks to run: the module's __call__ would only cost time

    def _map_chunks(self, road_map: RoadMap) -> MapChunks:
        """The map cut into chunks once per map (the static map of an episode)."""
        if self._chunks is None or self._chunks[0] is not road_map:
            self._chunks = (road_map, map_chunks(road_map, self.features))
        return self._chunks[1]

    def check_sensor(self, query: RiskQuery) -> None:
        """Refuse rays from a sensor the checkpoint was not trained for (ray count, range, sector).

        Raises:
            ValueError: naming the checkpoint, the field that differs and both values.
        """
        if query.fov_config is not None:
            self.check_fov(query.fov_config, f"scenario {query.scenario_id!r}")

    def check_run_config(self, run_config: Any) -> None:
        """Refuse a run whose sensor (``RunConfig.fov``) is not the one the checkpoint was trained for."""
        self.check_fov(run_config.fov, "the run's config")

    def check_fov(self, fov: Any, where: str = "the run") -> None:
        """``check_sensor`` for a ``FovConfig`` alone (a run checks it before its first episode)."""
        trained = self.features
        for field_name, got, want in (("num_rays", fov.num_rays, trained.num_rays),
                                      ("range_m", fov.range_m, trained.fov_range_m),
                                      ("fov_rad", fov.fov_rad, trained.fov_rad)):
            if abs(float(got) - float(want)) > 1e-9:
                raise ValueError(f"risk model {self.name or self.checkpoint_name} ({self.checkpoint or 'in memory'}): "
                                 f"trained for a sensor with FovConfig.{field_name} = {want}, the run's has {got} "
                                 f"({where}); retrain with that sensor or run with the trained one")

    def anchor_risk(self, query: RiskQuery) -> tuple[np.ndarray, Any]:
        """Steps 1-2: (F, N) predicted anchor risk and the step's features (the sensor checked first)."""
        self.check_sensor(query)
        sample = step_features(self._map_chunks(query.road_map), query.fov_distance_m, query.path_xy_m,
                               query.path_s_m, query.s_now_m, query.speed_mps, query.ego_xy_m, query.ego_yaw_rad,
                               self.features)
        import torch

        # The process's torch then runs on the model's threads, as OPBP's predictor leaves it: setting the count and
        # restoring it around every forward cost about 0.1 ms of wall time a step (the thread pool is rebuilt).
        if torch.get_num_threads() != self.config.threads:
            torch.set_num_threads(self.config.threads)
        # Batch-1 views made in numpy (a torch index costs several microseconds a tensor), the result read the same way.
        inputs = tuple(torch.from_numpy(a.reshape((1, *a.shape))) for a in (
            sample.fov, sample.polylines, sample.polyline_kind, sample.polyline_mask, sample.anchors))
        with torch.inference_mode():
            risk = self._forward(inputs)  # (1, N, F)
        return risk.numpy()[0].astype(np.float64).T, sample  # (F, N)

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
