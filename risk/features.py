"""Inputs of the learned risk predictor, in numpy: FOV rays, map polylines and lane anchors in the ego frame.

Paper, Occlusion Risk Prediction: "The model's input is a vectorized observation consisting of two
sequences: the field of view (FOV) and the scene map, both aligned to the ego vehicle's coordinate
frame." The FOV is the set of rays (angle, distance) the perception step casts; the map is polylines
with their attributes; the queries are "lane anchors ... key points selected along the lane space",
here ``num_anchors`` points spaced uniformly along the ego's reference path ahead of it (paper,
Implementation Details: "uniformly sampling 20 anchor points along the ego vehicle trajectories").

The same functions build the training set (``risk.dataset``) and the inputs at planning time
(``risk.learned``), so the two cannot drift apart. No torch here.

Dimension letters (DESIGN.md section 3): R rays, L polylines, P points per polyline, N anchors,
F future (label) steps.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import asdict, dataclass

import numpy as np

from scenarios.geometry import arc_length_m, compiled_kernels, to_frame
from scenarios.model import RoadMap

FEATURES_VERSION = 2
"""Bumped whenever what the functions below compute changes (part of the dataset hash)."""

NUM_LANE_TYPES = 4  # WOMD LaneType 0..3 (undefined, freeway, surface street, bike lane)
KIND_ROAD_EDGE = NUM_LANE_TYPES
KIND_OCCLUDER = NUM_LANE_TYPES + 1
NUM_POLYLINE_KINDS = NUM_LANE_TYPES + 2
"""Polyline attribute: the lane type of a lane chunk, or road edge, or static occluder outline."""

POINT_DIM = 4  # (x, y, dx, dy) per polyline point, ego frame, scaled
ANCHOR_DIM = 6  # (x, y, cos, sin of the path heading, arc length ahead, ego speed) per anchor, scaled


@dataclass(frozen=True)
class FeatureConfig:
    """What the predictor sees and predicts (a checkpoint is only valid for the config it was trained with).

    Attributes:
        num_anchors: N, anchors along the ego's path (paper: 20).
        anchor_span_m: [m] the anchors run from the ego's arc length to this far ahead, uniformly
            (a 4 s horizon at 12 m/s is 48 m).
        future_steps: horizon steps (of ``dt_s``) whose risk is predicted, increasing, >= 1; the
            planner's ``R(s, t)`` is interpolated between them (default every 0.5 s up to 4 s, the
            optimizer's 40-step horizon).
        dt_s: [s] the scene / planner step.
        num_rays: R, FOV rays (``scenarios.visibility.FovConfig.num_rays``).
        fov_range_m: [m] the sensor range the ray distances are divided by.
        fov_rad: [rad] the sensor's sector (``FovConfig.fov_rad``): the rays' angles follow from it.
        map_radius_m: [m] polylines whose nearest point lies farther from the ego are cropped.
        max_polylines: L, the nearest polylines kept (the rest are dropped).
        polyline_points: P, points per polyline chunk.
        polyline_length_m: [m] lanes, road edges and occluder outlines are cut into chunks this long.
        position_scale_m: [m] positions and arc lengths are divided by this.
        speed_scale_mps: [m/s] the ego speed is divided by this.
        field_kind: ``"static"`` (default, the paper's y_risk in R^{B x N_a}: one risk per anchor, the
            static label field of the sample's window) or ``"time"`` (one risk per anchor and
            ``future_steps`` step, read from the time-indexed label; the option to compare against).
        label_horizon_steps: K_w, steps of a sample's label window after its own step (the futures
            and the ego path the label is built from); 40 = 4 s, the optimizer's horizon.
    """

    num_anchors: int = 20
    anchor_span_m: float = 50.0
    future_steps: tuple[int, ...] = (5, 10, 15, 20, 25, 30, 35, 40)
    dt_s: float = 0.1
    num_rays: int = 360
    fov_range_m: float = 50.0
    fov_rad: float = 2.0 * math.pi
    map_radius_m: float = 60.0
    max_polylines: int = 96
    polyline_points: int = 8
    polyline_length_m: float = 15.0
    position_scale_m: float = 50.0
    speed_scale_mps: float = 10.0
    field_kind: str = "static"
    label_horizon_steps: int = 40

    def __post_init__(self) -> None:
        if self.field_kind not in ("static", "time"):
            raise ValueError(f"FeatureConfig.field_kind: expected 'static' or 'time', got {self.field_kind!r}")
        if (isinstance(self.label_horizon_steps, bool) or not isinstance(self.label_horizon_steps, int)
                or self.label_horizon_steps < 1):
            raise ValueError(f"FeatureConfig.label_horizon_steps: expected an int >= 1, "
                             f"got {self.label_horizon_steps!r}")
        for name in ("num_anchors", "num_rays", "max_polylines", "polyline_points"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < (2 if name != "num_rays" else 1):
                raise ValueError(f"FeatureConfig.{name}: expected an int >= 2 (rays >= 1), got {value!r}")
        for name in ("anchor_span_m", "dt_s", "fov_range_m", "fov_rad", "map_radius_m", "polyline_length_m",
                     "position_scale_m", "speed_scale_mps"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"FeatureConfig.{name}: expected a finite number > 0, got {value!r}")
        steps = tuple(self.future_steps)
        if (not steps or any(isinstance(k, bool) or not isinstance(k, int) for k in steps)
                or steps[0] < 1 or any(b <= a for a, b in itertools.pairwise(steps))):
            raise ValueError(f"FeatureConfig.future_steps: expected increasing ints >= 1, got {self.future_steps!r}")
        object.__setattr__(self, "future_steps", steps)

    @property
    def static(self) -> bool:
        return self.field_kind == "static"

    @property
    def num_future(self) -> int:
        """F, risks per anchor: 1 for the static field, one per ``future_steps`` step otherwise."""
        return 1 if self.static else len(self.future_steps)

    @property
    def future_t_s(self) -> np.ndarray:
        """(F,) float64 [s] times after now of the predicted steps ((0,) for the static field: one
        risk per anchor, the same at every horizon time)."""
        if self.static:
            return np.zeros(1)
        return self.dt_s * np.asarray(self.future_steps, np.float64)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(values: dict) -> FeatureConfig:
        known = set(FeatureConfig.__dataclass_fields__)
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"FeatureConfig: unknown keys {unknown}")
        values = dict(values)
        values.setdefault("field_kind", "time")  # checkpoints of FEATURES_VERSION 1 predicted R(s, t)
        if "future_steps" in values:
            values["future_steps"] = tuple(int(k) for k in values["future_steps"])
        return FeatureConfig(**values)


@dataclass(frozen=True, eq=False)
class MapChunks:
    """A scene's static map cut into polyline chunks, world frame (computed once per map).

    Attributes:
        xy_m: (C, P, 2) float64 [m] chunk points, resampled uniformly along each chunk.
        kind: (C,) int64 polyline kind (lane type, ``KIND_ROAD_EDGE`` or ``KIND_OCCLUDER``).
    """

    xy_m: np.ndarray
    kind: np.ndarray


def _resample_chunks(xy: np.ndarray, chunk_m: float, points: int, closed: bool = False) -> list[np.ndarray]:
    """Chunks (P, 2) of polyline ``xy (Q, 2)``, each about ``chunk_m`` long, P points each."""
    xy = np.asarray(xy, np.float64)[:, :2]
    if closed:
        xy = np.vstack([xy, xy[:1]])
    s = arc_length_m(xy) if len(xy) else np.zeros(1)  # (Q,)
    total = float(s[-1])
    if total < 1e-6:
        return [np.repeat(xy[:1], points, axis=0)]
    count = max(math.ceil(total / chunk_m), 1)
    edges = np.linspace(0.0, total, count + 1)
    chunks = []
    for a, b in itertools.pairwise(edges):
        t = np.linspace(a, b, points)
        chunks.append(np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=1))
    return chunks


def map_chunks(road_map: RoadMap, config: FeatureConfig) -> MapChunks:
    """Lanes, road edges and occluder outlines as fixed-size polyline chunks (world frame)."""
    xy: list[np.ndarray] = []
    kind: list[int] = []
    for lane in road_map.lanes:
        parts = _resample_chunks(lane.xy_m, config.polyline_length_m, config.polyline_points)
        xy += parts
        kind += [int(lane.lane_type)] * len(parts)
    for edge in road_map.road_edges:
        parts = _resample_chunks(edge.xyz_m[:, :2], config.polyline_length_m, config.polyline_points)
        xy += parts
        kind += [KIND_ROAD_EDGE] * len(parts)
    for occluder in road_map.occluders:
        parts = _resample_chunks(occluder.polygon_m, config.polyline_length_m, config.polyline_points, closed=True)
        xy += parts
        kind += [KIND_OCCLUDER] * len(parts)
    if not xy:
        return MapChunks(np.zeros((0, config.polyline_points, 2)), np.zeros(0, np.int64))
    return MapChunks(np.stack(xy), np.asarray(kind, np.int64))


@dataclass(frozen=True, eq=False)
class StepFeatures:
    """The predictor's inputs at one planning step (float32, ego frame, scaled by ``FeatureConfig``).

    Attributes:
        fov: (R,) float32 [-] ray distance / range, rays in the order of ``FovConfig.ray_offsets_rad``.
        polylines: (L, P, POINT_DIM) float32 [-] chunk points (x, y, dx, dy); zeros where masked.
        polyline_kind: (L,) int64 kind of each chunk (0 where masked).
        polyline_mask: (L,) bool, the chunk exists.
        anchors: (N, ANCHOR_DIM) float32 [-] anchor features.
        anchor_xy_m: (N, 2) float64 [m] anchor positions, world frame (for labels and plots).
        anchor_s_m: (N,) float64 [m] anchor arc lengths along the path (non-decreasing).
    """

    fov: np.ndarray
    polylines: np.ndarray
    polyline_kind: np.ndarray
    polyline_mask: np.ndarray
    anchors: np.ndarray
    anchor_xy_m: np.ndarray
    anchor_s_m: np.ndarray


def fov_features(distance_m: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """(R,) float32 ray distances scaled to [0, 1] by the range; refuses another ray count."""
    distance = np.asarray(distance_m, np.float64)
    if distance.shape != (config.num_rays,):
        raise ValueError(f"FOV: the predictor was trained on {config.num_rays} rays, got {distance.shape}")
    return np.clip(distance / config.fov_range_m, 0.0, 1.0).astype(np.float32)


def polyline_features(chunks: MapChunks, origin_xy_m: np.ndarray, heading_rad: float,
                      config: FeatureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``max_polylines`` chunks nearest the ego within ``map_radius_m``, in its frame.

    Returns:
        polylines (L, P, POINT_DIM) float32, kind (L,) int64, mask (L,) bool.
    """
    length, points = config.max_polylines, config.polyline_points
    if chunks.xy_m.shape[0] and (kernels := compiled_kernels()) is not None:  # the same numbers, one call
        return kernels.polyline_features(np.ascontiguousarray(chunks.xy_m), chunks.kind, *_origin(origin_xy_m),
                                         math.cos(heading_rad), math.sin(heading_rad), float(config.map_radius_m),
                                         length, float(config.position_scale_m),
                                         config.position_scale_m / config.polyline_length_m, float(points - 1))
    polylines = np.zeros((length, points, POINT_DIM), np.float32)
    kind = np.zeros(length, np.int64)
    mask = np.zeros(length, bool)
    if chunks.xy_m.shape[0] == 0:
        return polylines, kind, mask
    gap = np.min(np.linalg.norm(chunks.xy_m - np.asarray(origin_xy_m)[None, None], axis=-1), axis=1)  # (C,)
    near = np.flatnonzero(gap <= config.map_radius_m)
    near = near[np.argsort(gap[near], kind="stable")][:length]
    local = to_frame(chunks.xy_m[near], origin_xy_m, heading_rad) / config.position_scale_m  # (L', P, 2)
    direction = np.diff(local, axis=1, append=local[:, -1:] + (local[:, -1:] - local[:, -2:-1]))  # (L', P, 2)
    polylines[: near.size] = np.concatenate([local, direction * (config.position_scale_m / config.polyline_length_m)
                                             * (points - 1)], axis=-1)
    kind[: near.size] = chunks.kind[near]
    mask[: near.size] = True
    return polylines, kind, mask


def _origin(origin_xy_m: np.ndarray) -> tuple[float, float]:
    """The ego's (x, y) [m] as float64 numbers (what numpy subtracts from the float64 points)."""
    origin = np.asarray(origin_xy_m, np.float64)
    return float(origin[0]), float(origin[1])


@functools.lru_cache(maxsize=8)
def _anchor_offsets(span_m: float, num_anchors: int) -> np.ndarray:
    """(N,) [m] the anchors' distances ahead, ``np.linspace(0, span_m, N)`` (computed once per config)."""
    ahead = np.linspace(0.0, span_m, num_anchors)
    ahead.flags.writeable = False
    return ahead


def anchor_features(path_xy_m: np.ndarray, path_s_m: np.ndarray, s_now_m: float, speed_mps: float,
                    origin_xy_m: np.ndarray, heading_rad: float,
                    config: FeatureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """N anchors uniform along the path from ``s_now_m`` over ``anchor_span_m`` (clipped at its end).

    Returns:
        anchors (N, ANCHOR_DIM) float32, anchor_xy_m (N, 2) float64 world, anchor_s_m (N,) float64.
    """
    path_xy = np.asarray(path_xy_m, np.float64)
    path_s = np.asarray(path_s_m, np.float64)
    ahead = _anchor_offsets(config.anchor_span_m, config.num_anchors)  # (N,) [m]
    kernels = compiled_kernels()
    if kernels is not None:  # the same numbers in two calls around numpy's arctan2, cos and sin
        s, xy, delta = kernels.anchor_points(np.ascontiguousarray(path_xy[:, :2]), np.ascontiguousarray(path_s),
                                             float(s_now_m), ahead)
        relative = np.arctan2(delta[:, 1], delta[:, 0]) - heading_rad
        anchors = kernels.anchor_rows(xy, s, float(s_now_m), np.cos(relative), np.sin(relative),
                                      *_origin(origin_xy_m), math.cos(heading_rad), math.sin(heading_rad),
                                      float(config.position_scale_m), speed_mps / config.speed_scale_mps)
        return anchors, xy, s
    s = np.clip(s_now_m + ahead, 0.0, path_s[-1])  # (N,)
    x, y = np.interp(s, path_s, path_xy[:, 0]), np.interp(s, path_s, path_xy[:, 1])
    xy = np.stack([x, y], axis=1)  # (N, 2)
    segment = np.clip(np.searchsorted(path_s, s, side="right") - 1, 0, len(path_s) - 2)
    delta = path_xy[segment + 1] - path_xy[segment]  # (N, 2)
    relative = np.arctan2(delta[:, 1], delta[:, 0]) - heading_rad
    local = to_frame(xy, origin_xy_m, heading_rad) / config.position_scale_m  # (N, 2)
    anchors = np.column_stack([local, np.cos(relative), np.sin(relative), (s - s_now_m) / config.position_scale_m,
                               np.full(s.shape, speed_mps / config.speed_scale_mps)]).astype(np.float32)
    return anchors, xy, s


def step_features(chunks: MapChunks, fov_distance_m: np.ndarray, path_xy_m: np.ndarray, path_s_m: np.ndarray,
                  s_now_m: float, speed_mps: float, ego_xy_m: np.ndarray, ego_yaw_rad: float,
                  config: FeatureConfig) -> StepFeatures:
    """Every input of the predictor at one step (see ``StepFeatures``)."""
    polylines, kind, mask = polyline_features(chunks, ego_xy_m, ego_yaw_rad, config)
    anchors, anchor_xy, anchor_s = anchor_features(path_xy_m, path_s_m, s_now_m, speed_mps, ego_xy_m,
                                                   ego_yaw_rad, config)
    return StepFeatures(fov=fov_features(fov_distance_m, config), polylines=polylines, polyline_kind=kind,
                        polyline_mask=mask, anchors=anchors, anchor_xy_m=anchor_xy, anchor_s_m=anchor_s)
