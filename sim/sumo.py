"""Thin libsumo backend: the project's only libsumo importer.

libsumo runs ONE simulation per process (DESIGN.md section 7): ``SumoSimulation`` refuses to start
while another is running in this process. Parallel episodes need separate processes (spawn or
forkserver workers, never threads). Positions and headings cross the boundary through
``networks.frames`` only: callers see WOMD box centres, CCW yaw and velocity vectors.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from types import TracebackType
from typing import Any

import numpy as np

from networks.convert import SumoNet
from networks.frames import NetFrame, sumo_velocity_to_womd

_RUNNING: list[SumoSimulation] = []


class SumoError(RuntimeError):
    """libsumo could not do what was asked (start, insert a vehicle, ...)."""


def _libsumo() -> Any:
    os.environ.setdefault("SUMO_HOME", _sumo_home())
    import libsumo

    return libsumo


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

    Raises:
        SumoError: a simulation is already running in this process, the network has no file, or
            SUMO refused to start.
    """

    def __init__(self, net: SumoNet, step_length_s: float = 0.1, seed: int = 0,
                 extra_args: Sequence[str] = ()) -> None:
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
        self.start()

    def start(self) -> None:
        if self._open:
            return
        if _RUNNING:
            raise SumoError("a libsumo simulation is already running in this process "
                            "(libsumo runs one per process): close it first or use another process")
        libsumo = _libsumo()
        try:
            libsumo.start(self._args)
        except libsumo.TraCIException as error:
            raise SumoError(f"SUMO did not start on {self.net.net_path}: {error}") from error
        self._open = True
        _RUNNING.append(self)

    def __enter__(self) -> SumoSimulation:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """End the simulation (idempotent)."""
        if not self._open:
            return
        try:
            _libsumo().close()
        finally:
            self._open = False
            _RUNNING.remove(self)

    def _check_open(self) -> Any:
        if not self._open:
            raise SumoError("the simulation is closed")
        return _libsumo()

    @property
    def time_s(self) -> float:
        """[s] simulation time."""
        return float(self._check_open().simulation.getTime())

    def step(self) -> None:
        """Advance one step."""
        self._check_open().simulationStep()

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
