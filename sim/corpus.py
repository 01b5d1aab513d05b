"""The SUMO-recorded scene corpus: synthetic maps + seeded SUMO traffic -> WOMD-format scenes.

``build_corpus`` turns maps of ``scenarios.synthetic`` into scenes with real traffic:

1. Map ``m`` of the corpus is ``build_map(family(m), seed, m)``; it is converted once
   (``networks.convert``, content-hash cache) and reused for ``scenes_per_map`` scene slots.
2. Slot ``j`` of map ``m`` tries traffic seeds ``j * max_attempts + a`` (``a = 0, 1, ...``) until one
   gives a scene with an occluded interaction; the slot is otherwise a rejection with the reasons.
   In a family with a preferred interaction type (``FAMILY_INTERACTION_TYPES``: the left-turn
   family's ego turns left across oncoming traffic) the first ``preferred_attempts`` seeds are tried
   for a scene with one; where none has it, the first of them with any occluded interaction is taken.
3. A scene (``build_scene``): start SUMO (libsumo, through ``sim.sumo``), replace the compressed
   log-derived signal programs by the synthetic map's full fixed-time cycle at a seeded phase,
   define seeded vehicle types (driver imperfection ``sigma``, speed-factor spread, impatience),
   schedule Poisson arrivals on every source edge split over through and turning routes (left turns
   at permissive greens conflict with oncoming through traffic), warm up, then record 91 steps at
   10 Hz of every vehicle (box centre, CCW yaw, velocity, size, validity by presence) and of the
   signal states on the WOMD connector lanes (G/g -> GO, y -> CAUTION, r -> STOP).
4. The ego is the paper's selection (``scenarios.selection.choose_ego``): the vehicle with the most
   conflicts with vehicles it cannot see for part of the approach; it becomes ``sdc_index`` and
   ``tracks_to_predict``, the hidden partners go to ``objects_of_interest``, and the choice is stored
   in the scene's metadata (``selection``), which every episode then uses.
5. Workers (``sim.engine.executor``: forkserver processes, one libsumo simulation each at a time) build
   whole maps; the parent
   writes TFRecord shards and the JSON-lines index in (map, slot) order whatever the completion
   order, keeps the first ``n`` accepted scenes, and adds maps while fewer than ``n`` are accepted.
   A worker that dies breaks the pool: it is rebuilt and the unfinished maps resubmitted (a map
   whose worker died is re-run alone; if it kills that worker too, its slots are rejections).

The same config gives the same bytes (shards, index, manifest) for any number of workers.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.metadata
import importlib.util
import json
import math
import os
import shutil
import tempfile
import time
import traceback
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from networks.convert import ConversionError, ConvertOptions, SumoNet, convert_scenario
from scenarios import tfrecord
from scenarios.critical import CriticalConfig, SceneSelection, select_scene, selection_metadata
from scenarios.critical_scenes import (
    BENIGN_TWINS,
    CRITICAL_FAMILIES,
    CriticalKnobs,
    build_critical_scene,
    critical_map,
    scene_hazard,
)
from scenarios.geometry import TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, TURN_UTURN, classify_turn, heading_change_rad
from scenarios.model import ObjectType, Scenario, SignalState, Tracks, TrafficSignals
from scenarios.selection import INTERACTION_TYPES, ONCOMING_LEFT_TURN, SelectionConfig, choose_ego
from scenarios.synthetic import FAMILIES, build_map
from scenarios.womd import encode_scenario
from sim.engine.executor import Executor, InlineExecutor, ProcessExecutor, TaskFailure
from sim.traffic import (
    DT_S,
    RECORDED_TRAFFIC,
    DemandConfig,
    SignalRecorder,
    install_signal_programs,
    schedule_departures,
    vehicle_types,
)

GENERATOR = RECORDED_TRAFFIC  # the tag of every scene and manifest this builder writes
NUM_STEPS = 91  # recorded steps: WOMD's 11 past + 80 future
CURRENT_INDEX = 10
INDEX_NAME = "index.jsonl"
MANIFEST_NAME = "manifest.json"
SHARD_STEM = "scenes"

# Rejection kinds
NO_OCCLUSION = "no_occluded_interaction"
NO_BLOCKED_VIEW = "no_blocked_view_into_path"
CORPUS_POOLS = ("occluded_interaction", "view_uncertainty")
NOT_PREFERRED = "no_preferred_interaction"  # a scene, kept as the slot's fallback
SHARE_MISMATCH = "interaction_share"  # a pool slot wanted a scene with (or without) a logged interaction
NO_TRAFFIC = "no_traffic"
MAP_FAILED = "map"
CONVERSION = "conversion"
SUMO_ERROR = "sumo_error"
ERROR = "error"
WORKER_DIED = "worker_died"


class CorpusBuildError(ValueError):
    """A corpus build that gave no scene at all (every worker died, or every slot was rejected); a ValueError,
    so the command line reports it as an error of the build it was given."""


CRITICAL = "critical"
"""``CorpusConfig.family`` of the occlusion-critical corpus: map m is ``CRITICAL_FAMILIES`` m mod 4."""
CRITICAL_SELECTION = CriticalConfig()
"""The selection that keeps an occlusion-critical scene (the thresholds of ``scenarios.critical``)."""

FAMILY_INTERACTION_TYPES: dict[str, tuple[str, ...]] = {"left_turn": (ONCOMING_LEFT_TURN,)}
"""Per scene family, the interaction types of its paper scene, preferred in the ego choice
(``choose_ego(preferred_types=...)``): in the left-turn family an ego that turns left across
hidden oncoming traffic beats one with more interactions of other types. The other families'
scenes (a hidden car from a side road, a hidden car pulling out) are any of the selection's
conflict types."""


@dataclass(frozen=True)
class CorpusConfig:
    """What corpus to build (everything here but ``workers`` determines its bytes).

    Attributes:
        family: one of ``scenarios.synthetic.FAMILIES``, or ``all`` (map m is family m mod 4).
        n: scenes to write (the first n accepted slots in map order).
        seed: the corpus seed (maps and traffic).
        scenes_per_map: scene slots per map; they share one converted network.
        max_attempts: traffic seeds tried per slot before it is a rejection.
        preferred_attempts: in a family with a preferred interaction type, seeds tried per slot for
            a scene with one before the first scene with any occluded interaction is taken (1: none
            is retried); at most ``max_attempts``.
        warmup_s: [s] simulated before recording, so traffic fills the network.
        max_maps: maps tried at most (default: twice the maps ``n`` needs, plus 2).
        demand: traffic demand.
        selection: the occluded-interaction test of the ego choice.
        convert: the map conversion options.
        workers: worker processes (0: build in the calling process).
        shard_size: scenes per TFRecord shard.
        compress: gzip the shards (``.tfrecord.gz``).
        pool: which scenes are kept. ``occluded_interaction`` (default; the evaluation corpora): the
            ego has a logged occluded conflict. ``view_uncertainty`` (the risk model's training
            pool, paper: scenes "with potential perception uncertainty beyond the field of view"):
            the ego's view is blocked where lanes lead into its path
            (``scenarios.uncertainty.view_blocked_into_path``); no logged interaction is required or
            preferred, so those that occur are as rare as the traffic makes them.
        knobs: the occlusion-critical families' scene knobs (``scenarios.critical_scenes.CriticalKnobs``;
            unset ones are drawn per scene). A slot is kept by the selection of the scene *as drawn*, then
            built with the knobs, so every knob setting and twin shares the drawn corpus's slots.
        hazard_prevalence: None (every slot as ``knobs`` says), or the share of slots that stay critical in a
            mixed corpus: each kept slot is critical with this probability (a draw of (seed, map index)) and
            otherwise a benign twin of ``benign_twin`` kind.
        benign_twin: the twin of a mixed corpus's benign slots: ``removed``, ``shifted`` or ``any`` (each
            slot draws one of the two).
        interaction_share: None (a pool's logged occluded interactions are as rare as the traffic makes them),
            or, for a ``view_uncertainty`` pool, the share of its scenes that hold one, exactly: the pool holds
            ``interaction_quota`` (``share * n``, rounded half up) such scenes and ``n`` minus that without one.
            Each slot draws (seeded by seed, map and slot, probability ``share``) whether it wants a scene with
            one, and only such a traffic draw fills it (the same view-uncertainty rule otherwise); the writer
            keeps the first accepted scenes of each kind in (map, slot) order until its quota is full, and
            records a later one as a rejected slot. Tests the paper's premise that logs rarely hold the event.
    """

    family: str = "all"
    n: int = 1000
    seed: int = 0
    scenes_per_map: int = 10
    max_attempts: int = 6
    preferred_attempts: int = 3
    warmup_s: float = 30.0
    max_maps: int | None = None
    demand: DemandConfig = field(default_factory=DemandConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    convert: ConvertOptions = field(default_factory=ConvertOptions)
    workers: int = 2
    shard_size: int = 100
    compress: bool = True
    pool: str = "occluded_interaction"
    knobs: CriticalKnobs = field(default_factory=CriticalKnobs)
    hazard_prevalence: float | None = None
    benign_twin: str = "any"
    interaction_share: float | None = None

    def __post_init__(self) -> None:
        if self.interaction_share is not None:
            share = self.interaction_share
            if isinstance(share, bool) or not isinstance(share, int | float) or not 0.0 <= share <= 1.0:
                raise ValueError(f"CorpusConfig.interaction_share must be a share in [0, 1] or unset, got {share!r}")
            if self.pool != "view_uncertainty":
                raise ValueError("CorpusConfig.interaction_share applies to the view_uncertainty pool only, "
                                 f"not pool {self.pool!r}")
        if not isinstance(self.knobs, CriticalKnobs):
            raise ValueError(f"CorpusConfig.knobs must be CriticalKnobs, got {type(self.knobs).__name__}")
        if not (self.knobs.is_default and self.hazard_prevalence is None) and not self.scripted:
            raise ValueError(f"CorpusConfig.knobs and hazard_prevalence apply to the occlusion-critical families "
                             f"only, not family {self.family!r}")
        if self.hazard_prevalence is not None:
            p = self.hazard_prevalence
            if isinstance(p, bool) or not isinstance(p, int | float) or not 0.0 <= p <= 1.0:
                raise ValueError(f"CorpusConfig.hazard_prevalence must be a share in [0, 1] or unset, got {p!r}")
            if self.knobs.twin != "critical":
                raise ValueError("CorpusConfig.hazard_prevalence mixes critical scenes and twins; "
                                 f"knobs.twin must stay 'critical', got {self.knobs.twin!r}")
        if self.benign_twin not in (*BENIGN_TWINS, "any"):
            raise ValueError(f"CorpusConfig.benign_twin {self.benign_twin!r} is not one of "
                             f"{', '.join((*BENIGN_TWINS, 'any'))}")
        if self.pool not in CORPUS_POOLS:
            raise ValueError(f"CorpusConfig.pool {self.pool!r} is not one of {', '.join(CORPUS_POOLS)}")
        known = ("all", CRITICAL, *FAMILIES, *CRITICAL_FAMILIES)
        if self.family not in known:
            raise ValueError(f"CorpusConfig.family {self.family!r} is not 'all', {CRITICAL!r} or one of "
                             f"{', '.join((*FAMILIES, *CRITICAL_FAMILIES))}")
        for name, low in (("n", 1), ("seed", 0), ("scenes_per_map", 1), ("max_attempts", 1),
                          ("preferred_attempts", 1), ("workers", 0), ("shard_size", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
                raise ValueError(f"CorpusConfig.{name} must be an int >= {low}, got {value!r}")
        if self.preferred_attempts > self.max_attempts:
            raise ValueError(f"CorpusConfig.preferred_attempts must be <= max_attempts ({self.max_attempts}), "
                             f"got {self.preferred_attempts}")
        if self.max_maps is not None and (isinstance(self.max_maps, bool) or self.max_maps < 1):
            raise ValueError(f"CorpusConfig.max_maps must be an int >= 1 or None, got {self.max_maps!r}")
        if not math.isfinite(self.warmup_s) or self.warmup_s < 0:
            raise ValueError(f"CorpusConfig.warmup_s must be finite and >= 0, got {self.warmup_s}")
        if abs(round(self.warmup_s / DT_S) * DT_S - self.warmup_s) > 1e-9:
            raise ValueError(f"CorpusConfig.warmup_s must be a multiple of {DT_S} s, got {self.warmup_s}")

    @property
    def map_limit(self) -> int:
        """Maps tried at most."""
        if self.max_maps is not None:
            return int(self.max_maps)
        return 2 * math.ceil(self.n / self.scenes_per_map) + 2

    def family_of(self, map_index: int) -> str:
        if self.family == CRITICAL:
            return list(CRITICAL_FAMILIES)[map_index % len(CRITICAL_FAMILIES)]
        return FAMILIES[map_index % len(FAMILIES)] if self.family == "all" else self.family

    @property
    def scripted(self) -> bool:
        """Occlusion-critical families: scripted traffic, kept by ``scenarios.critical.select_scene``."""
        return self.family == CRITICAL or self.family in CRITICAL_FAMILIES

    def to_dict(self, full: bool = False) -> dict[str, Any]:
        """The config as JSON-ready data, without ``workers`` (it does not change the output). Options at
        their defaults are left out (corpora built before an option existed keep their hash), unless ``full``
        (every field, as a sweep's dotted keys address them); ``knobs`` holds only the knobs set."""
        data = dataclasses.asdict(self)
        data.pop("workers")
        if full:
            return data
        if data["pool"] == "occluded_interaction":
            data.pop("pool")
        data["knobs"] = self.knobs.set_values()
        for name, default in (("knobs", {}), ("hazard_prevalence", None), ("benign_twin", "any"),
                              ("interaction_share", None)):
            if data[name] == default:
                data.pop(name)
        return data

    @property
    def interaction_quota(self) -> int | None:
        """Scenes with a logged occluded interaction that the pool holds (None: as many as the traffic gives)."""
        if self.interaction_share is None:
            return None
        return math.floor(self.interaction_share * self.n + 0.5)

    def slot_wants_interaction(self, map_index: int, slot: int) -> bool | None:
        """Whether slot ``slot`` of map ``map_index`` must hold a logged occluded interaction (None: either)."""
        if self.interaction_share is None:
            return None
        return bool(np.random.default_rng([self.seed, map_index, slot, 29]).random() < self.interaction_share)

    def slot_twin(self, map_index: int) -> str:
        """The twin kind of the slot of map ``map_index``: ``knobs.twin``, or in a mixed corpus a seeded draw."""
        if self.hazard_prevalence is None:
            return self.knobs.twin
        rng = np.random.default_rng([self.seed, map_index, 28])  # 28: this draw's own stream
        critical, pick = rng.random(2)
        if critical < self.hazard_prevalence:
            return "critical"
        if self.benign_twin != "any":
            return self.benign_twin
        return BENIGN_TWINS[int(pick * len(BENIGN_TWINS))]


@dataclass(frozen=True)
class Rejection:
    """A scene attempt that gave no scene.

    Attributes:
        scenario_id: the scene it would have been (its ``Scenario.scenario_id``).
        traffic_seed: its traffic seed (-1 for map-level failures).
        kind: one of the module's rejection kinds (``no_occluded_interaction``, ``sumo_error``, ...).
        reason: one line.
        detail: a traceback for unexpected errors, else empty.
    """

    scenario_id: str
    traffic_seed: int
    kind: str
    reason: str
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        out = {"scenario_id": self.scenario_id, "traffic_seed": self.traffic_seed, "kind": self.kind,
               "reason": self.reason}
        if self.detail:
            out["detail"] = self.detail
        return out


@dataclass(frozen=True)
class SlotResult:
    """What a worker returns for one scene slot: the encoded scene (None when rejected) and its index row."""

    map_index: int
    slot: int
    data: bytes | None
    row: dict[str, Any]


@dataclass(frozen=True)
class CorpusSummary:
    """The outcome of ``build_corpus``.

    Attributes:
        out_dir: where the corpus lies.
        num_scenes: scenes written.
        num_rejected: slots rejected (within the written prefix of slots).
        rejection_counts: kind -> count of those slots.
        rejected: (scenario id, kind, reason) per rejected slot.
        shards: the shard files, in order.
        index_path: the JSON-lines index.
        maps_built: maps processed (including any beyond the written prefix).
        attempts: scene simulations run for the written prefix.
        wall_time_s: [s].
        scenes_per_min: written scenes per minute of wall time.
        pool_restarts: times the worker pool was rebuilt after a worker died.
        type_mix: the interaction types of the written scenes (``type_mix``).
    """

    out_dir: Path
    num_scenes: int
    num_rejected: int
    rejection_counts: dict[str, int]
    rejected: tuple[tuple[str, str, str], ...]
    shards: tuple[Path, ...]
    index_path: Path
    maps_built: int
    attempts: int
    wall_time_s: float
    scenes_per_min: float
    pool_restarts: int = 0
    type_mix: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["out_dir"] = str(self.out_dir)
        data["index_path"] = str(self.index_path)
        data["shards"] = [str(p) for p in self.shards]
        data["rejected"] = [list(r) for r in self.rejected]
        return data


MapBuilder = Callable[[CorpusConfig, int], Scenario]


def synthetic_map(config: CorpusConfig, map_index: int) -> Scenario:
    """Map ``map_index`` of the corpus: ``build_map(config.family_of(map_index), config.seed, map_index)``
    (``critical_map`` for the occlusion-critical families)."""
    family = config.family_of(map_index)
    if family in CRITICAL_FAMILIES:
        return critical_map(family, config.seed, map_index)
    return build_map(family, config.seed, map_index)


def build_critical(config: CorpusConfig, map_index: int, attempt: int) -> Scenario | Rejection:
    """Scene ``map_index`` of an occlusion-critical family with traffic draw ``attempt``
    (``scenarios.critical_scenes.build_critical_scene``), kept when ``scenarios.critical.select_scene`` finds an
    occluded interactor of its scripted ego; the evidence goes into the metadata (``critical_selection``
    and the ``selection`` the episodes read)."""
    family = config.family_of(map_index)
    sid = f"{family}-s{config.seed}-{map_index:05d}-a{attempt}"
    try:
        scene = build_critical_scene(family, config.seed, map_index, attempt)
    except ValueError as error:
        return Rejection(sid, attempt, MAP_FAILED, str(error))
    verdict = select_scene(scene, CRITICAL_SELECTION)
    if not verdict.kept or verdict.ego_index != scene.sdc_index:
        why = verdict.reason if not verdict.kept else "an other vehicle than the scripted ego qualified"
        return Rejection(scene.scenario_id, attempt, NO_OCCLUSION, why)
    twin = config.slot_twin(map_index)
    knobs = dataclasses.replace(config.knobs, twin=twin)
    if knobs.is_default:
        return _mark_critical(scene, verdict, verdict)
    try:  # the slot is the drawn scene's; the knobs build its variant (a twin, other timings, ...)
        variant = build_critical_scene(family, config.seed, map_index, attempt, knobs=knobs)
    except ValueError as error:
        return Rejection(sid, attempt, MAP_FAILED, f"with knobs {knobs.set_values()}: {error}")
    return _mark_critical(variant, verdict, select_scene(variant, CRITICAL_SELECTION))


def _mark_critical(scene: Scenario, drawn: SceneSelection, verdict: SceneSelection) -> Scenario:
    """``scene`` with the evidence in its metadata and its interactors as ``objects_of_interest``.

    ``drawn`` is the selection of the scene as drawn (what kept the slot), ``verdict`` that of ``scene`` itself.
    A benign twin has no occluded interaction (no interactor for the episodes; ``scene_hazard``); a knob
    variant the selection would leave out keeps the drawn scene's interactor (the same track id), and records
    why it would be left out, since the knobs, not the scene, moved it.
    """
    metadata = scene.metadata
    twin = metadata.get("twin", {}).get("kind", "critical")
    if twin != "critical":
        metadata["critical_selection"] = verdict.evidence(scene) if verdict.kept else {"kept": False,
                                                                                      "reason": verdict.reason}
        metadata["selection"] = {"ego_id": int(scene.tracks.ids[scene.sdc_index]), "reason": f"benign twin ({twin})",
                                 "selection": "critical", "preferred_types": [], "interactions": []}
        hidden: list[int] = []
    else:
        kept = verdict if verdict.kept and verdict.ego_index == scene.sdc_index else drawn
        metadata["critical_selection"] = kept.evidence(scene)
        if kept is drawn and verdict is not drawn:
            metadata["critical_selection_with_knobs"] = {"kept": bool(verdict.kept), "reason": verdict.reason}
        metadata["selection"] = selection_metadata(kept, scene)
        hidden = sorted({i.other_id for i in kept.interactors})
    return scene.replace(tracks_to_predict=np.array([scene.sdc_index], np.int64),
                         prediction_difficulty=np.zeros(1, np.int8), objects_of_interest=np.array(hidden, np.int64),
                         metadata_json=json.dumps(metadata, sort_keys=True, separators=(",", ":")))


def traffic_scenario_id(map_scenario: Scenario, traffic_seed: int) -> str:
    """The ``scenario_id`` of the scene a map's traffic seed gives."""
    return f"{map_scenario.scenario_id}-t{traffic_seed}"


# --------------------------------------------------------------------------------------------
# Signals: the synthetic map's full fixed-time cycle as SUMO programs, recorded states back to WOMD
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# One scene
# --------------------------------------------------------------------------------------------


def _tracks(states: list[dict[str, np.ndarray]]) -> Tracks:
    """Tracks of every vehicle present in any of the T recorded states; id = the number in ``v<n>``."""
    ids = sorted({int(v[1:]) for step in states for v in step["ids"]})
    row = {track_id: a for a, track_id in enumerate(ids)}
    a, t = len(ids), len(states)
    xy = np.zeros((a, t, 2))
    yaw, length, width, height = (np.zeros((a, t)) for _ in range(4))
    vel = np.zeros((a, t, 2))
    valid = np.zeros((a, t), bool)
    for step, s in enumerate(states):
        rows = np.array([row[int(v[1:])] for v in s["ids"]], dtype=np.int64)
        if not rows.size:
            continue
        xy[rows, step] = s["xy_m"]
        yaw[rows, step] = s["yaw_rad"]
        vel[rows, step] = s["vel_mps"]
        length[rows, step], width[rows, step], height[rows, step] = s["length_m"], s["width_m"], s["height_m"]
        valid[rows, step] = True
    f32 = np.float32  # WOMD stores box sizes, heading and velocity as float32
    return Tracks(ids=np.array(ids, np.int64), object_type=np.full(a, int(ObjectType.VEHICLE), np.int8),
                  xy_m=xy, z_m=np.zeros((a, t)), yaw_rad=yaw.astype(f32).astype(np.float64),
                  vel_mps=vel.astype(f32).astype(np.float64), length_m=length.astype(f32).astype(np.float64),
                  width_m=width.astype(f32).astype(np.float64), height_m=height.astype(f32).astype(np.float64),
                  valid=valid)


def _interaction_dict(interaction: Any) -> dict[str, Any]:
    return {"other_id": interaction.other_id, "ego_step": interaction.ego_step,
            "other_step": interaction.other_step, "gap_m": round(interaction.gap_m, 3),
            "time_gap_s": round(interaction.time_gap_s, 3), "hidden_steps": interaction.hidden_steps,
            "first_visible_step": interaction.first_visible_step, "type": interaction.interaction_type}


def _traffic_rng(config: CorpusConfig, map_scenario: Scenario, traffic_seed: int) -> np.random.Generator:
    map_code = zlib.crc32(map_scenario.scenario_id.encode())
    return np.random.default_rng([config.seed, map_code, int(traffic_seed)])


def build_scene(map_scenario: Scenario, traffic_seed: int, config: CorpusConfig,
                net: SumoNet) -> Scenario | Rejection:
    """One scene of SUMO traffic on ``net`` (the converted ``map_scenario``), with its ego chosen.

    Args:
        map_scenario: the map (its features, occluders, signal layout and metadata are kept).
        traffic_seed: seeds the demand, the vehicle types, the signal phase and SUMO.
        config: demand, warm-up and selection settings.
        net: ``convert_scenario(map_scenario, ...)``.

    Returns:
        The scene, or a ``Rejection`` when SUMO failed, no vehicle was recorded or no vehicle has an
        occluded interaction.
    """
    from sim.sumo import SumoError, SumoSimulation, libsumo_errors, sumo_version

    sid = traffic_scenario_id(map_scenario, traffic_seed)
    rng = _traffic_rng(config, map_scenario, traffic_seed)
    sumo_seed = int(rng.integers(2**31 - 1))
    warmup_steps = round(config.warmup_s / DT_S)
    horizon_s = (warmup_steps + NUM_STEPS) * DT_S
    states: list[dict[str, np.ndarray]] = []
    signal_rows: list[np.ndarray] = []
    num_signal_lanes = int(map_scenario.signals.lane_ids.shape[0])
    args = ("--max-depart-delay", f"{config.demand.max_depart_delay_s:g}")
    try:
        with SumoSimulation(net, step_length_s=DT_S, seed=sumo_seed, extra_args=args) as sim:
            routes = sim.enumerate_routes()
            if not routes:
                return Rejection(sid, traffic_seed, NO_TRAFFIC, "the network has no route from a source to a sink")
            signal_meta = install_signal_programs(sim, net, map_scenario, rng)
            types = vehicle_types(config.demand, rng)
            for spec in types:
                sim.add_vehicle_type(spec)
            lane_counts = {r.edges[0]: sim.edge_lane_count(r.edges[0]) for r in routes}
            departures, flows = schedule_departures(routes, lane_counts, config.demand, horizon_s, rng)
            for k, route in enumerate(routes):
                sim.add_route(f"r{k}", route.edges)
            for k, (depart_s, route, vtype) in enumerate(departures):
                sim.schedule_vehicle(f"v{k}", f"r{route}", depart_s, types[vtype].type_id)
            for _ in range(warmup_steps):
                sim.step()
            sim.subscribe_vehicles()
            recorder = SignalRecorder(sim, net, map_scenario)
            collisions = 0
            for _ in range(NUM_STEPS):
                sim.step()
                collisions += sim.collision_count()
                states.append(sim.subscribed_states())
                signal_rows.append(recorder.record())
            version = sumo_version()
    except (SumoError, *libsumo_errors()) as error:
        return Rejection(sid, traffic_seed, SUMO_ERROR, f"{type(error).__name__}: {error}".splitlines()[0])

    tracks = _tracks(states)
    if tracks.num_agents == 0:
        return Rejection(sid, traffic_seed, NO_TRAFFIC, "no vehicle in the network while recording")
    state = np.stack(signal_rows) if num_signal_lanes else np.zeros((NUM_STEPS, 0), np.int8)  # (T, S)
    signals = TrafficSignals(lane_ids=map_scenario.signals.lane_ids, state=state,
                             reported=state != int(SignalState.UNKNOWN),
                             stop_point_m=map_scenario.signals.stop_point_m)
    metadata = map_scenario.metadata
    metadata["traffic"] = {
        "generator": GENERATOR, "map_scenario_id": map_scenario.scenario_id, "traffic_seed": int(traffic_seed),
        "corpus_seed": config.seed, "sumo_seed": sumo_seed, "sumo_version": version, "warmup_s": config.warmup_s,
        "dt_s": DT_S, "vehicles_scheduled": len(departures), "routes": len(routes),
        "flow_vph": flows, "vehicle_types": [dataclasses.asdict(t) for t in types],
        "signals": signal_meta, "collisions": collisions, "demand": dataclasses.asdict(config.demand)}
    scene = Scenario(scenario_id=sid, timestamps_s=np.round(np.arange(NUM_STEPS) * DT_S, 1),
                     current_index=CURRENT_INDEX, tracks=tracks, sdc_index=-1, road_map=map_scenario.road_map,
                     signals=signals, metadata_json=json.dumps(metadata, sort_keys=True, separators=(",", ":")))
    preferred = FAMILY_INTERACTION_TYPES.get(str(metadata.get("family", "")), ())
    view: dict[str, Any] | None = None
    if config.pool == "view_uncertainty":
        from scenarios.uncertainty import ViewUncertaintyConfig, pool_ego

        preferred = ()
        picked = pool_ego(scene, config.selection, np.random.default_rng([config.seed, traffic_seed, 18]),
                          ViewUncertaintyConfig(fov=config.selection.fov))
        if picked is None:
            return Rejection(sid, traffic_seed, NO_BLOCKED_VIEW, f"no vehicle of {tracks.num_agents} has a view "
                                                                "blocked where lanes lead into its path")
        choice, view = picked
    else:
        choice = choose_ego(scene, config.selection, preferred_types=preferred)
    if choice is None:
        return Rejection(sid, traffic_seed, NO_OCCLUSION,
                         f"no vehicle of {tracks.num_agents} has an occluded interaction")
    hidden = sorted({i.other_id for i in choice.interactions})
    metadata["selection"] = {"ego_id": int(tracks.ids[choice.ego_index]), "reason": choice.reason,
                             "preferred_types": list(preferred),
                             "interactions": [_interaction_dict(i) for i in choice.interactions]}
    if view is not None:
        metadata["selection"]["view_uncertainty"] = view
    return scene.replace(sdc_index=choice.ego_index, tracks_to_predict=np.array([choice.ego_index], np.int64),
                         prediction_difficulty=np.zeros(1, np.int8),
                         objects_of_interest=np.array(hidden, np.int64),
                         metadata_json=json.dumps(metadata, sort_keys=True, separators=(",", ":")))


# --------------------------------------------------------------------------------------------
# One map (the worker's unit of work)
# --------------------------------------------------------------------------------------------


def _accepted_row(scene: Scenario, base: dict[str, Any]) -> dict[str, Any]:
    selection = scene.metadata["selection"]
    interactions = selection["interactions"]
    preferred = set(selection.get("preferred_types", ()))
    none = {"hidden_steps": 0, "first_visible_step": -1, "gap_m": float("nan"), "time_gap_s": float("nan"),
            "ego_step": -1, "type": "none"}  # a view-uncertainty pool scene without a logged interaction
    primary = max(interactions, key=lambda i: (i["type"] in preferred, i["hidden_steps"], -i["other_id"]),
                  default=none)
    ego = scene.sdc_index
    yaw = scene.tracks.yaw_rad[ego, scene.tracks.valid[ego]]
    ego_turn = classify_turn(heading_change_rad(float(yaw[0]), float(yaw[-1])))
    return {**base, "status": "ok", "scenario_id": scene.scenario_id, "ego_id": selection["ego_id"],
            "ego_turn": ego_turn, "ego_index": scene.sdc_index,
            "hidden_agent_ids": [int(i) for i in scene.objects_of_interest],
            "num_agents": scene.tracks.num_agents, "num_interactions": len(interactions),
            "hidden_steps": primary["hidden_steps"], "first_visible_step": primary["first_visible_step"],
            "gap_m": primary["gap_m"], "time_gap_s": primary["time_gap_s"], "ego_step": primary["ego_step"],
            "interaction_type": primary["type"], "interactions": interactions,
            **({"critical": scene.metadata["critical_selection"]} if "critical_selection" in scene.metadata else {}),
            "scene_hazard": scene_hazard(scene), **({"knobs": scene.metadata["knobs"]} if "knobs" in scene.metadata
                                                   else {})}


def _has_type(scene: Scenario, types: tuple[str, ...]) -> bool:
    return any(i["type"] in types for i in scene.metadata["selection"]["interactions"])


def _not_preferred(scene: Scenario, preferred: tuple[str, ...], first: bool) -> Rejection:
    """The attempt record of a scene without a preferred interaction type (``first``: the slot's fallback)."""
    kinds = sorted({i["type"] for i in scene.metadata["selection"]["interactions"]})
    note = "kept as the fallback" if first else "the fallback is an earlier seed"
    seed = int(scene.metadata["traffic"]["traffic_seed"])
    return Rejection(scene.scenario_id, seed, NOT_PREFERRED,
                     f"occluded interactions ({', '.join(kinds)}) but none of {', '.join(preferred)}; {note}")


def _rejected_row(base: dict[str, Any], attempts: list[Rejection]) -> dict[str, Any]:
    last = attempts[-1]
    return {**base, "status": "rejected", "scenario_id": last.scenario_id, "kind": last.kind,
            "reason": last.reason if len(attempts) == 1 else f"{last.reason} ({len(attempts)} attempts)"}


def build_map_slots(config: CorpusConfig, map_index: int, slots: tuple[int, ...], cache_dir: str | None = None,
                    map_builder: MapBuilder | None = None) -> list[SlotResult]:
    """Build, convert and fill one map's scene slots (the worker's job; also usable in-process).

    Never raises for a bad map or scene: those become rejected slots.
    """
    builder = map_builder or synthetic_map
    family = config.family_of(map_index)
    base = {"family": family, "seed": config.seed, "map_index": map_index}

    def reject_all(map_id: str, kind: str, reason: str, detail: str = "") -> list[SlotResult]:
        out = []
        for slot in slots:
            rejection = Rejection(f"{map_id}-slot{slot}", -1, kind, reason, detail)
            row = {**base, "map_id": map_id, "slot": slot, "traffic_seed": -1, "attempts": [rejection.to_dict()]}
            out.append(SlotResult(map_index, slot, None, _rejected_row(row, [rejection])))
        return out

    try:
        map_scenario = builder(config, map_index)
    except Exception as error:
        return reject_all(f"{family}-s{config.seed}-{map_index:05d}", MAP_FAILED,
                          f"{type(error).__name__}: {error}", traceback.format_exc())
    base["map_id"] = map_scenario.scenario_id
    work_dir = tempfile.mkdtemp(prefix="riskmap-corpus-")
    try:
        try:
            net = convert_scenario(map_scenario, work_dir, config.convert, cache_dir=cache_dir)
        except (ConversionError, ValueError, OSError) as error:
            return reject_all(map_scenario.scenario_id, CONVERSION, f"{type(error).__name__}: {error}")
        if net.net_path is None or not net.report.accepted:
            return reject_all(map_scenario.scenario_id, CONVERSION,
                              "the converter rejected the map: " + "; ".join(net.report.reasons))
        family_name = str(map_scenario.metadata.get("family", ""))
        preferred = () if config.scripted else FAMILY_INTERACTION_TYPES.get(family_name, ())
        if config.pool == "view_uncertainty":
            preferred = ()  # the training pool prefers no interaction type
        out = []
        for slot in slots:
            attempts: list[Rejection] = []
            result: Scenario | Rejection | None = None
            fallback: tuple[Scenario, Rejection] | None = None  # the first scene without a preferred type
            for attempt in range(config.max_attempts):
                traffic_seed = slot * config.max_attempts + attempt
                try:
                    result = (build_critical(config, map_index, traffic_seed) if config.scripted
                              else build_scene(map_scenario, traffic_seed, config, net))
                except Exception as error:  # one scene never stops the corpus
                    result = Rejection(traffic_scenario_id(map_scenario, traffic_seed), traffic_seed, ERROR,
                                       f"{type(error).__name__}: {error}".splitlines()[0], traceback.format_exc())
                wants = config.slot_wants_interaction(map_index, slot)
                if isinstance(result, Scenario) and wants is not None:
                    has = bool(result.metadata["selection"]["interactions"])
                    if has != wants:
                        result = Rejection(result.scenario_id, traffic_seed, SHARE_MISMATCH,
                                           f"the slot wants a scene {'with' if wants else 'without'} a logged "
                                           f"occluded interaction (interaction_share {config.interaction_share:g})")
                if isinstance(result, Scenario):
                    if not preferred or _has_type(result, preferred):
                        break
                    scene, result = result, _not_preferred(result, preferred, fallback is None)
                    fallback = fallback or (scene, result)
                attempts.append(result)
                if fallback is not None and attempt + 1 >= config.preferred_attempts:
                    result = fallback[0]
                    attempts.remove(fallback[1])
                    break
            row = {**base, "slot": slot, "attempts": [a.to_dict() for a in attempts]}
            if isinstance(result, Scenario):
                row["traffic_seed"] = (int(result.metadata["script"]["attempt"]) if config.scripted
                                       else int(result.metadata["traffic"]["traffic_seed"]))
                out.append(SlotResult(map_index, slot, encode_scenario(result), _accepted_row(result, row)))
            else:
                row["traffic_seed"] = attempts[-1].traffic_seed
                out.append(SlotResult(map_index, slot, None, _rejected_row(row, attempts)))
        return out
    finally:
        shutil.rmtree(work_dir, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# The corpus: scheduling, ordered writing
# --------------------------------------------------------------------------------------------


class _Writer:
    """Writes accepted scenes into shards and rows into the index, strictly in (map, slot) order."""

    def __init__(self, config: CorpusConfig, out_dir: Path) -> None:
        self.config, self.out_dir = config, out_dir
        self.pending: dict[int, list[SlotResult]] = {}
        self.next_map = 0
        self.rows: list[dict[str, Any]] = []
        self.buffer: list[bytes] = []
        self.shards: list[Path] = []
        self.shard_counts: list[int] = []
        self.num_scenes = 0
        quota = config.interaction_quota  # scenes with / without a logged occluded interaction, when fixed
        self.quota: dict[bool, int] | None = None if quota is None else {True: quota, False: config.n - quota}
        self.kept = {True: 0, False: 0}

    @property
    def done(self) -> bool:
        return self.num_scenes >= self.config.n

    def add(self, map_index: int, results: list[SlotResult]) -> None:
        self.pending[map_index] = sorted(results, key=lambda r: r.slot)
        while self.next_map in self.pending and not self.done:
            for result in self.pending.pop(self.next_map):
                if self.done:
                    break
                row = dict(result.row)
                if result.data is not None and self.quota is not None:
                    has = _holds_interaction(row)
                    if self.kept[has] >= self.quota[has]:
                        self.rows.append(_quota_full_row(row, has, self.quota[has], self.config))
                        continue
                    self.kept[has] += 1
                if result.data is not None:
                    row["shard"] = self._shard_name(len(self.shards))
                    row["shard_record"] = len(self.buffer)
                    self.buffer.append(result.data)
                    self.num_scenes += 1
                    if len(self.buffer) == self.config.shard_size:
                        self._flush()
                self.rows.append(row)
            self.next_map += 1
        if self.done:
            self.pending.clear()

    def accepted_so_far(self) -> int:
        return self.num_scenes + sum(r.data is not None for rs in self.pending.values() for r in rs)

    def accepted_of_kind(self, has: bool) -> int:
        """Scenes with (``has``) or without a logged occluded interaction written or waiting to be, quota aside."""
        return self.kept[has] + sum(r.data is not None and _holds_interaction(r.row) == has
                                    for rs in self.pending.values() for r in rs)

    def _shard_name(self, k: int) -> str:
        return f"{SHARD_STEM}-{k:05d}.tfrecord" + (".gz" if self.config.compress else "")

    def _flush(self) -> None:
        if not self.buffer:
            return
        path = self.out_dir / self._shard_name(len(self.shards))
        tfrecord.write_records(path, self.buffer, compress=self.config.compress)
        self.shards.append(path)
        self.shard_counts.append(len(self.buffer))
        self.buffer = []

    def finish(self, sumo: str) -> Path:
        self._flush()
        index = self.out_dir / INDEX_NAME
        temporary = self.out_dir / f".{INDEX_NAME}.tmp"
        temporary.write_text("".join(json.dumps(r, sort_keys=True, separators=(",", ":")) + "\n" for r in self.rows))
        os.replace(temporary, index)
        manifest = {"generator": GENERATOR, "config": self.config.to_dict(), "sumo_version": sumo,
                    "num_scenes": self.num_scenes, "num_rejected": sum(r["status"] != "ok" for r in self.rows),
                    "shards": [{"name": p.name, "scenes": c} for p, c in zip(self.shards, self.shard_counts,
                                                                             strict=True)]}
        (self.out_dir / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        return index


def _holds_interaction(row: dict[str, Any]) -> bool:
    return bool(row["num_interactions"])


def _quota_full_row(row: dict[str, Any], has: bool, quota: int, config: CorpusConfig) -> dict[str, Any]:
    """The index row of an accepted scene the pool does not keep: its kind's quota is already full."""
    kind = "with" if has else "without"
    reason = (f"the pool already holds its {quota} scene(s) {kind} a logged occluded interaction "
              f"(interaction_share {config.interaction_share:g} of {config.n})")
    attempts = [*row["attempts"], Rejection(row["scenario_id"], row["traffic_seed"], SHARE_MISMATCH,
                                            reason).to_dict()]
    return {"family": row["family"], "seed": row["seed"], "map_index": row["map_index"], "map_id": row["map_id"],
            "slot": row["slot"], "traffic_seed": row["traffic_seed"], "attempts": attempts, "status": "rejected",
            "scenario_id": row["scenario_id"], "kind": SHARE_MISMATCH, "reason": reason}


def _clear_outputs(out_dir: Path) -> None:
    for pattern in (f"{SHARD_STEM}-*.tfrecord", f"{SHARD_STEM}-*.tfrecord.gz", INDEX_NAME, MANIFEST_NAME):
        for path in out_dir.glob(pattern):
            path.unlink()


@dataclass(frozen=True)
class MapTask:
    """A worker's unit: build map ``map_index`` of ``config`` and fill its scene slots."""

    config: CorpusConfig
    map_index: int
    cache_dir: str | None
    map_builder: MapBuilder | None


def _worker_map_slots(task: MapTask) -> list[SlotResult]:
    return build_map_slots(task.config, task.map_index, tuple(range(task.config.scenes_per_map)), task.cache_dir,
                           task.map_builder)


def _map_results(config: CorpusConfig, cache_dir: str | None, map_builder: MapBuilder | None,
                 want_more: Callable[[int], bool], stats: dict[str, int]) -> Iterator[tuple[int, list[SlotResult]]]:
    """(map index, slot results) as maps finish; maps are started in order while ``want_more(next)``."""

    next_map = 0

    def feed() -> tuple[int, MapTask] | None:  # asked again after every finished map
        nonlocal next_map
        if not want_more(next_map):
            return None
        next_map += 1
        return next_map - 1, MapTask(config, next_map - 1, cache_dir, map_builder)

    executor: Executor = (InlineExecutor() if config.workers == 0
                          else ProcessExecutor(config.workers, preload=("sim.corpus",)))
    results = executor.imap(_worker_map_slots, feed)
    try:
        for map_index, result in results:
            if isinstance(result, TaskFailure):
                yield map_index, _died(config, map_index, result)
            else:
                yield map_index, result
    finally:
        results.close()  # cancels maps not yet started
        stats["pool_restarts"] = getattr(executor, "pool_restarts", 0)


def _died(config: CorpusConfig, map_index: int, failure: TaskFailure) -> list[SlotResult]:
    family = config.family_of(map_index)
    map_id = f"{family}-s{config.seed}-{map_index:05d}"
    return [SlotResult(map_index, slot, None, {
        "family": family, "seed": config.seed, "map_index": map_index, "map_id": map_id, "slot": slot,
        "traffic_seed": -1, "attempts": [], "status": "rejected", "scenario_id": f"{map_id}-slot{slot}",
        "kind": WORKER_DIED if failure.worker_died else ERROR,
        "reason": ("the worker process building this map died (twice)" if failure.worker_died
                   else failure.error)})
        for slot in range(config.scenes_per_map)]


def build_corpus(config: CorpusConfig, out_dir: str | os.PathLike[str], progress: bool = True,
                 cache_dir: str | os.PathLike[str] | None = None,
                 map_builder: MapBuilder | None = None) -> CorpusSummary:
    """Build a corpus of ``config.n`` scenes into ``out_dir`` (shards, ``index.jsonl``, ``manifest.json``).

    Args:
        config: the corpus.
        out_dir: created if missing; earlier corpus files there are replaced.
        progress: show a tqdm bar on stderr.
        cache_dir: the network cache (default ``networks.cache.default_cache_dir()``).
        map_builder: ``(config, map_index) -> Scenario`` (default ``synthetic_map``); must be picklable
            (a module-level function) when ``config.workers > 0``.

    Returns:
        The summary; fewer than ``n`` scenes when ``config.map_limit`` maps did not give enough.
    """
    from tqdm import tqdm

    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _clear_outputs(out)
    writer = _Writer(config, out)
    stats = {"pool_restarts": 0, "maps_built": 0}

    def want_more(next_map: int) -> bool:
        if writer.done or next_map >= config.map_limit:
            return False
        in_flight = next_map - stats["maps_built"]
        done_slots = stats["maps_built"] * config.scenes_per_map

        def short(accepted: int, wanted: int) -> bool:  # the maps in flight are not expected to give enough
            rate = accepted / done_slots if done_slots else 1.0
            return accepted + in_flight * config.scenes_per_map * max(rate, 0.05) < wanted

        if writer.quota is not None:  # each kind of scene fills its own quota
            return any(short(writer.accepted_of_kind(has), wanted) for has, wanted in writer.quota.items()
                       if writer.kept[has] < wanted)
        return short(writer.accepted_so_far(), config.n)

    cache = None if cache_dir is None else os.fspath(cache_dir)
    results = _map_results(config, cache, map_builder, want_more, stats)
    try:
        with tqdm(total=config.n, desc="scenes", unit="scene", disable=not progress) as bar:
            for map_index, slot_results in results:
                stats["maps_built"] += 1
                before = writer.num_scenes
                writer.add(map_index, slot_results)
                bar.update(writer.num_scenes - before)
                num_rejected = sum(r["status"] != "ok" for r in writer.rows)
                bar.set_postfix_str(f"maps {stats['maps_built']}, rejected {num_rejected}")
                if writer.done:
                    break  # maps still running are not needed
    finally:
        results.close()  # shuts the pool down, cancelling maps not yet started
    if writer.num_scenes == 0:  # no manifest: a cache or a later call must not take this for a built corpus
        kinds = sorted({r["kind"] for r in writer.rows})
        first = next((r["reason"] for r in writer.rows if r["status"] != "ok"), "no map was built")
        raise CorpusBuildError(f"{out}: built no scene from {stats['maps_built']} map(s) (rejections: "
                               f"{', '.join(kinds) or 'none'}; first: {first}); no manifest.json was written, "
                               "so the next build starts again")
    index = writer.finish(_sumo_package_version())
    wall = time.perf_counter() - start
    rejected = [r for r in writer.rows if r["status"] != "ok"]
    counts: dict[str, int] = {}
    for row in rejected:
        counts[row["kind"]] = counts.get(row["kind"], 0) + 1
    attempts = sum(len(r["attempts"]) + (r["status"] == "ok") for r in writer.rows)
    return CorpusSummary(out_dir=out, num_scenes=writer.num_scenes, num_rejected=len(rejected),
                         rejection_counts=dict(sorted(counts.items())),
                         rejected=tuple((r["scenario_id"], r["kind"], r["reason"]) for r in rejected),
                         shards=tuple(writer.shards), index_path=index, maps_built=stats["maps_built"],
                         attempts=attempts, wall_time_s=wall,
                         scenes_per_min=60.0 * writer.num_scenes / wall if wall > 0 else 0.0,
                         pool_restarts=stats["pool_restarts"], type_mix=type_mix(writer.rows))


SCENE_BUILDER_MODULES = ("sim.corpus", "sim.traffic", "sim.sumo", "scenarios.synthetic", "scenarios.critical_scenes",
                         "scenarios.knobs", "scenarios.selection",
                         "scenarios.critical",
                         "scenarios.visibility", "scenarios.geometry", "scenarios.model", "scenarios.womd",
                         "scenarios.tfrecord")
"""Modules whose code decides a corpus's bytes (with ``networks/``, which the converter fingerprint covers)."""


@functools.lru_cache(maxsize=1)
def builder_fingerprint() -> str:
    """sha256 (16 hex digits) of the code that builds scenes: the scene builders' sources, the SUMO
    release and the network converter's fingerprint. A cached corpus is reused only by the same code."""
    from networks.cache import converter_fingerprint

    digest = hashlib.sha256(GENERATOR.encode())
    digest.update(converter_fingerprint().encode())
    digest.update(_sumo_package_version().encode())
    for name in SCENE_BUILDER_MODULES:
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            raise ValueError(f"builder_fingerprint: cannot find the source of module {name!r}")
        digest.update(name.encode())
        digest.update(Path(spec.origin).read_bytes())
    return digest.hexdigest()[:16]


def _sumo_package_version() -> str:
    """The installed libsumo package version (read without importing libsumo into the parent)."""
    try:
        return f"SUMO {importlib.metadata.version('libsumo')}"
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


TURNS = (TURN_LEFT, TURN_STRAIGHT, TURN_RIGHT, TURN_UTURN)


def type_mix(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The interaction types of a corpus's accepted index rows.

    Returns:
        ``interactions``: type -> count over every stored interaction; ``scenes``: type -> scenes
        whose primary interaction (the index row's ``interaction_type``) has it; ``by_family``:
        family -> type -> scenes likewise; ``scenes_with``: type -> scenes with at least one
        interaction of it; ``ego_turns``: family -> the ego's turn over the scene (``classify_turn``
        of its first-to-last heading change) -> scenes. Every type of
        ``scenarios.selection.INTERACTION_TYPES`` is listed (0 if absent).
    """
    def zeros() -> dict[str, int]:
        return dict.fromkeys(INTERACTION_TYPES, 0)

    interactions, scenes, scenes_with = zeros(), zeros(), zeros()
    by_family: dict[str, dict[str, int]] = {}
    turns: dict[str, dict[str, int]] = {}
    for row in rows:
        if row.get("status") != "ok":
            continue
        kinds = [i.get("type", "untyped") for i in row["interactions"]]
        for kind in kinds:
            interactions[kind] = interactions.get(kind, 0) + 1
        for kind in set(kinds):
            scenes_with[kind] = scenes_with.get(kind, 0) + 1
        primary = row.get("interaction_type", "untyped")
        scenes[primary] = scenes.get(primary, 0) + 1
        family = by_family.setdefault(str(row["family"]), zeros())
        family[primary] = family.get(primary, 0) + 1
        turn = turns.setdefault(str(row["family"]), dict.fromkeys(TURNS, 0))
        kind = str(row.get("ego_turn", "unknown"))
        turn[kind] = turn.get(kind, 0) + 1
    return {"interactions": interactions, "scenes": scenes, "scenes_with": scenes_with,
            "by_family": dict(sorted(by_family.items())), "ego_turns": dict(sorted(turns.items()))}


def format_type_mix(mix: dict[str, Any]) -> str:
    """``type_mix`` as text: one line per count table, types in ``INTERACTION_TYPES`` order."""
    def counts(table: dict[str, int]) -> str:
        return ", ".join(f"{kind} {n}" for kind, n in table.items() if n) or "none"

    lines = [f"interaction types: {counts(mix.get('interactions', {}))}",
             f"scenes by primary interaction: {counts(mix.get('scenes', {}))}"]
    lines += [f"  {family}: {counts(table)}" for family, table in mix.get("by_family", {}).items()]
    lines.append("ego turns: " + "; ".join(f"{family} {counts(table)}"
                                           for family, table in mix.get("ego_turns", {}).items()))
    return "".join(line + "\n" for line in lines)


def read_index(out_dir: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The rows of a corpus index (one per scene slot, accepted or rejected), in corpus order.

    Indexes written before the rename say ``scene_id`` where they now say ``scenario_id`` (the results'
    name), in a row and in its attempts; they are read under the new name.
    """
    path = Path(out_dir) / INDEX_NAME
    return [_renamed_ids(json.loads(line)) for line in path.read_text().splitlines() if line.strip()]


def _renamed_ids(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` with an old index's ``scene_id`` keys (its own and its attempts') as ``scenario_id``."""
    if "scene_id" in row:
        row["scenario_id"] = row.pop("scene_id")
    for attempt in row.get("attempts") or ():
        if "scene_id" in attempt:
            attempt["scenario_id"] = attempt.pop("scene_id")
    return row
