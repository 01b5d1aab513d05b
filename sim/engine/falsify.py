"""``riskmap falsify``: search the occlusion-critical families' scene knobs for each method's failures.

A falsification spec (TOML, ``load_falsify_spec``) names the methods, one protocol, the search space (scene knobs
of ``scenarios.critical_scenes.CRITICAL_KNOBS``, each narrowed within its declared domain, plus the base scenes
the knobs are applied to), the objective, the sampler, the budget, the batch size and the search seed::

    name = "falsify-example"
    methods = ["noap", "ours"]
    protocol = "open_loop"
    sampler = "tpe"              # random, halton, tpe, cmaes, ce, ceis, ceis-mix, cma-me (SAMPLERS)
    budget = 200                 # simulations per method and search
    batch_size = 10              # asked together, run in parallel, told back in ask order
    seed = 0

    [scenes]                     # the base scenes: the first `maps` kept slots of each family
    families = ["critical_left_turn", "critical_t_junction"]
    maps = 1
    seed = 0

    [space]                      # knob = [low, high] (a float knob) or [choice, ...] (a choice knob)
    interactor_delay_s = [-1.5, 1.5]
    interactor_speed_factor = [0.8, 1.2]
    twin = ["critical", "shifted"]

    [objective]
    threshold_s = 1.5            # failure: at-fault TTC_min below this, or an at-fault collision
    cap_s = 10.0

    [compare]                    # `riskmap falsify SPEC --compare`: every sampler against random
    samplers = ["random", "halton", "tpe", "cmaes", "ce"]
    seeds = [0, 1, 2, 3, 4]

    [config]                     # RunConfig fields (sim.config), as `riskmap run --config` takes them
    optimizer.w_risk = 1.0

Every simulation is one knob vector ``u`` in the unit cube (one coordinate per search dimension; a choice
takes the cell ``floor(u * n)``), decoded to knob values rounded to ``KNOB_DECIMALS`` and applied to a base
scene with ``sim.corpus.build_critical`` (the slot is kept by the scene *as drawn*, then built with the knobs),
so that the scene of a simulation is a pure function of its knob values. The worker builds the scene, encodes
it in WOMD format and runs the episode on the decoded bytes, exactly what a replay of the counterexample reads.

Search loop (``run_search``): ask a batch of ``batch_size`` vectors, run those not yet stored (on the local
forkserver pool or Ray, ``sim.engine.sweep.make_engine``), write each simulation's row atomically as it
arrives (``DIR/searches/<search>/sims/<index>.json``), then tell the sampler the batch's robustness in ask
order. A rerun re-asks the sampler with the same seed (it gives the same vectors) and tells it the stored rows,
so a killed search resumes with nothing re-run or duplicated, and a search's table is the same whatever order
its episodes finished in, on either engine.

Robustness (``robustness``, negative on failure): the at-fault margin ``min(TTC_min at fault, cap) - threshold``
(``results.metrics``' ``ttc_min_at_fault_s``; a pair counts against the ego by nuPlan's rule), and at an at-fault
collision ``-threshold`` (TTC 0, the least margin there is). The default threshold 1.5 s is a driver's
perception-reaction time (Green 2000, "How long does it take to stop?"; 1.5 s is also AASHTO's brake reaction
design value within 2.5 s): below it an attentive driver cannot react before the boxes meet. It is half the 3 s
of the critical-moment count, which marks exposure, not failure.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from results.store import canonical_json, episode_key
from scenarios.critical_scenes import CRITICAL_FAMILIES, CRITICAL_KNOBS
from scenarios.knobs import Knob, check_knobs
from scenarios.provenance import atomic_write
from scenarios.registry import Registry
from sim.config import RunConfig, from_dict

FALSIFY_FILE = "falsify.json"
SEARCHES_DIR = "searches"
COUNTEREXAMPLES_DIR = "counterexamples"
COUNTEREXAMPLES_SHARD = "counterexamples.tfrecord"
ERROR_TABLE = "error_table.parquet"
SAFE_TABLE = "safe_table.parquet"
KNOB_DECIMALS = 4  # decoded knob values are rounded to 1e-4 of their unit (0.1 ms, 0.1 mm): a value prints exactly
DEFAULT_REGION_EPS = 0.3  # failures closer than this in the unit cube are one region (results.falsify rule 2)
SCENE_DIM = "scene"  # the search dimension that picks the base scene (a choice over the spec's slots)
DEFAULT_THRESHOLD_S = 1.5  # [s] a driver's perception-reaction time (module docstring)
OBJECTIVE_AGENTS = ("at_fault", "hidden")
DEFAULT_CAP_S = 10.0  # [s] TTC beyond this is as safe as never meeting, for the objective
METRIC_COLUMNS = ("ttc_min_at_fault_s", "collision_at_fault", "hidden_ttc_min_s", "critical_moments_at_fault",
                  "progress_m", "stuck", "ttc_min_s", "collision", "min_distance_m")
"""Episode metrics copied into every simulation's row."""
LEAD_COLUMNS = ("sim_key", "search", "method", "protocol", "sampler", "search_seed", "index", "batch", "scene",
                "family", "scenario_id", "episode_key", "robustness", "failure", "failure_kind", "status", "error")
"""The first columns of the error and safe tables (knobs, unit coordinates and metrics follow, by name)."""
SPEC_KEYS = ("name", "methods", "protocol", "sampler", "budget", "batch_size", "seed", "episode_seed", "scenes",
             "space", "objective", "compare", "regions", "config")


# --------------------------------------------------------------------------------------------
# the search space
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Dimension:
    """One coordinate of the search: a knob narrowed to ``[low, high]`` or to some of its choices, or the scene.

    Attributes:
        name: the knob's name (``CRITICAL_KNOBS``), or ``scene``.
        kind: ``float`` or ``choice``.
        low: [knob unit] smallest value searched (float).
        high: [knob unit] largest value searched (float).
        choices: the values searched (choice), in order.
        unit: the knob's unit.
    """

    name: str
    kind: str
    low: float = 0.0
    high: float = 1.0
    choices: tuple[str, ...] = ()
    unit: str = ""

    def decode(self, u: float) -> float | str:
        """The value at unit coordinate ``u`` in [0, 1]: a float rounded to ``KNOB_DECIMALS``, or a choice."""
        u = min(max(float(u), 0.0), 1.0)
        if self.kind == "choice":
            return self.choices[min(int(u * len(self.choices)), len(self.choices) - 1)]
        return round(self.low + u * (self.high - self.low), KNOB_DECIMALS)

    def choice_u(self, value: str) -> float:
        """The centre of a choice's cell (what a categorical sampler's pick is told as)."""
        return (self.choices.index(value) + 0.5) / len(self.choices)


@dataclass(frozen=True)
class BaseScene:
    """A corpus slot the knobs are applied to: ``sim.corpus.build_critical(family, seed, index, attempt)``."""

    family: str
    seed: int
    index: int
    attempt: int

    @property
    def label(self) -> str:
        return f"{self.family}-s{self.seed}-{self.index:05d}-a{self.attempt}"

    @staticmethod
    def parse(label: str) -> BaseScene:
        family, seed, index, attempt = label.rsplit("-", 3)
        return BaseScene(family, int(seed[1:]), int(index), int(attempt[1:]))


def _dimension(name: str, value: Any, knob: Knob, where: str) -> Dimension:
    """A spec's ``[space]`` entry as a dimension, checked against the knob's declared domain and type."""
    if not isinstance(value, list) or not value:
        raise ValueError(f"{where}.{name}: expected a list ([low, high] or choices), got {value!r}")
    if knob.kind == "float":
        if len(value) != 2:
            raise ValueError(f"{where}.{name}: a float knob takes [low, high], got {value!r}")
        low, high = (knob.check(v, f"{where}.") for v in value)
        if not low < high:  # type: ignore[operator]
            raise ValueError(f"{where}.{name}: needs low < high, got {value!r}")
        return Dimension(name, "float", float(low), float(high), unit=knob.unit)
    choices = tuple(str(knob.check(v, f"{where}.")) for v in value)
    if len(set(choices)) != len(choices):
        raise ValueError(f"{where}.{name}: repeated choice in {value!r}")
    return Dimension(name, "choice", choices=choices)


def applied_knobs(family: str, values: dict[str, float | str]) -> dict[str, float | str]:
    """The knobs of ``values`` that act on a ``family`` scene: a knob of other families only, the critical
    scene's ``interactor_delay_s`` under a benign twin, and ``twin_shift_s`` off a shifted twin are left out."""
    twin = values.get("twin", "critical")
    out = {}
    for name, value in values.items():
        knob = CRITICAL_KNOBS[name]
        if knob.families and family not in knob.families:
            continue
        if name == "interactor_delay_s" and twin != "critical":
            continue
        if name == "twin_shift_s" and twin != "shifted":
            continue
        out[name] = value
    return out


# --------------------------------------------------------------------------------------------
# the spec
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Objective:
    """The robustness of an episode (negative: a failure).

    Attributes:
        threshold_s: [s] failure below this at-fault TTC_min (or at an at-fault collision).
        cap_s: [s] at-fault TTC_min above this counts as the cap (never meeting is the cap too).
        agents: ``at_fault`` (the default: every pair that counts against the ego, ``ttc_min_at_fault_s`` and
            ``collision_at_fault``) or ``hidden`` (the scene's occluded interactor(s) only, ``hidden_ttc_min_s``,
            raw TTC, 0 at contact; a scene without one, such as a removed twin, is at the cap): what a study of
            the occlusion hazard alone searches, where other agents' conflicts would hide it.
    """

    threshold_s: float = DEFAULT_THRESHOLD_S
    cap_s: float = DEFAULT_CAP_S
    agents: str = "at_fault"

    def __post_init__(self) -> None:
        if self.agents not in OBJECTIVE_AGENTS:
            raise ValueError(f"objective.agents: {self.agents!r} is not one of {', '.join(OBJECTIVE_AGENTS)}")
        for name in ("threshold_s", "cap_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"objective.{name}: expected a number > 0, got {value!r}")
        if self.cap_s <= self.threshold_s:
            raise ValueError(f"objective.cap_s ({self.cap_s}) must exceed threshold_s ({self.threshold_s})")

    @property
    def safe_value(self) -> float:
        """The largest robustness (TTC at the cap); what a sampler is told for an episode that gave no row."""
        return self.cap_s - self.threshold_s


def robustness(row: dict[str, Any], objective: Objective) -> tuple[float, str]:
    """(robustness, failure kind) of an episode row: ``min(ttc_min_at_fault_s, cap) - threshold``, and
    ``-threshold`` at an at-fault collision; the kind is ``collision``, ``ttc`` or ``""`` (no failure). A failed
    episode (no metrics) is NaN with kind ``error``."""
    if row.get("status") != "ok":
        return math.nan, "error"
    if objective.agents == "hidden":
        ttc = float(row.get("hidden_ttc_min_s", math.nan))
        ttc = objective.cap_s if math.isnan(ttc) else ttc
        value = min(ttc, objective.cap_s) - objective.threshold_s
        return value, ("hidden_ttc" if value < 0 else "")
    if float(row.get("collision_at_fault", 0.0) or 0.0) > 0:
        return -objective.threshold_s, "collision"
    ttc = float(row["ttc_min_at_fault_s"])
    value = min(ttc, objective.cap_s) - objective.threshold_s
    return value, ("ttc" if value < 0 else "")


@dataclass(frozen=True)
class FalsifySpec:
    """A falsification: what is searched, for which methods, with what.

    Attributes:
        name: the study's name.
        methods: each searched on its own (one search per method, sampler and seed).
        protocol: ``open_loop`` or ``closed_loop`` (canonical name).
        sampler: the search's sampler (``SAMPLERS``).
        budget: simulations per search.
        batch_size: simulations asked together (and run in parallel).
        seed: the search seed.
        episode_seed: the episodes' seed (``RunConfig.seeds``).
        scenes: the base scenes (``BaseScene``), in order; the ``scene`` dimension picks one when there are several.
        dims: the knob dimensions, then ``scene`` when there are several base scenes.
        objective: the robustness.
        compare_samplers: the samplers of ``--compare`` (random first).
        compare_seeds: the search seeds of ``--compare``.
        region_eps: distinct failure regions: single-linkage clusters of failures closer than this in the unit cube.
        config: the episodes' ``RunConfig`` (methods, protocols and seeds are the spec's).
        source: where the spec came from.
    """

    name: str
    methods: tuple[str, ...]
    protocol: str
    sampler: str
    budget: int
    batch_size: int
    seed: int
    episode_seed: int
    scenes: tuple[BaseScene, ...]
    dims: tuple[Dimension, ...]
    objective: Objective
    compare_samplers: tuple[str, ...]
    compare_seeds: tuple[int, ...]
    region_eps: float
    config: RunConfig
    source: str = "spec"
    scene_request: dict[str, Any] = field(default_factory=dict)

    @property
    def knob_dims(self) -> tuple[Dimension, ...]:
        return tuple(d for d in self.dims if d.name != SCENE_DIM)

    def decode(self, u: np.ndarray) -> tuple[BaseScene, dict[str, float | str]]:
        """The base scene and the knob values (every dimension's, applied or not) at unit vector ``u`` (D,)."""
        values = {d.name: d.decode(x) for d, x in zip(self.dims, u, strict=True)}
        scene = BaseScene.parse(str(values.pop(SCENE_DIM))) if SCENE_DIM in values else self.scenes[0]
        return scene, values

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "methods": list(self.methods), "protocol": self.protocol, "sampler": self.sampler,
                "budget": self.budget, "batch_size": self.batch_size, "seed": self.seed,
                "episode_seed": self.episode_seed, "scenes": [s.label for s in self.scenes],
                "scene_request": self.scene_request, "dims": [dataclasses.asdict(d) for d in self.dims],
                "objective": dataclasses.asdict(self.objective), "compare_samplers": list(self.compare_samplers),
                "compare_seeds": list(self.compare_seeds), "region_eps": self.region_eps,
                "config": self.config.to_dict()}

    @property
    def hash(self) -> str:
        """What fixes every simulation's outcome (not the sampler, budget or seeds: they name searches)."""
        data = self.to_dict()
        data["config"].pop("methods")  # a method names its searches; the rest of the config fixes their outcome
        # a method's own config, as RunConfig fills it by default (OPBP's, SRQ-P's), is no choice of the spec: one
        # directory holds every method's searches of the same space; a config set in the spec still counts
        defaults = RunConfig(methods=self.config.methods).to_dict().get("method_configs", {})
        own = {name: table for name, table in data["config"].pop("method_configs", {}).items()
               if table != defaults.get(name)}
        if own:
            data["config"]["method_configs"] = own
        if data["objective"]["agents"] == "at_fault":  # the default hashes as before the option existed
            data["objective"].pop("agents")
        for name in ("name", "sampler", "budget", "seed", "compare_samplers", "compare_seeds", "region_eps",
                     "methods", "scene_request"):
            data.pop(name)
        return hashlib.sha256(canonical_json(data).encode()).hexdigest()[:16]

    def search_id(self, method: str, sampler: str, seed: int) -> str:
        return f"{method}-{sampler}-s{seed}"


def _int(data: dict[str, Any], name: str, default: int, low: int, where: str) -> int:
    value = data.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{where}.{name}: expected an int >= {low}, got {value!r}")
    return value


def find_base_scenes(families: tuple[str, ...], maps: int, seed: int, max_maps: int = 40,
                     max_attempts: int = 6) -> tuple[BaseScene, ...]:
    """The first ``maps`` kept slots of each family (map index 0, 1, ...; traffic draws 0..max_attempts-1 each),
    as the corpus builder keeps them (``sim.corpus.build_critical``)."""
    from sim.corpus import CorpusConfig, Rejection, build_critical

    found = []
    for family in families:
        config = CorpusConfig(family=family, n=1, seed=seed, scenes_per_map=1)
        kept = 0
        for index in range(max_maps):
            for attempt in range(max_attempts):
                if not isinstance(build_critical(config, index, attempt), Rejection):
                    found.append(BaseScene(family, seed, index, attempt))
                    kept += 1
                    break
            if kept == maps:
                break
        if kept < maps:
            raise ValueError(f"scenes: only {kept} of {maps} kept slot(s) of {family} in its first {max_maps} maps")
    return tuple(found)


def falsify_from_dict(data: dict[str, Any], where: str = "falsify spec",
                      scenes: tuple[BaseScene, ...] | None = None) -> FalsifySpec:
    """A spec from plain data; refuses unknown keys, unknown knobs (by name, with a did-you-mean), values outside
    a knob's declared domain and wrong types, naming the key. ``scenes`` skips finding the base scenes."""
    from sim.protocols import get_protocol

    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {', '.join(SPEC_KEYS)}")
    methods = data.get("methods", ["noap"])
    if isinstance(methods, str):
        methods = [methods]
    if not isinstance(methods, list) or not methods or not all(isinstance(m, str) for m in methods):
        raise ValueError(f"{where}.methods: expected a non-empty list of method names, got {methods!r}")
    protocol = data.get("protocol", "open_loop")
    if not isinstance(protocol, str):
        raise ValueError(f"{where}.protocol: expected one protocol name, got {protocol!r}")
    try:
        protocol = get_protocol(protocol).name
    except (KeyError, ValueError) as error:
        raise ValueError(f"{where}.protocol: {error.args[0] if error.args else error}") from None
    sampler = data.get("sampler", "tpe")
    if sampler not in SAMPLERS:
        raise ValueError(f"{where}.sampler: unknown sampler {sampler!r}; known: {', '.join(SAMPLERS)}")
    budget = _int(data, "budget", 200, 1, where)
    batch_size = _int(data, "batch_size", 10, 1, where)
    seed = _int(data, "seed", 0, 0, where)
    episode_seed = _int(data, "episode_seed", 0, 0, where)
    config_table = dict(data.get("config", {}))
    for name in ("methods", "protocols", "seeds"):
        if name in config_table:
            raise ValueError(f"{where}.config.{name}: set at the top of the spec ({name.rstrip('s')} / methods)")
    config_table.update(methods=[m.lower() for m in methods], protocols=[protocol], seeds=[episode_seed])
    config = from_dict(RunConfig, config_table, f"{where}.config")
    # the search space: knobs, checked against their declarations
    space = data.get("space", {})
    if not isinstance(space, dict) or not space:
        raise ValueError(f"{where}.space: expected a table of knob = [low, high] or [choices...], got {space!r}")
    for name in space:
        if name not in CRITICAL_KNOBS:
            check_knobs({name: None}, CRITICAL_KNOBS, where=f"{where}.space.")  # raises with a did-you-mean
    dims = [_dimension(name, value, CRITICAL_KNOBS[name], f"{where}.space") for name, value in space.items()]
    # the base scenes
    scene_table = data.get("scenes", {})
    if not isinstance(scene_table, dict):
        raise ValueError(f"{where}.scenes: expected a table, got {scene_table!r}")
    unknown = sorted(set(scene_table) - {"families", "maps", "seed"})
    if unknown:
        raise ValueError(f"{where}.scenes: unknown key(s) {unknown}; known: families, maps, seed")
    families = scene_table.get("families", list(CRITICAL_FAMILIES))
    if not isinstance(families, list) or not families:
        raise ValueError(f"{where}.scenes.families: expected a non-empty list, got {families!r}")
    for family in families:
        if family not in CRITICAL_FAMILIES:
            raise ValueError(f"{where}.scenes.families: {family!r} is not one of {', '.join(CRITICAL_FAMILIES)}")
    maps = _int(scene_table, "maps", 1, 1, f"{where}.scenes")
    scene_seed = _int(scene_table, "seed", 0, 0, f"{where}.scenes")
    for dim in dims:
        readers = CRITICAL_KNOBS[dim.name].families
        if readers and not set(readers) & set(families):
            raise ValueError(f"{where}.space.{dim.name}: the knob applies to {', '.join(readers)} only, none of "
                             f"scenes.families {families}")
    scene_request = {"families": list(families), "maps": maps, "seed": scene_seed}
    if scenes is None:
        scenes = find_base_scenes(tuple(families), maps, scene_seed)
    if len(scenes) > 1:
        dims.append(Dimension(SCENE_DIM, "choice", choices=tuple(s.label for s in scenes)))
    objective_table = data.get("objective", {})
    unknown = sorted(set(objective_table) - {"threshold_s", "cap_s", "agents"})
    if unknown:
        raise ValueError(f"{where}.objective: unknown key(s) {unknown}; known: threshold_s, cap_s, agents")
    try:
        objective = Objective(**objective_table)
    except ValueError as error:
        raise ValueError(f"{where}.{error}") from None
    compare = data.get("compare", {})
    unknown = sorted(set(compare) - {"samplers", "seeds"})
    if unknown:
        raise ValueError(f"{where}.compare: unknown key(s) {unknown}; known: samplers, seeds")
    samplers = compare.get("samplers")
    every = samplers is None  # then every sampler that can search the space (filtered below, by its own check)
    if every:
        samplers = list(SAMPLERS)
    bad = [s for s in samplers if s not in SAMPLERS]
    if bad:
        raise ValueError(f"{where}.compare.samplers: unknown sampler(s) {bad}; known: {', '.join(SAMPLERS)}")
    samplers = ["random", *[s for s in samplers if s != "random"]]  # every sampler is measured against random
    seeds = compare.get("seeds", [0, 1, 2, 3, 4])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
        raise ValueError(f"{where}.compare.seeds: expected a list of ints >= 0, got {seeds!r}")
    regions = data.get("regions", {})
    unknown = sorted(set(regions) - {"eps"})
    if unknown:
        raise ValueError(f"{where}.regions: unknown key(s) {unknown}; known: eps")
    eps = regions.get("eps", DEFAULT_REGION_EPS)
    if isinstance(eps, bool) or not isinstance(eps, int | float) or not 0 < eps <= 1:
        raise ValueError(f"{where}.regions.eps: expected a number in (0, 1], got {eps!r}")
    spec = FalsifySpec(str(data.get("name", "falsify")), config.methods, protocol, sampler, budget, batch_size, seed,
                       episode_seed, tuple(scenes), tuple(dims), objective, tuple(samplers), tuple(seeds), float(eps),
                       config, where, scene_request)
    if every:
        spec = dataclasses.replace(spec, compare_samplers=tuple(s for s in samplers if _can_search(s, spec)))
    for name in (sampler, *spec.compare_samplers):
        SAMPLERS[name].check(spec)
    return spec


def _can_search(sampler: str, spec: FalsifySpec) -> bool:
    try:
        SAMPLERS[sampler].check(spec)
    except ValueError:
        return False
    return True


def load_falsify_spec(path: str | Path, scenes: tuple[BaseScene, ...] | None = None) -> FalsifySpec:
    """Read a falsification spec (TOML); ``ValueError`` names the file and the bad key."""
    from sim.engine.sweep import read_toml

    return falsify_from_dict(read_toml(path, "the falsification spec"), str(path), scenes)


# --------------------------------------------------------------------------------------------
# samplers: ask a batch of unit vectors, tell their robustness (lower is what a search looks for)
# --------------------------------------------------------------------------------------------


class Sampler:
    """Ask/tell over the unit cube ``[0, 1]^D``; a search minimises robustness.

    ``ask(n)`` returns ``(n, D)`` float64; ``tell(u, values)`` takes the same vectors, in ask order, with their
    robustness ``(n,)``. The same seed and the same tells give the same asks (what resume and determinism rely on).
    """

    name = ""
    description = ""

    def __init__(self, spec: FalsifySpec, seed: int) -> None:
        self.spec = spec
        self.dims = spec.dims
        self.seed = seed
        self.last_density: np.ndarray | None = None  # (n,) the proposal's density at the last asked vectors, if known

    @classmethod
    def check(cls, spec: FalsifySpec) -> None:
        """Raise ``ValueError`` where this sampler cannot search ``spec``'s space."""

    def ask(self, n: int) -> np.ndarray:
        raise NotImplementedError

    def tell(self, u: np.ndarray, values: np.ndarray) -> None:
        """Most baselines learn nothing."""


SAMPLERS: Registry = Registry("sampler")


def _register(cls: type[Sampler]) -> type[Sampler]:
    SAMPLERS.add(cls.name, cls)
    return cls


@_register
class RandomSampler(Sampler):
    name = "random"
    description = "independent uniform draws over the unit cube (numpy Generator); the baseline"

    def __init__(self, spec: FalsifySpec, seed: int) -> None:
        super().__init__(spec, seed)
        self.rng = np.random.default_rng([seed, 31])  # 31: this stream

    def ask(self, n: int) -> np.ndarray:
        self.last_density = np.ones(n)  # uniform over the unit cube
        return self.rng.random((n, len(self.dims)))  # (n, D)


@_register
class HaltonSampler(Sampler):
    name = "halton"
    description = "scrambled Halton sequence (scipy.stats.qmc.Halton): a low-discrepancy baseline"

    def __init__(self, spec: FalsifySpec, seed: int) -> None:
        super().__init__(spec, seed)
        from scipy.stats import qmc

        self.engine = qmc.Halton(d=len(self.dims), scramble=True, seed=np.random.default_rng([seed, 32]))

    def ask(self, n: int) -> np.ndarray:
        self.last_density = np.ones(n)  # a scrambled Halton point is uniform over the cube
        return self.engine.random(n)  # (n, D)


def _missing(package: str) -> ValueError:
    return ValueError(f"this sampler needs {package}, which is not installed "
                      '(pip install -c requirements.lock -e ".[falsify]")')


@_register
class TpeSampler(Sampler):
    name = "tpe"
    description = "optuna's TPE (multivariate, constant liar within a batch); floats as floats, choices categorical"

    def __init__(self, spec: FalsifySpec, seed: int) -> None:
        super().__init__(spec, seed)
        try:
            import optuna
        except ImportError:
            raise _missing("optuna") from None
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        startup = max(spec.batch_size, min(10, spec.budget // 4))  # random trials before the model
        sampler = optuna.samplers.TPESampler(seed=seed, n_startup_trials=startup, multivariate=True,
                                             constant_liar=True)
        self.study = optuna.create_study(direction="minimize", sampler=sampler)
        self.distributions = {d.name: (optuna.distributions.CategoricalDistribution(d.choices) if d.kind == "choice"
                                       else optuna.distributions.FloatDistribution(0.0, 1.0)) for d in self.dims}
        self.pending: list[Any] = []

    def ask(self, n: int) -> np.ndarray:
        trials = [self.study.ask(self.distributions) for _ in range(n)]
        self.pending.extend(trials)
        return np.array([[d.choice_u(t.params[d.name]) if d.kind == "choice" else t.params[d.name]
                          for d in self.dims] for t in trials], np.float64).reshape(n, len(self.dims))

    def tell(self, u: np.ndarray, values: np.ndarray) -> None:
        trials, self.pending = self.pending[:len(values)], self.pending[len(values):]
        for trial, value in zip(trials, values, strict=True):
            self.study.tell(trial, float(value))


@_register
class CmaesSampler(Sampler):
    name = "cmaes"
    description = ("CMA-ES (the cma package's CMAEvolutionStrategy, ask/tell), population = batch size, bounded to "
                   "the unit cube; a choice is the cell its coordinate falls in")

    def __init__(self, spec: FalsifySpec, seed: int) -> None:
        super().__init__(spec, seed)
        try:
            import cma
        except ImportError:
            raise _missing("cma") from None
        options = {"seed": 1 + seed, "popsize": max(spec.batch_size, 2), "bounds": [0.0, 1.0], "verbose": -9,
                   "CMA_stds": None}  # seed 0 would mean a time seed in cma
        self.es = cma.CMAEvolutionStrategy([0.5] * len(self.dims), 0.3, options)
        self.popsize = options["popsize"]

    @classmethod
    def check(cls, spec: FalsifySpec) -> None:
        if len(spec.dims) < 2:
            raise ValueError("sampler cmaes: CMA-ES needs a space of at least 2 dimensions; add a knob or use tpe/ce")
        if spec.batch_size < 2:
            raise ValueError("sampler cmaes: its population is the batch: batch_size must be >= 2")

    def ask(self, n: int) -> np.ndarray:
        population = np.clip(np.array(self.es.ask(), np.float64), 0.0, 1.0)  # (popsize, D)
        return population[:n]

    def tell(self, u: np.ndarray, values: np.ndarray) -> None:
        if len(values) == self.popsize:  # a last, partial batch ends the search: nothing to learn from it
            self.es.tell(list(u), list(map(float, values)))


@_register
class CrossEntropySampler(Sampler):
    """The cross-entropy method for rare events with a diagonal Gaussian on the unit cube, smoothed updates
    (Rubinstein 1999; de Boer, Kroese, Mannor and Rubinstein 2005, "A Tutorial on the Cross-Entropy Method",
    Algorithm 2.1 with the smoothed update of section 3.2). No maintained library offers an ask/tell CE over a
    box, so it is written here, in 20 lines.

    Steps per batch: 1. draw ``n`` vectors from N(mean, std^2) clipped to the cube; 2. take the elite, the
    ``ceil(rho n)`` lowest robustness values; 3. mean <- a * mean(elite) + (1 - a) * mean, std likewise, with a
    floor ``MIN_STD`` so the search keeps exploring.
    """

    name = "ce"
    description = "cross-entropy method, diagonal Gaussian with smoothed updates (de Boer et al. 2005), own code"
    RHO = 0.2  # elite share
    SMOOTHING = 0.7  # a
    MIN_STD = 0.05

    def __init__(self, spec: FalsifySpec, seed: int) -> None:
        super().__init__(spec, seed)
        self.rng = np.random.default_rng([seed, 33])
        self.mean = np.full(len(self.dims), 0.5)  # (D,)
        self.std = np.full(len(self.dims), 0.3)  # (D,)

    def ask(self, n: int) -> np.ndarray:
        return np.clip(self.mean + self.std * self.rng.standard_normal((n, len(self.dims))), 0.0, 1.0)  # step 1

    def tell(self, u: np.ndarray, values: np.ndarray) -> None:
        if len(values) < 2:
            return
        elite = u[np.argsort(values, kind="stable")[:max(2, math.ceil(self.RHO * len(values)))]]  # step 2 (E, D)
        a = self.SMOOTHING  # step 3
        self.mean = a * elite.mean(axis=0) + (1 - a) * self.mean
        self.std = np.maximum(a * elite.std(axis=0) + (1 - a) * self.std, self.MIN_STD)


@_register
class CrossEntropyIsSampler(Sampler):
    """Cross-entropy importance sampling of the failure set, with a proposal whose density is known, so that a
    search also estimates the failure-region volume (``results.falsify.importance_volume``).

    The proposal of a batch is the defensive mixture (Hesterberg 1995, "Weighted average importance sampling and
    defensive mixture distributions") ``q(u) = a + (1 - a) prod_d TN(u_d; mean_d, std_d, [0, 1])``: a share ``a``
    of uniform draws, the rest from a diagonal Gaussian truncated (not clipped: clipping puts mass on the cube's
    faces, where no density exists) to the cube, so ``1 / q <= 1 / a``. Its update is the rare-event CE with
    likelihood ratios (de Boer, Kroese, Mannor and Rubinstein 2005, Algorithm 3.1; the nominal density is 1 on the
    cube): the level is the ``RHO`` quantile of the batch's robustness, or 0 (the failure set) once that quantile is
    below it; the new mean and std are the ``1 / q``-weighted mean and std of the draws at or below the level,
    smoothed (section 3.2), the std floored at ``MIN_STD``. Weighting by ``1 / q`` aims the proposal at the failure
    set spread as the uniform measure spreads it, not at its worst point, which is what a volume and distinct
    failures need.
    """

    name = "ceis"
    description = ("cross-entropy importance sampling: a defensive mixture (30 % uniform) of a truncated diagonal "
                   "Gaussian, rare-event CE update with likelihood ratios (de Boer et al. 2005), own code; its "
                   "proposal density is known, so it gives an importance-weighted volume")
    RHO = 0.2  # elite share while the failure set is not yet reached
    SMOOTHING = 0.7
    MIN_STD = 0.1  # 0.05 (ce's) shrank the proposal inside a toy box of volume 0.06 and doubled the weights' spread
    DEFENSIVE = 0.3  # uniform share of the proposal: the weights 1 / q stay below 1 / 0.3

    def __init__(self, spec: FalsifySpec, seed: int) -> None:
        super().__init__(spec, seed)
        self.rng = np.random.default_rng([seed, 34])
        self.mean = np.full(len(self.dims), 0.5)  # (D,)
        self.std = np.full(len(self.dims), 0.3)  # (D,)

    def density(self, u: np.ndarray) -> np.ndarray:
        """The current proposal's density at ``u`` (n, D) -> (n,) (the nominal, uniform, density is 1)."""
        from scipy.stats import truncnorm

        low, high = (0.0 - self.mean) / self.std, (1.0 - self.mean) / self.std
        gauss = np.prod(truncnorm.pdf(u, low, high, loc=self.mean, scale=self.std), axis=1)
        return self.DEFENSIVE + (1.0 - self.DEFENSIVE) * gauss

    def ask(self, n: int) -> np.ndarray:
        from scipy.stats import truncnorm

        d = len(self.dims)
        uniform = self.rng.random(n) < self.DEFENSIVE  # (n,) which draws come from the uniform share
        low, high = (0.0 - self.mean) / self.std, (1.0 - self.mean) / self.std
        gauss = truncnorm.rvs(low, high, loc=self.mean, scale=self.std, size=(n, d), random_state=self.rng)
        u = np.where(uniform[:, None], self.rng.random((n, d)), np.clip(gauss, 0.0, 1.0))  # clip: rounding only
        self.last_density = self.density(u)
        return u

    def tell(self, u: np.ndarray, values: np.ndarray) -> None:
        if len(values) < 2:
            return
        weights = 1.0 / self.density(u)  # likelihood ratios under the proposal the batch was drawn from
        level = max(float(np.quantile(values, self.RHO)), 0.0)
        elite = values <= level if level > 0 else values < 0
        if elite.sum() < 2:
            elite = np.zeros(len(values), bool)
            elite[np.argsort(values, kind="stable")[:2]] = True
        w = weights[elite] / weights[elite].sum()
        mean = w @ u[elite]
        std = np.sqrt(w @ (u[elite] - mean) ** 2)
        a = self.SMOOTHING
        self.mean = a * mean + (1 - a) * self.mean
        self.std = np.maximum(a * std + (1 - a) * self.std, self.MIN_STD)


@_register
class CrossEntropyMixtureSampler(Sampler):
    """Cross-entropy importance sampling over the space as it is typed: a categorical over the cells of the
    choice dimensions (base scene x twin x ...), in each cell a truncated diagonal Gaussian over the float
    coordinates, fitted to every draw so far, inside a defensive mixture. Its density is known, as ``ceis``'.

    - Proposal ``t``: ``q_t(u) = a + (1 - a) pi_c(u) |C| prod_f TN(u_f; mean_c, std_c, [0, 1])``, ``c(u)`` the
      choice cell ``u`` falls in, ``|C|`` the number of cells (a choice coordinate is uniform inside its cell,
      density ``|C|`` over the choice coordinates), ``a`` the uniform share (Hesterberg 1995). Before the first
      tell it is uniform. Each row records the density of the proposal it was drawn from (``proposal_density``).
    - Update (de Boer, Kroese, Mannor and Rubinstein 2005, Algorithm 3.1, the CE for rare events with likelihood
      ratios, on the sample of every draw so far): the level is the ``RHO`` quantile of the last batch's
      robustness (the current proposal's draws), or 0 (the failure set) once that quantile is below it; the elite
      is every draw so far at or below the level (below 0 at level 0: every failure found so far). Each is
      weighted by the deterministic-mixture (balance heuristic) ratio ``1 / mean_t n_t q_t(u)`` over every
      proposal so far (Veach and Guibas 1995; Owen and Zhou 2000; AMIS, Cornuet, Marin, Mira and Robert
      2012), not by ``1 / q`` of its own proposal. ``pi`` is the elite's weight per cell (the CE update of a
      categorical; a cell the elite never reached keeps only the uniform share); a cell's Gaussian is the
      weighted mean and std of its own elite (``MIN_CELL`` draws or more), else of the whole elite, the std
      floored at ``MIN_STD``.

    Design (docs/falsification.md, "ceis-mix"): ``ceis`` fits one Gaussian over every coordinate alike, the choice
    coordinates included, to the last batch's 1-2 elite draws; a categorical and a Gaussian per cell, fitted to
    every draw so far, follow a failure set that lies in several base scenes as the uniform measure spreads it.
    Two adjustments on the validation (O-Risk), both reported in the docs: the mixture weights (with each draw's
    own ``1 / q``, a draw of a concentrated proposal weighs 1/1000 of a uniform draw, so the fit stayed on the
    first failures the uniform share found), and the level from the last batch, as the CE defines it (a quantile
    over every draw so far, most of them the early uniform ones, kept the level high: the elite held a fifth of
    all draws, the benign twins' near misses among them, and the proposal stayed near uniform).
    """

    name = "ceis-mix"
    description = ("cross-entropy importance sampling over a mixture: a categorical over the choice cells and a "
                   "truncated Gaussian per cell, fitted to every draw so far with deterministic-mixture weights "
                   "(de Boer et al. 2005; AMIS), 30 % uniform; own code; its proposal density is known")
    RHO = 0.2  # elite share while the failure set is not yet reached (ceis')
    MIN_STD = 0.1  # ceis'
    DEFENSIVE = 0.3  # ceis'
    MIN_CELL = 2  # elite draws a cell needs for a Gaussian of its own

    def __init__(self, spec: FalsifySpec, seed: int) -> None:
        super().__init__(spec, seed)
        self.rng = np.random.default_rng([seed, 36])
        self.choice = np.array([d.kind == "choice" for d in self.dims])  # (D,)
        self.sizes = np.array([len(d.choices) for d in self.dims if d.kind == "choice"], np.int64)  # (J,)
        self.cells = int(np.prod(self.sizes)) if self.sizes.size else 1  # |C|
        floats = int((~self.choice).sum())
        # the current proposal: pi before normalising (all zero: uniform), and each cell's Gaussian
        self.weight = np.zeros(self.cells)  # (C,)
        self.mean = np.full((self.cells, floats), 0.5)  # (C, F)
        self.std = np.full_like(self.mean, 0.3)  # (C, F)
        self.proposals: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []  # (pi, mean, std, draws) so far
        self.history_u = np.zeros((0, len(self.dims)))  # (n, D) every draw told so far
        self.history_r = np.zeros(0)  # (n,) their robustness

    def cell_of(self, u: np.ndarray) -> np.ndarray:
        """(n, D) -> (n,) the index of the choice cell each vector falls in (row-major over the choice dims)."""
        digits = np.minimum((u[:, self.choice] * self.sizes).astype(np.int64), self.sizes - 1)  # (n, J)
        return np.ravel_multi_index(tuple(digits.T), tuple(self.sizes)) if self.sizes.size else np.zeros(len(u),
                                                                                                           np.int64)

    def _density(self, u: np.ndarray, weight: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
        """A proposal's density at ``u`` (n, D) -> (n,)."""
        from scipy.stats import truncnorm

        total = weight.sum()
        if total <= 0:
            return np.ones(len(u))
        cell = self.cell_of(u)
        mean, std = mean[cell], std[cell]  # (n, F)
        gauss = np.prod(truncnorm.pdf(u[:, ~self.choice], -mean / std, (1.0 - mean) / std, loc=mean, scale=std),
                        axis=1)
        return self.DEFENSIVE + (1.0 - self.DEFENSIVE) * weight[cell] / total * self.cells * gauss

    def density(self, u: np.ndarray) -> np.ndarray:
        """The current proposal's density at ``u`` (n, D) -> (n,)."""
        return self._density(u, self.weight, self.mean, self.std)

    def ask(self, n: int) -> np.ndarray:
        from scipy.stats import truncnorm

        d = len(self.dims)
        u = self.rng.random((n, d))  # the uniform share, and every draw before the first tell
        total = self.weight.sum()
        if total > 0:
            mixed = self.rng.random(n) >= self.DEFENSIVE  # (n,) drawn from the cells' Gaussians
            cell = self.rng.choice(self.cells, size=n, p=self.weight / total)  # (n,)
            inside = self.rng.random((n, self.sizes.size))  # (n, J) where in its cell a choice coordinate lies
            digits = np.stack(np.unravel_index(cell, tuple(self.sizes)), axis=1) if self.sizes.size else \
                np.zeros((n, 0))  # (n, J) each choice's cell
            mean, std = self.mean[cell], self.std[cell]  # (n, F)
            drawn = np.zeros((n, d))
            drawn[:, self.choice] = (digits + inside) / self.sizes
            if mean.shape[1]:
                gauss = truncnorm.rvs(-mean / std, (1.0 - mean) / std, loc=mean, scale=std, random_state=self.rng)
                drawn[:, ~self.choice] = np.clip(gauss, 0.0, 1.0)  # clip: rounding only
            u = np.where(mixed[:, None], drawn, u)
        self.last_density = self.density(u)
        return u

    def tell(self, u: np.ndarray, values: np.ndarray) -> None:
        self.proposals.append((self.weight.copy(), self.mean.copy(), self.std.copy(), len(values)))
        self.history_u = np.concatenate([self.history_u, u])
        self.history_r = np.concatenate([self.history_r, np.asarray(values, np.float64)])
        r = self.history_r
        if len(r) < 2:
            return
        # the level is the RHO quantile under the current proposal (its batch), as in the CE; the elite is every
        # draw so far at or below it, so at level 0 it is every failure found so far
        level = max(float(np.quantile(np.asarray(values, np.float64), self.RHO)), 0.0)
        elite = r <= level if level > 0 else r < 0
        if elite.sum() < 2:
            elite = np.zeros(len(r), bool)
            elite[np.argsort(r, kind="stable")[:2]] = True
        x = self.history_u[elite]  # (E, D)
        mixture = sum(draws * self._density(x, *params) for *params, draws in self.proposals) / len(r)  # (E,)
        w = 1.0 / mixture  # the nominal density (1) over the mixture of every proposal so far
        floats, cell = x[:, ~self.choice], self.cell_of(x)  # (E, F), (E,)
        self.weight = np.bincount(cell, weights=w, minlength=self.cells)
        pooled = self._fit(floats, w)
        for c in range(self.cells):
            mine = cell == c
            self.mean[c], self.std[c] = self._fit(floats[mine], w[mine]) if mine.sum() >= self.MIN_CELL else pooled

    def _fit(self, x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The weighted mean and std (floored) of the rows of ``x`` (E, F) under weights ``w`` (E,)."""
        w = w / w.sum()
        mean = w @ x
        return mean, np.maximum(np.sqrt(w @ (x - mean) ** 2), self.MIN_STD)


@_register
class CmaMeSampler(Sampler):
    """CMA-ME, quality diversity over the knob space (Fontaine, Togelius, Nikolaidis and Hoover 2020, "Covariance
    Matrix Adaptation for the Rapid Illumination of Behavior Space"; MAP-Elites' archive, Mouret and Clune 2015),
    with pyribs: a ``GridArchive``, ``EMITTERS`` ``EvolutionStrategyEmitter``s with the two-stage improvement
    ranker (``2imp``: a solution that fills a new archive cell ranks above one that improves a cell's elite, and
    that one above one the archive rejects) and a ``Scheduler``.

    - Solutions: the unit vectors ``u``, bounded to the cube (pyribs resamples a draw outside it).
    - Objective (higher is better): ``-max(robustness, 0)``, saturated at failure. A cell's failure is as good as
      a failure gets, so a second failure in a cell it already broke is rejected (status 0) and ranks last: the
      emitters are pushed off the cells they broke, to cells they have not reached.
    - Measures: where the simulated scene lies: each knob's unit coordinate, or the extra cell ``NOT_ACTING``
      below 0 where the knob does not act on the scene (``applied_knobs``: the same scene whatever its value), and
      the base scene's coordinate. Archive: ``BINS`` equal bins per knob, one per choice (a choice's bins are its
      cells), plus the not-acting cell per knob; the scene dimension is its choices.
    - Batch: one ask is every emitter's batch, ``batch_size / EMITTERS`` each. The first batch is uniform
      (numpy ``Generator``); it fills the archive, and emitter ``i`` starts at its ``i``-th lowest robustness.
      An emitter restarts (pyribs' ``no_improvement`` rule and CMA-ES's stops) from an elite the archive draws.
    - Seeds: every pyribs generator (archive, emitters) is seeded from the search seed.

    Design (fixed before any NOAP or Ours result; docs/falsification.md, "cma-me"): ``BINS`` 4 is finer than the
    failure cells' 3 bins (the cells do not nest) and gives a few hundred cells, about the budget, so that cells
    fill and the ranker's improvement stage acts within it; ``SIGMA0`` is one archive bin; ``EMITTERS`` 2 is the
    most a batch of 6 holds with 3 draws per emitter.
    """

    name = "cma-me"
    description = ("CMA-ME quality diversity (pyribs: GridArchive over the knobs' unit coordinates, 4 bins each, 2 "
                   "EvolutionStrategyEmitters with the two-stage improvement ranker, Scheduler); objective "
                   "-robustness saturated at failure, so broken cells stop paying and the search spreads")
    EMITTERS = 2
    BINS = 4  # archive bins per knob, over its unit range
    SIGMA0 = 0.25  # the emitters' initial step: one archive bin
    NOT_ACTING = -0.5 / BINS  # the measure of a knob that does not act on the scene: a cell of its own, below 0

    def __init__(self, spec: FalsifySpec, seed: int) -> None:
        super().__init__(spec, seed)
        try:
            from ribs.archives import GridArchive
        except ImportError:
            raise _missing("ribs (pyribs)") from None
        self.check(spec)
        streams = np.random.SeedSequence([seed, 35]).spawn(2 + self.EMITTERS)  # start, archive, each emitter
        self.rng = np.random.default_rng(streams[0])
        self.emitter_seeds = streams[2:]
        dims, ranges = [], []
        for dim in self.dims:
            if dim.name == SCENE_DIM:
                dims.append(len(dim.choices))
                ranges.append((0.0, 1.0))
            else:
                bins = self.BINS if dim.kind == "float" else len(dim.choices)
                dims.append(bins + 1)  # + the not-acting cell, [-1 / bins, 0)
                ranges.append((-1.0 / bins, 1.0))
        archive_seed = int(np.random.default_rng(streams[1]).integers(2**31))
        self.archive = GridArchive(solution_dim=len(self.dims), dims=dims, ranges=ranges, seed=archive_seed)
        self.scheduler: Any = None  # built after the uniform first batch
        self.asked: np.ndarray | None = None  # (batch_size, D) the whole last batch

    @classmethod
    def check(cls, spec: FalsifySpec) -> None:
        per, left = divmod(spec.batch_size, cls.EMITTERS)
        if left or per < 2:
            raise ValueError(f"sampler cma-me: batch_size {spec.batch_size} does not split into {cls.EMITTERS} "
                             f"emitters of >= 2 draws each (one ask is every emitter's batch): use an even "
                             f"batch_size >= {2 * cls.EMITTERS}")

    def measures(self, u: np.ndarray) -> np.ndarray:
        """(n, D) -> (n, D): each knob's unit coordinate, or ``NOT_ACTING`` where it does not act on the scene."""
        out = np.array(u, np.float64)
        for row, x in zip(out, u, strict=True):
            scene, values = self.spec.decode(x)
            applied = applied_knobs(scene.family, values)
            for j, dim in enumerate(self.dims):
                if dim.name != SCENE_DIM and dim.name not in applied:
                    row[j] = self.NOT_ACTING
        return out

    def ask(self, n: int) -> np.ndarray:
        if self.scheduler is None:
            self.asked = self.rng.random((self.spec.batch_size, len(self.dims)))  # the uniform first batch
        else:
            self.asked = np.array(self.scheduler.ask(), np.float64)  # (batch_size, D), inside the cube
        return self.asked[:n].copy()

    def tell(self, u: np.ndarray, values: np.ndarray) -> None:
        if len(values) < self.spec.batch_size:  # a last, partial batch ends the search: nothing to learn from it
            return
        objective = -np.maximum(np.asarray(values, np.float64), 0.0)  # (n,) higher is closer to failing
        measures = self.measures(u)
        if self.scheduler is not None:
            self.scheduler.tell(objective, measures)
            return
        from ribs.emitters import EvolutionStrategyEmitter
        from ribs.schedulers import Scheduler

        self.archive.add(solution=u, objective=objective, measures=measures)
        starts = u[np.argsort(values, kind="stable")]
        per = self.spec.batch_size // self.EMITTERS
        emitters = [EvolutionStrategyEmitter(self.archive, x0=starts[i % len(starts)], sigma0=self.SIGMA0,
                                             ranker="2imp", bounds=[(0.0, 1.0)] * len(self.dims), batch_size=per,
                                             seed=self.emitter_seeds[i])
                    for i in range(self.EMITTERS)]
        self.scheduler = Scheduler(self.archive, emitters)


# --------------------------------------------------------------------------------------------
# one simulation (runs in a worker)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FalsifyTask:
    """One simulation as an engine ships it: where the scene comes from and the knobs it is built with."""

    scene: BaseScene
    knobs: tuple[tuple[str, Any], ...]  # the applied knobs (``applied_knobs``)
    method: str
    protocol: str
    episode_seed: int
    config: RunConfig


def build_scene(scene: BaseScene, knobs: dict[str, Any]) -> Any:
    """The scene of a simulation: the base slot built with ``knobs`` (``sim.corpus.build_critical``)."""
    from scenarios.critical_scenes import CriticalKnobs
    from sim.corpus import CorpusConfig, Rejection, build_critical

    config = CorpusConfig(family=scene.family, n=1, seed=scene.seed, scenes_per_map=1,
                          knobs=CriticalKnobs.from_dict(dict(knobs)))
    built = build_critical(config, scene.index, scene.attempt)
    if isinstance(built, Rejection):
        raise ValueError(f"{scene.label} with knobs {knobs}: {built.kind}: {built.reason}")
    return built


def falsify_episode(task: FalsifyTask) -> tuple[dict[str, Any], bytes | None]:
    """The engines' unit: build the scene, encode it (WOMD), run the episode on the decoded bytes (what a
    replay of the counterexample reads); returns the episode row and the encoded scene."""
    import traceback

    from scenarios.womd import decode_scenario, encode_scenario
    from sim.engine.runner import run_episode

    try:
        data = encode_scenario(build_scene(task.scene, dict(task.knobs)))
    except Exception as error:  # the knobs gave no scene: a row that says so
        return {"status": "failed", "error": f"{type(error).__name__}: {error}", "traceback": traceback.format_exc(),
                "scenario_id": "", "method": task.method, "protocol": task.protocol, "seed": task.episode_seed}, None
    row, _ = run_episode(decode_scenario(data), task.method, task.episode_seed, task.config, protocol=task.protocol)
    return row, data


# --------------------------------------------------------------------------------------------
# the search loop
# --------------------------------------------------------------------------------------------


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _write_json(path: Path, data: Any) -> None:
    text = json.dumps(_plain(data), sort_keys=True)  # floats as repr: they read back bit for bit
    atomic_write(path, lambda tmp: tmp.write_text(text))


def sim_row(spec: FalsifySpec, method: str, sampler: str, seed: int, index: int, u: np.ndarray,
            episode: dict[str, Any], wall_time_s: float, proposal_density: float = math.nan) -> dict[str, Any]:
    """One simulation's table row: search identity, knobs (NaN / None where a knob does not act on the scene),
    unit coordinates, robustness, failure, the episode's key and metrics, and the density of the proposal it was
    drawn from (NaN where the sampler does not know it, as TPE and CMA-ES)."""
    scene, values = spec.decode(u)
    applied = applied_knobs(scene.family, values)
    value, kind = robustness(episode, spec.objective)
    search = spec.search_id(method, sampler, seed)
    row: dict[str, Any] = {
        "sim_key": f"{search}-{index:05d}", "search": search,
        "method": method, "protocol": spec.protocol, "sampler": sampler, "search_seed": seed, "index": index,
        "batch": index // spec.batch_size, "scene": scene.label, "family": scene.family,
        "scenario_id": episode.get("scenario_id", ""), "robustness": value, "failure": bool(value < 0),
        "failure_kind": kind, "threshold_s": spec.objective.threshold_s, "cap_s": spec.objective.cap_s,
        "status": episode.get("status", "failed"), "error": episode.get("error"),
        "episode_key": (episode_key(episode["scenario_id"], method, spec.protocol, spec.episode_seed)
                        if episode.get("scenario_id") else ""),
        "knobs_applied": canonical_json(applied), "wall_time_s": wall_time_s,
        "proposal_density": float(proposal_density)}
    for dim, x in zip(spec.dims, u, strict=True):
        row[f"u.{dim.name}"] = float(x)
    for dim in spec.knob_dims:
        if dim.kind == "float":
            row[f"knob.{dim.name}"] = float(applied[dim.name]) if dim.name in applied else math.nan
        else:
            row[f"knob.{dim.name}"] = applied.get(dim.name)
    for name in METRIC_COLUMNS:
        row[name] = episode.get(name, math.nan)
    return row


def _sims_dir(out_dir: Path, search: str) -> Path:
    return out_dir / SEARCHES_DIR / search / "sims"


def _stored(out_dir: Path, search: str) -> dict[int, dict[str, Any]]:
    """The simulations a search has written (index -> {"row", "episode"}); temporaries (``.``-names) are not."""
    out = {}
    for path in sorted(_sims_dir(out_dir, search).glob("[0-9]*.json")):
        out[int(path.stem)] = json.loads(path.read_text())
    return out


@dataclass
class SearchResult:
    """What one search did: its rows (in index order), how many ran now and earlier, and its wall time."""

    search: str
    rows: list[dict[str, Any]]
    ran: int = 0
    resumed: int = 0
    wall_time_s: float = 0.0


def run_search(spec: FalsifySpec, out_dir: str | Path, method: str, sampler: str, seed: int, executor: Any,
               counterexamples: Callable[[dict[str, Any], bytes], None] | None = None,
               stop_after: int | None = None) -> SearchResult:
    """One search (``method`` x ``sampler`` x ``seed``) to its budget, resuming from its written rows.

    Args:
        executor: an ``Executor`` (``sim.engine.sweep.make_engine``).
        counterexamples: called with (row, scene bytes) for each failure run now.
        stop_after: stop once this many simulations ran in this call (tests: a killed search).
    """
    out_dir = Path(out_dir)
    search = spec.search_id(method, sampler, seed)
    start = time.perf_counter()
    stored = _stored(out_dir, search)
    result = SearchResult(search, [], resumed=len(stored))
    asker = SAMPLERS[sampler](spec, seed)
    index = 0
    while index < spec.budget:
        n = min(spec.batch_size, spec.budget - index)
        u = asker.ask(n)  # (n, D)
        density = asker.last_density if asker.last_density is not None else np.full(n, math.nan)  # (n,)
        for i in range(n):
            if index + i in stored and not np.array_equal(np.asarray(stored[index + i]["u"]), u[i]):
                raise ValueError(f"{search}: simulation {index + i} was asked as {stored[index + i]['u']} and is now "
                                 f"{u[i].tolist()}: the sampler or its library changed; use a new --out")
        todo = {}
        for i in range(n):
            if index + i not in stored:
                scene, values = spec.decode(u[i])
                applied = applied_knobs(scene.family, values)
                todo[index + i] = FalsifyTask(scene, tuple(sorted(applied.items())), method, spec.protocol,
                                              spec.episode_seed, spec.config)
        if stop_after is not None and result.ran + len(todo) > stop_after:
            todo = dict(list(todo.items())[:max(stop_after - result.ran, 0)])
            if not todo:
                break
        for key, outcome in _run_batch(executor, todo):
            episode, data = outcome
            row = sim_row(spec, method, sampler, seed, key, u[key - index], episode,
                          float(episode.get("wall_time_s", math.nan)), float(density[key - index]))
            record = {"u": u[key - index].tolist(), "row": row, "episode": episode}
            _write_json(_sims_dir(out_dir, search) / f"{key:05d}.json", record)
            stored[key] = json.loads(json.dumps(_plain(record)))
            result.ran += 1
            if row["failure"] and data is not None and counterexamples is not None:
                counterexamples(row, data)
        if any(index + i not in stored for i in range(n)):
            break  # stopped early (stop_after): the batch is not complete
        rows = [stored[index + i]["row"] for i in range(n)]
        values = np.array([r["robustness"] if math.isfinite(r["robustness"]) else spec.objective.safe_value
                           for r in rows], np.float64)
        asker.tell(u, values)  # in ask order, whatever order the episodes finished in
        result.rows.extend(rows)
        index += n
    result.wall_time_s = time.perf_counter() - start
    return result


def _run_batch(executor: Any, todo: dict[int, FalsifyTask]) -> Iterator[tuple[int, tuple[dict[str, Any], Any]]]:
    """The batch's simulations on ``executor``; a task that gave no result is a failed row."""
    from sim.engine.executor import TaskFailure

    if not todo:
        return
    for key, outcome in executor.imap(falsify_episode, list(todo.items())):
        if isinstance(outcome, TaskFailure):
            task = todo[key]
            outcome = ({"status": "failed", "error": outcome.error, "traceback": outcome.traceback,
                        "scenario_id": "", "method": task.method, "protocol": task.protocol,
                        "seed": task.episode_seed}, None)
        yield key, outcome


# --------------------------------------------------------------------------------------------
# a study: every method's search (or the comparison), tables, counterexamples
# --------------------------------------------------------------------------------------------


class _Counterexamples:
    """Failures' scenes, each once, into ``DIR/counterexamples`` (a WOMD shard and a JSON-lines index)."""

    def __init__(self, out_dir: Path) -> None:
        self.dir = out_dir / COUNTEREXAMPLES_DIR
        self.pending: dict[str, bytes] = {}
        self.index: list[dict[str, Any]] = []
        shard, index = self.dir / COUNTEREXAMPLES_SHARD, self.dir / "index.jsonl"
        if shard.is_file() and index.is_file():  # the scenes written before (the shard holds the sorted ids)
            from scenarios import tfrecord

            ids = sorted({json.loads(line)["scenario_id"] for line in index.read_text().splitlines() if line})
            records = [bytes(r.data) for r in tfrecord.iter_records(shard)]
            if len(records) == len(ids):
                self.pending.update(zip(ids, records, strict=True))

    def add(self, row: dict[str, Any], data: bytes) -> None:
        self.pending.setdefault(row["scenario_id"], data)

    def collect(self, rows: list[dict[str, Any]], out_dir: Path) -> None:
        """Every failure of ``rows`` (scenes of earlier runs read back from their rebuilt bytes)."""
        for row in rows:
            if row["failure"] and row["status"] == "ok":
                self.index.append({k: row[k] for k in ("scenario_id", "method", "protocol", "search", "sim_key",
                                                       "robustness", "failure_kind", "knobs_applied", "scene",
                                                       "episode_key")})
                if row["scenario_id"] not in self.pending:
                    from scenarios.womd import encode_scenario

                    applied = json.loads(row["knobs_applied"])
                    self.pending[row["scenario_id"]] = encode_scenario(build_scene(BaseScene.parse(row["scene"]),
                                                                                   applied))

    def write(self) -> Path:
        from scenarios import tfrecord

        ids = sorted({r["scenario_id"] for r in self.index})
        atomic_write(self.dir / COUNTEREXAMPLES_SHARD,
                     lambda tmp: tfrecord.write_records(tmp, (self.pending[i] for i in ids), compress=False))
        text = "".join(json.dumps(_plain(r), sort_keys=True) + "\n" for r in self.index)
        atomic_write(self.dir / "index.jsonl", lambda tmp: tmp.write_text(text))
        return self.dir


def _check_dir(spec: FalsifySpec, out_dir: Path) -> None:
    """A directory holds one spec's simulations: refuse another spec's (its rows would mean something else)."""
    path = out_dir / FALSIFY_FILE
    if path.is_file():
        earlier = json.loads(path.read_text())
        if earlier.get("spec_hash") != spec.hash:
            raise ValueError(f"{out_dir}: holds the simulations of another falsification spec (hash "
                             f"{earlier.get('spec_hash')}, this one {spec.hash}): use a new --out")


def run_falsify(spec: FalsifySpec, out_dir: str | Path, compare: bool = False, engine: str = "local",
                workers: int = 2, address: str | None = None, executor: Any = None,
                log: Callable[[str], None] | None = None, stop_after: int | None = None) -> list[SearchResult]:
    """Every search of the study into ``out_dir``: per method, the spec's sampler at its seed, or with
    ``compare`` every ``compare_samplers`` at every ``compare_seeds``; then the error and safe tables and the
    counterexamples. Resumes from written rows."""
    from sim.engine.runner import PreflightError, preflight
    from sim.engine.sweep import make_engine

    say = log or (lambda _line: None)
    out_dir = Path(out_dir)
    _check_dir(spec, out_dir)
    try:
        preflight(spec.config, out_dir, max(workers, 1))
    except PreflightError as error:
        raise ValueError(str(error)) from None
    searches = [(m, s, seed) for m in spec.methods
                for s, seeds in ([(spec.sampler, [spec.seed])] if not compare
                                 else [(s, spec.compare_seeds) for s in spec.compare_samplers])
                for seed in seeds]
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_json(out_dir / FALSIFY_FILE, {"spec": spec.to_dict(), "spec_hash": spec.hash, "compare": compare,
                                         "searches": [spec.search_id(*s) for s in searches], "engine": engine,
                                         "workers": workers})
    owned = executor is None
    executor = executor or make_engine(engine, workers, address, methods=[m for m, _, _ in searches])
    results = []
    counterexamples = _Counterexamples(out_dir)
    try:
        for method, sampler, seed in searches:
            result = run_search(spec, out_dir, method, sampler, seed, executor, counterexamples.add, stop_after)
            results.append(result)
            say(f"search {result.search}: {len(result.rows)} simulation(s), {result.ran} run now, "
                f"{sum(r['failure'] for r in result.rows)} failure(s), {result.wall_time_s:.1f} s")
    finally:
        close = getattr(executor, "close", None)
        if owned and close is not None:
            close()
    rows = all_rows(out_dir)
    write_tables(out_dir, rows)
    counterexamples.collect(rows, out_dir)
    counterexamples.write()
    return results


def all_rows(out_dir: Path) -> list[dict[str, Any]]:
    """Every simulation written in ``out_dir`` (every search of every run of the spec there), by search and index."""
    rows = []
    for search_dir in sorted((out_dir / SEARCHES_DIR).glob("*")):
        rows += [record["row"] for _, record in sorted(_stored(out_dir, search_dir.name).items())]
    return rows


def write_tables(out_dir: Path, rows: list[dict[str, Any]]) -> None:
    """``error_table.parquet`` (failures) and ``safe_table.parquet`` (the rest), one row per simulation."""
    import pandas as pd

    table = pd.DataFrame(rows)
    if not len(table):
        return
    lead = [c for c in LEAD_COLUMNS if c in table]
    table = table[lead + sorted(c for c in table if c not in lead)]  # one order, rows stored or run now
    for name, part in ((ERROR_TABLE, table[table["failure"]]), (SAFE_TABLE, table[~table["failure"]])):
        atomic_write(out_dir / name, lambda tmp, part=part: part.reset_index(drop=True).to_parquet(tmp, index=False))


def load_tables(out_dir: str | Path) -> Any:
    """Every simulation of a falsification directory (error and safe tables together, in search/index order)."""
    import pandas as pd

    out_dir = Path(out_dir)
    parts = [pd.read_parquet(out_dir / name) for name in (ERROR_TABLE, SAFE_TABLE) if (out_dir / name).is_file()]
    if not parts:
        raise ValueError(f"{out_dir}: no error or safe table (not a riskmap falsify directory, or nothing ran)")
    table = pd.concat(parts, ignore_index=True)
    return table.sort_values(["search", "index"], kind="stable").reset_index(drop=True)


def read_spec_file(out_dir: str | Path) -> dict[str, Any]:
    path = Path(out_dir) / FALSIFY_FILE
    if not path.is_file():
        raise ValueError(f"{out_dir}: not a riskmap falsify directory (no {FALSIFY_FILE})")
    return json.loads(path.read_text())


def write_report(out_dir: str | Path, seeds: tuple[int, ...] | None = None,
                 report_dir: str | Path | None = None) -> dict[str, Any]:
    """``falsify.{txt,json,html}`` and ``boundary-<method>.png`` from ``out_dir``'s tables, in ``report_dir``
    (default ``out_dir``); returns the analysis.

    Args:
        seeds: keep only the searches of these search seeds (e.g. seeds a sampler's design never saw).

    Raises:
        ValueError: no simulation of ``out_dir`` has one of ``seeds``.
    """
    from results.falsify import falsify_analysis, format_falsify, plot_boundaries, write_html

    out_dir = Path(out_dir)
    spec = read_spec_file(out_dir)["spec"]
    table = load_tables(out_dir)
    kept: list[int] | None = None
    if seeds is not None:
        table = table[table["search_seed"].isin(list(seeds))].reset_index(drop=True)
        if not len(table):
            raise ValueError(f"{out_dir}: no simulation has search seed {', '.join(map(str, seeds))}")
        kept = sorted({int(s) for s in table["search_seed"].unique()})
    report = Path(report_dir) if report_dir is not None else out_dir
    report.mkdir(parents=True, exist_ok=True)
    analysis = falsify_analysis(table, spec)
    if kept is not None:
        analysis["search_seeds"] = kept
    text = format_falsify(analysis)
    figures = [p for method in sorted(table["method"].unique())
               if (p := plot_boundaries(table, spec["dims"], method, report / f"boundary-{method}.png")) is not None]
    analysis["figures"] = [p.name for p in figures]
    atomic_write(report / "falsify.txt", lambda tmp: tmp.write_text(text))
    atomic_write(report / "analysis.json",
                 lambda tmp: tmp.write_text(json.dumps(_json_ready(analysis), indent=2, allow_nan=False)))
    write_html(report / "falsify.html", text, figures)
    return analysis


def _json_ready(value: Any) -> Any:
    value = _plain(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_ready(v) for v in value]
    return value
