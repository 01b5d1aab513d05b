"""The replay check: the logged vehicles driven through the converted network by SUMO.

``replay_check`` (the closed loop depends on what it measures):

1. Every moving vehicle track that matched a SUMO route (``FidelityReport.track_routes``) is
   inserted at its first valid step, on its route's first edge, at the lane and position its
   logged front bumper projects to, with its logged speed, length and width.
2. SUMO runs for the scene's duration (91 steps of 0.1 s in WOMD). Each step every inserted vehicle
   is asked for its logged speed of the next step (``vehicle.setSpeed``; SUMO's safety checks and
   right-of-way stay on, so a vehicle SUMO holds back shows as position error). A vehicle is taken
   out after its last valid step.
3. Reported: insertion failures (SUMO refused the vehicle or did not insert it at its step, with
   the reason), teleports, SUMO collisions (junctions checked), vehicles SUMO kept standing while
   the log moved (``blocked``), and the position error of the box centre against the log (median,
   90th percentile, max; per vehicle for the worst).

SUMO runs as its own process through TraCI (the ``sumo`` binary of the eclipse-sumo wheel), so the
check can run in any worker without libsumo's one-simulation-per-process limit; positions cross
the boundary through ``networks.frames`` only.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import math
import os
import subprocess
import uuid
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from networks.convert import sumo_binary
from networks.fidelity import json_ready
from networks.frames import (
    centre_to_front_bumper,
    front_bumper_to_centre,
    sumo_angle_deg_to_womd_yaw,
    womd_yaw_to_sumo_angle_deg,
)
from scenarios import geometry

BLOCKED_SPEED_MPS = 0.1  # [m/s] SUMO speed below this while the log moves ...
BLOCKED_LOG_SPEED_MPS = 2.0  # [m/s] ... faster than this, for ...
BLOCKED_MIN_S = 1.0  # [s] ... this long: SUMO held the vehicle back


@dataclass(frozen=True)
class ReplayReport:
    """What happened when SUMO drove the logged vehicles.

    Attributes:
        scenario_id: the scene.
        num_vehicles: matched moving vehicle tracks that were offered to SUMO.
        num_inserted: of those, inserted at their step.
        insertion_failures: ``{track_id, reason}`` per vehicle not inserted.
        num_teleports: SUMO teleports.
        num_collisions: SUMO collisions (pairs, junctions included).
        collisions: ``{time_s, collider, victim, type}`` per collision (track ids).
        num_blocked: vehicles SUMO kept standing for >= 1 s while the log moved faster than 2 m/s.
        pos_err_median_m: [m] median distance between SUMO's and the log's box centre over all
            vehicle steps (NaN when nothing was measured).
        pos_err_p90_m: [m] 90th percentile.
        pos_err_max_m: [m] largest.
        worst_vehicles: ``{track_id, pos_err_max_m, pos_err_mean_m}`` of the worst ten.
        duration_s: [s] simulated time.
        follow_rules: whether SUMO's car-following and right-of-way were on (see ``replay_check``).
        notes: remarks (nothing to replay, ...).
    """

    scenario_id: str
    num_vehicles: int
    num_inserted: int
    insertion_failures: tuple[dict[str, Any], ...]
    num_teleports: int
    num_collisions: int
    collisions: tuple[dict[str, Any], ...]
    num_blocked: int
    pos_err_median_m: float
    pos_err_p90_m: float
    pos_err_max_m: float
    worst_vehicles: tuple[dict[str, Any], ...] = ()
    duration_s: float = 0.0
    follow_rules: bool = False
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def num_insertion_failures(self) -> int:
        return len(self.insertion_failures)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN -> None)."""
        out = {name: json_ready(getattr(self, name)) for name in self.__dataclass_fields__}
        out["num_insertion_failures"] = self.num_insertion_failures
        return out


def _sumo_binary() -> str:
    return sumo_binary("sumo") or "sumo"


def _depart(shapes: dict[str, np.ndarray], lengths: dict[str, float], edge: str, lanes: int,
            front_xy_m: np.ndarray) -> tuple[int, float, float]:
    """(lane index, position [m] along it, distance [m]) of the lane of ``edge`` nearest the front bumper."""
    best = (0, 0.0, math.inf)
    for index in range(lanes):
        shape = shapes.get(f"{edge}_{index}")
        if shape is None or len(shape) < 2:
            continue
        dist, s, _ = geometry.project(front_xy_m[None], shape)
        if dist[0] < best[2]:
            scale = lengths[f"{edge}_{index}"] / max(geometry.polyline_length_m(shape), 1e-9)
            best = (index, float(s[0]) * scale, float(dist[0]))
    return best


def _replay_options(dt_s: float, seed: int) -> list[tuple[str, str]]:
    """The SUMO options of the replay (one list for its command line and for ``net.sumocfg``)."""
    return [("step-length", f"{dt_s:g}"), ("begin", "0"), ("seed", str(seed)), ("no-step-log", "true"),
            ("no-warnings", "true"), ("collision.action", "warn"), ("collision.check-junctions", "true"),
            ("time-to-teleport", "-1"), ("ignore-route-errors", "true")]


_SUMOCFG_SECTIONS = {"step-length": "time", "begin": "time", "seed": "random_number", "no-step-log": "report",
                     "no-warnings": "report", "collision.action": "processing",
                     "collision.check-junctions": "processing", "time-to-teleport": "processing",
                     "ignore-route-errors": "processing"}


def write_replay_sumocfg(net_path: Path, routes_path: Path, options: list[tuple[str, str]]) -> Path:
    """Rewrite ``net.sumocfg`` beside ``net_path`` to load the replay's routes with the replay's options.

    sumo-gui on it then drives the same vehicles on the same routes without teleports, as the report
    says; the replay's per-step speed commands (TraCI) are not in it, so speeds follow SUMO's own model.
    """
    root = ET.Element("configuration")
    inputs = ET.SubElement(root, "input")
    ET.SubElement(inputs, "net-file", {"value": net_path.name})
    ET.SubElement(inputs, "route-files", {"value": routes_path.name})
    sections: dict[str, ET.Element] = {}
    for key, value in options:
        section = _SUMOCFG_SECTIONS[key]
        if section not in sections:
            sections[section] = ET.SubElement(root, section)
        ET.SubElement(sections[section], key, {"value": value})
    path = net_path.parent / f"{net_path.name.split('.')[0]}.sumocfg"
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="UTF-8", xml_declaration=True)
    return path


def replay_check(scenario: Any, net: Any, seed: int = 0, follow_rules: bool = False) -> ReplayReport:
    """Replay the scene's matched vehicle tracks in SUMO on ``net`` (a ``networks.convert.SumoNet``).

    Args:
        scenario: the scene.
        net: its converted network (the report's matched routes and spans say what to insert).
        seed: SUMO's seed.
        follow_rules: False (the network check): SUMO moves each vehicle at its logged speed with
            its safety checks off (speed mode 0), so the position error is the network's (route
            length, lane shape) and a collision is an overlap the log did not have. True: SUMO's
            car-following and right-of-way stay on (speed mode 31), as in the closed loop; then a
            vehicle SUMO holds back adds to the error and to ``num_blocked``.

    Raises:
        ValueError: the conversion built no network.
    """
    import traci

    from networks.fidelity import read_net

    if net.net_path is None:
        raise ValueError(f"scenario {scenario.scenario_id}: no network to replay on")
    report = net.report
    routes = {int(k): list(v) for k, v in report.track_routes.items()}
    spans = {int(k): (int(v[0]), int(v[1])) for k, v in report.track_spans.items()}
    tracks = scenario.tracks
    index_of = {int(t): k for k, t in enumerate(tracks.ids.tolist())}
    view = read_net(str(net.net_path), net.frame)
    lanes_of: dict[str, int] = {}
    for lane_id in view.lane_shapes:
        edge, index = lane_id.rsplit("_", 1)
        if not edge.startswith(":"):
            lanes_of[edge] = max(lanes_of.get(edge, 0), int(index) + 1)
    dt_s = float(scenario.dt_s)
    num_steps = int(scenario.num_steps)
    speed = np.linalg.norm(tracks.vel_mps, axis=2)  # (A, T) [m/s]
    frame = net.frame

    failures: list[dict[str, Any]] = []
    collisions: list[dict[str, Any]] = []
    errors: dict[int, list[float]] = {}
    blocked_steps: dict[int, int] = {}
    blocked: set[int] = set()
    teleports = 0
    pending: dict[str, tuple[int, int]] = {}  # vehicle id -> (track index, depart step)
    active: dict[str, int] = {}  # vehicle id -> track index
    lengths: dict[str, float] = {}  # vehicle id -> [m] its SUMO length
    place: dict[str, tuple[float, float, float]] = {}  # vehicle id -> SUMO (x, y, angle) to move it to
    notes: list[str] = []
    collided: set[tuple[int, int]] = set()
    just_moved: set[str] = set()
    last_step: dict[str, int] = {}  # vehicle id -> last log step of its matched span
    vtypes, vehicles = ET.Element("routes"), []
    for track_id, route in sorted(routes.items()):
        a = index_of.get(track_id)
        if a is None or not route:
            continue
        broken = next(((x, y) for x, y in itertools.pairwise(route) if y not in view.successors.get(x, ())), None)
        if broken is not None:
            failures.append({"track_id": track_id, "reason": f"route not connected: {broken[0]} -> {broken[1]}"})
            continue
        valid_steps = np.flatnonzero(tracks.valid[a])
        t0, t_end = spans.get(track_id, (int(valid_steps[0]), int(valid_steps[-1])))
        vid = str(track_id)
        last_step[vid] = t_end
        length = max(float(tracks.length_m[a, t0]), 0.5)
        front = centre_to_front_bumper(tracks.xy_m[a, t0], tracks.yaw_rad[a, t0], length)  # WOMD frame
        lane, pos, dist = _depart(view.lane_shapes, view.lane_lengths, route[0], lanes_of.get(route[0], 1), front)
        lane_length = view.lane_lengths.get(f"{route[0]}_{lane}", pos)
        if dist > 1.0 or pos > lane_length:  # it starts inside a junction: moved onto its route there
            sumo_front = frame.womd_to_sumo_xy(front)
            place[vid] = (float(sumo_front[0]), float(sumo_front[1]),
                          float(womd_yaw_to_sumo_angle_deg(tracks.yaw_rad[a, t0])))
        pos = float(np.clip(pos, 0.0, lane_length))
        ET.SubElement(vtypes, "vType", {
            "id": f"womd_{vid}", "length": f"{length:.2f}", "width": f"{max(float(tracks.width_m[a, t0]), 0.3):.2f}",
            "minGap": "0.5", "accel": "10", "decel": "10", "emergencyDecel": "20", "sigma": "0",
            "speedFactor": "2", "maxSpeed": "70"})
        vehicles.append((t0, vid, {
            "id": vid, "type": f"womd_{vid}", "depart": f"{t0 * dt_s:.2f}", "departLane": str(lane),
            "departPos": f"{pos:.3f}", "departSpeed": f"{float(speed[a, t0]):.3f}", "insertionChecks": "none"},
            " ".join(route)))
        pending[vid] = (a, t0)
        lengths[vid] = length
    for _, _, attrs, edges in sorted(vehicles, key=lambda item: (item[0], item[1])):
        element = ET.SubElement(vtypes, "vehicle", attrs)
        ET.SubElement(element, "route", {"edges": edges})
    routes_path = Path(net.net_path).parent / "replay.rou.xml"
    ET.indent(vtypes)
    ET.ElementTree(vtypes).write(routes_path, encoding="UTF-8", xml_declaration=True)

    options = _replay_options(dt_s, int(seed))
    write_replay_sumocfg(Path(net.net_path), routes_path, options)  # sumo-gui then shows what this replays
    label = f"replay-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    with contextlib.redirect_stdout(io.StringIO()):  # traci prints its connection retries on stdout
        traci.start([_sumo_binary(), "-n", str(net.net_path), "-r", str(routes_path),
                     *(item for key, value in options for item in (f"--{key}", value))],
                    label=label, stdout=subprocess.DEVNULL)
    conn = traci.getConnection(label)
    try:
        for step in range(num_steps):
            with contextlib.redirect_stdout(io.StringIO()):  # traci prints a line per subscribed vehicle that left
                conn.simulationStep()
            now = step + 1  # the log step SUMO's state now stands for (departures at t0 appear here)
            for vid in conn.simulation.getDepartedIDList():
                if vid in pending:
                    active[vid] = pending.pop(vid)[0]
                    conn.vehicle.setSpeedMode(vid, 31 if follow_rules else 0)
                    if vid in place:
                        x, y, angle = place[vid]
                        conn.vehicle.moveToXY(vid, "", -1, x, y, angle, keepRoute=1)
                        just_moved.add(vid)  # the move shows after the next step
                    conn.vehicle.subscribe(vid, [0x42, 0x43, 0x40])  # position, angle, speed
            for vid, (_, t0) in list(pending.items()):
                if t0 < now - 1:
                    failures.append({"track_id": int(vid), "reason": f"SUMO did not insert it at its step {t0}"})
                    pending.pop(vid)
                    with contextlib.suppress(traci.TraCIException):  # SUMO may have dropped it already
                        conn.vehicle.remove(vid)
            teleports += conn.simulation.getStartingTeleportNumber()
            for c in conn.simulation.getCollisions():
                pair = (int(c.collider), int(c.victim))
                if pair not in collided:  # SUMO reports a lasting overlap at every step
                    collided.add(pair)
                    collisions.append({"time_s": round((step + 1) * dt_s, 2), "collider": pair[0],
                                       "victim": pair[1], "type": c.type})
            results = conn.vehicle.getAllSubscriptionResults()
            log_t = min(now - 1, num_steps - 1)  # SUMO's state after step k is the log's step k (t0 aligned)
            for vid, a in list(active.items()):
                state = results.get(vid)
                if state is None:
                    active.pop(vid)  # arrived at its route's end
                    continue
                if vid in just_moved:
                    just_moved.discard(vid)
                elif tracks.valid[a, log_t]:
                    yaw = sumo_angle_deg_to_womd_yaw(np.array(state[0x43]))
                    centre = front_bumper_to_centre(frame.sumo_to_womd_xy(np.array(state[0x42][:2])), yaw,
                                                    lengths[vid])
                    errors.setdefault(int(vid), []).append(float(np.linalg.norm(centre - tracks.xy_m[a, log_t])))
                    if state[0x40] < BLOCKED_SPEED_MPS and speed[a, log_t] > BLOCKED_LOG_SPEED_MPS:
                        blocked_steps[int(vid)] = blocked_steps.get(int(vid), 0) + 1
                        if blocked_steps[int(vid)] * dt_s >= BLOCKED_MIN_S:
                            blocked.add(int(vid))
                    else:
                        blocked_steps[int(vid)] = 0
                nxt = log_t + 1
                if nxt > last_step[vid] or not tracks.valid[a, nxt:].any():
                    conn.vehicle.unsubscribe(vid)  # else SUMO answers its next update with 'not known' errors
                    conn.vehicle.remove(vid)
                    active.pop(vid)
                    continue
                if tracks.valid[a, nxt]:
                    conn.vehicle.setSpeed(vid, float(speed[a, nxt]))
    finally:
        conn.close()
    offered = sum(1 for t in routes if t in index_of and routes[t])
    all_errors = np.concatenate([np.asarray(v) for v in errors.values()]) if errors else np.zeros(0)
    worst = sorted(({"track_id": t, "pos_err_max_m": round(max(v), 3), "pos_err_mean_m": round(float(np.mean(v)), 3)}
                    for t, v in errors.items()), key=lambda row: -row["pos_err_max_m"])[:10]
    if not routes:
        notes.append("no matched vehicle track: nothing to replay")
    return ReplayReport(
        scenario_id=scenario.scenario_id, num_vehicles=offered, num_inserted=offered - len(failures),
        insertion_failures=tuple(failures), num_teleports=int(teleports), num_collisions=len(collisions),
        collisions=tuple(collisions), num_blocked=len(blocked),
        pos_err_median_m=float(np.median(all_errors)) if len(all_errors) else math.nan,
        pos_err_p90_m=float(np.percentile(all_errors, 90)) if len(all_errors) else math.nan,
        pos_err_max_m=float(all_errors.max()) if len(all_errors) else math.nan,
        worst_vehicles=tuple(worst), duration_s=round(num_steps * dt_s, 3), follow_rules=follow_rules,
        notes=tuple(notes))
