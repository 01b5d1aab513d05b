"""SUMO traffic, for the scene corpus and the closed loop alike: seeded demand and signal programs.

- Demand: vehicle types and Poisson departures on SUMO routes. Every draw comes from the scene's traffic
  generator (``numpy.random.Generator``), so a traffic seed gives the same vehicles, the same departures and
  the same SUMO seed on any machine.
- Signals: a synthetic map's full fixed-time cycle installed as SUMO programs (``install_signal_programs``),
  and SUMO's link states read back as WOMD signal states (``SignalRecorder``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from networks.signals import SUMO_TO_WOMD_STATE, WOMD_TO_SUMO_STATE
from scenarios.bounds import bounded, check_bounds
from scenarios.model import Scenario, SignalState
from scenarios.synthetic import SignalProgram, build_map

if TYPE_CHECKING:
    from networks.convert import SumoNet

DT_S = 0.1  # [s] SUMO's step, the planner's and the recording interval
RECORDED_TRAFFIC = "riskmap.corpus/1"
"""``metadata["traffic"]["generator"]`` of a scene whose traffic the corpus (``sim.corpus``) recorded in SUMO."""


def _check_range(name: str, value: tuple[float, float], lo: float, hi: float = math.inf) -> None:
    if (len(value) != 2 or not all(math.isfinite(v) for v in value) or not lo <= value[0] <= value[1] <= hi):
        raise ValueError(f"{name} must be a (low, high) pair with {lo} <= low <= high <= {hi}, got {value}")


@dataclass(frozen=True)
class DemandConfig:
    """Seeded traffic demand of one scene (ranges are sampled per scene from its traffic seed).

    Attributes:
        flow_vph_per_lane: [veh/h] per lane of a source edge, (low, high), sampled per source edge.
        turn_weights: relative weights of (left, straight, right) movements at each junction passed;
            a route's weight is the product over its turns, normalised per source edge.
        num_vehicle_types: vehicle types per scene (sizes and drivers sampled per type).
        sigma: Krauss driver imperfection, (low, high) per type.
        speed_factor: mean factor on the speed limit, (low, high) per type.
        speed_dev: spread (standard deviation) of the per-vehicle speed factor.
        impatience: (low, high) per type, willingness to force right of way after waiting.
        tau_s: [s] desired headway, (low, high) per type.
        length_m, width_m, height_m: [m] body size ranges per type.
        max_depart_delay_s: [s] a vehicle SUMO could not insert for this long is dropped.
    """

    flow_vph_per_lane: tuple[float, float] = bounded((500.0, 1000.0), low=0.0, high=3600.0, why="a lane carries "
                                                     "about 2000 veh/h; 3600 is one a second")
    turn_weights: tuple[float, float, float] = bounded((0.4, 0.35, 0.25), low=0.0, high=1.0, why="shares of "
                                                       "the turns")
    num_vehicle_types: int = bounded(4, low=1, high=64, why="vehicle types SUMO is given")
    sigma: tuple[float, float] = bounded((0.2, 0.8), low=0.0, high=1.0, why="SUMO's Krauss imperfection is in "
                                         "[0, 1]")
    speed_factor: tuple[float, float] = bounded((0.9, 1.1), low=0.0, high=3.0, low_open=True, why="a factor on "
                                                "the lane's limit")
    speed_dev: float = bounded(0.1, low=0.0, high=1.0, why="a spread of speed factors around 1")
    impatience: tuple[float, float] = bounded((0.0, 0.5), low=0.0, high=1.0, why="SUMO's impatience is in [0, 1]")
    tau_s: tuple[float, float] = bounded((0.8, 1.4), low=0.0, high=10.0, low_open=True, why="a driver's "
                                         "headway time")
    length_m: tuple[float, float] = bounded((4.2, 5.4), low=0.0, high=30.0, low_open=True, why="a road "
                                            "vehicle's length")
    width_m: tuple[float, float] = bounded((1.75, 2.0), low=0.0, high=5.0, low_open=True, why="a road vehicle's "
                                           "width")
    height_m: tuple[float, float] = bounded((1.4, 2.0), low=0.0, high=6.0, low_open=True, why="a road vehicle's "
                                            "height")
    max_depart_delay_s: float = bounded(20.0, low=0.0, high=3600.0, low_open=True, why="a delay within a "
                                        "simulated hour")

    def __post_init__(self) -> None:
        check_bounds(self)
        _check_range("DemandConfig.flow_vph_per_lane", self.flow_vph_per_lane, 0.0, 3600.0)
        if (len(self.turn_weights) != 3 or not all(math.isfinite(w) and w >= 0 for w in self.turn_weights)
                or sum(self.turn_weights) <= 0):
            raise ValueError(f"DemandConfig.turn_weights must be 3 weights >= 0 with a positive sum, "
                             f"got {self.turn_weights}")
        if isinstance(self.num_vehicle_types, bool) or not 1 <= self.num_vehicle_types <= 64:
            raise ValueError(f"DemandConfig.num_vehicle_types must be in 1..64, got {self.num_vehicle_types}")
        _check_range("DemandConfig.sigma", self.sigma, 0.0, 1.0)
        _check_range("DemandConfig.impatience", self.impatience, 0.0, 1.0)
        for name in ("speed_factor", "tau_s", "length_m", "width_m", "height_m"):
            _check_range(f"DemandConfig.{name}", getattr(self, name), 1e-3)
        if not math.isfinite(self.speed_dev) or self.speed_dev < 0:
            raise ValueError(f"DemandConfig.speed_dev must be >= 0, got {self.speed_dev}")
        if not math.isfinite(self.max_depart_delay_s) or self.max_depart_delay_s <= 0:
            raise ValueError(f"DemandConfig.max_depart_delay_s must be > 0, got {self.max_depart_delay_s}")


def vehicle_types(demand: DemandConfig, rng: np.random.Generator) -> list[Any]:
    from sim.sumo import VehicleTypeSpec

    def pick(bounds: tuple[float, float], digits: int = 3) -> float:
        return round(float(rng.uniform(*bounds)), digits)

    return [VehicleTypeSpec(type_id=f"car{k}", length_m=pick(demand.length_m), width_m=pick(demand.width_m),
                            height_m=pick(demand.height_m), sigma=pick(demand.sigma),
                            speed_factor=pick(demand.speed_factor), speed_dev=demand.speed_dev,
                            impatience=pick(demand.impatience), tau_s=pick(demand.tau_s))
            for k in range(demand.num_vehicle_types)]


def schedule_departures(routes: tuple[Any, ...], lane_counts: dict[str, int], demand: DemandConfig, horizon_s: float,
              rng: np.random.Generator) -> tuple[list[tuple[float, int, int]], dict[str, float]]:
    """Poisson arrivals per source edge over [0, horizon_s): (depart [s], route index, type index) sorted.

    Returns the departures and the sampled flow [veh/h] per source edge.
    """
    weights_by_turn = dict(zip(("left", "straight", "right"), demand.turn_weights, strict=True))
    sources = list(dict.fromkeys(route.edges[0] for route in routes))
    departures: list[tuple[float, int, int]] = []
    flows: dict[str, float] = {}
    for source in sources:
        members = [k for k, route in enumerate(routes) if route.edges[0] == source]
        weights = np.array([math.prod(weights_by_turn[t] for t in routes[k].turns) for k in members])
        flow_vph = round(float(rng.uniform(*demand.flow_vph_per_lane)) * lane_counts[source], 1)
        flows[source] = flow_vph
        if weights.sum() <= 0 or flow_vph <= 0:
            continue
        weights = weights / weights.sum()
        t = 0.0
        rate = flow_vph / 3600.0  # [veh/s]
        while True:
            t += float(rng.exponential(1.0 / rate))
            if t >= horizon_s:
                break
            route = members[int(rng.choice(len(members), p=weights))]
            departures.append((round(t, 1), route, int(rng.integers(demand.num_vehicle_types))))
    departures.sort(key=lambda d: (d[0], d[1]))
    return departures, flows


# --------------------------------------------------------------------------------------------
# Signals: a synthetic map's full fixed-time cycle as SUMO programs, and SUMO's states back to WOMD
# --------------------------------------------------------------------------------------------


def _junction_programs(map_scenario: Scenario) -> dict[int, tuple[SignalProgram, int]]:
    """WOMD connector lane id -> (its junction's fixed-time program, its signal group) for synthetic maps.

    ``networks.signals`` can only build programs from the 9.1 s signal log, which compresses the
    cycle into 9.1 s; the synthetic map's metadata holds the real program. A lane's group is the one
    whose states over the logged steps equal the log (the groups differ within any 9.1 s window).
    """
    metadata = map_scenario.metadata
    params, layout = metadata.get("params", {}), metadata.get("layout", {})
    junctions = layout.get("junctions", [])
    raw = params.get("signals")
    if raw is None and "signal" in params:
        raw = [params["signal"]]
    if not isinstance(raw, list) or len(raw) != len(junctions):
        return {}
    signals = map_scenario.signals
    column = {int(lane_id): k for k, lane_id in enumerate(signals.lane_ids.tolist())}
    t_s = map_scenario.timestamps_s
    out: dict[int, tuple[SignalProgram, int]] = {}
    for junction, spec in zip(junctions, raw, strict=True):
        if not spec or not junction.get("signalised"):
            continue
        program = SignalProgram(green_s=tuple(spec["green_s"]), yellow_s=spec["yellow_s"],
                                all_red_s=spec["all_red_s"], offset_s=spec["offset_s"])
        by_group = [program.states(group, t_s) for group in (0, 1)]
        for lane_id in junction["lane_ids"]:
            if int(lane_id) not in column:
                continue
            logged = signals.state[:, column[int(lane_id)]]
            for group in (0, 1):
                if np.array_equal(by_group[group], logged):
                    out[int(lane_id)] = (program, group)
                    break
    return out


def _cycle_s(program: SignalProgram) -> float:
    return program.green_s[0] + program.green_s[1] + 2.0 * (program.yellow_s + program.all_red_s)


def _link_lanes(net: SumoNet, links: tuple[tuple[tuple[str, str, str], ...], ...],
                wanted: set[int]) -> list[int | None]:
    """Per link index: the WOMD lane (from ``wanted``) of its internal (via) lane, or None."""
    out: list[int | None] = []
    for triples in links:
        found = None
        for _, _, via in triples:
            for womd_id, _ in net.lane_map.to_womd(via):
                if womd_id in wanted:
                    found = womd_id
                    break
            if found is not None:
                break
        out.append(found)
    return out


def _full_cycle_phases(program: SignalProgram, groups: list[int], permissive: list[bool],
                       phase_offset_s: float) -> list[tuple[float, str]]:
    """(duration [s], state) phases of one cycle from program time ``phase_offset_s`` on, in 0.1 s steps."""
    steps = max(1, round(_cycle_s(program) / DT_S))
    t_s = phase_offset_s + (np.arange(steps) + 0.5) * DT_S  # mid-step samples: boundaries fall between
    by_group = [program.states(group, t_s) for group in (0, 1)]  # (2, steps)
    chars = []
    for group, minor in zip(groups, permissive, strict=True):
        column = [WOMD_TO_SUMO_STATE[int(v)] for v in by_group[group]]
        chars.append(["g" if minor and c == "G" else c for c in column])
    phases: list[list[Any]] = []
    for k in range(steps):
        state = "".join(column[k] for column in chars)
        if phases and phases[-1][1] == state:
            phases[-1][0] += 1
        else:
            phases.append([1, state])
    return [(round(count * DT_S, 1), state) for count, state in phases]


def install_signal_programs(sim: Any, net: SumoNet, map_scenario: Scenario,
                            rng: np.random.Generator | None,
                            phase_offsets_s: dict[str, float] | None = None) -> dict[str, Any]:
    """Give every traffic light of a synthetic map its full fixed-time cycle, at a phase drawn from ``rng``.

    Lights whose links do not all map to connector lanes of one synthetic junction program (WOMD
    maps, say) keep the network's program.

    Args:
        sim: a running ``sim.sumo.SumoSimulation`` of ``net``, before its first step.
        net: the converted ``map_scenario``.
        map_scenario: the map, with its synthetic metadata and signal log.
        rng: draws each light's phase offset [s] into its cycle (not used for lights in ``phase_offsets_s``).
        phase_offsets_s: light id -> the phase offset [s] to install instead of a drawn one (the
            closed loop replays a recorded scene's signal phase this way).

    Returns:
        Per light id: ``source`` (``synthetic_program`` or ``network``) and, where installed,
        ``phase_offset_s`` (program time at SUMO time 0) and ``cycle_s``. After the step that ends
        at SUMO time t, the light shows ``program.states(group, phase_offset_s + t - dt / 2)``: the
        program's state in the middle of that step.
    """
    lanes = _junction_programs(map_scenario)
    installed: dict[str, Any] = {}
    for tl_id in sim.traffic_light_ids():
        link_lanes = _link_lanes(net, sim.controlled_links(tl_id), set(lanes))
        programs = {id(lanes[lane][0]) for lane in link_lanes if lane is not None}
        if not link_lanes or None in link_lanes or len(programs) != 1:
            installed[tl_id] = {"source": "network"}
            continue
        program = lanes[link_lanes[0]][0]
        original = sim.signal_program_states(tl_id)
        permissive = [any(state[i] == "g" for state in original) for i in range(len(link_lanes))]
        if phase_offsets_s is not None and tl_id in phase_offsets_s:
            phase_offset_s = round(float(phase_offsets_s[tl_id]) % _cycle_s(program), 1)
        elif rng is not None:
            phase_offset_s = round(float(rng.uniform(0.0, _cycle_s(program))), 1)
        else:
            raise ValueError(f"traffic light {tl_id}: no phase offset given and no generator to draw one")
        groups = [lanes[lane][1] for lane in link_lanes]
        sim.set_signal_program(tl_id, _full_cycle_phases(program, groups, permissive, phase_offset_s))
        installed[tl_id] = {"source": "synthetic_program", "phase_offset_s": phase_offset_s,
                            "cycle_s": round(_cycle_s(program), 3)}
    return installed


class SignalRecorder:
    """Reads SUMO's link states into WOMD states of the map's signal-controlled (connector) lanes.

    A lane takes the state of the traffic-light link whose internal lane it maps to: G/g -> GO,
    y -> CAUTION, r -> STOP (s -> FLASHING_STOP, o -> FLASHING_CAUTION); lanes no link maps to stay
    UNKNOWN. Columns follow ``map_scenario.signals.lane_ids``.
    """

    def __init__(self, sim: Any, net: SumoNet, map_scenario: Scenario) -> None:
        self.sim = sim
        self.lane_ids = map_scenario.signals.lane_ids
        column = {int(lane_id): k for k, lane_id in enumerate(self.lane_ids.tolist())}
        self._lights: list[tuple[str, list[tuple[int, int]]]] = []
        for tl_id in sim.traffic_light_ids():
            link_lanes = _link_lanes(net, sim.controlled_links(tl_id), set(column))
            pairs = [(i, column[lane]) for i, lane in enumerate(link_lanes) if lane is not None]
            if pairs:
                self._lights.append((tl_id, pairs))

    def record(self) -> np.ndarray:
        """(S,) int8 ``SignalState`` of every signal lane now."""
        row = np.full(self.lane_ids.shape[0], int(SignalState.UNKNOWN), np.int8)
        for tl_id, pairs in self._lights:
            state = self.sim.signal_state(tl_id)
            for link, col in pairs:
                row[col] = int(SUMO_TO_WOMD_STATE.get(state[link], SignalState.UNKNOWN))
        return row


def recorded_signal_map(scenario: Scenario) -> tuple[Scenario, dict[str, float]] | None:
    """(synthetic map, light id -> phase offset at this scene's step 0) for a scene whose traffic the corpus
    recorded in SUMO (``RECORDED_TRAFFIC``: the legacy corpus); None for any other scene.

    Such a scene holds its lights' recorded states, not their programs: the closed loop replays its signal
    phase on the programs of the map it was recorded on, rebuilt from the scene's family, seed and index
    (``scenarios.synthetic.build_map``; checked against the recorded map id). Every other scene, the
    occlusion-critical corpus's among them, is its own signal map (its programs in its synthetic metadata)."""
    metadata = scenario.metadata
    traffic = metadata.get("traffic", {})
    if traffic.get("generator") != RECORDED_TRAFFIC or "family" not in metadata:
        return None
    map_scenario = build_map(str(metadata["family"]), int(metadata["seed"]), int(metadata["index"]))
    if map_scenario.scenario_id != traffic.get("map_scenario_id"):
        return None
    # The recording's step 0 followed the step ending at SUMO time warmup + dt.
    shift_s = float(traffic.get("warmup_s", 0.0))
    offsets = {tl: float(info["phase_offset_s"]) + shift_s for tl, info in traffic.get("signals", {}).items()
               if info.get("source") == "synthetic_program"}
    return map_scenario, offsets
