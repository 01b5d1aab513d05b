"""The run's configuration: the frozen config dataclasses of a run and its protocols, and TOML files ->
those dataclasses, rejecting unknown keys.

``RunConfig`` is everything that determines a run's numbers; it holds the protocols' own settings
(``OpenLoopConfig``, ``ClosedLoopConfig``) and the hidden agents' (``scenarios.hidden.HiddenAgentConfig``,
from ``RUN_HIDDEN``). They live
here, below the protocols and the runner, so that every layer can name them without importing upward.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from results.metrics import DEFAULT_TTC_CAP_S
from results.store import config_hash
from risk.labels import LabelConfig
from scenarios.bounds import bounded, check_bounds
from scenarios.hidden import LOGGED_ONLY, NO_GENERATOR, HiddenAgentConfig
from scenarios.registry import did_you_mean
from scenarios.selection import SelectionConfig
from scenarios.visibility import FovConfig
from sim.planning.methods import PLANNERS
from sim.planning.optimizer import OptimizerConfig
from sim.protocols import get_protocol
from sim.traffic import DemandConfig

T = TypeVar("T")


# --------------------------------------------------------------------------------------------
# Config dataclasses
# --------------------------------------------------------------------------------------------


RUN_HIDDEN = HiddenAgentConfig(generator=NO_GENERATOR, num_agents=1, futures=1, horizon_s=None)
"""The hidden agents of an episode by default: none generated; when a generator is named, one agent per episode,
one future, reaching the ego's path within the episode's window."""

_HIDDEN_ALWAYS_HASHED = ("generator", "num_agents", "speed_range_mps")
"""The ``[hidden]`` fields a run hashed before the hidden agents had one config; the others enter the hash
only where they differ from ``RUN_HIDDEN``, so that every earlier config keeps its hash."""


def run_hidden(**fields: Any) -> HiddenAgentConfig:
    """``RUN_HIDDEN`` with ``fields`` changed (what a run's ``[hidden]`` table gives)."""
    return dataclasses.replace(RUN_HIDDEN, **fields)


_STEPS_WHY = ("5 min at 0.1 s (WOMD scenes have 91 steps): the Risk Score's time-indexed label holds one (H, W) "
              "float64 slice per step, and 3000 slices of a 200 m x 200 m grid at 0.5 m are 3.8 GB")


@dataclass(frozen=True)
class OpenLoopConfig:
    """Settings of the open-loop protocol.

    Attributes:
        plan_steps: re-planning steps from ``start_step`` (paper: the first 8 s at 10 Hz = 80).
        start_step: step the ego starts from (its logged state there).
        path_extension_m: [m] straight extension of the logged path, so a planner may drive on.
        default_speed_limit_mps: [m/s] desired speed where the map gives no speed limit.
        min_desired_speed_mps: [m/s] floor of the desired speed.
        selection: the occluded-interaction test that picks the ego and the hidden agents of a scene
            that does not store its ego (real WOMD scenes).
        risk: how the ground-truth risk labels of the Risk Score are built (``risk.labels.LabelConfig``).
    """

    plan_steps: int = bounded(80, low=1, high=3000, why=_STEPS_WHY)
    start_step: int = bounded(0, low=0, high=100_000, why="a step of a scene; checked against each scene's "
                              "length before the first episode")
    path_extension_m: float = bounded(30.0, low=0.0, high=1000.0, why="a path extension; the risk grid grows "
                                      "with it")
    default_speed_limit_mps: float = bounded(11.2, low=0.0, high=70.0, low_open=True,
                                             why="a road speed; 70 m/s = 252 km/h")  # 11.2: 25 mph, a US urban default
    min_desired_speed_mps: float = bounded(5.0, low=0.0, high=70.0, why="a road speed; 70 m/s = 252 km/h")
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    risk: LabelConfig = field(default_factory=LabelConfig)

    def __post_init__(self) -> None:
        check_bounds(self)


TRAFFIC_SOURCES = ("log", "demand")
LOGGED_SPEEDS = ("log", "limit")
HIDDEN_MOTIONS = ("trajectory", "sumo")


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Settings of the closed-loop protocol (the ego's set-up is the open loop's: ``OpenLoopConfig``).

    Attributes:
        max_steps: time limit in 0.1 s steps (80 = the open loop's 8 s, so pairs cover the same time).
        traffic: ``log`` (logged vehicles at their logged states, then SUMO-driven) or ``demand``.
        demand: SUMO demand when ``traffic="demand"``.
        demand_warmup_s: [s] demand simulated before the ego enters.
        hidden_motion: ``trajectory`` (generated agents follow their trajectory) or ``sumo``.
        sigma: Krauss driver imperfection of logged vehicles (SUMO's seed drives it).
        speed_dev: spread of logged vehicles' speed factor (drawn per vehicle from SUMO's seed) under
            ``logged_speed = "limit"``; under ``"log"`` a vehicle's desired speed is its logged one, no spread.
        placement_tolerance_m: [m] a placed vehicle's box centre may be this far off its pose.
        heading_tolerance_deg: [deg] and its heading this far off.
        logged_speed: what a SUMO-driven logged vehicle cruises at: ``log`` (its 95th-percentile logged
            speed over the window, its cruise robust to a noisy sample, so the log's timing holds: a car
            logged at 0.9 x the limit that SUMO drives at the limit reaches a conflict 10 % early, and one
            given a drawn factor of 1.1 on top of its logged speed 10 % early too) or ``limit`` (SUMO's
            lane limit times a factor drawn with ``speed_dev``, as before).
        hold_stationary: a logged vehicle that does not move over the window (parked, waiting) is
            held still in SUMO instead of being driven away by its car-following model.
        static_unplaced: such a vehicle that SUMO cannot take (no lane under it, e.g. in a parking
            lot, or a placement SUMO refuses) stays in the world as a static box at its logged pose: it
            still occludes the ego's view and counts for TTC and collisions; SUMO's vehicles do not see
            it. False drops it from the episode, as before.
        end_on_collision: stop the episode at the ego's first collision.
        write_outputs: write FCD, the replay ``.sumocfg`` and ``episode.npz`` when given a directory.
        accept_rejected_networks: run a scene whose network the converter built but rejected (fidelity
            below its thresholds) instead of failing its episodes; such rows say ``network_accepted``
            False and carry the fidelity summary (``network_fidelity_json``). Off by default (and then
            left out of the config hash).
    """

    max_steps: int = bounded(80, low=1, high=3000, why=_STEPS_WHY)
    traffic: str = "log"
    demand: DemandConfig = field(default_factory=DemandConfig)
    demand_warmup_s: float = bounded(20.0, low=0.0, high=3600.0, why="simulated before the ego enters; an hour "
                                     "fills any network")
    hidden_motion: str = "trajectory"
    sigma: float = bounded(0.5, low=0.0, high=1.0, why="SUMO's Krauss imperfection is in [0, 1]")
    speed_dev: float = bounded(0.1, low=0.0, high=1.0, why="a spread of speed factors around 1")
    placement_tolerance_m: float = bounded(1.5, low=0.0, high=100.0, low_open=True, why="a distance within a "
                                           "scene")
    heading_tolerance_deg: float = bounded(30.0, low=0.0, high=180.0, low_open=True, why="an angle between "
                                           "headings")
    logged_speed: str = "log"
    hold_stationary: bool = True
    static_unplaced: bool = True
    end_on_collision: bool = True
    write_outputs: bool = True
    accept_rejected_networks: bool = False

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.traffic not in TRAFFIC_SOURCES:
            raise ValueError(f"ClosedLoopConfig.traffic: {self.traffic!r} is not one of {TRAFFIC_SOURCES}")
        if self.hidden_motion not in HIDDEN_MOTIONS:
            raise ValueError(f"ClosedLoopConfig.hidden_motion: {self.hidden_motion!r} is not one of {HIDDEN_MOTIONS}")
        if self.logged_speed not in LOGGED_SPEEDS:
            raise ValueError(f"ClosedLoopConfig.logged_speed: {self.logged_speed!r} is not one of {LOGGED_SPEEDS}")


@dataclass(frozen=True)
class RunConfig:
    """Everything that determines a run's numbers (hashed into the manifest and every row).

    Attributes:
        protocols: registered protocol names or aliases (``sim.protocols``); stored canonical.
        methods: registered method names (``sim.planning.methods``).
        seeds: episode seeds. Several seeds are refused for a protocol where the seed drives nothing
            (``sim.protocols.Protocol.seeded_by``): they would repeat identical work.
        ttc_cap_s: [s] cap on TTC before averaging (stated in the tables).
        fov: the ego's sensor model, the same for every protocol and method.
        open_loop: the open-loop protocol's settings.
        optimizer: the shared speed optimizer's settings.
        hidden: the generated hidden agents of every episode (the same in every protocol); a ``[hidden]``
            table changes the fields it names of ``RUN_HIDDEN``.
        closed_loop: the closed-loop protocol's settings.
        method_configs: each method's own free parameters, as ``(name, config)`` pairs (a mapping of
            name -> config or -> table of its fields is accepted); a method of ``methods`` with a
            ``config_class`` that is not given runs on, and records, its defaults. Stored sorted by name.
    """

    protocols: tuple[str, ...] = ("open_loop",)
    methods: tuple[str, ...] = ("noap",)
    seeds: tuple[int, ...] = bounded((0,), low=0, high=2**31 - 1,
                                     why="seeds must be >= 0 and fit SUMO's --seed, a C int")
    ttc_cap_s: float = bounded(DEFAULT_TTC_CAP_S, low=0.0, high=3600.0, low_open=True, why="a TTC cap; above an "
                               "hour every TTC is no conflict")
    fov: FovConfig = field(default_factory=FovConfig)
    open_loop: OpenLoopConfig = field(default_factory=OpenLoopConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    hidden: HiddenAgentConfig = RUN_HIDDEN
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    method_configs: Any = ()

    def __post_init__(self) -> None:
        for name, kind in (("protocols", str), ("methods", str), ("seeds", int)):
            value = getattr(self, name)
            if not isinstance(value, tuple) or not value or not all(
                    isinstance(v, kind) and not isinstance(v, bool) for v in value):
                raise ValueError(f"RunConfig.{name}: expected a non-empty tuple of {kind.__name__}, got {value!r}")
        check_bounds(self)
        object.__setattr__(self, "protocols", tuple(dict.fromkeys(get_protocol(p).name for p in self.protocols)))
        object.__setattr__(self, "methods", tuple(m.lower() for m in self.methods))
        unknown = [m for m in self.methods if m not in PLANNERS]
        if unknown:
            raise ValueError(f"RunConfig.methods: unknown method(s) {unknown}{did_you_mean(unknown[0], PLANNERS)}; "
                             f"known: {', '.join(sorted(PLANNERS))}")
        refused = [f"{m} under {p}" for m in self.methods for p in self.protocols
                   if PLANNERS[m].protocols is not None and p not in PLANNERS[m].protocols]  # type: ignore[attr-defined]
        if refused:
            raise ValueError(f"RunConfig: method(s) cannot run there: {', '.join(refused)} (a method's "
                             "Planner.protocols names where it runs)")
        _check_run_hidden(self.hidden)
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"RunConfig.seeds: repeated seed(s) in {self.seeds}")
        if len(self.seeds) > 1:
            idle = [p for p in self.protocols if not get_protocol(p).seeded_by(self)]
            if idle:
                raise ValueError(
                    f"RunConfig.seeds: {len(self.seeds)} seeds, but under protocol(s) {', '.join(idle)} the seed "
                    "drives nothing with this config (log replay without generated hidden agents), so every seed "
                    "would repeat the same episode; give one seed, or set hidden.generator (e.g. 'rule')")
        object.__setattr__(self, "method_configs", _method_configs(self.method_configs, self.methods))

    def method_config(self, method: str) -> Any:
        """The config ``method`` runs with (None for a method without one)."""
        return dict(self.method_configs).get(method.lower())

    def to_dict(self, full: bool = False) -> dict[str, Any]:
        """The config as JSON-ready tables: what is hashed, or with ``full`` every field (what a sweep sets its
        knobs in and reads them back from). The hashed form leaves out a field added since configs were first
        hashed while it holds the value that reproduces the old behaviour, so that earlier configs keep their
        hashes."""
        data = {f.name: dataclasses.asdict(getattr(self, f.name)) if dataclasses.is_dataclass(getattr(self, f.name))
                else getattr(self, f.name) for f in dataclasses.fields(self)}
        # Each method's free parameters; left out when no method has any, so such configs hash as before.
        data.pop("method_configs")
        if self.method_configs:
            data["method_configs"] = {name: dataclasses.asdict(config) for name, config in self.method_configs}
        if full:
            return data
        # A method that does not run has no effect on the numbers: its config is kept (a later ``methods``
        # may name it) but not hashed, so ``--method noap`` hashes as a config that never named the others.
        if "method_configs" in data:
            running = {name: table for name, table in data["method_configs"].items() if name in self.methods}
            if running:
                data["method_configs"] = running
            else:
                del data["method_configs"]
        default_hidden = dataclasses.asdict(RUN_HIDDEN)
        data["hidden"] = {name: value for name, value in data["hidden"].items()
                          if name in _HIDDEN_ALWAYS_HASHED or value != default_hidden[name]}
        if data["optimizer"].get("risk_cost") == "speed":  # the paper's C_risk: configs hash as before it existed
            del data["optimizer"]["risk_cost"]
        if not data["closed_loop"].get("accept_rejected_networks", True):  # off: hashes as before it existed
            del data["closed_loop"]["accept_rejected_networks"]
        return data

    @property
    def hash(self) -> str:
        return config_hash(self.to_dict())


def _check_run_hidden(hidden: HiddenAgentConfig) -> None:
    """Refuses a ``[hidden]`` an episode cannot run: not the one config, or a generator no episode knows."""
    if not isinstance(hidden, HiddenAgentConfig):
        raise ValueError(f"RunConfig.hidden: expected a scenarios.hidden.HiddenAgentConfig, got "
                         f"{type(hidden).__name__}")
    if hidden.generator not in LOGGED_ONLY:
        from scenarios.generators import known_generators

        if hidden.generator not in known_generators():
            raise ValueError(f"RunConfig.hidden.generator: unknown generator {hidden.generator!r}; known: "
                             f"{', '.join([*LOGGED_ONLY, *known_generators()])}")
    if hidden.num_agents < 1:
        raise ValueError(f"RunConfig.hidden.num_agents: expected an int >= 1, got {hidden.num_agents!r}")
    if hidden.checkpoint and hidden.generator != "diffusion":
        raise ValueError(f"RunConfig.hidden.checkpoint: only the diffusion generator has a checkpoint, not "
                         f"{hidden.generator!r}")
    if hidden.checkpoint and not Path(hidden.checkpoint).is_file():
        raise ValueError(f"RunConfig.hidden.checkpoint: no such file {hidden.checkpoint!r}")


def _method_configs(value: Any, methods: tuple[str, ...]) -> tuple[tuple[str, Any], ...]:
    """``RunConfig.method_configs`` as sorted ``(name, config)`` pairs, defaults filled for ``methods``."""
    pairs = value.items() if isinstance(value, dict) else value
    if not isinstance(pairs, tuple | list) and not isinstance(value, dict):
        raise ValueError(f"RunConfig.method_configs: expected a table or (name, config) pairs, got {value!r}")
    configs: dict[str, Any] = {}
    for pair in pairs:
        if not isinstance(pair, tuple | list) or len(pair) != 2 or not isinstance(pair[0], str):
            raise ValueError(f"RunConfig.method_configs: expected (name, config) pairs, got {pair!r}")
        name = pair[0].lower()
        if name not in PLANNERS:
            raise ValueError(f"RunConfig.method_configs: unknown method {pair[0]!r}{did_you_mean(name, PLANNERS)}; "
                             f"known: {', '.join(sorted(PLANNERS))}")
        cls = PLANNERS[name].config_class  # type: ignore[attr-defined]
        if cls is None:
            raise ValueError(f"RunConfig.method_configs: method {name!r} has no config")
        config = from_dict(cls, pair[1], f"method_configs.{name}") if isinstance(pair[1], dict) else pair[1]
        configs[name] = PLANNERS[name].checked_config(config)  # type: ignore[attr-defined]
    for name in methods:
        cls = PLANNERS[name].config_class  # type: ignore[attr-defined]
        if cls is not None and name not in configs:
            configs[name] = cls()
    return tuple(sorted(configs.items()))


# --------------------------------------------------------------------------------------------
# TOML files -> dataclasses
# --------------------------------------------------------------------------------------------


def from_dict(cls: type[T], data: dict[str, Any], where: str, base: T | None = None) -> T:
    """Build dataclass ``cls`` from ``data``; nested dataclasses from nested tables.

    A key left out takes the field's default, or ``base``'s value when given; a nested table changes the
    fields it names of its field's default (``RunConfig.hidden``: of ``RUN_HIDDEN``).

    Raises:
        ValueError: an unknown key (with the known ones), or a value the dataclass refuses.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}{did_you_mean(unknown[0], fields)}; "
                         f"known: {sorted(fields)}")
    values: dict[str, Any] = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            values[name] = from_dict(hint, value, f"{where}.{name}", _field_default(fields[name]))  # type: ignore[arg-type]
        else:
            values[name] = _coerce(value, hint, f"{where}.{name}")
    try:
        return cls(**values) if base is None else dataclasses.replace(base, **values)  # type: ignore[type-var]
    except (TypeError, ValueError) as error:
        raise ValueError(f"{where}: {error}") from None


def _field_default(spec: dataclasses.Field[Any]) -> Any:
    """The default value of a dataclass field (None where it has none)."""
    if spec.default_factory is not dataclasses.MISSING:
        return spec.default_factory()
    return None if spec.default is dataclasses.MISSING else spec.default


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """``value`` as the type ``hint`` names (float, int, bool, str, tuple[X, ...]); refuses others.

    TOML integers become floats where a float is meant, so ``100`` and ``100.0`` give one config (and
    one config hash).
    """
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType) and value is not None:  # ``X | None``: a value is an X
        members = [member for member in typing.get_args(hint) if member is not type(None)]
        if len(members) == 1:
            return _coerce(value, members[0], where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        args = typing.get_args(hint)
        item = args[0] if args else Any
        return tuple(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
        return float(value)
    for kind in (bool, int, str):
        if hint is kind:
            if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
                raise ValueError(f"{where}: expected {kind.__name__}, got {type(value).__name__} {value!r}")
            return value
    return value


def load_config(cls: type[T], path: str | Path) -> T:
    """Read a TOML file into ``cls`` (see ``from_dict``)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise ValueError(f"{path}: cannot read config: {error}") from None
    return from_dict(cls, data, str(path))
