"""The risk predictor's training set: lane anchors along the ego's path with their risk labels.

Paper, Implementation Details (Risk Prediction Network Training): "The training set is constructed by
uniformly sampling 20 anchor points along the ego vehicle trajectories ... and caching the
corresponding risk values derived from the risk modeling at these anchors."

Per scene and ego step t (every ``step_stride``-th of the first ``plan_steps`` steps where the ego is
logged), one sample:

1. the ego's pose, speed and arc length along its logged path (the open loop's reference path);
2. its FOV rays from that pose against the other agents' logged boxes and the map's occluders;
3. the map chunks near it, in its frame (``risk.features``);
4. ``num_anchors`` anchors uniform along its path ahead;
5. the sample's own label field (``scene_label_field``): the window t .. t + ``label_horizon_steps``;
   every other agent's futures from t on and, for ``augmented`` data, hidden agents sampled in the
   blind zones of *this* sample's view at t (``DatasetConfig.hidden``), with their generated futures; the
   collision term against the ego's logged path from t on (``risk.labels.window_label_field``).
   Labels: the static field at each anchor (one risk per anchor, the paper's y_risk), or with
   ``FeatureConfig.field_kind = "time"`` the window's slice of each ``future_steps`` step (masked
   where it lies beyond the scene).

Two kinds of data (``DATA_KINDS``):

- ``raw``: each logged agent's logged future only (S = 1), no hidden agents. Trains O-Risk.
- ``augmented``: each logged agent's weighted futures (logged, constant velocity, lane following;
  ``risk.labels.FutureConfig``) plus the generated hidden agents. Trains Ours.

A dataset is cached under a content hash of its scenes, the hidden-agent generator (name and
checkpoint digest), the label and feature configs and the feature code version; train and validation
are split by scene, never by step.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from risk.features import FEATURES_VERSION, FeatureConfig, map_chunks, step_features
from risk.labels import FutureConfig, HiddenAgentBatch, LabelConfig, model_futures, window_label_field
from scenarios.geometry import arc_length_m, project_near_s, thin_polyline
from scenarios.hidden import HiddenAgentConfig, sample_initial_states
from scenarios.model import ObjectType, Scenario
from scenarios.provenance import cache_path, encoding_digest
from scenarios.selection import choose_ego, stored_choice
from scenarios.visibility import FovConfig, agent_boxes, visibility_from_pose

DATA_KINDS = ("raw", "augmented")
DATASET_FORMAT = 2
DEFAULT_DIFFUSION_CHECKPOINT = (Path(__file__).resolve().parents[1] / "scenarios" / "checkpoints"
                                / "diffusion_default.pt")
"""The shipped generator checkpoint (``scenarios.diffusion.DEFAULT_CHECKPOINT``, without importing torch)."""

RAW_LABELS = LabelConfig(futures=FutureConfig(modes=("log",), mode_weights=(1.0,)))
"""The raw labels: logged futures only (what a risk model learns from the logs alone)."""


def label_config_for(kind: str, field_kind: str = "static") -> LabelConfig:
    """The label config of a data kind (``raw``: logged futures; ``augmented``: the default several
    futures), of the field kind ``field_kind`` (``static``, the paper's, or ``time``)."""
    if kind == "raw":
        return dataclasses.replace(RAW_LABELS, field_kind=field_kind)
    if kind == "augmented":
        return LabelConfig(field_kind=field_kind)
    raise ValueError(f"data kind {kind!r}: expected one of {DATA_KINDS}")


# --------------------------------------------------------------------------------------------
# Hidden agents of the augmented data
# --------------------------------------------------------------------------------------------


LABEL_HIDDEN = HiddenAgentConfig(generator="diffusion", num_agents=12, futures=3)
"""The hidden agents of the augmented labels by default: the paper's guided diffusion generator, 3 futures
each, placed by the blind-zone sampler at the class defaults (the paper's 8 s horizon), 12 drawn per sample
view and the first ``DatasetConfig.hidden_per_sample`` kept. The generators: ``diffusion``
(``scenarios.diffusion``), ``rule`` (constant velocity), or ``occluded_lane`` (constant velocity and lane
following, ``risk.labels.model_futures``; needs no torch)."""

LABEL_GENERATORS = ("occluded_lane", "rule", "diffusion")

# Fields the occluded_lane sampler had before it drew from the shared initial states (its own segment length
# and a speed law of the lane's limit). They stay in the hash of the other generators' data, so data built
# before they went (the shipped nets' data hashes) keeps its key; occluded_lane data changed, and its key too.
_RETIRED_HIDDEN_FIELDS = {"min_segment_m": 5.0, "speed_fraction": (0.5, 1.0), "default_speed_mps": 11.2}


def _initial_states(scenario: Scenario, ego_index: int, step: int, config: DatasetConfig,
                    rng: np.random.Generator) -> tuple[Any, ...]:
    """The sample's hidden agents' initial states: the first ``hidden_per_sample`` of the blind-zone sampler's
    draws, hidden from the sample's own view."""
    if step >= scenario.num_steps or not scenario.tracks.valid[ego_index, step]:
        return ()
    return sample_initial_states(scenario, ego_index, step, config.hidden, rng,
                                 fov=config.fov)[: config.hidden_per_sample]


def occluded_lane_agents(scenario: Scenario, ego_index: int, step: int, config: DatasetConfig,
                         rng: np.random.Generator, num_steps: int) -> HiddenAgentBatch | None:
    """Hidden vehicles in the blind zones at ``step`` (``_initial_states``) with model futures over the window
    of ``num_steps`` steps from ``step`` on: constant velocity and lane following, weighted 0.5 each
    (``risk.labels.model_futures``)."""
    states = _initial_states(scenario, ego_index, step, config, rng)
    if not states:
        return None
    from risk.labels import WeightedFutures

    model_config = FutureConfig(modes=("constant_velocity", "lane_following"), mode_weights=(0.5, 0.5))
    elapsed = scenario.dt_s * np.arange(num_steps)
    futures = [model_futures(state.xy_m[None], np.array([state.yaw_rad]),
                             state.speed_mps * np.array([[math.cos(state.yaw_rad), math.sin(state.yaw_rad)]]),
                             np.array([int(ObjectType.VEHICLE)]), scenario.road_map, elapsed, model_config)
               for state in states]
    return HiddenAgentBatch(np.array([state.xy_m for state in states]),
                            np.array([state.yaw_rad for state in states]),
                            np.array([state.speed_mps for state in states]), WeightedFutures.concatenate(*futures),
                            source="occluded_lane")


HiddenSampler = Callable[[Scenario, int, int, "DatasetConfig", np.random.Generator, int], "HiddenAgentBatch | None"]
"""(scene, ego index, step, dataset config, rng, window steps) -> the sample's hidden agents, or None."""


@functools.lru_cache(maxsize=4)
def _cached_generator(name: str, checkpoint: str, fov: FovConfig) -> Any:
    """One generator per (name, checkpoint, sensor) and process: a diffusion checkpoint loads once."""
    from scenarios.generators import make_hidden_generator

    return make_hidden_generator(name, fov, checkpoint)


def _generator_sampler(name: str) -> HiddenSampler:
    """A sampler from ``scenarios.generators`` (``rule``: constant velocity; ``diffusion``: the paper's):
    the sample's initial states (``_initial_states``), then ``hidden.futures`` futures each from the generator,
    converted to label agents over the sample's window."""
    from risk.labels import hidden_agents_from_generated

    def sample(scenario: Scenario, ego_index: int, step: int, config: DatasetConfig, rng: np.random.Generator,
               num_steps: int) -> HiddenAgentBatch | None:
        states = _initial_states(scenario, ego_index, step, config, rng)
        if not states:
            return None
        generator = _cached_generator(name, config.hidden.checkpoint, config.fov)
        agents = generator.generate(scenario, ego_index, states, config.hidden.futures, rng)
        return hidden_agents_from_generated(agents, step, num_steps)

    return sample


def hidden_sampler(name: str) -> HiddenSampler:
    """The hidden-agent sampler ``name``; unknown names raise ValueError."""
    if name == "occluded_lane":
        return occluded_lane_agents
    if name in ("rule", "diffusion"):
        return _generator_sampler(name)
    raise ValueError(f"unknown hidden-agent generator {name!r}; known: {', '.join(LABEL_GENERATORS)}")


# --------------------------------------------------------------------------------------------
# Config and hash
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetConfig:
    """What a risk dataset holds.

    Attributes:
        kind: ``raw`` or ``augmented`` (``DATA_KINDS``).
        features: the predictor's inputs and outputs.
        hidden: the hidden agents (``augmented`` only; ``LABEL_HIDDEN``'s fields by default).
        hidden_per_sample: hidden agents per training sample: the first this many of ``hidden``'s draws
            (fewer where little is occluded). Earlier data pooled the agents of the views at steps 0/20/40/60
            into every sample's label, so a label could hold agents where that sample's own FOV saw empty road.
        fov: the sensor model of the rays (ray count and range must match ``features``).
        plan_steps: ego steps per scene (the open loop's 80).
        step_stride: every this many of them becomes a sample (consecutive steps are near copies).
        path_extension_m: [m] the reference path's straight extension (the open loop's 30 m).
        val_fraction: share of scenes held out for validation (by scene).
        seed: seeds the hidden agents and the split.
    """

    kind: str = "raw"
    features: FeatureConfig = field(default_factory=FeatureConfig)
    hidden: HiddenAgentConfig = LABEL_HIDDEN
    hidden_per_sample: int = 4
    fov: FovConfig = field(default_factory=FovConfig)
    plan_steps: int = 80
    step_stride: int = 2
    path_extension_m: float = 30.0
    val_fraction: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in DATA_KINDS:
            raise ValueError(f"DatasetConfig.kind: expected one of {DATA_KINDS}, got {self.kind!r}")
        if (self.fov.num_rays != self.features.num_rays or abs(self.fov.range_m - self.features.fov_range_m) > 1e-9
                or abs(self.fov.fov_rad - self.features.fov_rad) > 1e-9):
            raise ValueError(f"DatasetConfig: the FOV has {self.fov.num_rays} rays of {self.fov.range_m} m, the "
                             f"features expect {self.features.num_rays} of {self.features.fov_range_m} m")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"DatasetConfig.val_fraction: expected [0, 1), got {self.val_fraction}")
        if self.plan_steps < 1 or self.step_stride < 1:
            raise ValueError(f"DatasetConfig: plan_steps and step_stride must be >= 1, got {self.plan_steps}, "
                             f"{self.step_stride}")
        if not isinstance(self.hidden, HiddenAgentConfig) or self.hidden.generator not in LABEL_GENERATORS:
            raise ValueError(f"DatasetConfig.hidden: expected a HiddenAgentConfig of a label generator "
                             f"({', '.join(LABEL_GENERATORS)}), got {self.hidden!r}")
        if self.hidden.horizon_s is None:
            raise ValueError("DatasetConfig.hidden.horizon_s: a label's hidden agents need a horizon, got None")
        if isinstance(self.hidden_per_sample, bool) or not isinstance(self.hidden_per_sample, int) \
                or self.hidden_per_sample < 0:
            raise ValueError(f"DatasetConfig.hidden_per_sample: expected an int >= 0, got {self.hidden_per_sample!r}")

    @property
    def labels(self) -> LabelConfig:
        return label_config_for(self.kind, self.features.field_kind)

    def _hidden_description(self) -> dict[str, Any]:
        """The hidden agents' part of ``describe``: the four fields the labels' own config had before the hidden
        agents had one config (``per_step`` is ``hidden_per_sample``), and under ``sampler`` every other field
        that differs from ``LABEL_HIDDEN`` (absent when none does: the data built so far was sampled at those
        values, and keeps its key). ``sampler`` is its own table so that no field meets a retired key of
        ``_RETIRED_HIDDEN_FIELDS`` (``min_segment_m`` is both)."""
        hidden, default = dataclasses.asdict(self.hidden), dataclasses.asdict(LABEL_HIDDEN)
        described: dict[str, Any] = {"generator": self.hidden.generator, "per_step": self.hidden_per_sample,
                                     "checkpoint": self.hidden.checkpoint, "futures": self.hidden.futures}
        sampler = {name: value for name, value in hidden.items() if name not in described and value != default[name]}
        if sampler:
            described["sampler"] = sampler
        return described

    def describe(self) -> dict[str, Any]:
        """Everything that changes the data, as JSON-ready values (hashed)."""
        hidden = self._hidden_description() if self.kind == "augmented" else None
        if hidden is not None and self.hidden.generator != "occluded_lane":
            hidden.update(_RETIRED_HIDDEN_FIELDS)
        elif hidden is not None:
            hidden["initial_states"] = "scenarios.hidden.sample_initial_states"
        if hidden is not None and self.hidden.checkpoint:
            hidden["checkpoint"] = _file_digest(self.hidden.checkpoint)
        elif hidden is not None and self.hidden.generator == "diffusion" and DEFAULT_DIFFUSION_CHECKPOINT.is_file():
            hidden["checkpoint"] = _file_digest(str(DEFAULT_DIFFUSION_CHECKPOINT))  # the shipped generator
        return {"format": DATASET_FORMAT, "features_version": FEATURES_VERSION, "kind": self.kind,
                "features": self.features.to_dict(), "hidden": hidden, "fov": dataclasses.asdict(self.fov),
                "labels": repr(self.labels), "plan_steps": self.plan_steps, "step_stride": self.step_stride,
                "path_extension_m": self.path_extension_m, "val_fraction": self.val_fraction, "seed": self.seed}


def _file_digest(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def dataset_hash(scene_digests: Sequence[str], config: DatasetConfig) -> str:
    """The cache key: the scenes (in order), the generator and every config that changes the data."""
    text = json.dumps({"scenes": list(scene_digests), "config": config.describe()}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RiskDataset:
    """Samples (one per scene and ego step) with inputs and masked multi-step anchor labels.

    Attributes:
        fov: (B, R) float32 scaled ray distances.
        polylines: (B, L, P, POINT_DIM) float32; polyline_kind (B, L) int64; polyline_mask (B, L) bool.
        anchors: (B, N, ANCHOR_DIM) float32.
        labels: (B, N, F) float32 [-] risk in [0, 1]; label_mask (B, N, F) bool.
        scene: (B,) int64 index into ``scene_ids``; step (B,) int64 scene step.
        scene_ids: the scenes, in order; ``val_scenes`` (V,) int64 the held-out scene indices.
        config: what built it; ``hash`` its cache key.
    """

    fov: np.ndarray
    polylines: np.ndarray
    polyline_kind: np.ndarray
    polyline_mask: np.ndarray
    anchors: np.ndarray
    labels: np.ndarray
    label_mask: np.ndarray
    scene: np.ndarray
    step: np.ndarray
    scene_ids: tuple[str, ...]
    val_scenes: np.ndarray
    config: DatasetConfig
    hash: str

    ARRAYS = ("fov", "polylines", "polyline_kind", "polyline_mask", "anchors", "labels", "label_mask", "scene",
              "step", "val_scenes")

    def __post_init__(self) -> None:
        b = self.fov.shape[0]
        for name in self.ARRAYS[1:-1]:
            if getattr(self, name).shape[0] != b:
                raise ValueError(f"RiskDataset.{name}: {getattr(self, name).shape[0]} samples, fov has {b}")
        if self.labels.shape != self.label_mask.shape:
            raise ValueError(f"RiskDataset: labels {self.labels.shape} and mask {self.label_mask.shape} differ")

    @property
    def num_samples(self) -> int:
        return int(self.fov.shape[0])

    def split_indices(self) -> tuple[np.ndarray, np.ndarray]:
        """(train, validation) sample indices; a scene's samples are all on one side."""
        val = np.isin(self.scene, self.val_scenes)
        return np.flatnonzero(~val), np.flatnonzero(val)

    def save(self, directory: str | os.PathLike[str]) -> Path:
        """``<dir>/risk-<kind>-<hash>.npz`` plus its ``.json`` description (written last, atomically)."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"risk-{self.config.kind}-{self.hash}.npz"
        tmp = out / f".{path.name}.tmp.npz"
        np.savez_compressed(tmp, **{name: getattr(self, name) for name in self.ARRAYS})
        os.replace(tmp, path)
        meta = {"hash": self.hash, "scenario_ids": list(self.scene_ids), "config": self.config.describe(),
                "num_samples": self.num_samples, "num_val_scenes": int(self.val_scenes.size)}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=1, default=str))
        return path

    @staticmethod
    def load(path: str | os.PathLike[str], config: DatasetConfig) -> RiskDataset:
        path = Path(path)
        meta = json.loads(path.with_suffix(".json").read_text())
        with np.load(path) as data:
            arrays = {name: data[name] for name in RiskDataset.ARRAYS}
        ids = meta["scenario_ids"] if "scenario_ids" in meta else meta["scene_ids"]  # files before the rename
        return RiskDataset(**arrays, scene_ids=tuple(ids), config=config, hash=meta["hash"])


def ego_path(scenario: Scenario, ego_index: int, extend_m: float, min_spacing_m: float = 0.5,
             start_step: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The open loop's reference path: logged ego points >= ``min_spacing_m`` apart, extended straight.

    The construction of ``sim.planning.path.ReferencePath.from_points`` (both use
    ``scenarios.geometry.thin_polyline``). Returns xy (M, 2) and arc length (M,).
    """
    tracks = scenario.tracks
    valid = tracks.valid[ego_index, start_step:]
    xy = thin_polyline(tracks.xy_m[ego_index, start_step:][valid], min_spacing_m, extend_m)
    if xy.shape[0] < 2:
        raise ValueError(f"scenario {scenario.scenario_id!r}: the ego's path spans less than {min_spacing_m} m")
    return xy, arc_length_m(xy)


def label_window(scenario: Scenario, step: int, config: DatasetConfig) -> slice:
    """The steps a sample at ``step`` is labelled from: ``step`` .. ``step + label_horizon_steps`` (clipped)."""
    return slice(step, min(step + config.features.label_horizon_steps + 1, scenario.num_steps))


def scene_label_field(scenario: Scenario, ego_index: int, config: DatasetConfig, rng: np.random.Generator,
                      step: int = 0) -> Any:
    """The label field of the sample at ``step`` (a ``risk.field.RiskField``, static or time-indexed by
    ``config.features.field_kind``) over its window (``label_window``); ``augmented``: with hidden
    agents sampled from ``rng`` in the blind zones of the ego's logged view at ``step``."""
    window = label_window(scenario, step, config)
    num_steps = window.stop - window.start
    hidden = None
    if config.kind == "augmented":
        hidden = hidden_sampler(config.hidden.generator)(scenario, ego_index, step, config, rng, num_steps)
    return window_label_field(scenario, ego_index, window, config.labels, hidden)


def anchor_labels(field: Any, anchor_xy_m: np.ndarray, features: FeatureConfig, window_steps: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(N, F) float32 labels of the anchors ``(N, 2)`` [m] from a sample's label field, and their (N, F) mask.

    Static: the field at each anchor (F = 1). Time-indexed: the slice of each ``future_steps`` step
    (masked where the window ends before it).
    """
    n = anchor_xy_m.shape[0]
    if features.static:
        labels = field.sample(anchor_xy_m).astype(np.float32)[:, None]  # (N, 1)
        return labels, np.ones((n, 1), bool)
    horizon = np.asarray(features.future_steps, np.int64)  # (F,)
    valid = horizon < window_steps  # (F,)
    labels = np.zeros((n, horizon.size), np.float32)
    for f in np.flatnonzero(valid):
        labels[:, f] = field.sample_at_time(anchor_xy_m, float(field.times_s[horizon[f]]))
    return labels, np.broadcast_to(valid[None, :], labels.shape).copy()


def scene_samples(scenario: Scenario, config: DatasetConfig, rng: np.random.Generator,
                  ego_index: int | None = None) -> dict[str, np.ndarray]:
    """The samples of one scene (arrays with a leading sample axis; see ``RiskDataset``)."""
    tracks = scenario.tracks
    if ego_index is None:
        choice = stored_choice(scenario) or choose_ego(scenario, require_occlusion=False)
        if choice is None:
            raise ValueError(f"scenario {scenario.scenario_id!r}: no vehicle can be the ego")
        ego_index = choice.ego_index
    features = config.features
    num_steps = scenario.num_steps
    path_xy, path_s = ego_path(scenario, ego_index, config.path_extension_m)
    chunks = map_chunks(scenario.road_map, features)
    others = np.array([a for a in range(tracks.num_agents) if a != ego_index], np.int64)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("fov", "polylines", "polyline_kind", "polyline_mask",
                                                          "anchors", "labels", "label_mask", "step")}
    s_now = 0.0
    for step in range(min(config.plan_steps, num_steps - 1)):
        if not tracks.valid[ego_index, step]:
            continue
        xy, yaw = tracks.xy_m[ego_index, step], float(tracks.yaw_rad[ego_index, step])
        s_now = project_near_s(path_xy, path_s, xy, s_now)
        if step % config.step_stride:
            continue
        seen = visibility_from_pose(xy, yaw, agent_boxes(scenario, step)[others], tracks.valid[others, step],
                                    scenario.road_map.occluders, config.fov)
        sample = step_features(chunks, seen.ray_distance_m, path_xy, path_s, s_now,
                               float(tracks.speed_mps[ego_index, step]), xy, yaw, features)
        window = label_window(scenario, step, config)
        field_ = scene_label_field(scenario, ego_index, config, rng, step)
        labels, mask = anchor_labels(field_, sample.anchor_xy_m, features, window.stop - window.start)
        for name in ("fov", "polylines", "polyline_kind", "polyline_mask", "anchors"):
            rows[name].append(getattr(sample, name))
        rows["labels"].append(labels)
        rows["label_mask"].append(mask)
        rows["step"].append(np.int64(step))
    return {name: np.stack(values) if values else np.zeros((0,)) for name, values in rows.items()}


def _val_scenes(scene_ids: Sequence[str], fraction: float, seed: int) -> np.ndarray:
    """Indices of the held-out scenes: the first ``round(fraction * n)`` by a seeded hash of their ids."""
    n = len(scene_ids)
    count = min(max(round(fraction * n), 1 if fraction > 0 and n >= 2 else 0), max(n - 1, 0))
    order = sorted(range(n), key=lambda i: hashlib.sha256(f"{seed}:{scene_ids[i]}".encode()).hexdigest())
    return np.sort(np.array(order[:count], np.int64))


SceneTask = tuple[int, Scenario, "DatasetConfig"]
"""(index in the scene list, the scene, the config): one scene's samples, a unit a worker can take."""


def scene_part(task: SceneTask) -> dict[str, np.ndarray]:
    """The samples of one scene, drawn from ``default_rng([config.seed, index])``: the same whichever process
    builds them (given the same torch thread count where the generator uses torch)."""
    index, scenario, config = task
    try:
        part = scene_samples(scenario, config, np.random.default_rng([config.seed, index]))
    except ValueError as error:
        raise ValueError(f"scenario {scenario.scenario_id!r}: {error}") from None
    part["scene"] = np.full(part["step"].shape[0], index, np.int64)
    return part


def build_dataset(scenarios: Iterable[Scenario], config: DatasetConfig, progress: bool = False,
                  cache_dir: str | os.PathLike[str] | None = None,
                  map_tasks: Callable[[Callable[[SceneTask], dict[str, np.ndarray]], list[SceneTask]],
                                      list[dict[str, np.ndarray]]] | None = None) -> RiskDataset:
    """The dataset of ``scenarios`` (loaded from ``cache_dir`` when it holds one of the same hash).

    ``map_tasks(scene_part, tasks)`` -> the parts in task order, e.g. on worker processes (the CLI's
    ``--workers`` maps them through ``sim.engine.executor``); None builds them here, one by one. Every scene's
    samples come from its own seed, so the dataset is the same either way.

    A scene whose ego cannot be set up raises ValueError naming it.
    """
    scenes = list(scenarios)
    if not scenes:
        raise ValueError("build_dataset: no scenes")
    digests = [encoding_digest(s) for s in scenes]
    key = dataset_hash(digests, config)
    if cache_dir is not None:
        cached = Path(cache_dir) / f"risk-{config.kind}-{key}.npz"
        if cached.is_file() and cached.with_suffix(".json").is_file():
            return RiskDataset.load(cached, config)
    tasks: list[SceneTask] = [(index, scenario, config) for index, scenario in enumerate(scenes)]
    if map_tasks is not None:
        parts = list(map_tasks(scene_part, tasks))
    else:
        iterator: Iterable[SceneTask] = tasks
        if progress:
            from tqdm import tqdm

            iterator = tqdm(tasks, desc=f"risk dataset ({config.kind})", unit="scene")
        parts = [scene_part(task) for task in iterator]
    parts = [p for p in parts if p["step"].shape[0]]
    arrays = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    ids = tuple(s.scenario_id for s in scenes)
    dataset = RiskDataset(**arrays, scene_ids=ids, val_scenes=_val_scenes(ids, config.val_fraction, config.seed),
                          config=config, hash=key)
    if cache_dir is not None:
        dataset.save(cache_dir)
    return dataset


def default_cache_dir() -> Path:
    """``$RISKMAP_CACHE_DIR/risk-datasets`` (default ``~/.cache/riskmap/risk-datasets``)."""
    return cache_path("risk-datasets")
