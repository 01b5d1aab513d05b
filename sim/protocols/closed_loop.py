"""The closed loop in SUMO: reactive traffic, hidden agents inserted unseen, the planner driving the ego.

One episode (``run_closed_loop``), DESIGN.md section 5:

1. Network: the scene's map converted by ``networks.convert.convert_scenario`` (content-hash cache).
   A scene of the built-in corpus is converted from its synthetic map (the network it was recorded
   on), and its lights get the map's full fixed-time cycle at the recorded phase
   (``sim.traffic.install_signal_programs``); other scenes keep the lights their conversion built.
2. SUMO (``sim.sumo``, libsumo, one simulation per process) with a seed derived from the episode
   seed, a 0.1 s step, collision checks on (junctions included, ``warn``: nobody is removed) and
   teleports off.
3. Traffic: ``log`` inserts every logged vehicle at its logged state on the route its logged
   trajectory matches (at the first step it is valid), then SUMO drives it (Krauss car following,
   junction right of way; SUMO's seed drives the drivers' imperfection); ``demand`` runs SUMO demand
   (``sim.traffic``) through a warm-up instead.
4. The ego: a SUMO vehicle on the route of its reference path, at its logged start state; its speed
   is set every step from the planner, with every SUMO speed rule off for it alone (speed mode 0) and
   no lane changes.
5. Hidden agents (``sim.protocols.hidden_agents.choose_hidden_agents``, the open loop's too): each is inserted
   at a step and pose the ego cannot see (checked with ``scenarios.visibility`` at insertion, the
   insertion slides along its trajectory until it is unseen), then follows its generated trajectory
   or is handed to SUMO (``ClosedLoopConfig.hidden_motion``).
6. Every inserted vehicle's lane and heading are checked after the step that places it
   (``moveToXY`` may pick a wrong internal lane, sumo issue 15282): a vehicle off its pose is
   re-placed once, then removed, and the outcome recorded. Off means more than
   ``ClosedLoopConfig.placement_tolerance_m`` (1.5 m: under half a 3.5 m lane, so the box is still on the lane
   it was generated on and conflicts where it was meant to) or ``heading_tolerance_deg`` (30 deg) from its pose.
   A generated hidden agent SUMO put off its pose is kept out of perception and the record for that step
   (``staging``) and re-placed on its trajectory's next pose; it counts as placed only once SUMO holds it there,
   so no step of the record shows it where it was not generated. A generated agent that is not placed (SUMO has
   no lane under its trajectory, or the reactive world shows it at every pose: a queue SUMO drove off no longer
   hides it) is stood in for by a spare, drawn on the first such failure by continuing the episode's draw
   (``choose_hidden_agents(spares=...)``, ``SPARES_PER_AGENT``). Every requested agent gets an entry in
   ``hidden_agents_json``, those never sampled (``HiddenChoice.missing``) and never inserted included, each with
   its reason; a spare's names the agent it stands in for.
7. The loop: ``sim.protocols.episode.run_episode`` over ``SumoWorld`` (observe, saw, end_reason, act, advance;
   then ``SumoWorld.finish`` builds the log): observe -> estimate risk -> plan -> act -> step -> record, until the ego
   collides (SUMO's report or box overlap), reaches its goal, leaves its route or the time limit.

Per episode it writes (when given a directory) SUMO's FCD output, a ``.sumocfg`` replaying it in
sumo-gui (SUMO's ``fcd-replay`` device) and ``episode.npz`` for ``riskmap animate``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import shutil
import tempfile
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

import sim.timing as timing
from networks.convert import ConvertOptions, SumoNet, convert_scenario
from results.episode import EpisodeLog
from risk.labels import ground_truth_risk
from scenarios.geometry import boxes_overlap
from scenarios.hidden import HiddenAgent
from scenarios.model import ObjectType, Scenario, Tracks, TrafficSignals
from scenarios.visibility import Visibility, visibility_from_pose
from sim.config import ClosedLoopConfig, RunConfig
from sim.planning.methods.base import Planner, SpeedPlan
from sim.planning.perception import EgoState, EgoTask, WorldState
from sim.protocols import register_protocol
from sim.protocols.episode import (
    END_COLLISION,
    END_GOAL,
    EgoSetup,
    EpisodeRecord,
    Observation,
    World,
    run_episode,
    setup_ego,
)
from sim.protocols.hidden_agents import (
    HIDDEN_ID_BASE,
    HiddenChoice,
    choose_hidden_agents,
    first_visible_s,
)
from sim.traffic import recorded_signal_map

if TYPE_CHECKING:
    from sim.sumo import SumoSimulation

PROTOCOL = "closed_loop"
DT_S = 0.1  # [s] SUMO step = planner step
EGO_ID = "ego"
DEMAND_ID_BASE = 1_000_000
"""Demand vehicle k gets agent id ``DEMAND_ID_BASE + k`` in the log."""

STATIONARY_M = 0.5  # [m] a logged vehicle moving less than this over the window is held still
MAX_ENTRY_DELAY_S = 2.0
"""[s] a generated agent the closed-loop ego sees at every pose of its trajectory for this long from when it was
to enter is not placed (a spare stands in): that episode has not the occlusion it was generated in."""
INSERTED = ("placed", "replaced", "released")
"""Statuses of a vehicle that is (or was) in the simulation."""


SPARES_PER_AGENT = 2
"""Spare hidden agents drawn per requested one (``choose_hidden_agents(spares=...)``), at least ``MIN_SPARES``:
SUMO refuses some placements (no lane under a generated trajectory) and the reactive world shows some agents
the log hid (a queue SUMO drives off no longer hides what was behind it)."""
MIN_SPARES = 3


def spare_agents(config: Any) -> int:
    """Spares an episode of hidden-agent config ``config`` draws (0 where none is generated)."""
    return max(SPARES_PER_AGENT * config.num_agents, MIN_SPARES) if config.generates else 0


def sumo_seed(scenario_id: str, seed: int) -> int:
    """SUMO's ``--seed`` of an episode: a function of the episode seed and the scene (never 0 by accident)."""
    return int(np.random.default_rng([int(seed), zlib.crc32(scenario_id.encode())]).integers(1, 2**31 - 1))


# --------------------------------------------------------------------------------------------
# Network and signals
# --------------------------------------------------------------------------------------------


def scene_network(scenario: Scenario, work_dir: Path, cache_dir: str | None = None,
                  accept_rejected: bool = False) -> tuple[SumoNet, Scenario, dict[str, float]]:
    """The SUMO network of a scene, the map its lights come from and their recorded phase offsets.

    ``accept_rejected`` takes a network that was built but failed the fidelity thresholds.

    Raises:
        ValueError: no network, or the converter rejected it and ``accept_rejected`` is False (its
            reasons in the message).
    """
    recorded = recorded_signal_map(scenario)
    map_scenario, offsets = recorded if recorded is not None else (scenario, {})
    net = convert_scenario(map_scenario, work_dir, ConvertOptions(), cache_dir=cache_dir)
    if net.net_path is None or not (net.report.accepted or accept_rejected):
        hint = "" if net.net_path is None else " (--accept-rejected-networks runs it anyway, flagged)"
        raise ValueError(f"scenario {scenario.scenario_id!r}: netconvert/fidelity rejected the network: "
                         + "; ".join(net.report.reasons) + hint)
    return net, map_scenario, offsets


_NETWORK_SCENES = 16  # networks a process keeps (a worker gets a scene's episodes one after another)
_NETWORKS: dict[tuple[int, bool], tuple[Scenario, Path, tuple[SumoNet, Scenario, dict[str, float]]]] = {}
"""This process's converted networks: (id of the scene, accept_rejected) -> (the scene, its directory, what
``scene_network`` returned), so that the episodes of one scene convert (and measure) its network once."""


def _networks_dir() -> Path:
    """This process's directory of kept networks (removed when the process exits, worker processes included)."""
    global _NETWORKS_DIR
    if _NETWORKS_DIR is None:
        from multiprocessing import util

        _NETWORKS_DIR = Path(tempfile.mkdtemp(prefix="riskmap-nets-"))
        util.Finalize(None, shutil.rmtree, args=(str(_NETWORKS_DIR), True), exitpriority=0)
    return _NETWORKS_DIR


_NETWORKS_DIR: Path | None = None


def kept_scene_network(scenario: Scenario, work_dir: Path | None, accept_rejected: bool = False
                       ) -> tuple[SumoNet, Scenario, dict[str, float]]:
    """``scene_network`` once per scene and process: the episodes after the first reuse its conversion.

    ``work_dir``, where given, receives a copy of the network's files (the episode's outputs replay from there) and
    the returned network points there, as a fresh conversion into it would; None: the kept copy is used in place.
    A conversion that raised is not kept (the next episode tries again and fails the same way).
    """
    key = (id(scenario), bool(accept_rejected))
    entry = _NETWORKS.get(key)
    if entry is None or entry[0] is not scenario:
        while len(_NETWORKS) >= _NETWORK_SCENES:
            _, old_dir, _ = _NETWORKS.pop(next(iter(_NETWORKS)))
            shutil.rmtree(old_dir, ignore_errors=True)
        where = Path(tempfile.mkdtemp(prefix="net-", dir=_networks_dir()))
        try:
            converted = scene_network(scenario, where, accept_rejected=accept_rejected)
        except BaseException:
            shutil.rmtree(where, ignore_errors=True)
            raise
        entry = _NETWORKS[key] = (scenario, where, converted)
    _, where, (net, map_scenario, offsets) = entry
    if work_dir is not None:
        work_dir.mkdir(parents=True, exist_ok=True)
        for item in where.iterdir():
            if item.is_file():
                shutil.copyfile(item, work_dir / item.name)
        net = dataclasses.replace(net, net_path=None if net.net_path is None else work_dir / net.net_path.name,
                                  sumocfg_path=None if net.sumocfg_path is None else work_dir / net.sumocfg_path.name)
    return net, map_scenario, dict(offsets)


def forget_networks() -> None:
    """Drop this process's kept networks (the next episode of every scene converts afresh)."""
    while _NETWORKS:
        _, where, _ = _NETWORKS.pop(next(iter(_NETWORKS)))
        shutil.rmtree(where, ignore_errors=True)
    _EDGES_UNDER.clear()
    _NETWORK_DIGESTS.clear()


FIDELITY_SUMMARY_FIELDS = ("accepted", "reasons", "lane_shape_dev_mean_m", "lane_shape_dev_max_m",
                           "links_preserved_frac", "tracks_matched_frac", "num_lanes_converted", "num_womd_lanes",
                           "thresholds")


def network_columns(net: SumoNet) -> dict[str, Any]:
    """The row's network flag and fidelity summary (what a rejected-but-run network was like)."""
    report = net.report.to_dict()
    return {"network_accepted": bool(net.report.accepted),
            "network_fidelity_json": json.dumps({k: report[k] for k in FIDELITY_SUMMARY_FIELDS}, sort_keys=True)}


# --------------------------------------------------------------------------------------------
# Routes from trajectories
# --------------------------------------------------------------------------------------------


_EDGES_UNDER: dict[tuple[Any, ...], tuple[str, ...]] = {}
"""``_RouteMatcher.edges_under`` per (network content, trajectory, length, tolerance) in this process: it reads only
the network's lanes (SUMO's ``convertRoad`` and lane shapes), so a scene's logged vehicles match once, not once per
episode (their matching was two thirds of a closed-loop episode's set-up)."""
_EDGES_UNDER_MAX = 20_000
_NETWORK_DIGESTS: dict[tuple[str, int, int], str] = {}


def _network_digest(path: Path) -> str:
    """SHA-1 of a network file's bytes (kept per path, size and modification time): the same network copied into
    every episode's directory is one network."""
    stat = path.stat()
    key = (str(path), stat.st_size, stat.st_mtime_ns)
    digest = _NETWORK_DIGESTS.get(key)
    if digest is None:
        if len(_NETWORK_DIGESTS) >= _EDGES_UNDER_MAX:
            _NETWORK_DIGESTS.clear()
        digest = _NETWORK_DIGESTS[key] = hashlib.sha1(path.read_bytes()).hexdigest()
    return digest


@dataclass
class _RouteMatcher:
    """Matches a WOMD trajectory to a SUMO route: the normal edges under it, extended to a sink."""

    sim: SumoSimulation
    heading_tolerance_rad: float

    def __post_init__(self) -> None:
        self.internal = self.sim.internal_lane_links()
        self.full_routes = [r.edges for r in self.sim.enumerate_routes()]
        net_path = self.sim.net.net_path
        self.network_key = None if net_path is None else _network_digest(Path(net_path))

    def edges_under(self, xy: np.ndarray, yaw: np.ndarray, length_m: float) -> list[str]:
        """Normal edges along a trajectory ((N, 2) centres, (N,) yaw), in order, heading-checked; kept per network
        and trajectory (``_EDGES_UNDER``)."""
        if self.network_key is None:
            return self._edges_under(xy, yaw, length_m)
        key = (self.network_key, xy.shape, xy.dtype.str, np.ascontiguousarray(xy).tobytes(),
               np.ascontiguousarray(yaw).tobytes(), yaw.dtype.str, float(length_m), self.heading_tolerance_rad)
        edges = _EDGES_UNDER.get(key)
        if edges is None:
            if len(_EDGES_UNDER) >= _EDGES_UNDER_MAX:
                _EDGES_UNDER.clear()
            edges = _EDGES_UNDER[key] = tuple(self._edges_under(xy, yaw, length_m))
        return list(edges)

    def _edges_under(self, xy: np.ndarray, yaw: np.ndarray, length_m: float) -> list[str]:
        """Normal edges along a trajectory ((N, 2) centres, (N,) yaw), in order, heading-checked.

        A junction's internal lanes overlap near its entries and exits (a straight and a right-turn
        connector leave the same lane side by side), so the internal lane under a point may be the wrong
        connector: between two normal edges they are skipped and SUMO's router joins the edges. Only a
        trajectory that starts or ends inside a junction (or never leaves it) takes its edges from there.
        """
        matches: list[tuple[str, ...]] = []  # per probe: (edge,) on a normal edge, (incoming, outgoing) inside
        probe = np.unique(np.r_[np.arange(0, len(xy), 5), len(xy) - 1])  # every 0.5 s and the last point
        for p, h in zip(xy[probe], yaw[probe], strict=True):
            try:
                edge, pos, lane = self.sim.road_at(p, float(h), length_m)
            except Exception:  # off every lane
                continue
            lane_id = f"{edge}_{lane}"
            lane_heading = self.sim.lane_heading_rad(lane_id, pos)
            if abs(math.remainder(lane_heading - float(h), 2 * math.pi)) > self.heading_tolerance_rad:
                continue
            if not edge.startswith(":"):
                matches.append((edge,))
            elif (link := self.internal.get(lane_id)) is not None:
                matches.append((link[0].rsplit("_", 1)[0], link[1].rsplit("_", 1)[0]))
        normal = [k for k, m in enumerate(matches) if len(m) == 1]
        if not normal:
            picked = list(matches[0]) if matches else []  # inside a junction throughout
        else:
            first, last = normal[0], normal[-1]
            head = [matches[0][0]] if first > 0 else []  # it starts inside a junction: where it came from
            tail = [matches[-1][1]] if last < len(matches) - 1 else []  # it ends inside one: where it goes
            picked = head + [matches[k][0] for k in normal] + tail
        edges: list[str] = []
        for name in picked:
            if not edges or edges[-1] != name:
                edges.append(name)
        return edges

    def route(self, xy: np.ndarray, yaw: np.ndarray, length_m: float) -> tuple[str, ...]:
        """The route of a trajectory: its edges joined by SUMO's router, continued to a sink.

        Empty when no lane lies under it along its heading.
        """
        edges = self.edges_under(xy, yaw, length_m)
        if not edges:
            return ()
        joined: list[str] = [edges[0]]
        for edge in edges[1:]:
            if edge == joined[-1]:
                continue
            path = self.sim.find_route(joined[-1], edge)
            if len(path) < 2:
                continue  # a mismatch (e.g. an edge of the other direction): skip it
            joined.extend(path[1:])
        n = len(joined)
        for full in self.full_routes:  # continue along a source-to-sink route holding the match
            for k in range(len(full) - n + 1):
                if tuple(full[k:k + n]) == tuple(joined):
                    return tuple(full[k:])
        return tuple(joined)


# --------------------------------------------------------------------------------------------
# The episode
# --------------------------------------------------------------------------------------------


@dataclass
class _Vehicle:
    """A vehicle the episode put into SUMO (not the ego), with what happened at its insertion."""

    sumo_id: str
    agent_id: int
    kind: str  # log | demand | hidden
    length_m: float
    width_m: float
    insert_step: int = -1
    status: str = "pending"  # pending | staging | placed | replaced | rejected | static | inserted (demand)
    reason: str = ""
    trajectory: HiddenAgent | None = None  # a generated agent's one realised future on the window
    target: tuple[np.ndarray, float] | None = None  # the pose it was placed at
    hidden: bool = False
    stationary: bool = False  # logged, and it does not move over the window
    spare_for: int = -1  # a spare hidden agent: the agent id it stands in for (-1: a requested one)
    entry_from: int = -1  # a generated agent: the window step its insertion was first tried at


@dataclass(frozen=True)
class ClosedLoopResult:
    """What ``run_closed_loop`` returns besides the log: the row's closed-loop columns, for the runner."""

    row: dict[str, Any]


def _placement_error(sim: SumoSimulation, states: dict[str, np.ndarray], index: dict[str, int],
                     vehicle_id: str, xy: np.ndarray, yaw: float) -> tuple[float, float] | None:
    """(position error [m], heading error [rad]) of a placed vehicle against its pose; None if absent."""
    i = index.get(vehicle_id)
    if i is None:
        return None
    return (float(np.linalg.norm(states["xy_m"][i] - xy)),
            abs(math.remainder(float(states["yaw_rad"][i]) - yaw, 2 * math.pi)))


def _ego_route_trajectory(scenario: Scenario, ego: EgoSetup, first: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) points and (N,) headings along the ego's reference path (logged part and extension)."""
    path = ego.path
    s = np.arange(0.0, path.length_m, 2.0)
    poses = [path.pose_at(float(v)) for v in s]
    return np.array([p[0] for p in poses]), np.array([p[1] for p in poses])


def _recorded_scene(scenario: Scenario, first: int, t: int, ego_xy: np.ndarray, ego_yaw: np.ndarray,
                    ego_vel: np.ndarray, ego_size: np.ndarray, agent_ids: np.ndarray, xy: np.ndarray, yaw: np.ndarray,
                    vel: np.ndarray, length: np.ndarray, width: np.ndarray, valid: np.ndarray) -> Scenario:
    """The closed-loop episode as a scene (ego first, then the agents), for the ground-truth risk labels."""
    a = agent_ids.shape[0] + 1
    tracks = Tracks(
        ids=np.concatenate([[-1], agent_ids]).astype(np.int64),
        object_type=np.full(a, int(ObjectType.VEHICLE), np.int8),
        xy_m=np.concatenate([ego_xy[None], xy]), z_m=np.zeros((a, t)),
        yaw_rad=np.concatenate([ego_yaw[None], yaw]), vel_mps=np.concatenate([ego_vel[None], vel]),
        length_m=np.repeat(np.concatenate([[ego_size[0]], length])[:, None], t, axis=1),
        width_m=np.repeat(np.concatenate([[ego_size[1]], width])[:, None], t, axis=1),
        height_m=np.full((a, t), 1.5), valid=np.concatenate([np.ones((1, t), bool), valid]))
    signals = scenario.signals
    rows = np.clip(first + np.arange(t), 0, max(signals.state.shape[0] - 1, 0))
    recorded = TrafficSignals(lane_ids=signals.lane_ids, state=signals.state[rows] if signals.state.shape[0] else
                              np.zeros((t, 0), np.int8),
                              reported=signals.reported[rows] if signals.state.shape[0] else np.zeros((t, 0), bool),
                              stop_point_m=signals.stop_point_m)
    return Scenario(scenario_id=f"{scenario.scenario_id}-closed", timestamps_s=np.round(DT_S * np.arange(t), 3),
                    current_index=0, tracks=tracks, sdc_index=0, road_map=scenario.road_map, signals=recorded)


def run_closed_loop(scenario: Scenario, planner: Planner, seed: int, config: RunConfig,
                    out_dir: str | Path | None = None) -> tuple[EpisodeLog, EgoSetup, ClosedLoopResult]:
    """One closed-loop episode of ``planner`` on ``scenario`` (module docstring); returns log, ego, row columns.

    Raises:
        ValueError: the network was rejected, the ego has no route, or the planner's step is not 0.1 s.
        SumoError: SUMO failed (start, the ego's insertion, a step).
    """
    from sim.sumo import SumoError, SumoSimulation, VehicleTypeSpec

    closed: ClosedLoopConfig = config.closed_loop
    if planner.privileged:
        raise ValueError(f"planner {planner.name}: it (or its risk model {planner.risk_model.name}) is a privileged "
                         "oracle of the logged scene; it runs under the open loop only")
    if abs(planner.optimizer.config.dt_s - DT_S) > 1e-9:
        raise ValueError(f"the closed loop steps {DT_S} s, the planner {planner.optimizer.config.dt_s} s")
    timing.start_episode()
    ego = setup_ego(scenario, config.open_loop)
    first = config.open_loop.start_step
    num_steps = closed.max_steps + 1
    choice = choose_hidden_agents(scenario, ego, seed, config.hidden, config.fov, first, num_steps)
    timing.episode_lap("hidden_agents")

    def draw_spares() -> tuple[HiddenAgent, ...]:  # the same draw continued, only when a requested agent fails
        return choose_hidden_agents(scenario, ego, seed, config.hidden, config.fov, first, num_steps,
                                    spares=spare_agents(config.hidden)).spares
    work = Path(out_dir) if out_dir is not None else None  # the episode's files (none without a directory)
    if work is not None:
        work.mkdir(parents=True, exist_ok=True)
    writes = closed.write_outputs and work is not None
    net, map_scenario, offsets = kept_scene_network(scenario, work / "net" if work is not None else None,
                                                    accept_rejected=closed.accept_rejected_networks)
    timing.episode_lap("network")
    rng = np.random.default_rng([int(seed), zlib.crc32(scenario.scenario_id.encode()), 1])
    warmup_steps = round(closed.demand_warmup_s / DT_S) if closed.traffic == "demand" else 0
    # The lights show at episode step i what they showed at scene step first + i (recorded_signal_map).
    shift_s = first * DT_S - warmup_steps * DT_S
    offsets = {tl: v + shift_s for tl, v in offsets.items()}
    args = ["--collision.check-junctions", "true", "--collision.mingap-factor", "0"]
    if closed.traffic == "log":  # logged queues stand closer than SUMO's insertion gaps
        args += ["--insertion-checks", "none"]
    if writes:
        fcd = work / "fcd.xml"
        args += ["--fcd-output", str(fcd), "--fcd-output.geo", "false"]
    # libsumo stays up for the next episode unless SUMO writes files (it completes them when it closes)
    with SumoSimulation(net, step_length_s=DT_S, seed=sumo_seed(scenario.scenario_id, seed),
                        extra_args=args, keep_open=not writes) as sim:
        from sim.traffic import install_signal_programs

        timing.episode_lap("sumo_start")
        signal_info = install_signal_programs(sim, net, map_scenario, rng, offsets)
        timing.episode_lap("signals")
        world = SumoWorld(sim, scenario, config, ego, choice, first, num_steps, warmup_steps, rng,
                          VehicleTypeSpec, SumoError, spares=draw_spares)
        timing.episode_lap("traffic")
        record = run_episode(world, planner, world.task, config.fov)
        timing.episode_lap("loop")
        log, extras = world.finish(record, planner.name, seed)
        timing.episode_lap("log")
    timing.episode_lap("sumo_close")
    timing.end_episode()
    extras["signals"] = json.dumps(signal_info, sort_keys=True)
    extras.update(network_columns(net))
    if writes:
        _write_replay(work, net, fcd, num_steps + warmup_steps, extras["_sizes"])
    return log, ego, ClosedLoopResult(extras)


class SumoWorld(World):
    """The closed loop's world: the ego is a SUMO vehicle driven at its plan's speed, traffic reacts, hidden
    agents enter where the ego cannot see them (module docstring, steps 3-7).

    Building it sets up traffic, the ego and the hidden agents in the running simulation ``sim`` and steps
    it once; ``task`` is the ego's task; after the loop, ``finish`` builds the log and the row's columns.
    """

    dt_s = DT_S

    def __init__(self, sim: SumoSimulation, scenario: Scenario, config: RunConfig, ego: EgoSetup,
                 choice: HiddenChoice, first: int, num_steps: int, warmup_steps: int, rng: np.random.Generator,
                 vehicle_type: Any, sumo_error: type[Exception],
                 spares: Callable[[], tuple[HiddenAgent, ...]] | None = None) -> None:
        closed: ClosedLoopConfig = config.closed_loop
        self.sim, self.scenario, self.config, self.closed = sim, scenario, config, closed
        self.choice = choice
        self.spares = spares  # drawn on the first failed generated agent (_load_spares), else never
        self.first, self.num_steps, self.sumo_error = first, num_steps, sumo_error
        tracks = scenario.tracks
        self.matcher = _RouteMatcher(sim, math.radians(60.0))
        self.tolerance_rad = math.radians(closed.heading_tolerance_deg)
        sim.add_vehicle_type(vehicle_type("logged", sigma=closed.sigma, speed_dev=closed.speed_dev))
        sim.add_vehicle_type(vehicle_type("ego", sigma=0.0, speed_dev=0.0))
        self.vehicles: dict[str, _Vehicle] = {}
        vehicles = self.vehicles

        # 1. Background traffic.
        self.last_step = min(first + num_steps, scenario.num_steps)
        if closed.traffic == "log":
            for a in range(tracks.num_agents):
                if a == ego.ego_index or tracks.object_type[a] != int(ObjectType.VEHICLE):
                    continue
                valid = np.flatnonzero(tracks.valid[a, first:self.last_step])
                if not valid.size:
                    continue
                vid = f"v{int(tracks.ids[a])}"
                vehicles[vid] = _Vehicle(vid, int(tracks.ids[a]), "log",
                                         float(max(tracks.length_m[a, first + valid[0]], 1.0)),
                                         float(max(tracks.width_m[a, first + valid[0]], 0.5)),
                                         insert_step=int(valid[0]), hidden=a in ego.hidden_indices)
        else:
            from sim.traffic import schedule_departures, vehicle_types

            routes = sim.enumerate_routes()
            types = vehicle_types(closed.demand, rng)
            for spec in types:
                sim.add_vehicle_type(spec)
            lane_counts = {r.edges[0]: sim.edge_lane_count(r.edges[0]) for r in routes}
            departures, _ = schedule_departures(routes, lane_counts, closed.demand, (warmup_steps + num_steps) * DT_S,
                                                rng)
            for k, route in enumerate(routes):
                sim.add_route(f"r{k}", route.edges)
            for k, (depart_s, route, vtype) in enumerate(departures):
                sim.schedule_vehicle(f"d{k}", f"r{route}", depart_s, types[vtype].type_id)
                vehicles[f"d{k}"] = _Vehicle(f"d{k}", DEMAND_ID_BASE + k, "demand", types[vtype].length_m,
                                             types[vtype].width_m, status="inserted")
            for _ in range(warmup_steps):
                sim.step()
        for agent in choice.agents:
            vid = f"h{agent.agent_id - HIDDEN_ID_BASE}"
            vehicles[vid] = _Vehicle(vid, agent.agent_id, "hidden", agent.length_m, agent.width_m,
                                     insert_step=agent.first_valid_index, trajectory=agent, hidden=True)
        self.order: list[str] = []  # agent rows of the log (set below; spares drawn later append theirs)
        self.stand_ins = {m.agent_id: self._stand_in(m.agent_id, 0) for m in choice.missing}

        # 2. The ego at its logged start state, on the route of its reference path.
        ego_xy0, ego_yaw0 = ego.path.pose_at(0.0)
        ego_size = tracks.box_size_m(first)[ego.ego_index]
        self.ego_length_m, self.ego_width_m = float(ego_size[0]), float(ego_size[1])
        self.ego_route = self.matcher.route(*_ego_route_trajectory(scenario, ego, first), float(ego_size[0]))
        if not self.ego_route:
            raise ValueError(f"scenario {scenario.scenario_id!r}: no SUMO route under the ego's path")
        if closed.traffic == "demand":  # clear the ego's start from demand vehicles
            states = sim.vehicle_states()
            near = np.linalg.norm(states["xy_m"] - ego_xy0, axis=1) < float(ego_size[0]) + 6.0
            for vid in states["ids"][near]:
                sim.remove_vehicle(str(vid))
                vehicles[str(vid)].status, vehicles[str(vid)].reason = "removed", "at the ego's start"
        sim.place_vehicle(EGO_ID, self.ego_route, ego_xy0, float(ego_yaw0),
                          float(tracks.speed_mps[ego.ego_index, first]), float(ego_size[0]), float(ego_size[1]),
                          "ego", external_control=True)
        for vehicle in vehicles.values():
            if vehicle.kind == "log" and vehicle.insert_step == 0:
                self._insert_logged(vehicle, 0)
        sim.subscribe_vehicles()
        sim.step()

        # 3. The loop's task and the record of everything but the ego's side (sim.protocols.episode records that).
        self.task = EgoTask(scenario_id=scenario.scenario_id, path=ego.path, desired_speed_mps=ego.desired_speed_mps,
                            goal_s_m=ego.path.length_m - config.open_loop.path_extension_m, road_map=scenario.road_map)
        self.order = list(vehicles)  # agent rows of the log
        self.row_of = {vid: r for r, vid in enumerate(self.order)}
        a = len(self.order)
        self.xy = np.zeros((a, num_steps, 2))
        self.yaw = np.zeros((a, num_steps))
        self.vel = np.zeros((a, num_steps, 2))
        self.valid = np.zeros((a, num_steps), bool)
        self.visible = np.zeros((a, num_steps), bool)
        self.ego_vel = np.zeros((num_steps, 2))
        self.fov_distance = np.zeros((num_steps, config.fov.num_rays))
        self.sumo_collisions: list[dict[str, Any]] = []
        self.teleports: list[str] = []
        self.step_wall_s: list[float] = []
        self.odometer0 = sim.odometer_m(EGO_ID) if sim.has_vehicle(EGO_ID) else 0.0
        self.read = _states(sim)
        self.fresh = not self._check_placements(0, *self.read)  # the read still holds: SUMO has not changed since
        self._tick = 0.0
        self._index: dict[str, int] = {}
        self._rows = np.zeros(0, np.int64)
        self._boxes = np.zeros((0, 5))

    # -- the loop's calls ------------------------------------------------------------------------

    def observe(self, i: int) -> Observation | None:
        """Every vehicle's box from SUMO (front bumper -> centre in sim.sumo): the read after the last step,
        unless a placement check moved or removed a vehicle since."""
        self._tick = time.perf_counter()
        timing.start_step(self._tick)
        vehicles, row_of = self.vehicles, self.row_of
        if self.fresh:
            states, index = self.read
        else:
            timing.lap("glue")
            states, index = _states(self.sim)
            timing.lap("libsumo")
        if EGO_ID not in index:
            if i == 0:
                raise ValueError(f"scenario {self.scenario.scenario_id!r}: SUMO did not insert the ego")
            return None
        e = index[EGO_ID]
        self.ego_vel[i] = states["vel_mps"][e]
        others = [vid for vid in states["ids"] if vid in row_of and not (  # a generated agent off its pose: unseen
            vehicles[vid].kind == "hidden" and vehicles[vid].status in ("staging", "rejected"))]
        rows = np.array([row_of[v] for v in others], np.int64)
        cols = np.array([index[v] for v in others], np.int64)
        self.xy[rows, i], self.yaw[rows, i] = states["xy_m"][cols], states["yaw_rad"][cols]
        self.vel[rows, i] = states["vel_mps"][cols]
        self.valid[rows, i] = True
        boxes = np.column_stack([states["xy_m"][cols], states["yaw_rad"][cols], states["length_m"][cols],
                                 states["width_m"][cols]]).reshape(-1, 5)
        moving = states["vel_mps"][cols].reshape(-1, 2)
        statics = [vid for vid in self.order if vehicles[vid].status == "static"]
        if statics:  # parked cars SUMO could not take, at their logged poses (ClosedLoopConfig.static_unplaced)
            static_rows = np.array([row_of[v] for v in statics], np.int64)
            self.xy[static_rows, i] = [vehicles[v].target[0] for v in statics]  # type: ignore[index]
            self.yaw[static_rows, i] = [vehicles[v].target[1] for v in statics]  # type: ignore[index]
            self.valid[static_rows, i] = True
            static_boxes = np.column_stack([self.xy[static_rows, i], self.yaw[static_rows, i],
                                            [[vehicles[v].length_m, vehicles[v].width_m] for v in statics]])
            others, rows = others + statics, np.concatenate([rows, static_rows])
            boxes = np.concatenate([boxes, static_boxes])
            moving = np.concatenate([moving, np.zeros((len(statics), 2))])
        self._index, self._rows, self._boxes = index, rows, boxes
        world = WorldState(step=i, t_s=i * DT_S, agent_ids=np.array([vehicles[v].agent_id for v in others], np.int64),
                           boxes=boxes, vel_mps=moving, valid=np.ones(len(others), bool))
        timing.lap("glue")
        odometer_m = self.sim.odometer_m(EGO_ID)
        timing.lap("libsumo")
        state = EgoState(xy_m=states["xy_m"][e], yaw_rad=float(states["yaw_rad"][e]),
                         s_m=float(odometer_m - self.odometer0),
                         speed_mps=float(states["speed_mps"][e]), length_m=self.ego_length_m, width_m=self.ego_width_m)
        return Observation(world, state)

    def saw(self, i: int, observation: Observation, seen: Visibility) -> None:
        self.visible[self._rows, i] = seen.visible
        self.fov_distance[i] = seen.ray_distance_m

    def end_reason(self, i: int, observation: Observation) -> str | None:
        """A collision (SUMO's report, or the boxes overlap), or the goal."""
        ego, boxes = observation.ego, self._boxes
        # Only boxes whose circumscribed circles meet the ego's can overlap it (1 um slack for rounding).
        offset = boxes[:, :2] - ego.xy_m
        close = np.flatnonzero(np.hypot(offset[:, 0], offset[:, 1]) <= 0.5 * (
            math.hypot(self.ego_length_m, self.ego_width_m) + np.hypot(boxes[:, 3], boxes[:, 4])) + 1e-6)
        overlap = bool(close.size) and bool(np.any(boxes_overlap(
            offset[close], np.full(close.size, ego.yaw_rad), boxes[close, 2],
            np.broadcast_to([self.ego_length_m, self.ego_width_m], (close.size, 2)), boxes[close, 3:5])))
        ego_hit = any(EGO_ID in (c["collider"], c["victim"]) for c in self.sumo_collisions if c["step"] == i)
        if self.closed.end_on_collision and (overlap or ego_hit):
            return END_COLLISION
        if ego.s_m >= self.task.goal_s_m:
            return END_GOAL
        return None

    def act(self, i: int, plan: SpeedPlan, observation: Observation) -> None:
        """The ego's speed for the next step; hidden agents and logged arrivals enter unseen."""
        timing.lap("glue")
        self.sim.set_speed(EGO_ID, float(max(plan.v_mps[0], 0.0)))
        timing.lap("libsumo")
        ego_pose = (observation.ego.xy_m, float(observation.ego.yaw_rad))
        for vehicle in _growing(self.vehicles):  # spares drawn on the way are visited too
            if vehicle.status != "pending" or vehicle.insert_step > i + 1:
                continue
            if vehicle.kind == "log":
                self._insert_logged(vehicle, i + 1)
            elif vehicle.kind == "hidden":
                self._insert_hidden(vehicle, i + 1, ego_pose, observation.world)
        _follow_trajectories(self.sim, self.vehicles, self._index, i + 1, self.closed.hidden_motion)
        timing.lap("libsumo")  # placements: route matching (SUMO's convertRoad) and libsumo's add and move

    def advance(self, i: int) -> None:
        """Step SUMO; record what it reports about the step; check what it placed."""
        sim = self.sim
        timing.lap("glue")
        sim.step()
        collisions, teleported = sim.collisions(), sim.teleported_ids()
        self.read = _states(sim)
        timing.lap("libsumo")
        self.sumo_collisions += [{"step": i + 1, "collider": c, "victim": v, "type": k} for c, v, k in collisions]
        self.teleports += list(teleported)
        self.fresh = not self._check_placements(i + 1, *self.read)
        end = time.perf_counter()
        self.step_wall_s.append(end - self._tick)
        timing.end_step(end)

    # -- after the loop ---------------------------------------------------------------------------

    def finish(self, record: EpisodeRecord, method: str, seed: int) -> tuple[EpisodeLog, dict[str, Any]]:
        """The episode's log and the row's closed-loop columns."""
        scenario, vehicles, closed = self.scenario, self.vehicles, self.closed
        t = max(record.steps, 2)
        sl = slice(0, t)
        rows = np.array([r for r, v in enumerate(self.order) if vehicles[v].status != "spare"], np.int64)
        order = [self.order[r] for r in rows]  # spares never used leave no row
        ego_xy, ego_yaw = record.ego_xy_m[sl], record.ego_yaw_rad[sl]
        hidden_rows = np.array([vehicles[v].hidden for v in order], bool)
        sizes = np.array([[vehicles[v].length_m, vehicles[v].width_m] for v in order]).reshape(-1, 2)
        ids = np.array([vehicles[v].agent_id for v in order], np.int64)
        xy, yaw, vel, valid = self.xy[rows, sl], self.yaw[rows, sl], self.vel[rows, sl], self.valid[rows, sl]
        recorded = _recorded_scene(scenario, self.first, t, ego_xy, ego_yaw, self.ego_vel[sl],
                                   np.array([self.ego_length_m, self.ego_width_m]),
                                   ids, xy, yaw, vel, sizes[:, 0], sizes[:, 1], valid)
        truth = ground_truth_risk(recorded, 0, None, self.config.open_loop.risk, lazy=True)  # built if read
        elapsed = DT_S * np.arange(t)
        log = EpisodeLog(
            scenario_id=scenario.scenario_id, method=method, protocol=PROTOCOL, seed=seed, t_s=elapsed,
            ego_xy_m=ego_xy, ego_yaw_rad=ego_yaw, ego_vel_mps=self.ego_vel[sl], ego_s_m=record.ego_s_m[sl],
            ego_length_m=self.ego_length_m, ego_width_m=self.ego_width_m, goal_s_m=self.task.goal_s_m, agent_ids=ids,
            agent_xy_m=np.where(valid[..., None], xy, 0.0), agent_yaw_rad=yaw, agent_vel_mps=vel,
            agent_length_m=sizes[:, 0], agent_width_m=sizes[:, 1], agent_valid=valid,
            agent_visible=self.visible[rows, sl], agent_hidden=hidden_rows, planner_ok=record.planner_ok[sl],
            solve_time_s=record.solve_time_s[sl], risk_at_ego=truth.risk_at(ego_xy, elapsed),
            risk_static_at_ego=truth.static_at(ego_xy))
        first_visible = first_visible_s(log)
        collisions, step_wall_s = self.sumo_collisions, self.step_wall_s
        ego_collisions = [c for c in collisions if EGO_ID in (c["collider"], c["victim"])]
        placements = [{"id": v.agent_id, "kind": v.kind, "status": v.status, "reason": v.reason,
                       "insert_step": v.insert_step} for v in vehicles.values()
                      if v.status not in ("pending", "inserted", "spare")]
        ended_s = round((t - 1) * DT_S, 3)
        for vehicle in vehicles.values():  # generated agents the episode ended before inserting (or checking)
            if vehicle.kind == "hidden" and vehicle.status in ("pending", "staging"):
                vehicle.reason = "; ".join(filter(None, [vehicle.reason, (
                    f"not inserted: the episode ended ({record.end_reason}) at {ended_s:g} s, before its time "
                    f"{vehicle.insert_step * DT_S:g} s" if vehicle.status == "pending" else
                    f"not placed: the episode ended ({record.end_reason}) at {ended_s:g} s while it was re-placed")]))
                vehicle.status = "not_inserted"
        off_m = {}  # [m] per recorded generated agent: how far SUMO held it from its trajectory, first and at most
        for r, vid in enumerate(order):
            agent = vehicles[vid].trajectory
            steps = np.flatnonzero(valid[r] & agent.valid[0, :t]) if agent is not None else np.zeros(0, np.int64)
            if steps.size:
                gap = np.linalg.norm(xy[r, steps] - agent.xy_m[0, steps], axis=1)  # (n,)
                off_m[vid] = {"entry_off_m": round(float(gap[0]), 2), "max_off_m": round(float(gap.max()), 2)}
        generated = [v for v in vehicles.values() if v.kind == "hidden"]
        placed = int(sum(v.status in INSERTED for v in generated))
        entries = [{"id": v.agent_id, "kind": v.kind, "status": v.status, "insert_t_s": round(v.insert_step * DT_S, 3),
                    "reason": v.reason, **({"placed": v.status in INSERTED} if v.kind == "hidden" else {}),
                    **({"spare_for": v.spare_for} if v.spare_for >= 0 else {}),
                    **off_m.get(v.sumo_id, {})}
                   for v in vehicles.values() if v.hidden and v.status != "spare"]
        entries += [{"id": m.agent_id, "kind": "hidden", "status": "not_sampled", "insert_t_s": None,
                     "reason": m.reason + (f"; spare {self.stand_ins[m.agent_id]} stands in for it"
                                           if self.stand_ins.get(m.agent_id, -1) >= 0 else ""), "placed": False}
                    for m in self.choice.missing]
        extras = {
            "end_reason": record.end_reason, "sumo_seed": sumo_seed(scenario.scenario_id, seed),
            "traffic": closed.traffic, "risk_field": self.config.open_loop.risk.field_kind,
            "hidden_generator": self.choice.generator,
            "hidden_agents_requested": int(self.choice.requested), "hidden_agents_placed": placed,
            "hidden_agents_inserted": placed,
            "hidden_agents_json": json.dumps(entries),
            "hidden_first_visible_json": json.dumps(first_visible, sort_keys=True),
            "sumo_collisions": len(ego_collisions), "sumo_collisions_all": len(collisions),
            "sumo_collisions_json": json.dumps(ego_collisions), "teleports": len(self.teleports),
            "vehicles_rejected": int(sum(v.status == "rejected" for v in vehicles.values())),
            "vehicles_static": int(sum(v.status == "static" for v in vehicles.values())),
            "vehicles_replaced": int(sum(v.status == "replaced" for v in vehicles.values())),
            "placements_json": json.dumps(placements), "ego_route": " ".join(self.ego_route),
            "_fov_distance_m": self.fov_distance[sl], "_first_step": self.first, "_step_wall_s": np.array(step_wall_s),
            "step_median_ms": float(np.median(step_wall_s) * 1e3) if step_wall_s else float("nan"),
            "_sizes": {EGO_ID: (self.ego_length_m, self.ego_width_m),
                       **{v.sumo_id: (v.length_m, v.width_m) for v in vehicles.values()}},
        }
        return log, extras

    # -- insertions ------------------------------------------------------------------------------

    def _unplaced_status(self, vehicle: _Vehicle) -> str:
        """What a vehicle SUMO cannot take becomes: a parked logged car stays as a static box (it still
        hides what is behind it, ``ClosedLoopConfig.static_unplaced``), anything else is rejected."""
        return "static" if self.closed.static_unplaced and vehicle.kind == "log" and vehicle.stationary else "rejected"

    def _insert_logged(self, vehicle: _Vehicle, window_step: int) -> None:
        tracks, first, closed = self.scenario.tracks, self.first, self.closed
        a = int(np.flatnonzero(tracks.ids == vehicle.agent_id)[0])
        steps = np.arange(first + window_step, self.last_step)
        steps = steps[tracks.valid[a, steps]]
        step = first + window_step
        vehicle.target = (tracks.xy_m[a, step].copy(), float(tracks.yaw_rad[a, step]))
        moved_m = float(np.linalg.norm(tracks.xy_m[a, steps[-1]] - tracks.xy_m[a, steps[0]]))
        vehicle.stationary = moved_m < STATIONARY_M
        unplaced = self._unplaced_status(vehicle)
        route = self.matcher.route(tracks.xy_m[a, steps], tracks.yaw_rad[a, steps], vehicle.length_m)
        if not route:
            vehicle.status, vehicle.reason = unplaced, "no lane under its logged trajectory along its heading"
            return
        held = closed.hold_stationary and vehicle.stationary and len(steps) > 1
        try:
            self.sim.place_vehicle(vehicle.sumo_id, route, tracks.xy_m[a, step], float(tracks.yaw_rad[a, step]),
                                   0.0 if held else float(tracks.speed_mps[a, step]), vehicle.length_m,
                                   vehicle.width_m, "logged", external_control=held,
                                   desired_speed_mps=(float(np.percentile(tracks.speed_mps[a, steps], 95))
                                                      if closed.logged_speed == "log" and not held else None))
            vehicle.status = "placed"
        except self.sumo_error as error:
            vehicle.status, vehicle.reason = unplaced, str(error)

    def _insert_hidden(self, vehicle: _Vehicle, window_step: int, ego_pose: tuple[np.ndarray, float],
                       world: WorldState) -> None:
        """Place a hidden agent at the first step from ``window_step`` on where the ego cannot see it: now, or
        (``insert_step``) when its trajectory gets to that pose, checked again then."""
        agent = vehicle.trajectory
        if agent is None:
            return
        xy, yaw, vel, valid = agent.xy_m[0], agent.yaw_rad[0], agent.vel_mps[0], agent.valid[0]
        if vehicle.entry_from < 0:
            vehicle.entry_from = window_step
        last = min(agent.num_steps, vehicle.entry_from + round(MAX_ENTRY_DELAY_S / DT_S) + 1)
        for k in range(window_step, last):
            if not valid[k]:
                continue
            box = np.array([[*xy[k], yaw[k], agent.length_m, agent.width_m]])
            boxes = np.concatenate([world.boxes, box])
            seen = visibility_from_pose(ego_pose[0], ego_pose[1], boxes, np.concatenate([world.valid, [True]]),
                                        self.scenario.road_map.occluders, self.config.fov)
            if seen.visible[-1]:
                continue
            if k > window_step:  # first unseen at a later pose: insert it then (placed now, SUMO would drive it
                vehicle.insert_step = k  # off that pose until its trajectory got there: 30 m off on a real scene)
                return
            route = self.matcher.route(xy[k:][valid[k:]], yaw[k:][valid[k:]], agent.length_m)
            if not route:
                vehicle.status, vehicle.reason = "rejected", "no lane under its trajectory along its heading"
                self._replace_failed(vehicle, window_step)
                return
            speed = float(np.linalg.norm(vel[k]))
            try:
                self.sim.place_vehicle(vehicle.sumo_id, route, xy[k], float(yaw[k]), speed,
                                       agent.length_m, agent.width_m, "logged",
                                       external_control=self.closed.hidden_motion == "trajectory")
            except self.sumo_error as error:
                vehicle.status, vehicle.reason = "rejected", str(error)
                self._replace_failed(vehicle, window_step)
                return
            vehicle.status, vehicle.insert_step = "placed", k
            vehicle.target = (xy[k].copy(), float(yaw[k]))
            if k > vehicle.entry_from:
                vehicle.reason = "; ".join(filter(None, [vehicle.reason, (
                    f"entered at {k * DT_S:g} s on its trajectory (due at {vehicle.entry_from * DT_S:g} s), its "
                    "first pose the closed-loop ego could not see")]))
            return
        vehicle.status, vehicle.reason = "rejected", (
            f"visible from the ego at every pose of its trajectory from {vehicle.entry_from * DT_S:g} s to "
            f"{(last - 1) * DT_S:g} s (at most {MAX_ENTRY_DELAY_S:g} s late)")
        self._replace_failed(vehicle, window_step)

    def _replace_failed(self, vehicle: _Vehicle, window_step: int) -> None:
        """A generated agent that was not placed: the next spare stands in for it (noted in its reason)."""
        failed = vehicle.spare_for if vehicle.spare_for >= 0 else vehicle.agent_id
        spare = self._stand_in(failed, window_step)
        if spare >= 0:
            vehicle.reason += f"; spare {spare} stands in for it"

    def _load_spares(self) -> None:
        """Draw the spares (``choose_hidden_agents(spares=...)``, the episode's draw continued) as unused
        vehicles after every other, with their rows in the record (dropped at the end unless used)."""
        source, self.spares = self.spares, None
        added = []
        for agent in source() if source is not None else ():
            vid = f"h{agent.agent_id - HIDDEN_ID_BASE}"
            self.vehicles[vid] = _Vehicle(vid, agent.agent_id, "hidden", agent.length_m, agent.width_m,
                                          status="spare", insert_step=agent.first_valid_index, trajectory=agent,
                                          hidden=True)
            added.append(vid)
        if not added or not self.order:  # still building: __init__ lays out the rows of every vehicle
            return
        self.row_of.update({vid: len(self.order) + k for k, vid in enumerate(added)})
        self.order += added
        for name in ("xy", "yaw", "vel", "valid", "visible"):
            array = getattr(self, name)
            setattr(self, name, np.concatenate([array, np.zeros((len(added), *array.shape[1:]), array.dtype)]))

    def _stand_in(self, failed_id: int, window_step: int) -> int:
        """Make the first unused spare whose trajectory lasts past ``window_step`` (+ 1 s) pending, for agent
        ``failed_id``; returns its id (-1: none left)."""
        if self.spares is not None:
            self._load_spares()
        for vehicle in self.vehicles.values():
            agent = vehicle.trajectory
            if vehicle.status != "spare" or agent is None:
                continue
            last = int(np.flatnonzero(agent.valid[0])[-1])
            if last < window_step + round(1.0 / DT_S):
                continue
            vehicle.status, vehicle.spare_for = "pending", failed_id
            vehicle.insert_step = max(vehicle.insert_step, window_step)
            vehicle.reason = f"spare for agent {failed_id}"
            return vehicle.agent_id
        return -1

    def _check_placements(self, step: int, states: dict[str, np.ndarray], index: dict[str, int]) -> bool:
        """Step 6: a vehicle placed this step is on its pose, else re-placed once, else removed.

        Returns whether it moved or removed a vehicle (the states read before are then out of date)."""
        sim, closed = self.sim, self.closed
        touched = False
        for vehicle in list(self.vehicles.values()):  # spares may be drawn on the way
            if vehicle.insert_step != step or vehicle.status not in ("placed", "replaced", "staging") \
                    or vehicle.target is None:
                continue
            error = _placement_error(sim, states, index, vehicle.sumo_id, *vehicle.target)
            if error is not None and error[0] <= closed.placement_tolerance_m and error[1] <= self.tolerance_rad:
                if vehicle.status == "staging":  # re-placed on its pose: it enters the record now
                    vehicle.status = "replaced"
                    vehicle.reason += f"; re-placed on its pose at {step * DT_S:g} s ({error[0]:.2f} m off)"
                continue
            what = "not inserted" if error is None else f"{error[0]:.2f} m, {math.degrees(error[1]):.0f} deg off"
            touched = True
            if vehicle.kind == "hidden":
                self._restage_hidden(vehicle, step, error)
                continue
            if vehicle.status == "placed" and error is not None:
                sim.move_vehicle(vehicle.sumo_id, vehicle.target[0], vehicle.target[1], vehicle.length_m,
                                 float(states["speed_mps"][index[vehicle.sumo_id]]))
                vehicle.status, vehicle.reason, vehicle.insert_step = "replaced", f"first placement {what}", step + 1
                continue
            with contextlib.suppress(self.sumo_error):  # it may have left already
                sim.remove_vehicle(vehicle.sumo_id)  # from the network, or from SUMO's insertion queue
            vehicle.status, vehicle.reason = self._unplaced_status(vehicle), f"{vehicle.reason}; {what}".lstrip("; ")
        return touched


    def _restage_hidden(self, vehicle: _Vehicle, step: int, error: tuple[float, float] | None) -> None:
        """A generated agent SUMO put off its pose (module docstring, step 6): the first time, keep it out of the
        record and move it onto its trajectory's pose of the next step; the second time, remove it (not placed)."""
        closed, agent = self.closed, vehicle.trajectory
        tolerance = f"tolerance {closed.placement_tolerance_m:g} m, {closed.heading_tolerance_deg:g} deg"
        what = ("SUMO did not insert it" if error is None else
                f"SUMO put it {error[0]:.2f} m, {math.degrees(error[1]):.0f} deg off its pose ({tolerance})")
        k = step + 1
        if vehicle.status == "placed" and error is not None and agent is not None and k < agent.num_steps \
                and agent.valid[0, k]:
            xy, yaw = agent.xy_m[0, k], float(agent.yaw_rad[0, k])
            speed = float(np.linalg.norm(agent.vel_mps[0, k]))
            self.sim.move_vehicle(vehicle.sumo_id, xy, yaw, vehicle.length_m, speed)
            vehicle.status, vehicle.insert_step, vehicle.target = "staging", k, (xy.copy(), yaw)
            vehicle.reason = f"{what} at {step * DT_S:g} s, kept out of the record"
            return
        with contextlib.suppress(self.sumo_error):  # it may have left already
            self.sim.remove_vehicle(vehicle.sumo_id)
        first = vehicle.reason if vehicle.status == "staging" else ""
        vehicle.status = "rejected"
        vehicle.reason = "; ".join(filter(None, [first, f"{what} at {step * DT_S:g} s: not placed"]))
        self._replace_failed(vehicle, step + 1)


def _growing(vehicles: dict[str, _Vehicle]) -> Iterator[_Vehicle]:
    """The vehicles in order, including those appended while the caller iterates (spares drawn on the way)."""
    keys = list(vehicles)
    k = 0
    while k < len(keys):
        yield vehicles[keys[k]]
        k += 1
        if len(vehicles) != len(keys):
            keys = list(vehicles)


def _states(sim: SumoSimulation) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    states = sim.subscribed_states()
    return states, {str(v): k for k, v in enumerate(states["ids"])}


def _follow_trajectories(sim: SumoSimulation, vehicles: dict[str, _Vehicle], index: dict[str, int], step: int,
                         motion: str) -> None:
    """Generated agents in ``trajectory`` motion: put each on its pose of ``step``; past its end, hand it to SUMO."""
    if motion != "trajectory":
        return
    for vehicle in vehicles.values():
        agent = vehicle.trajectory
        if agent is None or vehicle.status not in INSERTED or vehicle.sumo_id not in index:
            continue
        if vehicle.insert_step >= step:
            continue  # placed this step already
        if step < agent.num_steps and agent.valid[0, step]:  # its one realised future
            sim.move_vehicle(vehicle.sumo_id, agent.xy_m[0, step], float(agent.yaw_rad[0, step]), agent.length_m,
                             float(np.linalg.norm(agent.vel_mps[0, step])))
        elif vehicle.status != "released":
            sim.release_vehicle(vehicle.sumo_id)
            vehicle.status = "released"


def _write_replay(work: Path, net: SumoNet, fcd: Path, num_steps: int, sizes: dict[str, tuple[float, float]]) -> None:
    """A ``.sumocfg`` that replays the episode's FCD in sumo-gui (SUMO's ``fcd-replay`` device).

    The FCD names each vehicle's type (``<type>@<vehicle>`` where a vehicle got its own size);
    ``vtypes.add.xml`` defines them all with the sizes the episode gave.
    """
    import re

    if not fcd.is_file() or net.net_path is None:
        return
    types = sorted(set(re.findall(r' type="([^"]+)"', fcd.read_text())))
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<additional>"]
    for type_id in types:
        vehicle = type_id.split("@", 1)[1] if "@" in type_id else ""
        length, width = sizes.get(vehicle, (4.5, 1.8))
        lines.append(f'    <vType id="{type_id}" length="{length:.3f}" width="{width:.3f}"/>')
    (work / "vtypes.add.xml").write_text("\n".join([*lines, "</additional>", ""]))
    net_file = Path("net") / net.net_path.name
    (work / "replay.sumocfg").write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n<configuration>\n'
        f'    <input>\n        <net-file value="{net_file}"/>\n'
        '        <additional-files value="vtypes.add.xml"/>\n    </input>\n'
        f'    <time>\n        <step-length value="{DT_S:g}"/>\n        <end value="{num_steps * DT_S + 1:g}"/>\n'
        '    </time>\n'
        f'    <fcd_replay_device>\n        <device.fcd-replay.files value="{fcd.name}"/>\n'
        '    </fcd_replay_device>\n</configuration>\n')


def write_episode_arrays(path: Path, log: EpisodeLog, extras: dict[str, Any], config: RunConfig) -> None:
    """``episode.npz``: the log, the FOV ray distances, and what rebuilds the ground-truth field, for ``riskmap
    animate``.

    The time-indexed field itself (K, H, W) is not written: building it took about two thirds of a closed-loop
    episode's CPU, for a picture few episodes are ever drawn in. ``episode_risk_field`` rebuilds the same field
    from these arrays and the scene when an episode is animated: the velocities, the log's first step and the
    label config are here for it.
    """
    fov = config.fov
    arrays: dict[str, Any] = {name: getattr(log, name) for name in (
        "t_s", "ego_xy_m", "ego_yaw_rad", "ego_vel_mps", "ego_s_m", "agent_ids", "agent_xy_m", "agent_yaw_rad",
        "agent_vel_mps", "agent_length_m", "agent_width_m", "agent_valid", "agent_visible", "agent_hidden",
        "risk_at_ego")}
    arrays.update(ego_size_m=np.array([log.ego_length_m, log.ego_width_m]),
                  fov_distance_m=extras["_fov_distance_m"], fov_range_m=np.array(fov.range_m),
                  fov_rad=np.array(fov.fov_rad),
                  fov_num_rays=np.array(fov.num_rays), protocol=np.array(log.protocol), method=np.array(log.method),
                  first_step=np.array(int(extras["_first_step"])),
                  risk_config=np.array(json.dumps(dataclasses.asdict(config.open_loop.risk), sort_keys=True)))
    np.savez_compressed(path, **arrays)


def episode_truth(data: Any, scenario: Scenario) -> Any:
    """The ground-truth risk (``risk.labels.GroundTruthRisk``, its time-indexed field built when read) of an episode
    written by ``write_episode_arrays`` (``data``: its ``episode.npz``), rebuilt on ``scenario`` from the same recorded
    scene the episode labelled; None for arrays without what it needs (written before these fields)."""
    if "risk_config" not in data or "agent_vel_mps" not in data:
        return None
    from risk.labels import LabelConfig
    from sim.config import from_dict

    label_config = from_dict(LabelConfig, json.loads(str(data["risk_config"])), "episode.npz risk_config")
    recorded = _recorded_scene(scenario, int(data["first_step"]), int(data["t_s"].shape[0]), data["ego_xy_m"],
                               data["ego_yaw_rad"], data["ego_vel_mps"], data["ego_size_m"], data["agent_ids"],
                               data["agent_xy_m"], data["agent_yaw_rad"], data["agent_vel_mps"],
                               data["agent_length_m"], data["agent_width_m"], data["agent_valid"])
    return ground_truth_risk(recorded, 0, None, label_config, lazy=True)


def episode_risk_field(data: Any, scenario: Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``episode_truth``'s time-indexed field as ``riskmap animate`` draws it: (K, H, W) uint8 (risk x 255), its
    times (K,) [s] and its grid (origin x, origin y, resolution) [m]; None where ``episode_truth`` is."""
    truth = episode_truth(data, scenario)
    if truth is None:
        return None
    field = truth.time_indexed
    return (np.round(np.clip(field.values, 0, 1) * 255).astype(np.uint8), field.times_s,
            np.array([*field.grid.origin_xy_m, field.grid.resolution_m]))


def closed_loop_seed_drives(config: RunConfig) -> tuple[str, ...]:
    """What a seed drives in the closed loop: SUMO's traffic (always), and any generated hidden agents."""
    from sim.protocols.hidden_agents import seed_drives

    closed: ClosedLoopConfig = config.closed_loop
    random_traffic = closed.traffic == "demand" or closed.sigma > 0 or closed.speed_dev > 0
    return (*(("SUMO traffic (--seed)",) if random_traffic else ()), *seed_drives(config.hidden))


@register_protocol(PROTOCOL, aliases=("closed",), description="SUMO closed loop (libsumo): reactive traffic, hidden "
                                                                "agents inserted unseen, the method drives the ego",
                   seed_drives=closed_loop_seed_drives, writes_outputs=True, isolated=True)
def closed_loop_episode(scenario: Scenario, planner: Planner, seed: int, config: RunConfig,
                        out_dir: str | Path | None = None) -> tuple[EpisodeLog, EgoSetup, dict[str, Any]]:
    """A runner episode under the closed-loop protocol; ``out_dir`` receives FCD, replay config and arrays."""
    log, ego, result = run_closed_loop(scenario, planner, seed, config, out_dir)
    row = dict(result.row)
    if out_dir is not None and config.closed_loop.write_outputs:
        write_episode_arrays(Path(out_dir) / "episode.npz", log, row, config)
    return log, ego, {k: v for k, v in row.items() if not k.startswith("_")}

