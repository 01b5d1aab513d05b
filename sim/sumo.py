"""Thin libsumo backend: the project's only libsumo importer.

libsumo runs ONE simulation per process (DESIGN.md section 7): ``SumoSimulation`` refuses to start
while another is running in this process. Parallel episodes need separate processes (spawn or
forkserver workers, never threads). Positions and headings cross the boundary through
``networks.frames`` only: callers see WOMD box centres, CCW yaw and velocity vectors.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np

import sim.timing as timing
from networks.convert import SumoNet
from networks.frames import NetFrame, sumo_velocity_to_womd
from scenarios.geometry import TURN_LEFT, TURN_RIGHT, TURN_UTURN, classify_turn, wrap_angle_rad

_RUNNING: list[SumoSimulation] = []
_KEPT: list[bool] = []
"""Holds True while libsumo is started but idle: the last simulation of this process closed with ``keep_open``, and
the next one loads into it (``simulation.load``) instead of starting libsumo again (``close_kept`` ends it)."""
_STARTS = {"fresh": 0, "reloaded": 0}  # how this process's simulations began (``start_counts``)


class SumoError(RuntimeError):
    """libsumo could not do what was asked (start, insert a vehicle, ...)."""


_LIBSUMO: list[Any] = []  # the module, once imported (every libsumo call of a step goes through _libsumo)


def _libsumo() -> Any:
    if _LIBSUMO:
        return _LIBSUMO[0]
    os.environ.setdefault("SUMO_HOME", _sumo_home())
    import libsumo

    _LIBSUMO.append(libsumo)
    return libsumo


def sumo_version() -> str:
    """The version string of the libsumo in use, e.g. ``SUMO 1.28.0``."""
    return str(_libsumo().getVersion()[1])


def start_counts() -> dict[str, int]:
    """How many simulations of this process started libsumo afresh and how many reloaded a kept one."""
    return dict(_STARTS)


def close_kept(started: bool = False) -> None:
    """End the libsumo a ``keep_open`` simulation left idle, if any (``started``: libsumo is up, kept or not)."""
    if not (_KEPT or started) or _RUNNING:
        return
    _KEPT.clear()
    with contextlib.suppress(Exception):  # a libsumo that failed half-way may refuse to close: it is gone anyway
        _libsumo().close()


def libsumo_errors() -> tuple[type[BaseException], ...]:
    """The exception types libsumo raises (for callers that must not import libsumo themselves)."""
    libsumo = _libsumo()
    return tuple(e for e in (getattr(libsumo, "TraCIException", None), getattr(libsumo, "FatalTraCIError", None))
                 if isinstance(e, type))




@dataclass(frozen=True)
class SumoRoute:
    """A route of the network from a source edge to a sink edge.

    Attributes:
        edges: SUMO edge ids, first to last (no internal edges).
        turns: one of ``left``, ``straight``, ``right`` per junction passed (len(edges) - 1).
    """

    edges: tuple[str, ...]
    turns: tuple[str, ...]

    @property
    def kind(self) -> str:
        """``left`` if the route turns left anywhere, else ``right`` if it turns right, else ``straight``."""
        for kind in ("left", "right"):
            if kind in self.turns:
                return kind
        return "straight"


@dataclass(frozen=True)
class VehicleTypeSpec:
    """A SUMO vehicle type (Krauss car-following) with its driver imperfection.

    Attributes:
        type_id: SUMO vType id.
        length_m, width_m, height_m: [m] body size.
        sigma: Krauss driver imperfection in [0, 1].
        speed_factor: mean of the per-vehicle factor on the lane speed limit.
        speed_dev: standard deviation of that factor (SUMO samples it per vehicle with its seed).
        impatience: [0, 1], willingness to force right of way after waiting.
        tau_s: [s] desired time headway.
        min_gap_m: [m] standstill gap.
        accel_mps2, decel_mps2: [m/s^2] comfortable acceleration and deceleration.
    """

    type_id: str
    length_m: float = 4.5
    width_m: float = 1.8
    height_m: float = 1.5
    sigma: float = 0.5
    speed_factor: float = 1.0
    speed_dev: float = 0.1
    impatience: float = 0.0
    tau_s: float = 1.0
    min_gap_m: float = 2.5
    accel_mps2: float = 2.6
    decel_mps2: float = 4.5

    def __post_init__(self) -> None:
        if not self.type_id:
            raise ValueError("VehicleTypeSpec.type_id must be non-empty")
        for name in ("length_m", "width_m", "height_m", "speed_factor", "tau_s", "accel_mps2", "decel_mps2"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"vehicle type {self.type_id}: {name} must be > 0, got {value}")
        for name in ("sigma", "impatience"):
            value = getattr(self, name)
            if not math.isfinite(value) or not 0 <= value <= 1:
                raise ValueError(f"vehicle type {self.type_id}: {name} must be in [0, 1], got {value}")
        for name in ("speed_dev", "min_gap_m"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"vehicle type {self.type_id}: {name} must be >= 0, got {value}")


def _heading_deg(shape: Sequence[tuple[float, float]], at_end: bool) -> float:
    """[deg] CCW from +x of a lane shape's last (``at_end``) or first segment."""
    (x0, y0), (x1, y1) = (shape[-2], shape[-1]) if at_end else (shape[0], shape[1])
    return math.degrees(math.atan2(y1 - y0, x1 - x0))


def _turn_name(delta_deg: float) -> str:
    """``straight``, ``left`` or ``right`` (a U-turn counts as its side): ``scenarios.geometry``'s threshold."""
    turn = classify_turn(float(wrap_angle_rad(math.radians(delta_deg))))
    if turn == TURN_UTURN:
        return TURN_LEFT if wrap_angle_rad(math.radians(delta_deg)) > 0 else TURN_RIGHT
    return turn


def _sumo_home() -> str:
    try:
        import sumo

        return sumo.SUMO_HOME
    except ImportError:
        return ""


class SumoSimulation:
    """A libsumo simulation of a converted network, as a context manager.

    Args:
        net: the converted network (its ``.net.xml`` and frame).
        step_length_s: [s] simulation step.
        seed: SUMO's random seed.
        extra_args: further SUMO command-line options.
        keep_open: on a clean ``close``, leave libsumo running (idle) for the next simulation of this process, which
            then reloads it with its own options (``simulation.load``: every vehicle, route, type, program, RNG and
            subscription reset as at a start) instead of starting it again. A simulation that writes output files
            (FCD) must not keep it open: SUMO completes them only when it closes. A close after an error always
            ends libsumo, so that the next simulation starts a fresh one.

    Raises:
        SumoError: a simulation is already running in this process, the network has no file, or
            SUMO refused to start.
    """

    def __init__(self, net: SumoNet, step_length_s: float = 0.1, seed: int = 0,
                 extra_args: Sequence[str] = (), keep_open: bool = False) -> None:
        if net.net_path is None:
            raise SumoError(f"scenario {net.scenario_id}: the conversion built no network "
                            f"({'; '.join(net.report.reasons)})")
        if not np.isfinite(step_length_s) or step_length_s <= 0:
            raise ValueError(f"step_length_s must be > 0, got {step_length_s}")
        self.net = net
        self.frame: NetFrame = net.frame
        self.step_length_s = float(step_length_s)
        self._args = ["sumo", "-n", str(net.net_path), "--step-length", f"{step_length_s:g}",
                      "--seed", str(int(seed)), "--no-step-log", "true", "--no-warnings", "true",
                      "--collision.action", "warn", "--time-to-teleport", "-1", *extra_args]
        self._open = False
        self._subscribing = False
        self._internal_links: dict[str, tuple[str, str]] | None = None
        self._lane_geometry: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # lane id -> (segments, arc length)
        self.keep_open = keep_open
        self.reloaded = False  # whether start loaded into a kept libsumo (not a fresh start)
        self.start()

    def start(self) -> None:
        if self._open:
            return
        if _RUNNING:
            raise SumoError("a libsumo simulation is already running in this process "
                            "(libsumo runs one per process): close it first or use another process")
        libsumo = _libsumo()
        self.reloaded = False
        if _KEPT:
            _KEPT.clear()
            try:
                libsumo.simulation.load(self._args[1:])  # the network and every state read afresh, libsumo kept
                self.reloaded = True
            except Exception:  # a kept libsumo that cannot reload: end it and start a fresh one
                close_kept(started=True)
        if not self.reloaded:
            try:
                libsumo.start(self._args)
            except libsumo.TraCIException as error:
                raise SumoError(f"SUMO did not start on {self.net.net_path}: {error}") from error
        self._open = True
        _STARTS["reloaded" if self.reloaded else "fresh"] += 1
        _RUNNING.append(self)

    def __enter__(self) -> SumoSimulation:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close(failed=exc_type is not None)

    def close(self, failed: bool = False) -> None:
        """End the simulation (idempotent); with ``keep_open`` and no failure, libsumo stays up for the next one."""
        if not self._open:
            return
        keep = self.keep_open and not failed
        try:
            if not keep:
                _libsumo().close()
        finally:
            self._open = False
            _RUNNING.remove(self)
            if keep:
                _KEPT.append(True)

    def _check_open(self) -> Any:
        if not self._open:
            raise SumoError("the simulation is closed")
        return _libsumo()

    @property
    def time_s(self) -> float:
        """[s] simulation time."""
        return float(self._check_open().simulation.getTime())

    def step(self) -> None:
        """Advance one step (and subscribe the vehicles that departed, after ``subscribe_vehicles``)."""
        libsumo = self._check_open()
        try:
            libsumo.simulationStep()
        except libsumo.TraCIException as error:
            raise SumoError(f"SUMO failed a step at {libsumo.simulation.getTime():.1f} s: {error}") from error
        timing.lap("sumo_step")
        if self._subscribing:
            for vehicle_id in libsumo.simulation.getDepartedIDList():
                libsumo.vehicle.subscribe(vehicle_id, list(_state_vars(libsumo).values()))

    def add_vehicle(self, vehicle_id: str, route_edges: Sequence[str], depart_lane: int = 0,
                    depart_pos_m: float = 0.0, depart_speed_mps: float = 0.0,
                    vtype: str = "DEFAULT_VEHTYPE", *, keep_lane: bool = False) -> None:
        """Insert a vehicle (it appears after the next ``step``) on a route of SUMO edge ids.

        ``depart_pos_m`` is the front bumper's position along the first edge's lane; ``keep_lane``
        turns off SUMO's lane changing for it (the vehicle follows the connection of its lane).
        """
        libsumo = self._check_open()
        if not route_edges:
            raise ValueError(f"vehicle {vehicle_id}: empty route")
        route_id = f"route_{vehicle_id}"
        try:
            libsumo.route.add(route_id, list(route_edges))
            libsumo.vehicle.add(vehicle_id, route_id, typeID=vtype, depart="now",
                                departLane=str(int(depart_lane)), departPos=f"{depart_pos_m:.3f}",
                                departSpeed=f"{depart_speed_mps:.3f}")
            if keep_lane:
                libsumo.vehicle.setLaneChangeMode(vehicle_id, 0)
        except libsumo.TraCIException as error:
            raise SumoError(f"vehicle {vehicle_id}: SUMO refused the insertion: {error}") from error

    def set_speed(self, vehicle_id: str, speed_mps: float) -> None:
        """Hold a vehicle at ``speed_mps`` (negative hands control back to SUMO's car-following)."""
        libsumo = self._check_open()
        try:
            libsumo.vehicle.setSpeed(vehicle_id, float(speed_mps))
        except libsumo.TraCIException as error:
            raise SumoError(f"vehicle {vehicle_id}: {error}") from error

    def vehicle_ids(self) -> tuple[str, ...]:
        return tuple(self._check_open().vehicle.getIDList())

    def vehicle_states(self) -> dict[str, np.ndarray]:
        """Every vehicle's state in the WOMD frame.

        Returns:
            ``ids`` (V,) str; ``xy_m`` (V, 2) float64 [m] box centre; ``yaw_rad`` (V,) CCW from +x;
            ``vel_mps`` (V, 2) velocity vector; ``speed_mps`` (V,); ``length_m`` (V,); ``width_m`` (V,);
            ``lane_ids`` (V,) str, the SUMO lane each is on.
        """
        libsumo = self._check_open()
        ids = list(libsumo.vehicle.getIDList())
        v = libsumo.vehicle
        front = np.array([v.getPosition(i) for i in ids], dtype=np.float64).reshape(-1, 2)  # (V, 2)
        angle = np.array([v.getAngle(i) for i in ids], dtype=np.float64)
        speed = np.array([v.getSpeed(i) for i in ids], dtype=np.float64)
        length = np.array([v.getLength(i) for i in ids], dtype=np.float64)
        width = np.array([v.getWidth(i) for i in ids], dtype=np.float64)
        centre, yaw = self.frame.sumo_pose_to_womd_box(front, angle, length)
        return {"ids": np.array(ids, dtype=object), "xy_m": centre.reshape(-1, 2), "yaw_rad": yaw,
                "vel_mps": sumo_velocity_to_womd(speed, angle).reshape(-1, 2), "speed_mps": speed,
                "length_m": length, "width_m": width,
                "lane_ids": np.array([v.getLaneID(i) for i in ids], dtype=object)}

    # ----------------------------------------------------------------------------------------
    # Demand, signals and bulk state reads (the scene corpus)
    # ----------------------------------------------------------------------------------------

    def enumerate_routes(self) -> tuple[SumoRoute, ...]:
        """Every route from a source edge (no incoming connection) to a sink edge (no outgoing one).

        Routes come from SUMO's own router (``simulation.findRoute``); turns are classified from the
        heading change between consecutive edges' lane shapes (SUMO's link direction letters are
        unreliable on converted junction shapes). Order: by source, then sink, in network file order.
        """
        libsumo = self._check_open()
        edges = [e for e in libsumo.edge.getIDList() if not e.startswith(":")]
        successors: dict[str, set[str]] = {e: set() for e in edges}
        has_incoming: set[str] = set()
        for edge in edges:
            for index in range(libsumo.edge.getLaneNumber(edge)):
                for link in libsumo.lane.getLinks(f"{edge}_{index}"):
                    target = libsumo.lane.getEdgeID(link[0])
                    successors[edge].add(target)
                    has_incoming.add(target)
        sources = [e for e in edges if e not in has_incoming and successors[e]]
        sinks = [e for e in edges if not successors[e] and e in has_incoming]
        shape_end = {e: _heading_deg(libsumo.lane.getShape(f"{e}_0"), True) for e in edges}
        shape_start = {e: _heading_deg(libsumo.lane.getShape(f"{e}_0"), False) for e in edges}
        routes = []
        for source in sources:
            for sink in sinks:
                try:
                    found = tuple(libsumo.simulation.findRoute(source, sink).edges)
                except libsumo.TraCIException:
                    continue
                if len(found) < 2:
                    continue
                turns = tuple(_turn_name(shape_start[b] - shape_end[a]) for a, b in itertools.pairwise(found))
                routes.append(SumoRoute(found, turns))
        return tuple(routes)

    def edge_lane_count(self, edge_id: str) -> int:
        libsumo = self._check_open()
        try:
            return int(libsumo.edge.getLaneNumber(edge_id))
        except libsumo.TraCIException as error:
            raise SumoError(f"edge {edge_id}: {error}") from error

    def add_vehicle_type(self, spec: VehicleTypeSpec) -> None:
        """Define a vehicle type (a copy of SUMO's default passenger car with ``spec``'s values)."""
        libsumo = self._check_open()
        vt = libsumo.vehicletype
        try:
            vt.copy("DEFAULT_VEHTYPE", spec.type_id)
            vt.setLength(spec.type_id, spec.length_m)
            vt.setWidth(spec.type_id, spec.width_m)
            vt.setHeight(spec.type_id, spec.height_m)
            vt.setImperfection(spec.type_id, spec.sigma)
            vt.setSpeedFactor(spec.type_id, spec.speed_factor)
            vt.setSpeedDeviation(spec.type_id, spec.speed_dev)
            vt.setImpatience(spec.type_id, spec.impatience)
            vt.setTau(spec.type_id, spec.tau_s)
            vt.setMinGap(spec.type_id, spec.min_gap_m)
            vt.setAccel(spec.type_id, spec.accel_mps2)
            vt.setDecel(spec.type_id, spec.decel_mps2)
        except libsumo.TraCIException as error:
            raise SumoError(f"vehicle type {spec.type_id}: {error}") from error

    def add_route(self, route_id: str, route_edges: Sequence[str]) -> None:
        libsumo = self._check_open()
        try:
            libsumo.route.add(route_id, list(route_edges))
        except libsumo.TraCIException as error:
            raise SumoError(f"route {route_id}: {error}") from error

    def schedule_vehicle(self, vehicle_id: str, route_id: str, depart_s: float, vtype: str,
                         depart_lane: str = "best", depart_speed: str = "max") -> None:
        """Queue a vehicle on a route added with ``add_route`` for insertion at ``depart_s`` (or later).

        SUMO inserts it when there is room (delaying it otherwise); lane and speed use SUMO's
        departure keywords (``best``: the lane with the longest continuation of the route).
        """
        libsumo = self._check_open()
        if not math.isfinite(depart_s) or depart_s < 0:
            raise ValueError(f"vehicle {vehicle_id}: depart_s must be >= 0, got {depart_s}")
        try:
            libsumo.vehicle.add(vehicle_id, route_id, typeID=vtype, depart=f"{depart_s:.1f}",
                                departLane=depart_lane, departSpeed=depart_speed)
        except libsumo.TraCIException as error:
            raise SumoError(f"vehicle {vehicle_id}: SUMO refused it: {error}") from error

    def subscribe_vehicles(self) -> None:
        """Subscribe every vehicle in the network to its state, and from now on each one as it departs."""
        libsumo = self._check_open()
        for vehicle_id in libsumo.vehicle.getIDList():
            libsumo.vehicle.subscribe(vehicle_id, list(_state_vars(libsumo).values()))
        self._subscribing = True

    def subscribed_states(self) -> dict[str, np.ndarray]:
        """``vehicle_states`` (plus ``height_m``) from the subscriptions of ``subscribe_vehicles``.

        One bulk read per step instead of seven getters per vehicle; vehicles in the network that
        were never subscribed are missing, so call ``subscribe_vehicles`` first.
        """
        libsumo = self._check_open()
        results = libsumo.vehicle.getAllSubscriptionResults()
        var = _state_vars(libsumo)
        ids = sorted(results)
        rows = [results[i] for i in ids]
        front = np.array([r[var["position"]] for r in rows], dtype=np.float64).reshape(-1, 2)  # (V, 2)
        angle = np.array([r[var["angle"]] for r in rows], dtype=np.float64)
        speed = np.array([r[var["speed"]] for r in rows], dtype=np.float64)
        length = np.array([r[var["length"]] for r in rows], dtype=np.float64)
        width = np.array([r[var["width"]] for r in rows], dtype=np.float64)
        height = np.array([r[var["height"]] for r in rows], dtype=np.float64)
        centre, yaw = self.frame.sumo_pose_to_womd_box(front, angle, length)
        return {"ids": np.array(ids, dtype=object), "xy_m": centre.reshape(-1, 2), "yaw_rad": yaw,
                "vel_mps": sumo_velocity_to_womd(speed, angle).reshape(-1, 2), "speed_mps": speed,
                "length_m": length, "width_m": width, "height_m": height,
                "lane_ids": np.array([r[var["lane"]] for r in rows], dtype=object)}

    def traffic_light_ids(self) -> tuple[str, ...]:
        return tuple(self._check_open().trafficlight.getIDList())

    def controlled_links(self, tl_id: str) -> tuple[tuple[tuple[str, str, str], ...], ...]:
        """Per link index of ``tl_id``'s state string: its (from lane, to lane, via internal lane) triples."""
        libsumo = self._check_open()
        try:
            return tuple(tuple(tuple(link) for link in links)
                         for links in libsumo.trafficlight.getControlledLinks(tl_id))
        except libsumo.TraCIException as error:
            raise SumoError(f"traffic light {tl_id}: {error}") from error

    def signal_state(self, tl_id: str) -> str:
        """The current link states of ``tl_id`` (one of ``GgyYrRusoO`` per link index)."""
        return str(self._check_open().trafficlight.getRedYellowGreenState(tl_id))

    def signal_program_states(self, tl_id: str) -> tuple[str, ...]:
        """The state strings of the phases of ``tl_id``'s current program."""
        libsumo = self._check_open()
        current = libsumo.trafficlight.getProgram(tl_id)
        for logic in libsumo.trafficlight.getAllProgramLogics(tl_id):
            if logic.programID == current:
                return tuple(phase.state for phase in logic.phases)
        return ()

    def set_signal_program(self, tl_id: str, phases: Sequence[tuple[float, str]],
                           program_id: str = "riskmap") -> None:
        """Replace ``tl_id``'s program by a static cycle of (duration [s], state) phases, from its first.

        Raises:
            ValueError: no phase, a non-positive duration or a state of the wrong length.
            SumoError: SUMO refused the program.
        """
        libsumo = self._check_open()
        if not phases:
            raise ValueError(f"traffic light {tl_id}: a program needs at least one phase")
        num_links = len(libsumo.trafficlight.getRedYellowGreenState(tl_id))
        for duration_s, state in phases:
            if not math.isfinite(duration_s) or duration_s <= 0:
                raise ValueError(f"traffic light {tl_id}: phase duration must be > 0, got {duration_s}")
            if len(state) != num_links:
                raise ValueError(f"traffic light {tl_id}: phase state {state!r} has {len(state)} links, "
                                 f"the light controls {num_links}")
        try:
            logic = libsumo.trafficlight.Logic(
                program_id, 0, 0, [libsumo.trafficlight.Phase(float(d), s) for d, s in phases])
            libsumo.trafficlight.setProgramLogic(tl_id, logic)
            libsumo.trafficlight.setProgram(tl_id, program_id)
        except libsumo.TraCIException as error:
            raise SumoError(f"traffic light {tl_id}: SUMO refused the program: {error}") from error

    def collision_count(self) -> int:
        """Vehicles involved in a collision in the last step."""
        return int(self._check_open().simulation.getCollidingVehiclesNumber())

    # ----------------------------------------------------------------------------------------
    # The closed loop: vehicles placed at WOMD poses, the ego under external speed control
    # ----------------------------------------------------------------------------------------

    def road_at(self, centre_xy_m: np.ndarray, yaw_rad: float, length_m: float) -> tuple[str, float, int]:
        """(edge id, front-bumper position along its lane [m], lane index) nearest a WOMD box pose.

        The edge may be internal (``:``, inside a junction); SUMO picks the nearest lane for a
        passenger car, whatever its heading: callers check the heading themselves.
        """
        libsumo = self._check_open()
        front, _ = self.frame.womd_box_to_sumo_pose(np.asarray(centre_xy_m, np.float64), float(yaw_rad),
                                                    float(length_m))
        try:
            edge, pos, lane = libsumo.simulation.convertRoad(float(front[0]), float(front[1]), False, "passenger")
        except libsumo.TraCIException as error:
            raise SumoError(f"no lane near {np.round(centre_xy_m, 2).tolist()}: {error}") from error
        return str(edge), float(pos), int(lane)

    def lane_heading_rad(self, lane_id: str, pos_m: float) -> float:
        """[rad] CCW from +x: the heading of SUMO lane ``lane_id`` at position ``pos_m`` along it."""
        libsumo = self._check_open()
        geometry = self._lane_geometry.get(lane_id)
        if geometry is None:  # a lane's shape is fixed: read and measure it once (route matching probes it often)
            shape = np.asarray(libsumo.lane.getShape(lane_id), np.float64).reshape(-1, 2)  # (P, 2)
            seg = np.diff(shape, axis=0)
            geometry = self._lane_geometry[lane_id] = (seg, np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg,
                                                                                                             axis=1))]))
        seg, cum = geometry
        k = int(np.clip(np.searchsorted(cum, pos_m, side="right") - 1, 0, len(seg) - 1))
        return float(math.atan2(seg[k, 1], seg[k, 0]))

    def internal_lane_links(self) -> dict[str, tuple[str, str]]:
        """Internal (junction) lane id -> (incoming normal lane id, outgoing normal lane id).

        Multi-part internal chains map every via lane SUMO reports for the connection. Read once.
        """
        libsumo = self._check_open()
        if getattr(self, "_internal_links", None) is not None:
            return self._internal_links
        out: dict[str, tuple[str, str]] = {}
        self._internal_links = out
        for edge in libsumo.edge.getIDList():
            if edge.startswith(":"):
                continue
            for index in range(libsumo.edge.getLaneNumber(edge)):
                lane = f"{edge}_{index}"
                for link in libsumo.lane.getLinks(lane):
                    to_lane, via = str(link[0]), str(link[4]) if len(link) > 4 else ""
                    while via.startswith(":") and via not in out:  # walk the connection's internal lanes
                        out[via] = (lane, to_lane)
                        following = [str(v[0]) for v in libsumo.lane.getLinks(via)]
                        via = following[0] if following else ""
        return out

    def place_vehicle(self, vehicle_id: str, route_edges: Sequence[str], centre_xy_m: np.ndarray, yaw_rad: float,
                      speed_mps: float, length_m: float, width_m: float, vtype: str = "DEFAULT_VEHTYPE", *,
                      keep_lane: bool = False, external_control: bool = False,
                      desired_speed_mps: float | None = None) -> None:
        """Insert a vehicle on ``route_edges`` at a WOMD box pose; it appears there after the next ``step``.

        The vehicle departs on the route's first edge and is moved to the pose with ``moveToXY``
        (``keepRoute=1``: onto the route, internal junction lanes included). SUMO may still pick the
        wrong internal lane (sumo issue 15282): check the result with ``vehicle_states`` after the step.
        ``external_control`` turns off every SUMO speed rule for it (safe speed, right of way,
        acceleration bounds: ``setSpeedMode(0)``), so ``set_speed`` is obeyed exactly.
        ``desired_speed_mps`` [m/s], where given, sets its speed factor so that it cruises at that speed on
        the departure lane instead of the lane's limit; the factor SUMO drew from the type's spread is
        replaced, not scaled: the spread models a population's unknown desired speeds, and this one is known.
        """
        libsumo = self._check_open()
        if not route_edges:
            raise ValueError(f"vehicle {vehicle_id}: empty route")
        front, angle = self.frame.womd_box_to_sumo_pose(np.asarray(centre_xy_m, np.float64), float(yaw_rad),
                                                        float(length_m))
        route_id = f"route_{vehicle_id}"
        speed = max(float(speed_mps), 0.0)
        try:
            edge, pos, lane = libsumo.simulation.convertRoad(float(front[0]), float(front[1]), False, "passenger")
            on_first_edge = edge == route_edges[0] and pos >= float(length_m)
            depart_lane = lane
            if edge != route_edges[0]:  # inside a junction: depart on the lane its internal lane comes from
                incoming = self.internal_lane_links().get(f"{edge}_{lane}", (f"{route_edges[0]}_0", ""))[0]
                depart_lane = int(incoming.rsplit("_", 1)[1]) if incoming.startswith(route_edges[0] + "_") else 0
            # (on its first edge but nearer its start than its length: the lane it is on, moved there below)
            depart_lane = self._usable_lane(route_edges[0], depart_lane, vtype, vehicle_id)
            lane_id = f"{route_edges[0]}_{depart_lane}"
            lane_limit = float(libsumo.lane.getMaxSpeed(lane_id))
            limit = lane_limit * float(libsumo.vehicletype.getSpeedFactor(vtype))
            libsumo.route.add(route_id, list(route_edges))
            # On a normal edge: depart exactly there; inside a junction: depart on the route's first
            # edge and move onto the internal lane (moveToXY, keepRoute=1) before the step.
            libsumo.vehicle.add(vehicle_id, route_id, typeID=vtype, depart="now",
                                departLane=str(depart_lane),
                                departPos=f"{pos:.3f}" if on_first_edge else "base",
                                departSpeed=f"{min(speed, limit) if limit > 0 else speed:.4f}")
            libsumo.vehicle.setLength(vehicle_id, float(length_m))
            libsumo.vehicle.setWidth(vehicle_id, float(width_m))
            # the speed factor after setLength/setWidth: the vehicle's own type they create resets it
            if speed > limit > 0 or external_control:  # let it keep its speed above the limit
                libsumo.vehicle.setSpeedFactor(vehicle_id, max(2.0, 1.05 * speed / limit) if limit > 0 else 2.0)
            elif desired_speed_mps is not None and desired_speed_mps > 0 and limit > 0:
                libsumo.vehicle.setSpeedFactor(vehicle_id, max(desired_speed_mps, speed) / lane_limit)
            if not on_first_edge:
                libsumo.vehicle.moveToXY(vehicle_id, "", -1, float(front[0]), float(front[1]), float(angle), 1)
            if keep_lane or external_control:
                libsumo.vehicle.setLaneChangeMode(vehicle_id, 0)
            if external_control:
                libsumo.vehicle.setSpeedMode(vehicle_id, 0)
                libsumo.vehicle.setSpeed(vehicle_id, max(float(speed_mps), 0.0))
        except libsumo.TraCIException as error:
            raise SumoError(f"vehicle {vehicle_id}: SUMO refused the insertion: {error}") from error

    def _usable_lane(self, edge_id: str, wanted: int, vtype: str, vehicle_id: str) -> int:
        """``wanted`` if that lane of ``edge_id`` exists and takes ``vtype``'s class, else the nearest one that
        does (a WOMD bike lane is a bicycle-only SUMO lane, often index 0: SUMO calls a departLane there
        invalid)."""
        libsumo = self._check_open()
        vclass = str(libsumo.vehicletype.getVehicleClass(vtype))

        def takes(index: int) -> bool:
            lane_id = f"{edge_id}_{index}"
            allowed = tuple(libsumo.lane.getAllowed(lane_id))
            return (not allowed or vclass in allowed) and vclass not in tuple(libsumo.lane.getDisallowed(lane_id))

        usable = [i for i in range(int(libsumo.edge.getLaneNumber(edge_id))) if takes(i)]
        if not usable:
            raise SumoError(f"vehicle {vehicle_id}: no lane of edge {edge_id} takes vehicle class {vclass}")
        return wanted if wanted in usable else min(usable, key=lambda i: (abs(i - wanted), i))

    def move_vehicle(self, vehicle_id: str, centre_xy_m: np.ndarray, yaw_rad: float, length_m: float,
                     speed_mps: float, keep_route: int = 1) -> None:
        """Put a vehicle at a WOMD box pose and speed for the next step (``moveToXY``, then ``setSpeed``)."""
        libsumo = self._check_open()
        front, angle = self.frame.womd_box_to_sumo_pose(np.asarray(centre_xy_m, np.float64), float(yaw_rad),
                                                        float(length_m))
        try:
            libsumo.vehicle.moveToXY(vehicle_id, "", -1, float(front[0]), float(front[1]), float(angle), keep_route)
            libsumo.vehicle.setSpeed(vehicle_id, max(float(speed_mps), 0.0))
        except libsumo.TraCIException as error:
            raise SumoError(f"vehicle {vehicle_id}: {error}") from error

    def release_vehicle(self, vehicle_id: str) -> None:
        """Hand a vehicle back to SUMO's car-following and right-of-way (speed mode 31, no fixed speed)."""
        libsumo = self._check_open()
        try:
            libsumo.vehicle.setSpeedMode(vehicle_id, 31)
            libsumo.vehicle.setSpeed(vehicle_id, -1.0)
        except libsumo.TraCIException as error:
            raise SumoError(f"vehicle {vehicle_id}: {error}") from error

    def remove_vehicle(self, vehicle_id: str) -> None:
        """Take a vehicle out of the network, or out of the insertion queue if it is still waiting."""
        libsumo = self._check_open()
        try:
            if self._subscribing:  # a removed vehicle that stays subscribed breaks the next step
                libsumo.vehicle.unsubscribe(vehicle_id)
            libsumo.vehicle.remove(vehicle_id)
        except libsumo.TraCIException as error:
            raise SumoError(f"vehicle {vehicle_id}: {error}") from error

    def has_vehicle(self, vehicle_id: str) -> bool:
        return vehicle_id in self._check_open().vehicle.getIDList()

    def odometer_m(self, vehicle_id: str) -> float:
        """[m] distance a vehicle has driven since it departed (SUMO's ``getDistance``)."""
        return float(self._check_open().vehicle.getDistance(vehicle_id))

    def vehicle_lane(self, vehicle_id: str) -> tuple[str, float]:
        """(SUMO lane id, front-bumper position along it [m]) of a vehicle in the network."""
        libsumo = self._check_open()
        return str(libsumo.vehicle.getLaneID(vehicle_id)), float(libsumo.vehicle.getLanePosition(vehicle_id))

    def collisions(self) -> list[tuple[str, str, str]]:
        """The collisions SUMO detected in the last step: (collider id, victim id, type) each."""
        return [(str(c.collider), str(c.victim), str(c.type)) for c in self._check_open().simulation.getCollisions()]

    def teleported_ids(self) -> tuple[str, ...]:
        """Vehicles SUMO started teleporting in the last step (none while teleports are off)."""
        return tuple(self._check_open().simulation.getStartingTeleportIDList())

    def find_route(self, from_edge: str, to_edge: str) -> tuple[str, ...]:
        """SUMO's shortest route between two normal edges (empty when none)."""
        libsumo = self._check_open()
        try:
            return tuple(libsumo.simulation.findRoute(from_edge, to_edge).edges)
        except libsumo.TraCIException:
            return ()



def _state_vars(libsumo: Any) -> dict[str, int]:
    """libsumo's variable ids of the subscribed vehicle state."""
    return {"position": libsumo.VAR_POSITION, "angle": libsumo.VAR_ANGLE, "speed": libsumo.VAR_SPEED,
            "length": libsumo.VAR_LENGTH, "width": libsumo.VAR_WIDTH, "height": libsumo.VAR_HEIGHT,
            "lane": libsumo.VAR_LANE_ID}
