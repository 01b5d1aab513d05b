"""Inputs and labels of the Scene-Informer-style occluded-agent predictor (numpy only).

Scene Informer (Lange, Li and Kochenderfer, ICRA 2024) encodes a partially observed scene as vectors
(observed agents' histories, map polylines) and queries it with *anchors* placed in the occluded
regions that might meet the ego's planned path; per anchor it predicts whether an occluded agent is
there and where it goes. This module builds those vectors for one ego pose, the anchors, and the
training labels, and turns a corpus of logged scenes into a dataset (split by scene, cached by content
hash). The network is ``risk.scene_informer``; the planner is ``sim.planning.methods.opbp``.

Steps (numbered as in the code):

1. Region that meets the ego path (static per path and map): the points, every ``region_spacing_m``,
   of each lane that comes within ``path_corridor_m`` of the path, from ``upstream_m`` before its
   first corridor point on (through its predecessors, ``entry_lanes``), with the lane heading there.
   ``upstream_m`` is how far a phantom travels in the horizon (SRQ's v_max T = 10 m/s x 4 s).
2. Shadows: a point is in a shadow when it lies inside the sensor's range and sector and farther than
   the first hit of its ray (``scenarios.visibility`` rays, the same sensor every method gets) by more
   than ``shadow_margin_m``.
3. Anchors: the cells of a world-fixed grid (pitch ``anchor_spacing_m``; fixed so that anchors do not
   flicker on and off a lane as the ego moves) within ``lane_reach_m`` of the region and in a shadow,
   nearest the ego first, at most ``max_anchors``.
4. Inputs, in the ego frame (x forward, y left): the ego and the agents it sees now with their last
   ``history_steps`` states; lane polylines (chunks of ``polyline_points`` points every
   ``polyline_spacing_m``) with a per-point shadow flag; the anchors with their lane heading and depth
   in the shadow.
5. Labels: hidden agents are those valid now, not seen (``visibility_from_pose``) and whose centre lies
   in a shadow; an anchor is occupied when a hidden agent's centre lies within ``label_radius_m`` (the
   nearest one); its target is that agent's centre over the next 4 s (every ``future_step_s``, from
   now), relative to the anchor in the anchor's lane frame.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from scenarios.conflicts import Region, upstream_region
from scenarios.geometry import arc_length_m, resample_every, to_frame
from scenarios.model import RoadMap, Scenario
from scenarios.provenance import content_digest
from scenarios.visibility import FovConfig, agent_boxes, in_shadow, visibility_from_pose

AGENT_FEATURES = 7  # [x, y, cos yaw, sin yaw, vx, vy, valid] per history step
POLYLINE_FEATURES = 5  # [x, y, dx, dy, in shadow] per polyline point
ANCHOR_FEATURES = 6  # [x, y, cos lane, sin lane, shadow depth, 1]
VELOCITY_SCALE_MPS = 10.0  # [m/s] input scaling
DEPTH_SCALE_M = 10.0  # [m] input scaling
DATASET_VERSION = "occlusion-data/2"  # bump when features or labels change (invalidates the cache)


@dataclass(frozen=True)
class OcclusionFeatureConfig:
    """How a scene becomes predictor inputs and labels (stored in the checkpoint).

    Attributes:
        history_steps: H, past states per agent, the current one included (Scene Informer / WOMD: 11).
        max_agents: A, the ego plus the nearest visible agents.
        max_polylines: L, nearest lane chunks kept.
        polyline_points: P, points per chunk.
        polyline_spacing_m: [m] point spacing along a chunk.
        region_spacing_m: [m] resampling of the region lanes (step 1).
        path_corridor_m: [m] a lane meets the path when a point comes this close to it.
        upstream_m: [m] region extent before a lane's first corridor point (SRQ's v_max T = 10 x 4).
        lane_reach_m: [m] anchors lie this close to a region lane centre (half a 3.75 m lane).
        shadow_margin_m: [m] a point is in a shadow only this far behind its ray's first hit.
        anchor_spacing_m: [m] anchor grid pitch.
        max_anchors: N, anchors kept, nearest the ego first.
        label_radius_m: [m] an anchor is occupied by a hidden agent whose centre is this close.
        future_step_s: [s] spacing of the predicted future positions.
        future_points: F, predicted positions at 0, dt, ..., (F - 1) dt (0..4 s: 9).
        position_scale_m: [m] input scaling of positions.
    """

    history_steps: int = 11
    max_agents: int = 32
    max_polylines: int = 96
    polyline_points: int = 10
    polyline_spacing_m: float = 2.0
    region_spacing_m: float = 1.0
    path_corridor_m: float = 3.0
    upstream_m: float = 40.0
    lane_reach_m: float = 1.9
    shadow_margin_m: float = 1.0
    anchor_spacing_m: float = 2.5
    max_anchors: int = 64
    label_radius_m: float = 2.5
    future_step_s: float = 0.5
    future_points: int = 9
    position_scale_m: float = 50.0

    def __post_init__(self) -> None:
        for name in ("history_steps", "max_agents", "max_polylines", "polyline_points", "max_anchors",
                     "future_points"):
            if getattr(self, name) < 1 + (name in ("polyline_points", "future_points")):
                raise ValueError(f"OcclusionFeatureConfig.{name} too small: {getattr(self, name)}")
        for name in ("polyline_spacing_m", "region_spacing_m", "path_corridor_m", "upstream_m", "lane_reach_m",
                     "anchor_spacing_m", "label_radius_m", "future_step_s", "position_scale_m"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"OcclusionFeatureConfig.{name} must be finite and > 0, got {value}")
        if self.shadow_margin_m < 0:
            raise ValueError(f"OcclusionFeatureConfig.shadow_margin_m must be >= 0, got {self.shadow_margin_m}")

    @property
    def future_times_s(self) -> np.ndarray:
        """(F,) float64 [s] times of the predicted positions after now (0 first)."""
        return self.future_step_s * np.arange(self.future_points)

    @property
    def horizon_s(self) -> float:
        return self.future_step_s * (self.future_points - 1)


@dataclass(frozen=True, eq=False)
class AgentHistory:
    """The ego and the agents it sees now, over the last H steps, world frame (row 0 is the ego).

    Attributes:
        xy_m: (A, H, 2) float64 [m] box centres, oldest first.
        yaw_rad: (A, H) float64 [rad].
        vel_mps: (A, H, 2) float64 [m/s].
        valid: (A, H) bool (the last column is now, True for every row).
    """

    xy_m: np.ndarray
    yaw_rad: np.ndarray
    vel_mps: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        a, h = np.shape(self.valid)
        for name, shape in (("xy_m", (a, h, 2)), ("yaw_rad", (a, h)), ("vel_mps", (a, h, 2))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"AgentHistory.{name}: expected {shape}, got {np.shape(getattr(self, name))}")


@dataclass(frozen=True, eq=False)
class SceneFeatures:
    """Predictor inputs at one ego pose (step 4), padded; float32 features in the ego frame.

    Attributes:
        agents: (A, H, 7) float32 [x/s, y/s, cos yaw, sin yaw, vx/10, vy/10, valid].
        agent_mask: (A,) bool, real rows.
        polylines: (L, P, 5) float32 [x/s, y/s, dx, dy, in shadow].
        polyline_mask: (L,) bool.
        anchors: (N, 6) float32 [x/s, y/s, cos lane, sin lane, depth/10, 1].
        anchor_mask: (N,) bool.
        anchor_xy_m: (N, 2) float64 [m] anchor positions, ego frame.
        anchor_heading_rad: (N,) float64 [rad] lane heading at the anchors, ego frame.
    """

    agents: np.ndarray
    agent_mask: np.ndarray
    polylines: np.ndarray
    polyline_mask: np.ndarray
    anchors: np.ndarray
    anchor_mask: np.ndarray
    anchor_xy_m: np.ndarray
    anchor_heading_rad: np.ndarray

    @property
    def num_anchors(self) -> int:
        return int(self.anchor_mask.sum())


@dataclass(frozen=True, eq=False)
class AnchorLabels:
    """Step 5: per anchor, whether a hidden agent is there and where it goes.

    Attributes:
        occupied: (N,) bool.
        future_xy_m: (N, F, 2) float32 [m] the agent's centre relative to the anchor, anchor-lane frame.
        future_valid: (N, F) bool.
    """

    occupied: np.ndarray
    future_xy_m: np.ndarray
    future_valid: np.ndarray


def find_region(path_xy_m: np.ndarray, road_map: RoadMap, config: OcclusionFeatureConfig) -> Region:
    """Step 1: the upstream region of the path (``scenarios.conflicts.upstream_region``) at the config's spacing,
    corridor and upstream extent."""
    return upstream_region(path_xy_m, road_map, config.region_spacing_m, config.path_corridor_m, config.upstream_m)


@dataclass(frozen=True)
class LaneChunks:
    """A map's lanes cut into the predictor's polylines (world frame), padded.

    Attributes:
        xy_m: (C, P, 2) float64 [m] points, NaN past a chunk's length.
        lengths: (C,) int points of each chunk (2..P), in map order.
    """

    xy_m: np.ndarray
    lengths: np.ndarray


_LANE_CHUNKS: dict[tuple[int, float, int], tuple[RoadMap, LaneChunks]] = {}
_LANE_CHUNKS_KEPT = 8  # maps: an episode plans on one; a dataset build walks them one by one


def lane_chunks(road_map: RoadMap, config: OcclusionFeatureConfig) -> LaneChunks:
    """Step 4b's lane pieces: each lane resampled every ``polyline_spacing_m`` and cut into pieces of at most
    ``polyline_points`` points that share their end points. They depend on the map alone, so they are kept for the
    last few maps (by identity; the entry holds the map, so its id is not reused while kept)."""
    key = (id(road_map), float(config.polyline_spacing_m), int(config.polyline_points))
    kept = _LANE_CHUNKS.get(key)
    if kept is not None and kept[0] is road_map:
        return kept[1]
    pieces = []
    for lane in road_map.lanes:
        if lane.xy_m.shape[0] < 2:
            continue
        dense = resample_every(lane.xy_m[:, :2], config.polyline_spacing_m)
        for lo in range(0, max(dense.shape[0] - 1, 1), config.polyline_points - 1):
            piece = dense[lo: lo + config.polyline_points]
            if piece.shape[0] >= 2:
                pieces.append(piece)
    xy = np.full((len(pieces), config.polyline_points, 2), np.nan)
    for i, piece in enumerate(pieces):
        xy[i, : piece.shape[0]] = piece
    chunks = LaneChunks(xy, np.array([p.shape[0] for p in pieces], np.int64))
    if len(_LANE_CHUNKS) >= _LANE_CHUNKS_KEPT:
        _LANE_CHUNKS.pop(next(iter(_LANE_CHUNKS)))
    _LANE_CHUNKS[key] = (road_map, chunks)
    return chunks


def scene_features(origin_xy_m: np.ndarray, heading_rad: float, history: AgentHistory, road_map: RoadMap,
                   region: Region, angles_rad: np.ndarray, distance_m: np.ndarray, fov: FovConfig,
                   config: OcclusionFeatureConfig) -> SceneFeatures:
    """Steps 2-4: the predictor's inputs at one ego pose (origin, heading) given what it sees."""
    from scipy.spatial import cKDTree

    origin = np.asarray(origin_xy_m, np.float64)
    scale = config.position_scale_m
    a_max, h = config.max_agents, config.history_steps

    # Step 4a: agents (row 0 the ego), the nearest first.
    if history.valid.shape[1] != h:
        raise ValueError(f"scene_features: history has {history.valid.shape[1]} steps, the config {h}")
    order = np.argsort(np.hypot(*(history.xy_m[:, -1] - origin).T), kind="stable")[:a_max]  # ego (0 m) first
    agents = np.zeros((a_max, h, AGENT_FEATURES), np.float32)
    xy = to_frame(history.xy_m[order], origin, heading_rad)  # (A', H, 2)
    yaw = history.yaw_rad[order] - heading_rad  # (A', H)
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    vel = history.vel_mps[order]
    vel = np.stack([c * vel[..., 0] + s * vel[..., 1], -s * vel[..., 0] + c * vel[..., 1]], axis=-1)  # (A', H, 2)
    valid = history.valid[order]
    rows = np.concatenate([xy / scale, np.cos(yaw)[..., None], np.sin(yaw)[..., None], vel / VELOCITY_SCALE_MPS,
                           np.ones_like(yaw)[..., None]], axis=-1)  # (A', H, 7)
    agents[: len(order)] = np.where(valid[..., None], rows, 0.0)
    agent_mask = np.zeros(a_max, bool)
    agent_mask[: len(order)] = True

    # Step 4b: lane chunks with their shadow flags, the nearest first (ties: map order).
    chunks = lane_chunks(road_map, config)
    gap = np.hypot(chunks.xy_m[..., 0] - origin[0], chunks.xy_m[..., 1] - origin[1])  # (C, P) NaN past a chunk
    nearest_m = np.nanmin(gap, axis=1) if len(chunks.lengths) else np.zeros(0)  # (C,)
    reach = np.flatnonzero(nearest_m <= fov.range_m + config.polyline_points * config.polyline_spacing_m)
    chosen = reach[np.argsort(nearest_m[reach], kind="stable")][: config.max_polylines]
    polylines = np.zeros((config.max_polylines, config.polyline_points, POLYLINE_FEATURES), np.float32)
    polyline_mask = np.zeros(config.max_polylines, bool)
    if chosen.shape[0]:
        lengths = chunks.lengths[chosen]
        points = np.concatenate([chunks.xy_m[i, :m] for i, m in zip(chosen, lengths, strict=True)])  # (sum P', 2)
        shadow_all, _ = in_shadow(points, origin, heading_rad, angles_rad, distance_m, fov, config.shadow_margin_m)
        local_all = to_frame(points, origin, heading_rad)  # elementwise, so one call equals one per chunk
        for row, (lo, m) in enumerate(zip(np.cumsum(lengths) - lengths, lengths, strict=True)):
            local, shadow = local_all[lo: lo + m], shadow_all[lo: lo + m]  # (P', 2), (P',)
            direction = np.diff(local, axis=0, append=local[-1:] + (local[-1:] - local[-2:-1]))
            direction /= np.maximum(np.hypot(*direction.T), 1e-9)[:, None]
            polylines[row, :m] = np.column_stack([local / scale, direction, shadow])
        polyline_mask[: chosen.shape[0]] = True

    # Steps 2-3: anchors in the shadowed part of the region.
    n = config.max_anchors
    anchors = np.zeros((n, ANCHOR_FEATURES), np.float32)
    anchor_mask = np.zeros(n, bool)
    anchor_xy = np.zeros((n, 2))
    anchor_heading = np.zeros(n)
    if region.xy_m.shape[0]:
        # A world-fixed lattice (multiples of the pitch): anchors stay put while the ego moves.
        pitch = config.anchor_spacing_m
        lo = np.ceil((origin - fov.range_m) / pitch) * pitch
        gx, gy = np.meshgrid(np.arange(lo[0], origin[0] + fov.range_m, pitch),
                             np.arange(lo[1], origin[1] + fov.range_m, pitch), indexing="ij")
        grid_world = np.column_stack([gx.ravel(), gy.ravel()])  # (G, 2) world frame
        grid_local = to_frame(grid_world, origin, heading_rad)  # (G, 2) ego frame
        gap, nearest = cKDTree(region.xy_m).query(grid_world, distance_upper_bound=config.lane_reach_m)
        on_region = np.isfinite(gap)
        shadow, depth = in_shadow(grid_world, origin, heading_rad, angles_rad, distance_m, fov,
                                  config.shadow_margin_m)
        cells = np.flatnonzero(on_region & shadow)
        cells = cells[np.argsort(np.hypot(*grid_local[cells].T), kind="stable")][:n]
        k = cells.shape[0]
        anchor_xy[:k] = grid_local[cells]
        anchor_heading[:k] = np.mod(region.heading_rad[nearest[cells]] - heading_rad + math.pi, 2 * math.pi) - math.pi
        anchors[:k] = np.column_stack([anchor_xy[:k] / scale, np.cos(anchor_heading[:k]), np.sin(anchor_heading[:k]),
                                       depth[cells] / DEPTH_SCALE_M, np.ones(k)])
        anchor_mask[:k] = True
    return SceneFeatures(agents, agent_mask, polylines, polyline_mask, anchors, anchor_mask, anchor_xy, anchor_heading)


def anchor_labels(features: SceneFeatures, origin_xy_m: np.ndarray, heading_rad: float, hidden_future_xy_m: np.ndarray,
                  hidden_future_valid: np.ndarray, config: OcclusionFeatureConfig) -> AnchorLabels:
    """Step 5: occupancy and targets from the hidden agents' futures.

    Args:
        features: the inputs at this pose (anchors).
        origin_xy_m, heading_rad: the ego pose (the frame of the anchors).
        hidden_future_xy_m: (Z, F, 2) float64 [m] world centres of the hidden agents at the future
            times (index 0: now).
        hidden_future_valid: (Z, F) bool.
        config: the feature config.
    """
    n, f = config.max_anchors, config.future_points
    occupied = np.zeros(n, bool)
    future = np.zeros((n, f, 2), np.float32)
    future_valid = np.zeros((n, f), bool)
    if hidden_future_xy_m.shape[0] == 0 or not features.anchor_mask.any():
        return AnchorLabels(occupied, future, future_valid)
    local = to_frame(hidden_future_xy_m, origin_xy_m, heading_rad)  # (Z, F, 2) ego frame
    k = features.num_anchors
    gap = np.hypot(*(features.anchor_xy_m[:k, None, :] - local[None, :, 0, :]).transpose(2, 0, 1))  # (k, Z)
    nearest = np.argmin(gap, axis=1)  # (k,)
    hit = gap[np.arange(k), nearest] <= config.label_radius_m
    occupied[:k] = hit
    for i in np.flatnonzero(hit):
        rel = local[nearest[i]] - features.anchor_xy_m[i]  # (F, 2)
        c, s = math.cos(features.anchor_heading_rad[i]), math.sin(features.anchor_heading_rad[i])
        future[i] = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]])
        future_valid[i] = hidden_future_valid[nearest[i]]
    return AnchorLabels(occupied, future, future_valid)


def anchor_to_ego_frame(features: SceneFeatures, anchor_frame_xy_m: np.ndarray) -> np.ndarray:
    """(N', ..., 2) positions in the lane frames of the first N' anchors -> the ego frame (inverse of step 5)."""
    n, extra = anchor_frame_xy_m.shape[0], (1,) * (anchor_frame_xy_m.ndim - 2)
    c = np.cos(features.anchor_heading_rad[:n]).reshape((n,) + extra)
    s = np.sin(features.anchor_heading_rad[:n]).reshape(c.shape)
    x, y = anchor_frame_xy_m[..., 0], anchor_frame_xy_m[..., 1]
    base = features.anchor_xy_m[:n].reshape((n,) + extra + (2,))
    return np.stack([c * x - s * y, s * x + c * y], axis=-1) + base


def interpolation_matrix(times_s: np.ndarray, knots_s: np.ndarray) -> np.ndarray:
    """(K, F) weights W with ``W @ y(knots)`` = y linearly interpolated at ``times_s`` (held past the ends)."""
    t = np.clip(np.asarray(times_s, np.float64), knots_s[0], knots_s[-1])
    right = np.clip(np.searchsorted(knots_s, t, side="right"), 1, len(knots_s) - 1)  # (K,)
    left = right - 1
    frac = (t - knots_s[left]) / (knots_s[right] - knots_s[left])
    w = np.zeros((t.shape[0], knots_s.shape[0]))
    w[np.arange(t.shape[0]), left] = 1 - frac
    w[np.arange(t.shape[0]), right] += frac
    return w


# --------------------------------------------------------------------------------------------
# Dataset from logged scenes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OcclusionDatasetConfig:
    """Which samples a corpus of logged scenes gives.

    Attributes:
        features: the feature config.
        fov: the sensor model (the run's default).
        current_steps: the scene steps used as "now" (each needs H - 1 steps before and 4 s after).
        egos_per_scene: the stored ego plus up to this many - 1 other vehicles (moving, valid throughout)
            as egos, for more samples.
        min_path_m: [m] an ego must travel at least this far over the rest of the scene.
        val_fraction: share of scenes held out (by a hash of the scene id).
        seed: picks the extra egos.
    """

    features: OcclusionFeatureConfig = field(default_factory=OcclusionFeatureConfig)
    fov: FovConfig = field(default_factory=FovConfig)
    current_steps: tuple[int, ...] = tuple(range(10, 51, 5))
    egos_per_scene: int = 4
    min_path_m: float = 10.0
    val_fraction: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"OcclusionDatasetConfig.val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.egos_per_scene < 1:
            raise ValueError(f"OcclusionDatasetConfig.egos_per_scene must be >= 1, got {self.egos_per_scene}")
        if not self.current_steps or min(self.current_steps) < self.features.history_steps - 1:
            raise ValueError(f"OcclusionDatasetConfig.current_steps {self.current_steps}: each needs "
                             f"{self.features.history_steps - 1} steps of history")

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


ARRAY_NAMES = ("agents", "agent_mask", "polylines", "polyline_mask", "anchors", "anchor_mask", "occupied",
               "future_xy_m", "future_valid")


@dataclass(frozen=True, eq=False)
class Dataset:
    """Stacked samples (B = number of samples) and the scene each came from.

    Attributes:
        arrays: name -> (B, ...) array, names ``ARRAY_NAMES`` (the ``SceneFeatures`` inputs and the
            ``AnchorLabels``).
        scene_ids: (B,) str.
        split: (B,) str, "train" or "val".
        content_hash: hash of the scenes' content, the config and ``DATASET_VERSION``.
    """

    arrays: dict[str, np.ndarray]
    scene_ids: np.ndarray
    split: np.ndarray
    content_hash: str

    @property
    def num_samples(self) -> int:
        return int(self.scene_ids.shape[0])

    def subset(self, split: str) -> Dataset:
        keep = self.split == split
        return Dataset({k: v[keep] for k, v in self.arrays.items()}, self.scene_ids[keep], self.split[keep],
                       self.content_hash)


def scene_split(scenario_id: str, val_fraction: float) -> str:
    """"val" for a stable ``val_fraction`` share of scene ids (by hash), else "train"."""
    bucket = int(hashlib.sha256(scenario_id.encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    return "val" if bucket < val_fraction else "train"


def _egos(scenario: Scenario, config: OcclusionDatasetConfig) -> list[int]:
    """The stored ego first, then up to ``egos_per_scene - 1`` moving vehicles valid over the used steps."""
    tracks = scenario.tracks
    meta = scenario.metadata.get("selection") or {}
    first = [int(np.flatnonzero(tracks.ids == int(meta["ego_id"]))[0])] if "ego_id" in meta else [scenario.sdc_index]
    lo = min(config.current_steps) - config.features.history_steps + 1
    hi = min(max(config.current_steps) + 1, tracks.num_steps)
    moving = [a for a in range(tracks.num_agents) if a not in first and tracks.valid[a, lo:hi].all()
              and np.hypot(*(tracks.xy_m[a, hi - 1] - tracks.xy_m[a, lo])) >= config.min_path_m]
    rng = np.random.default_rng([config.seed, int(content_digest(scenario)[:8], 16)])
    extra = list(rng.permutation(moving)[: config.egos_per_scene - 1]) if moving else []
    return first + [int(a) for a in extra]


def history_from_track(scenario: Scenario, rows: Sequence[int], step: int, history_steps: int) -> AgentHistory:
    """The logged last ``history_steps`` states of tracks ``rows`` up to ``step`` (invalid before the scene)."""
    window = np.arange(step - history_steps + 1, step + 1)  # (H,)
    inside = window >= 0
    use = np.clip(window, 0, None)
    tracks = scenario.tracks
    rows = np.asarray(rows, np.int64)
    return AgentHistory(xy_m=tracks.xy_m[rows][:, use], yaw_rad=tracks.yaw_rad[rows][:, use],
                        vel_mps=tracks.vel_mps[rows][:, use], valid=tracks.valid[rows][:, use] & inside[None])


def scene_samples(scenario: Scenario, config: OcclusionDatasetConfig) -> list[tuple[SceneFeatures, AnchorLabels]]:
    """Every (ego, current step) sample of one logged scene."""
    fcfg = config.features
    tracks = scenario.tracks
    stride = max(round(fcfg.future_step_s / scenario.dt_s), 1)
    samples = []
    for ego in _egos(scenario, config):
        for step in config.current_steps:
            if step + stride * (fcfg.future_points - 1) >= tracks.num_steps or not tracks.valid[ego, step]:
                continue
            future = tracks.xy_m[ego, step:][tracks.valid[ego, step:]]
            if future.shape[0] < 2 or arc_length_m(future)[-1] < config.min_path_m:
                continue
            boxes = agent_boxes(scenario, step)
            origin, heading = boxes[ego, :2], float(boxes[ego, 2])
            seen = visibility_from_pose(origin, heading, boxes, tracks.valid[:, step], scenario.road_map.occluders,
                                        config.fov, ego_index=ego)
            region = find_region(future, scenario.road_map, fcfg)
            visible = [ego] + [int(a) for a in np.flatnonzero(seen.visible)]
            history = history_from_track(scenario, visible, step, fcfg.history_steps)
            features = scene_features(origin, heading, history, scenario.road_map, region, seen.angles_rad,
                                      seen.ray_distance_m, config.fov, fcfg)
            candidates = np.flatnonzero(tracks.valid[:, step] & ~seen.visible)
            candidates = candidates[candidates != ego]
            shadow, _ = in_shadow(tracks.xy_m[candidates, step], origin, heading, seen.angles_rad,
                                  seen.ray_distance_m, config.fov, 0.0)
            hidden = candidates[shadow]
            times = step + stride * np.arange(fcfg.future_points)  # (F,)
            labels = anchor_labels(features, origin, heading, tracks.xy_m[hidden][:, times],
                                   tracks.valid[hidden][:, times], fcfg)
            samples.append((features, labels))
    return samples


def build_dataset(scenes: Iterable[Scenario], config: OcclusionDatasetConfig,
                  cache_dir: str | os.PathLike[str] | None = None,
                  progress: bool = False) -> Dataset:
    """The samples of ``scenes`` (split by scene), cached under ``cache_dir`` by content hash.

    The cache key hashes every scene's content (``scenarios.provenance.content_digest``), the config and
    ``DATASET_VERSION``: the same scenes and config load the same file; any change rebuilds.
    """
    scenes = list(scenes)
    digest = hashlib.sha256((DATASET_VERSION + json.dumps(config.to_dict(), sort_keys=True)).encode())
    for scenario in scenes:
        digest.update(content_digest(scenario).encode())
    key = digest.hexdigest()[:16]
    path = Path(cache_dir) / f"occlusion-{key}.npz" if cache_dir is not None else None
    if path is not None and path.is_file():
        with np.load(path, allow_pickle=False) as stored:
            return Dataset({k: stored[k] for k in ARRAY_NAMES}, stored["scene_ids"], stored["split"], key)
    from tqdm import tqdm

    parts: dict[str, list[np.ndarray]] = {k: [] for k in ARRAY_NAMES}
    ids, splits = [], []
    for scenario in tqdm(scenes, desc="occlusion samples", unit="scene", disable=not progress):
        split = scene_split(scenario.scenario_id, config.val_fraction)
        for features, labels in scene_samples(scenario, config):
            for name in ARRAY_NAMES:
                parts[name].append(getattr(features, name) if hasattr(features, name) else getattr(labels, name))
            ids.append(scenario.scenario_id)
            splits.append(split)
    if not ids:
        raise ValueError("build_dataset: the scenes gave no sample (too short, or no ego moves)")
    dataset = Dataset({k: np.stack(v) for k, v in parts.items()}, np.array(ids), np.array(splits), key)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
        np.savez_compressed(tmp, scene_ids=dataset.scene_ids, split=dataset.split, **dataset.arrays)
        os.replace(tmp, path)
    return dataset
