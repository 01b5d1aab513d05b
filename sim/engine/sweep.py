"""Scenario sweeps: a TOML spec -> points (a grid or a seeded design over dotted config keys) -> episodes.

A sweep is scenes x methods x protocols x seeds at every point of a design over ``RunConfig`` fields
(dotted keys, ``fov.range_m``) and, where the scenes are a corpus to build, over its build knobs
(``corpus.demand.flow_vph_per_lane``). Layout of a sweep directory::

    SWEEP_DIR/sweep.json                  the spec, its points, the engine runs (what ran where)
    SWEEP_DIR/points/<point id>/          one results store per point (``results.store``): manifest, episodes, steps
    SWEEP_DIR/corpora/<hash>/             corpora built for points with scene-build knobs

Every point has a stable id from its knob values (``point_id``); every episode a key from the scene
hash, method, protocol, seed, point and the code and library versions (``sweep_key``, in each row).
A rerun skips the episodes whose row carries the current key, so a killed sweep resumes with nothing
lost or repeated; the driver alone writes rows, so the engine (``sim.engine.executor``: the local process
pool, or Ray through ``sim.engine.ray``) needs no shared disk for results.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import itertools
import math
import tempfile
import time
import tomllib
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from results.store import (
    POINTS_DIR,
    SWEEP_FILE,
    OutputLock,
    ResultStore,
    RunManifest,
    canonical_json,
    is_sweep,  # noqa: F401 (re-exported: a sweep's rows are results.load_sweep)
    library_versions,
    load_sweep,  # noqa: F401
)
from scenarios.provenance import atomic_write, code_version
from scenarios.registry import did_you_mean
from sim.config import RunConfig

MIN_SCENES_FOR_CI = 10  # below this a bootstrap CI over scenes is too wide to read (and its coverage poor)
CORPUS_KNOB = "corpus."  # dotted keys with this prefix are scene-build knobs (``sim.corpus.CorpusConfig``)
DESIGNS = ("grid", "random", "lhs")
ENGINES = ("local", "ray")
LIST_KEYS = ("methods", "protocols", "seeds")  # RunConfig lists set at the top of a spec, never knobs
TIMING_COLUMNS = ("wall_time_s", "solve_time_median_ms", "traceback")
"""Episode columns that depend on the machine, not on the spec and seeds (left out of engine comparisons)."""


# --------------------------------------------------------------------------------------------
# built-in corpora and the built-in spec
# --------------------------------------------------------------------------------------------


def _named_corpus(name: str) -> Callable[[bool], Path]:
    def build(progress: bool) -> Path:
        from sim.corpora import default_corpus

        return default_corpus(progress=progress, name=name)

    return build


BUILTIN_CORPORA: dict[str, Callable[[bool], Path]] = {
    "default": _named_corpus("critical"),  # what `riskmap run` uses (sim.corpora.DEFAULT_CORPUS)
    "critical": _named_corpus("critical"),
    "legacy": _named_corpus("legacy"),
    "mixed": _named_corpus("mixed"),
}
"""Named corpora a spec can give as ``scenes.builtin``: name -> (progress) -> corpus directory
(``sim.corpora.builtin_corpus_config``)."""


def builtin_corpus(name: str, progress: bool = True) -> Path:
    """The directory of the built-in corpus ``name`` (built and cached on first use)."""
    if name not in BUILTIN_CORPORA:
        raise ValueError(f"scenes.builtin: unknown corpus {name!r}; known: {', '.join(sorted(BUILTIN_CORPORA))}")
    return BUILTIN_CORPORA[name](progress)


BUILTIN_SPEC = '''# The main job (`riskmap sweep` with no spec): the paper's five methods and the full-observability
# bound, both protocols, on 12 occlusion-critical scenes (built for the sweep: the first 12 of the built-in
# corpus's slots), over the knob that decides the hazard: when the hidden interactor reaches the conflict
# after the ego's nominal arrival (0 s: together; 2.5 s: the nominal ego is through first). The learned maps'
# risk weight is what `riskmap frontier` sweeps (safety against progress); a grid over it here would double
# the sweep's 10 minutes.
name = "builtin"
methods = ["noap", "full-obs", "o-risk", "srq-p", "opbp", "ours"]
protocols = ["open_loop", "closed_loop"]
seeds = [0]

[scenes.build]
family = "critical"
n = 12
seed = 0
scenes_per_map = 1

[grid]
"corpus.knobs.interactor_delay_s" = [0.0, 2.5]
'''


# --------------------------------------------------------------------------------------------
# the spec
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneSpec:
    """Where a sweep's scenes come from (one of ``paths``, ``builtin``, ``build``).

    Attributes:
        paths: WOMD TFRecord shards, directories or globs (corpora from ``riskmap scenes build``).
        builtin: a named built-in corpus (``BUILTIN_CORPORA``).
        build: a corpus to build (``sim.corpus.CorpusConfig``), cached under the sweep directory; its
            fields are the ``corpus.*`` knobs.
        scenario_ids: keep only these scenes.
        limit: keep the first ``limit`` scenes (0: all), in file order.
    """

    paths: tuple[str, ...] = ()
    builtin: str = ""
    build: Any = None
    scenario_ids: tuple[str, ...] = ()
    limit: int = 0

    def __post_init__(self) -> None:
        given = [name for name, value in (("paths", self.paths), ("builtin", self.builtin), ("build", self.build))
                 if value]
        if len(given) != 1:
            raise ValueError(f"scenes: give exactly one of paths, builtin, build; got {given or 'none'}")
        if isinstance(self.limit, bool) or not isinstance(self.limit, int) or self.limit < 0:
            raise ValueError(f"scenes.limit: expected an int >= 0, got {self.limit!r}")
        if self.builtin and self.builtin not in BUILTIN_CORPORA:
            raise ValueError(f"scenes.builtin: unknown corpus {self.builtin!r}; known: "
                             f"{', '.join(sorted(BUILTIN_CORPORA))}")

    def to_dict(self) -> dict[str, Any]:
        return {"paths": list(self.paths), "builtin": self.builtin,
                "build": self.build.to_dict() if self.build is not None else None,
                "scenario_ids": list(self.scenario_ids), "limit": self.limit}


@dataclass(frozen=True)
class Knob:
    """One swept key: discrete ``values``, or (random / lhs designs) a continuous ``[low, high]`` range.

    Attributes:
        key: dotted ``RunConfig`` key (``optimizer.w_risk``) or ``corpus.``-prefixed build knob.
        values: the levels (grid: every one; random / lhs: drawn from).
        low, high: a continuous range instead of levels (random and lhs designs only).
    """

    key: str
    values: tuple[Any, ...] = ()
    low: float | None = None
    high: float | None = None

    @property
    def is_range(self) -> bool:
        return self.low is not None


@dataclass(frozen=True)
class Design:
    """How points are drawn from the knobs.

    Attributes:
        kind: ``grid`` (every combination), ``random`` (``samples`` independent draws) or ``lhs``
            (a Latin hypercube of ``samples``: each knob's range cut in ``samples`` strata, one draw each).
        samples: points of a random or lhs design.
        seed: seeds the draws of a random or lhs design.
    """

    kind: str = "grid"
    samples: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in DESIGNS:
            raise ValueError(f"design.kind: {self.kind!r} is not one of {', '.join(DESIGNS)}")
        if self.kind != "grid" and (isinstance(self.samples, bool) or not isinstance(self.samples, int)
                                    or self.samples < 1):
            raise ValueError(f"design.samples: a {self.kind} design needs an int >= 1, got {self.samples!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"design.seed: expected an int >= 0, got {self.seed!r}")


@dataclass(frozen=True)
class SweepPoint:
    """One point of a sweep: its knob values, the run config and (with build knobs) the corpus there.

    Attributes:
        point_id: ``p-`` + 10 hex digits of the knob values (``point_id``).
        knobs: ``(key, value)`` pairs in the spec's knob order; values are JSON-ready.
        config: the ``RunConfig`` of the point.
        corpus: the ``CorpusConfig`` built for the point (None: the spec's scenes).
    """

    point_id: str
    knobs: tuple[tuple[str, Any], ...]
    config: RunConfig
    corpus: Any = None

    def label(self) -> str:
        return ", ".join(f"{k}={_short(v)}" for k, v in self.knobs) or "(no knobs)"


@dataclass(frozen=True)
class SweepSpec:
    """A sweep: scenes, the base config (methods, protocols, seeds included), knobs and their design."""

    name: str
    scenes: SceneSpec
    base: RunConfig
    knobs: tuple[Knob, ...] = ()
    design: Design = field(default_factory=Design)
    source: str = ""  # the file (or "builtin") it was read from, for messages

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "scenes": self.scenes.to_dict(), "base_config": self.base.to_dict(),
                "knobs": [dataclasses.asdict(k) for k in self.knobs], "design": dataclasses.asdict(self.design)}


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list):
        return "[" + ",".join(_short(v) for v in value) + "]"
    return str(value)


def _json_value(value: Any) -> Any:
    """A knob value as JSON-ready data (tuples -> lists, numpy scalars -> Python)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, list | tuple):
        return [_json_value(v) for v in value]
    return value


def point_id(knobs: Iterable[tuple[str, Any]]) -> str:
    """A point's stable id: sha256 of the canonical JSON of its knob values (order-free), 10 hex digits."""
    values = {key: _json_value(value) for key, value in knobs}
    return "p-" + hashlib.sha256(canonical_json(values).encode()).hexdigest()[:10]


def _flatten(table: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``[grid]`` entries as (dotted key, value); TOML's bare dotted keys arrive as nested tables."""
    out = []
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and not ({"low", "high"} >= set(value) and value):
            out += _flatten(value, dotted + ".")
        else:
            out.append((dotted, value))
    return out


def _knob(key: str, value: Any, where: str) -> Knob:
    if isinstance(value, dict):  # {low, high}
        low, high = value.get("low"), value.get("high")
        for name, bound in (("low", low), ("high", high)):
            if isinstance(bound, bool) or not isinstance(bound, int | float) or not math.isfinite(bound):
                raise ValueError(f"{where}.{key}: a range needs numbers low and high, got {name} = {bound!r}")
        if not low < high:
            raise ValueError(f"{where}.{key}: a range needs low < high, got [{low}, {high}]")
        return Knob(key, low=float(low), high=float(high))
    if not isinstance(value, list) or not value:
        raise ValueError(f"{where}.{key}: expected a non-empty list of values (or a {{low, high}} range), "
                         f"got {value!r}")
    values = tuple(_json_value(v) for v in value)
    repeated = [v for v, n in Counter(canonical_json(v) for v in values).items() if n > 1]
    if repeated:
        raise ValueError(f"{where}.{key}: repeated value(s) {repeated}")
    return Knob(key, values)


_TOP_KEYS = ("name", "description", "methods", "protocols", "seeds", "scenes", "config", "grid", "design")
_SCENE_KEYS = ("paths", "builtin", "build", "scenario_ids", "limit")


def spec_from_dict(data: dict[str, Any], where: str = "spec") -> SweepSpec:
    """A ``SweepSpec`` from parsed TOML; unknown keys are refused by name and every value is type-checked.

    Every point's config is built here, so a knob value the config refuses (a wrong type, an unknown
    field, an out-of-range number) fails now, naming the knob.
    """
    from sim.config import _coerce, from_dict
    from sim.corpus import CorpusConfig

    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}{did_you_mean(unknown[0], _TOP_KEYS)}; "
                         f"known: {sorted(_TOP_KEYS)}")
    name = data.get("name", "sweep")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{where}.name: expected a non-empty string, got {name!r}")
    scenes_raw = data.get("scenes")
    if not isinstance(scenes_raw, dict):
        raise ValueError(f"{where}.scenes: expected a table (paths, builtin or build), got {scenes_raw!r}")
    unknown = sorted(set(scenes_raw) - set(_SCENE_KEYS))
    if unknown:
        raise ValueError(f"{where}.scenes: unknown key(s) {unknown}{did_you_mean(unknown[0], _SCENE_KEYS)}; "
                         f"known: {sorted(_SCENE_KEYS)}")
    build = scenes_raw.get("build")
    if build is not None:
        build = from_dict(CorpusConfig, build, f"{where}.scenes.build")
    paths = scenes_raw.get("paths", [])
    if isinstance(paths, str):
        paths = [paths]
    try:
        scenes = SceneSpec(paths=_coerce(paths, tuple[str, ...], f"{where}.scenes.paths"),
                           builtin=_coerce(scenes_raw.get("builtin", ""), str, f"{where}.scenes.builtin"),
                           build=build,
                           scenario_ids=_coerce(scenes_raw.get("scenario_ids", []), tuple[str, ...],
                                                f"{where}.scenes.scenario_ids"),
                           limit=_coerce(scenes_raw.get("limit", 0), int, f"{where}.scenes.limit"))
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None
    config = dict(data.get("config", {}))
    if not isinstance(data.get("config", {}), dict):
        raise ValueError(f"{where}.config: expected a table of RunConfig fields")
    for key in LIST_KEYS:
        if key in data:
            if key in config:
                raise ValueError(f"{where}: {key} given twice (top level and [config])")
            config[key] = data[key]
    base = from_dict(RunConfig, config, f"{where}.config")
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise ValueError(f"{where}.grid: expected a table of dotted keys -> lists of values")
    knobs = tuple(_knob(key, value, f"{where}.grid") for key, value in _flatten(grid))
    design_raw = data.get("design", {})
    if not isinstance(design_raw, dict):
        raise ValueError(f"{where}.design: expected a table (kind, samples, seed)")
    design = from_dict(Design, design_raw, f"{where}.design")
    spec = SweepSpec(name=name, scenes=scenes, base=base, knobs=knobs, design=design, source=where)
    for knob in knobs:
        if knob.key.split(".")[0] in LIST_KEYS:
            raise ValueError(f"{where}.grid.{knob.key}: {knob.key} is a list of the spec (top-level "
                             f"{knob.key} = [...]), not a knob")
        if knob.key.startswith(CORPUS_KNOB) and build is None:
            raise ValueError(f"{where}.grid.{knob.key}: a scene-build knob needs scenes to build "
                             "([scenes.build]); these scenes are given, not built")
        if knob.is_range and design.kind == "grid":
            raise ValueError(f"{where}.grid.{knob.key}: a {{low, high}} range needs a random or lhs design; "
                             "a grid takes a list of values")
    points(spec)  # every point's config is valid, or this raises naming the knob
    return spec


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """The parsed TOML file ``path``; ``ValueError`` naming the file and ``what`` it should be when unreadable."""
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise ValueError(f"{path}: cannot read {what}: {error}") from None


def load_spec(path: str | Path | None) -> SweepSpec:
    """The spec of TOML file ``path`` (None: the built-in spec, ``BUILTIN_SPEC``)."""
    if path is None:
        return spec_from_dict(tomllib.loads(BUILTIN_SPEC), "builtin spec")
    return spec_from_dict(read_toml(path, "sweep spec"), str(path))


# --------------------------------------------------------------------------------------------
# points
# --------------------------------------------------------------------------------------------


def _set_dotted(data: dict[str, Any], key: str, value: Any, kind: str, where: str) -> None:
    parts = key.split(".")
    node = data
    for depth, part in enumerate(parts):
        if not isinstance(node, dict):
            raise ValueError(f"{where}: {'.'.join(parts[:depth])} of {kind} is a value, not a table")
        if part not in node:
            known = sorted(node)
            raise ValueError(f"{where}: {kind} has no key {'.'.join(parts[:depth + 1])!r}"
                             f"{did_you_mean(part, known)}; known there: {known}")
        if depth == len(parts) - 1:
            if isinstance(node[part], dict):
                raise ValueError(f"{where}: {key} is a table of {kind} ({sorted(node[part])}); name one of its fields")
            node[part] = value
        else:
            node = node[part]


def _draws(spec: SweepSpec) -> list[tuple[tuple[str, Any], ...]]:
    """The knob values of every point, in design order."""
    knobs = spec.knobs
    if not knobs:
        return [()]
    if spec.design.kind == "grid":
        import itertools

        return [tuple(zip([k.key for k in knobs], combo, strict=True))
                for combo in itertools.product(*(k.values for k in knobs))]
    n = spec.design.samples
    rng = np.random.default_rng(spec.design.seed)
    if spec.design.kind == "random":
        u = rng.random((n, len(knobs)))  # (n, knobs) uniform in [0, 1)
    else:  # lhs: per knob a random permutation of the n strata, one uniform draw inside each
        strata = np.stack([rng.permutation(n) for _ in knobs], axis=1)  # (n, knobs)
        u = (strata + rng.random((n, len(knobs)))) / n
    out = []
    for row in u:
        values = []
        for knob, x in zip(knobs, row, strict=True):
            if knob.is_range:
                values.append((knob.key, float(knob.low + (knob.high - knob.low) * x)))
            else:
                values.append((knob.key, knob.values[min(int(x * len(knob.values)), len(knob.values) - 1)]))
        out.append(tuple(values))
    return out


def points(spec: SweepSpec) -> list[SweepPoint]:
    """Every point of the spec (repeated draws of a discrete design counted once), each config built and checked.

    Raises:
        ValueError: a knob the config has no field for, or a value it refuses, naming the knob and point.
    """
    from sim.config import from_dict
    from sim.corpus import CorpusConfig

    base = spec.base.to_dict(full=True)  # every field a knob may set
    corpus_base = None
    if spec.scenes.build is not None:
        corpus_base = spec.scenes.build.to_dict(full=True) | {"workers": spec.scenes.build.workers}
    out: dict[str, SweepPoint] = {}
    for knobs in _draws(spec):
        data = canonical_copy(base)
        corpus = canonical_copy(corpus_base) if corpus_base is not None else None
        where = f"{spec.source}: grid key"
        for key, value in knobs:
            if key.startswith(CORPUS_KNOB):
                _set_dotted(corpus, key[len(CORPUS_KNOB):], value, "CorpusConfig", f"{where} {key!r}")
            else:
                _set_dotted(data, key, value, "RunConfig", f"{where} {key!r}")
        label = ", ".join(f"{k} = {_short(v)}" for k, v in knobs)
        config = from_dict(RunConfig, data, f"{spec.source}: point ({label})")
        built = from_dict(CorpusConfig, corpus, f"{spec.source}: point ({label})") if corpus else None
        # the values as the configs hold them (TOML's 40 is 40.0 where a float is meant): one point, one id
        full = config.to_dict(full=True)
        knobs = tuple((key, _json_value(_get_dotted(built.to_dict(), key[len(CORPUS_KNOB):])
                                        if key.startswith(CORPUS_KNOB) else _get_dotted(full, key)))
                      for key, _ in knobs)
        pid = point_id(knobs)
        if pid not in out:
            out[pid] = SweepPoint(pid, knobs, config, built)
    return list(out.values())


def _get_dotted(data: dict[str, Any], key: str) -> Any:
    for part in key.split("."):
        data = data[part]
    return data


def canonical_copy(data: Any) -> Any:
    """A deep copy of JSON-like data with tuples as lists (what TOML gives)."""
    if isinstance(data, dict):
        return {k: canonical_copy(v) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return [canonical_copy(v) for v in data]
    return data


def check_methods(spec: SweepPoint | Iterable[SweepPoint]) -> list[str]:
    """Why a method cannot take a point's knob values, one line each (empty: every method takes every point).

    Each method is built once per distinct config it would run under and asked
    (``Planner.check_run_config``): a learned risk model refuses a sensor it was not trained for, so
    ``fov.range_m = 30`` is refused here for ``ours`` instead of failing each of its episodes.
    """
    from sim.engine.runner import needed_extra
    from sim.planning.methods import make_planner

    problems = []
    for point in [spec] if isinstance(spec, SweepPoint) else spec:
        config = point.config
        for method in config.methods:
            try:
                make_planner(method, config.optimizer, config.method_config(method)).check_run_config(config)
            except ImportError as error:
                problems.append(f"method {method!r} (point {point.point_id}): {needed_extra(error)}")
            except (ValueError, KeyError) as error:
                message = str(error.args[0] if isinstance(error, KeyError) and error.args else error)
                named = [f"{k} = {_short(v)}" for k, v in point.knobs if k.split(".")[-1] in message]
                knob = ", ".join(named) or point.label()
                problems.append(f"method {method!r} cannot take {knob} (point {point.point_id}): {message}")
    return problems


# --------------------------------------------------------------------------------------------
# episodes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Versions:
    """The code version (``code_version()``: two git commands) and the library versions (``library_versions()``:
    a dozen package metadata reads), read once per sweep: 20-40 ms each time on the project's machine, and a sweep
    needs them for its plan, every point's manifest and its index."""

    code: str
    libraries: dict[str, str]

    @staticmethod
    def now() -> Versions:
        return Versions(code_version(), library_versions())

    def stamp(self) -> str:
        """Both as one short hash (part of each episode's key)."""
        return hashlib.sha256(canonical_json({"code": self.code, "libraries": self.libraries}).encode()
                              ).hexdigest()[:12]


def sweep_key(scene_hash: str, method: str, protocol: str, seed: int, pid: str, versions: str) -> str:
    """An episode's identity in a sweep: scene hash, method, protocol, seed, point, code and library versions."""
    raw = canonical_json([scene_hash, method, protocol, int(seed), pid, versions])
    return hashlib.sha256(raw.encode()).hexdigest()[:20]


@dataclass(frozen=True)
class SweepTask:
    """One episode of a sweep as an engine ships it.

    Attributes:
        episode: the runner's task (a scene reference, protocol, method, seed, the point's config).
        point_id: the point.
        knobs: the point's ``(key, value)`` pairs, copied into the row as ``knob.<key>`` columns.
        key: the episode's ``sweep_key``.
        scene_bytes: the encoded scene as a handle of ``Executor.share`` (its ``get()``), for engines whose
            workers may not see the scene file (Ray); None: the worker reads ``episode.scene``.
        ship_outputs: the worker writes the protocol's files (the closed loop's FCD, replay config,
            network) in a directory of its own and returns them, and the driver writes them into the
            point's run directory: for engines whose workers may not share its disk (Ray). False: the
            worker writes them there itself.
    """

    episode: Any
    point_id: str
    knobs: tuple[tuple[str, Any], ...]
    key: str
    scene_bytes: Any = None
    ship_outputs: bool = False


def knob_column(key: str) -> str:
    """The row column that holds knob ``key``'s value (``knob.fov.range_m``)."""
    return f"knob.{key}"


def sweep_episode(task: SweepTask) -> tuple[dict[str, Any], Any, dict[str, bytes] | None]:
    """One episode: its row stamped with the point, its knob values and its key; the row and its steps encoded as
    the store's files (``results.store.encode_episode``: the worker, not the driver, spends the CPU); with
    ``ship_outputs``, also the protocol's files (path relative to the run directory -> bytes), else None."""
    from results.store import encode_episode
    from sim.engine import runner

    if task.scene_bytes is not None and task.episode.scene not in runner._SCENES:
        from scenarios.womd import decode_scenario

        runner._SCENES[task.episode.scene] = decode_scenario(task.scene_bytes.get())
    if not (task.ship_outputs and task.episode.run_dir):
        row, steps = runner.episode_task(task.episode)
        row = stamp_row(row, task)
        return row, encode_episode(row, steps), None
    with tempfile.TemporaryDirectory(prefix="riskmap-outputs-") as local:
        row, steps = runner.episode_task(dataclasses.replace(task.episode, run_dir=local))
        outputs = {path.relative_to(local).as_posix(): path.read_bytes()
                   for path in sorted(Path(local).rglob("*")) if path.is_file()}
    row = stamp_row(row, task)
    return row, encode_episode(row, steps), outputs


@dataclass(frozen=True)
class SweepChunk:
    """Consecutive episodes of one scene that one worker runs one after another (its kept planners, network and
    libsumo serve them all) and returns together: one dispatch and one reply for several episodes."""

    tasks: tuple[SweepTask, ...]


@dataclass(frozen=True)
class ChunkDone:
    """What a worker returns for a chunk: each episode as ``(key, sweep_episode's result or TaskFailure)``, and
    which worker ran it when (``worker``: host and process id; ``started`` / ``finished``: its ``time.time()``
    [s]; ``cpu_s``: the CPU time it took, libsumo's included), from which ``SweepResult.chunk_log`` tells a
    worker's start-up from its steady state."""

    episodes: list[tuple[str, Any]]
    worker: str
    started: float
    finished: float
    cpu_s: float


def sweep_chunk(chunk: SweepChunk) -> ChunkDone:
    """The engines' unit: every episode of ``chunk``, run one after another in this worker."""
    import os
    import socket

    from sim.engine.executor import call_task

    started, cpu = time.time(), time.process_time()
    episodes = [call_task(sweep_episode, task.key, task) for task in chunk.tasks]
    return ChunkDone(episodes, f"{socket.gethostname()}:{os.getpid()}", started, time.time(),
                     time.process_time() - cpu)


@dataclass(frozen=True)
class ChunkTiming:
    """One chunk of a sweep as the driver saw it: its worker, its episodes, and its start and end in the worker and
    its arrival in the driver, in seconds since the driver began dispatching (``time.time()`` on both sides: on a
    cluster the nodes' clocks must agree for ``started_s`` / ``finished_s`` to mean anything; ``arrived_s`` is the
    driver's own; ``cpu_s``: the worker's CPU time for it)."""

    worker: str
    episodes: int
    started_s: float
    finished_s: float
    arrived_s: float
    cpu_s: float


CHUNK_MAX = 8  # episodes per chunk at most: a chunk's rows reach the disk together, when it ends
CHUNKS_PER_WORKER = 3  # at least this many chunks per worker where the episodes allow: an even tail


def chunk_episodes(tasks: Iterable[SweepTask], workers: int) -> list[SweepChunk]:
    """The episodes scene after scene (in the order the scenes first appear; each scene's in their own order) cut
    into chunks of one scene, at most ``CHUNK_MAX`` long and small enough that each of ``workers`` gets
    ``CHUNKS_PER_WORKER`` of them. With more than one worker the last ``workers`` chunks go out as single
    episodes, closed-loop ones first (the longer): a worker that finishes early takes the next one instead of
    idling while another runs a whole chunk, so the workers end within about an episode of each other. The order
    changes nothing in a row: each episode is a function of its task."""
    groups: dict[Any, list[SweepTask]] = {}
    for task in tasks:
        groups.setdefault(task.episode.scene, []).append(task)
    total = sum(len(group) for group in groups.values())
    size = max(1, min(CHUNK_MAX, math.ceil(total / (max(workers, 1) * CHUNKS_PER_WORKER))))
    chunks = []
    for group in groups.values():
        pieces = math.ceil(len(group) / size)
        bounds = np.linspace(0, len(group), pieces + 1).round().astype(int)  # near-equal pieces
        chunks += [SweepChunk(tuple(group[a:b])) for a, b in itertools.pairwise(bounds)]
    if workers > 1 and len(chunks) > workers:
        tail = [task for chunk in chunks[-workers:] for task in chunk.tasks]
        tail.sort(key=lambda task: task.episode.protocol != "closed_loop")  # stable: scene order kept within
        chunks = chunks[:-workers] + [SweepChunk((task,)) for task in tail]
    return chunks


@dataclass(frozen=True)
class WarmUp:
    """What a worker gets ready before its first chunk (``warm_worker``).

    Attributes:
        modules: imported beyond ``sim.engine.worker_modules`` (a learned model's torch modules).
        planners: (method, the point's config) of each planner to build and keep, one per ``kept_planner`` key.
    """

    modules: tuple[str, ...] = ()
    planners: tuple[tuple[str, RunConfig], ...] = ()


def warm_worker(warm: WarmUp) -> None:
    """Get a worker ready before its first chunk: the sweep's modules imported (``sim.engine.worker_modules``: a
    no-op in a forkserver worker, which has them already) and its planners built and kept
    (``sim.engine.runner.kept_planner``: their models loaded), so that this happens while the driver still plans
    the sweep. The rows are the same with or without it (a kept planner plans as a new one would)."""
    from sim.engine import runner, worker_modules

    worker_modules.load(warm.modules)
    for method, config in warm.planners:
        with contextlib.suppress(Exception):  # a planner that cannot be built fails its episodes, with its error
            runner.kept_planner(method, config)


WARM_PLANNERS = 8  # planners a worker builds before its first chunk at most (the first points' methods)


def warm_up_for(spec: SweepSpec) -> WarmUp:
    """The warm-up of ``spec``'s workers: torch's modules where a method runs a learned model, and the (method,
    config) of the first points' planners, one per planner a worker would keep (``kept_planner``'s key)."""
    out, keys = [], set()
    for point in points(spec):
        for method in point.config.methods:
            key = (method, repr(point.config.optimizer), repr(point.config.method_config(method)))
            if key not in keys and len(out) < WARM_PLANNERS:
                keys.add(key)
                out.append((method, point.config))
    return WarmUp(_torch_modules(spec.base.methods), tuple(out))


def _write_outputs(run_dir: Path, outputs: dict[str, bytes]) -> None:
    """A shipped episode's files into its run directory, each written whole (``ship_outputs``)."""
    for relative, data in outputs.items():
        target = run_dir / relative
        atomic_write(target, lambda tmp, data=data: tmp.write_bytes(data))


def stamp_row(row: dict[str, Any], task: SweepTask) -> dict[str, Any]:
    row = dict(row)
    row["point_id"] = task.point_id
    row["sweep_key"] = task.key
    for key, value in task.knobs:
        row[knob_column(key)] = canonical_json(value) if isinstance(value, list) else value
    return row


@dataclass(frozen=True)
class _Scenes:
    refs: list[Any]
    hashes: dict[str, str]
    steps: dict[str, int]


def _read_scenes(paths: list[str], scene_spec: SceneSpec, report: Any) -> _Scenes:
    from scenarios.womd import iter_scenes_with_refs
    from sim.engine.runner import PreflightError, scenario_hash

    ids = list(scene_spec.scenario_ids) or None
    refs, hashes, steps = [], {}, {}
    for ref, scenario in iter_scenes_with_refs(paths, scenario_ids=ids, on_error="skip", report=report):
        if scenario.scenario_id in hashes:
            raise PreflightError(f"scenario id {scenario.scenario_id!r} occurs more than once in {' '.join(paths)}")
        refs.append(ref)
        hashes[scenario.scenario_id] = scenario_hash(scenario)
        steps[scenario.scenario_id] = scenario.num_steps
        if scene_spec.limit and len(refs) >= scene_spec.limit:
            break
    if ids:
        missing = sorted(set(ids) - set(hashes))
        if missing:
            raise PreflightError(f"scenes.scenario_ids: not found in {' '.join(paths)}: {missing[:5]}")
    return _Scenes(refs, hashes, steps)


def _scene_paths(spec: SweepSpec, point: SweepPoint, corpora_dir: Path, progress: bool) -> list[str]:
    if spec.scenes.paths:
        return list(spec.scenes.paths)
    if spec.scenes.builtin:
        return [str(builtin_corpus(spec.scenes.builtin, progress))]
    from results.store import config_hash
    from sim.corpus import build_corpus

    corpus = point.corpus
    where = corpora_dir / config_hash(corpus.to_dict())
    if not (where / "manifest.json").is_file():
        build_corpus(corpus, where, progress=progress)
    return [str(where)]


@dataclass
class SweepResult:
    """What a sweep did: its points, counts, the failures (point, episode key, error) and timing."""

    out_dir: Path
    points: list[SweepPoint]
    engine: str
    total: int = 0
    skipped: int = 0
    done: int = 0
    failed: int = 0
    failures: list[tuple[str, str, str]] = field(default_factory=list)
    wall_time_s: float = 0.0
    worker_restarts: int = 0
    driver_cpu_s: float = 0.0  # [s] CPU time of this process while the episodes ran (writing their rows)
    chunk_log: list[ChunkTiming] = field(default_factory=list)  # every chunk that came back, in arrival order
    dispatch_s: float = 0.0  # [s] from the sweep's start to its first dispatch (the driver's planning)
    dispatch_cpu_s: float = 0.0  # [s] CPU time of this process in that planning
    scenes: dict[str, int] = field(default_factory=dict)  # point id -> scenes it runs on
    placement_warnings: list[str] = field(default_factory=list)

    @property
    def episodes_failed(self) -> int:
        """Failed rows of the whole sweep (this run's and earlier ones)."""
        return len(self.failures)


def plan_episodes(spec: SweepSpec, out_dir: str | Path, progress: bool = False,
                  report: Any = None, corpora_dir: str | Path | None = None, versions: Versions | None = None,
                  ) -> list[tuple[SweepPoint, list[SweepTask]]]:
    """Every episode of the sweep, per point (scenes read, hashes taken; nothing runs).

    ``corpora_dir``: where corpora of ``[scenes.build]`` are built and found (default ``out_dir/corpora``;
    sweeps on the same corpus, such as a frontier's two, share one). ``versions``: the code and library versions
    the episodes' keys and rows carry (None: read now).
    """
    from scenarios.womd import ReadReport
    from sim.engine.runner import EpisodeTask, check_scene_lengths
    from sim.planning.methods import PLANNERS

    out_dir = Path(out_dir)
    report = report if report is not None else ReadReport()
    versions = versions or Versions.now()
    stamp, version = versions.stamp(), versions.code
    cache: dict[tuple[str, ...], _Scenes] = {}
    planned = []
    for point in points(spec):
        paths = _scene_paths(spec, point, Path(corpora_dir) if corpora_dir else out_dir / "corpora", progress)
        scenes = cache.get(tuple(paths))
        if scenes is None:
            scenes = cache[tuple(paths)] = _read_scenes(paths, spec.scenes, report)
        config = point.config
        check_scene_lengths(config, scenes.steps)  # a start_step past a scene's end: refused before any episode
        run_dir = out_dir / POINTS_DIR / point.point_id
        tasks = []
        for protocol in config.protocols:
            for ref in scenes.refs:
                scene_hash = scenes.hashes[ref.scenario_id]
                for method in config.methods:
                    for seed in config.seeds:
                        episode = EpisodeTask(ref, protocol, method, seed, config, version, scene_hash,
                                              PLANNERS[method].__module__, str(run_dir))
                        key = sweep_key(scene_hash, method, protocol, seed, point.point_id, stamp)
                        tasks.append(SweepTask(episode, point.point_id, point.knobs, key))
        planned.append((point, tasks))
    return planned


def _point_rows(run_dir: Path) -> Any:
    """A point's rows as ``results.load`` reads them; None where the point has no manifest yet."""
    import results

    return results.load(run_dir) if (run_dir / "manifest.json").is_file() else None


def finished_keys(run_dir: Path, retry_failed: bool = False) -> tuple[set[str], list[tuple[str, str, str]]]:
    """The sweep keys of a point's rows (failed ones left out with ``retry_failed``) and its failures."""
    return _finished(_point_rows(run_dir), retry_failed)


def _finished(rows: Any, retry_failed: bool) -> tuple[set[str], list[tuple[str, str, str]]]:
    """``finished_keys`` of a point's rows already read (``_point_rows``)."""
    if rows is None or not len(rows) or "sweep_key" not in rows:
        return set(), []
    failed = rows[rows["status"] != "ok"]
    keys = set(rows["sweep_key"].dropna())
    if retry_failed:
        keys -= set(failed["sweep_key"].dropna())
    failures = [(str(r.point_id), _row_key(r), str(r.error)) for r in failed.itertuples()]
    return keys, failures


def _row_key(row: Any) -> str:
    from results.store import episode_key

    return episode_key(row.scenario_id, row.method, row.protocol, row.seed)


def make_engine(engine: str, workers: int, address: str | None = None, max_retries: int = 3,
                methods: Iterable[str] = ()) -> Any:
    """The executor of ``engine``: the local process pool (every episode in a worker process) or Ray.

    The pool's workers start with the sweep's modules imported (``preload``: once, in the forkserver they fork
    from; ``sim.engine.worker_modules``), torch too when one of ``methods`` runs a learned model, so that no worker
    pays for the import itself; Ray's workers import the same in their warm-up (``warm_worker``).
    """
    from sim.engine.executor import make_executor

    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; known: {', '.join(ENGINES)}")
    if engine == "ray":
        return make_executor(workers, backend="ray", address=address, max_retries=max_retries)
    if address:
        raise ValueError("--address names a Ray cluster; it needs --engine ray")
    # its owner closes it (run_sweep, run_falsify), so a search's batches share one pool
    return make_executor(workers, preload=("sim.engine.preload", *_torch_modules(methods)),
                         isolate=True, keep_pool=True)


def _torch_modules(methods: Iterable[str]) -> tuple[str, ...]:
    from sim.engine.worker_modules import learned_modules

    return learned_modules(methods)


def run_sweep(spec: SweepSpec, out_dir: str | Path, engine: str = "local", workers: int = 2,
              address: str | None = None, progress: bool = True, retry_failed: bool = False,
              executor: Any = None, log: Callable[[str], None] | None = None,
              corpora_dir: str | Path | None = None) -> SweepResult:
    """Run every episode of ``spec`` not yet in ``out_dir``; returns what was done (rows: ``load_sweep``).

    Args:
        engine: ``local`` (forkserver worker processes) or ``ray`` (``sim.engine.ray``).
        workers: parallel episodes (local: processes; ray: at most this many in flight, and the CPUs
            of a local Ray).
        address: a Ray cluster (``auto``, ``ray://host:port``); None starts a local Ray.
        retry_failed: run the failed episodes again (their rows are replaced).
        executor: an ``sim.engine.executor.Executor`` to use instead of building one for ``engine``.
        log: receives one line per message (default: nothing).
        corpora_dir: where ``[scenes.build]`` corpora live (``plan_episodes``; default ``out_dir/corpora``).

    Raises:
        ValueError: a method cannot take a point's knob values (nothing has run then).
        results.store.OutputRefusedError: ``out_dir`` is in use by another run or sweep, or holds a run's
            results (nothing has run then).
    """
    start, start_cpu = time.perf_counter(), time.process_time()
    out_dir = Path(out_dir)
    problems = check_methods(points(spec))
    if problems:
        from sim.engine.runner import PreflightError

        raise PreflightError(f"{spec.source}: refused before running:\n  " + "\n  ".join(problems))
    stores: dict[str, ResultStore] = {}
    with OutputLock(out_dir, "sweep"):  # the lock rule of runs and sweeps (results.store), before any work
        try:
            return _run_sweep(spec, out_dir, engine, workers, address, progress, retry_failed, executor,
                              log or (lambda _line: None), (start, start_cpu), stores, corpora_dir)
        finally:
            for store in stores.values():
                store.close()


def _run_sweep(spec: SweepSpec, out_dir: Path, engine: str, workers: int, address: str | None, progress: bool,
               retry_failed: bool, executor: Any, say: Callable[[str], None], start: tuple[float, float],
               stores: dict[str, ResultStore], corpora_dir: str | Path | None = None) -> SweepResult:
    """``run_sweep``'s body, under the sweep's lock; ``stores`` receives each point's open store; ``start``: the
    sweep's start (``perf_counter``, ``process_time``)."""
    owned = executor is None
    executor = executor or make_engine(engine, workers, address, methods=spec.base.methods)
    try:
        # the workers start, import and load their models while this process reads and hashes the scenes
        executor.warm_up(warm_worker, warm_up_for(spec))
        return _dispatch(spec, out_dir, engine, workers, address, progress, retry_failed, executor, say, start,
                         stores, corpora_dir)
    finally:
        if owned:
            executor.close()


def _dispatch(spec: SweepSpec, out_dir: Path, engine: str, workers: int, address: str | None, progress: bool,
              retry_failed: bool, executor: Any, say: Callable[[str], None], start: tuple[float, float],
              stores: dict[str, ResultStore], corpora_dir: str | Path | None) -> SweepResult:
    """Plan the sweep, then run what is left to do on ``executor`` (warming up meanwhile), writing each row."""
    from scenarios.womd import encode_scenario, load_scene
    from sim.engine.executor import TaskFailure
    from sim.engine.overlap import model_overlap, run_checkpoints
    from sim.engine.runner import _failure_row

    versions = Versions.now()  # once: the plan, every point's manifest and the index carry the same
    planned = plan_episodes(spec, out_dir, progress, corpora_dir=corpora_dir, versions=versions)
    result = SweepResult(out_dir, [p for p, _ in planned], engine)
    todo: dict[str, SweepTask] = {}
    earlier_failures: list[tuple[str, str, str]] = []
    tallies: dict[str, PlacementTally] = {}  # point id -> its rows' hidden agents, kept as rows are written
    for point, tasks in planned:
        run_dir = out_dir / POINTS_DIR / point.point_id
        store = stores[point.point_id] = ResultStore(run_dir, command="sweep")
        hashes = {t.episode.scene.scenario_id: t.episode.scene_hash for t in tasks}
        result.scenes[point.point_id] = len(hashes)
        store.open(RunManifest.create(point.config.to_dict(), hashes, point.config.seeds,
                                      model_overlap(hashes, run_checkpoints(point.config)), versions.code,
                                      versions.libraries))
        rows = _point_rows(run_dir)
        done, failures = _finished(rows, retry_failed)
        tallies[point.point_id] = PlacementTally.of_rows(rows)
        earlier_failures += [f for f in failures if not retry_failed]
        result.total += len(tasks)
        for task in tasks:
            if task.key in done:
                result.skipped += 1
            else:
                todo[task.key] = task
    _write_sweep_file(out_dir, spec, result, engine, workers, address, versions.code)
    say(f"sweep {spec.name}: {len(planned)} point(s), {result.total} episode(s); {result.skipped} finished "
        f"earlier, {len(todo)} to run on {engine} ({workers} worker(s))")
    rerun = {(t.point_id, _episode_key(t)) for t in todo.values()}  # failed rows of older versions run again
    result.failures = [f for f in earlier_failures if (f[0], f[1]) not in rerun]
    if todo:
        if engine == "ray":  # workers need not share the driver's disk: scenes go out and protocol files come back
            scene_bytes: dict[Any, Any] = {}  # each scene once (into Ray's object store: ``Executor.share``)
            for key, task in todo.items():
                ref = task.episode.scene
                if ref not in scene_bytes:
                    scene_bytes[ref] = executor.share(encode_scenario(load_scene(ref)))
                todo[key] = dataclasses.replace(task, scene_bytes=scene_bytes[ref], ship_outputs=True)
        from tqdm import tqdm

        counts = Counter()
        queue = deque(enumerate(chunk_episodes(todo.values(), workers)))  # scene by scene, a chunk per dispatch
        chunks = dict(queue)
        alone = itertools.count(len(chunks))

        def feed() -> tuple[int, SweepChunk] | None:
            return queue.popleft() if queue else None

        def write(task: SweepTask, outcome: Any) -> None:
            store = stores[task.point_id]
            if isinstance(outcome, TaskFailure):
                row = stamp_row(_failure_row(task.episode, outcome), task)
                key = store.write_episode(row, None)
            else:
                row, encoded, outputs = outcome
                if outputs:  # the files first: a row on disk always has its files
                    _write_outputs(Path(task.episode.run_dir), outputs)
                key = store.write_encoded(encoded)  # bytes the worker encoded
            tallies[task.point_id].add(key, row)
            counts["failed" if row["status"] != "ok" else "ok"] += 1
            if row["status"] != "ok":
                result.failures.append((task.point_id, _episode_key(task), str(row["error"])))

        cpu_start, dispatched = time.process_time(), time.time()
        result.dispatch_s, result.dispatch_cpu_s = time.perf_counter() - start[0], cpu_start - start[1]
        with tqdm(total=len(todo), desc=f"sweep [{engine}]", unit="ep", disable=not progress,
                  dynamic_ncols=True) as bar:
            try:
                for chunk_id, outcome in executor.imap(sweep_chunk, feed):
                    chunk = chunks.pop(chunk_id)
                    if isinstance(outcome, ChunkDone):
                        result.chunk_log.append(ChunkTiming(outcome.worker, len(chunk.tasks),
                                                            outcome.started - dispatched,
                                                            outcome.finished - dispatched, time.time() - dispatched,
                                                            outcome.cpu_s))
                        outcome = outcome.episodes
                    if isinstance(outcome, TaskFailure):
                        if outcome.worker_died and len(chunk.tasks) > 1:
                            # which episode took its worker down is unknown: each runs again as a chunk of its own
                            for task in reversed(chunk.tasks):
                                single = next(alone)
                                chunks[single] = SweepChunk((task,))
                                queue.appendleft((single, chunks[single]))
                            continue
                        outcome = [(task.key, TaskFailure(task.key, outcome.error, outcome.traceback,
                                                          outcome.worker_died)) for task in chunk.tasks]
                    for task, (_, episode) in zip(chunk.tasks, outcome, strict=True):
                        write(task, episode)
                        bar.update(1)
                    bar.set_postfix_str(f"done {counts['ok']} failed {counts['failed']} "
                                        f"remaining {len(todo) - counts.total()}")
            finally:
                result.driver_cpu_s = time.process_time() - cpu_start
        result.done, result.failed = counts["ok"], counts["failed"]
        result.worker_restarts = int(getattr(executor, "pool_restarts", 0) or getattr(executor, "workers_died", 0))
    # format_summary prints them; from the rows as they were written, not read back
    result.placement_warnings = placement_warnings(out_dir, result.points, tallies)
    result.wall_time_s = time.perf_counter() - start[0]
    _write_sweep_file(out_dir, spec, result, engine, workers, address, versions.code)
    return result


def placement_warnings(out_dir: str | Path, sweep_points: list[SweepPoint],
                       tallies: dict[str, PlacementTally] | None = None) -> list[str]:
    """One warning per point whose episodes requested generated hidden agents and placed none (its rows,
    failed ones included: they keep ``hidden_agents_requested`` and ``hidden_agents_placed``), since such a
    point measures the scenes without the hidden agents its knobs name; a note per point that placed some.
    ``tallies``: each point's rows as the sweep tallied them (``PlacementTally``); None reads them from disk."""
    lines = []
    for point in sweep_points:
        if tallies is None:
            run_dir = Path(out_dir) / POINTS_DIR / point.point_id
            tally = PlacementTally.of_rows(_point_rows(run_dir))
        else:
            tally = tallies.get(point.point_id, PlacementTally())
        requested, placed, rows = tally.totals()
        if requested > 0 and placed == 0:
            lines.append(f"warning: point {point.point_id} ({point.label()}) placed none of the {requested} hidden "
                         f"agents its {rows} episode(s) requested (each row's hidden_agents_json says why)")
        elif placed < requested:
            lines.append(f"note: point {point.point_id} ({point.label()}) placed {placed} of the {requested} hidden "
                         f"agents its episodes requested ({100.0 * placed / requested:.0f} %)")
    return lines


def _agents(value: Any) -> float:
    """A row's hidden-agent count, 0 where it has none (a missing column, None or NaN: pandas' ``fillna(0)``)."""
    try:
        value = float(value)
    except TypeError:  # None, pandas' NA
        return 0.0
    return 0.0 if math.isnan(value) else value


@dataclass
class PlacementTally:
    """The hidden agents each episode row of a point requested and placed, by the row's episode key (its file's
    name, so a row written anew replaces its old count): the rows found at the sweep's start, then every row the
    driver writes, so that ``placement_warnings`` at the end need not read the point's rows back (0.3-0.5 s and as
    much of the driver's CPU for 64 rows on the project's machine)."""

    requested: dict[str, float] = field(default_factory=dict)
    placed: dict[str, float] = field(default_factory=dict)

    def add(self, key: str, row: Any) -> None:
        self.requested[key] = _agents(row.get("hidden_agents_requested"))
        self.placed[key] = _agents(row.get("hidden_agents_placed"))

    def totals(self) -> tuple[int, int, int]:
        """(agents requested, agents placed, rows)."""
        return int(sum(self.requested.values())), int(sum(self.placed.values())), len(self.requested)

    @staticmethod
    def of_rows(rows: Any) -> PlacementTally:
        """The tally of a point's rows as ``results.load`` reads them (None or empty: nothing)."""
        from results.store import episode_key

        tally = PlacementTally()
        if rows is not None and len(rows):
            for row in rows.to_dict("records"):
                tally.add(episode_key(row["scenario_id"], row["method"], row["protocol"], row["seed"]), row)
        return tally


def _episode_key(task: SweepTask) -> str:
    e = task.episode
    from results.store import episode_key

    return episode_key(e.scene.scenario_id, e.method, e.protocol, e.seed)


def _write_sweep_file(out_dir: Path, spec: SweepSpec, result: SweepResult, engine: str, workers: int,
                      address: str | None, code: str) -> None:
    import json
    import os

    path = out_dir / SWEEP_FILE
    runs = []
    if path.is_file():
        try:
            runs = json.loads(path.read_text()).get("runs", [])
        except (OSError, ValueError):
            runs = []
    entry = {"engine": engine, "workers": workers, "address": address, "total": result.total,
             "skipped": result.skipped, "done": result.done, "failed": result.failed,
             "wall_time_s": round(result.wall_time_s, 3), "code_version": code}
    if runs and runs[-1].get("open"):
        runs[-1] = entry | {"open": result.wall_time_s == 0.0}
    else:
        runs.append(entry | {"open": result.wall_time_s == 0.0})
    data = {"spec": spec.to_dict(), "knobs": [k.key for k in spec.knobs],
            "points": [{"point_id": p.point_id, "knobs": dict(p.knobs)} for p in result.points], "runs": runs}
    temporary = out_dir / f".{SWEEP_FILE}.tmp"
    temporary.write_text(json.dumps(data, indent=2, sort_keys=True, default=str))
    os.replace(temporary, path)


def format_summary(result: SweepResult) -> str:
    """The end-of-sweep summary: counts, then every failure by point, episode and error."""
    lines = [f"sweep: {result.total} episode(s) in {len(result.points)} point(s): {result.done} ok and "
             f"{result.failed} failed in this run, {result.skipped} finished earlier; "
             f"{result.wall_time_s:.1f} s on {result.engine}"
             + (f"; {result.worker_restarts} dead worker(s) replaced" if result.worker_restarts else "")]
    few = {pid: n for pid, n in result.scenes.items() if n < MIN_SCENES_FOR_CI}
    if few:
        lines.append(f"warning: {len(few)} point(s) run on fewer than {MIN_SCENES_FOR_CI} scenes "
                     f"({', '.join(f'{pid}: {n}' for pid, n in sorted(few.items()))}): their CIs over scenes span "
                     "most of the axis")
    if result.failures:
        lines.append(f"{len(result.failures)} failed episode(s):")
        labels = {p.point_id: p.label() for p in result.points}
        for pid, key, error in result.failures:
            first = error.splitlines()[0] if error else ""
            lines.append(f"  {pid} ({labels.get(pid, '?')}) {key}: {first}")
    lines += result.placement_warnings
    return "\n".join(lines)


def describe_points(spec: SweepSpec, planned: list[tuple[SweepPoint, list[SweepTask]]]) -> str:
    """``--dry-run``'s text: every point, its knob values and episodes, and the total."""
    lines = [f"sweep {spec.name} ({spec.source}): design {spec.design.kind}, "
             f"methods {' '.join(spec.base.methods)}, protocols {' '.join(spec.base.protocols)}, "
             f"seeds {' '.join(map(str, spec.base.seeds))}"]
    for point, tasks in planned:
        lines.append(f"  {point.point_id}  {point.label()}  {len(tasks)} episode(s)")
    total = sum(len(t) for _, t in planned)
    lines.append(f"{len(planned)} point(s), {total} episode(s)")
    return "\n".join(lines)


def describe_build_points(spec: SweepSpec) -> str:
    """``--dry-run``'s text for scenes to build: per point at most ``CorpusConfig.n`` scenes (nothing is built)."""
    lines = [f"sweep {spec.name} ({spec.source}): design {spec.design.kind}, scenes built per point"]
    total = 0
    for point in points(spec):
        c = point.config
        count = point.corpus.n * len(c.methods) * len(c.protocols) * len(c.seeds)
        total += count
        lines.append(f"  {point.point_id}  {point.label()}  up to {count} episode(s) ({point.corpus.n} scene(s))")
    lines.append(f"{len(lines) - 1} point(s), up to {total} episode(s)")
    return "\n".join(lines)
