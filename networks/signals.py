"""WOMD logged signal states -> SUMO static traffic-light programs.

Per junction with signal-controlled connectors:

1. Every connection of the junction gets a link index (its position in the state string).
2. A connection is controlled by the first lane of its WOMD chain that the log lists.
3. Per step, its state maps GO -> 'G' ('g' on a left turn: permissive), ARROW_GO -> 'G',
   CAUTION / ARROW_CAUTION -> 'y', STOP / ARROW_STOP -> 'r', FLASHING_STOP -> 's',
   FLASHING_CAUTION -> 'o'. UNKNOWN steps take the lane's nearest known state in time.
4. Connections whose lane is never known (or that no logged lane controls) get ``default_state``
   ('g': permissive green, yield to prioritised foes).
5. Consecutive equal states form one phase (duration = steps x dt); the program cycles.

A junction whose log holds no known state at all keeps netconvert's default program. Sources:
``log`` (every link known at every step), ``default`` (no link known), ``mixed`` otherwise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from networks.topology import NetworkPlan, PlannedConnection
from scenarios.model import SignalState, TrafficSignals

WOMD_TO_SUMO_STATE = {
    int(SignalState.ARROW_STOP): "r",
    int(SignalState.ARROW_CAUTION): "y",
    int(SignalState.ARROW_GO): "G",
    int(SignalState.STOP): "r",
    int(SignalState.CAUTION): "y",
    int(SignalState.GO): "G",
    int(SignalState.FLASHING_STOP): "s",
    int(SignalState.FLASHING_CAUTION): "o",
}
"""WOMD ``SignalState`` -> SUMO link state character (the one table for that direction)."""

SUMO_TO_WOMD_STATE = {
    "G": SignalState.GO, "g": SignalState.GO, "y": SignalState.CAUTION, "Y": SignalState.CAUTION,
    "r": SignalState.STOP, "R": SignalState.STOP, "u": SignalState.STOP, "s": SignalState.FLASHING_STOP,
    "o": SignalState.FLASHING_CAUTION,
}
"""SUMO link state character -> WOMD ``SignalState`` (the one table for that direction; 'u', red-yellow,
reads as STOP; a permissive 'g' as GO: WOMD has no 'yield on green')."""


@dataclass(frozen=True)
class Phase:
    duration_s: float
    state: str


@dataclass(frozen=True)
class SignalProgram:
    """The program of one traffic-light junction; ``phases`` empty means netconvert's default."""

    node_id: str
    phases: tuple[Phase, ...]
    source: str  # "log" | "default" | "mixed"
    num_links: int


def _filled(states: np.ndarray) -> tuple[np.ndarray, bool]:
    """(T,) int states -> (T,) with UNKNOWN filled from the nearest known step; whether any was known."""
    known = states != int(SignalState.UNKNOWN)
    if not known.any():
        return states, False
    steps = np.arange(len(states))
    known_steps = steps[known]
    nearest = known_steps[np.abs(steps[:, None] - known_steps[None, :]).argmin(axis=1)]  # (T,)
    return states[nearest], True


def build_programs(plan: NetworkPlan, signals: TrafficSignals, dt_s: float,
                   default_state: str = "g") -> tuple[tuple[PlannedConnection, ...], tuple[SignalProgram, ...]]:
    """Link indices for the connections of traffic-light junctions and their programs.

    Returns:
        The plan's connections (those at traffic lights with ``link_index`` set) and one program per
        traffic-light node.
    """
    column = {int(lane_id): k for k, lane_id in enumerate(signals.lane_ids.tolist())}
    tl_nodes = [node.node_id for node in plan.nodes if node.node_type == "traffic_light"]
    connections = list(plan.connections)
    programs = []
    for node_id in tl_nodes:
        members = [k for k, conn in enumerate(connections) if conn.node_id == node_id]
        chars: list[list[str] | None] = []
        full = True
        any_known = False
        for link_index, k in enumerate(members):
            conn = connections[k]
            connections[k] = dataclasses.replace(conn, link_index=link_index)
            lane = next((i for i in conn.path if i in column), None)
            if lane is None:
                chars.append(None)
                full = False
                continue
            raw = signals.state[:, column[lane]].astype(np.int64)
            full &= bool(np.all(raw != int(SignalState.UNKNOWN)))
            filled, known = _filled(raw)
            if not known:
                chars.append(None)
                continue
            any_known = True
            row = [WOMD_TO_SUMO_STATE[int(v)] for v in filled]
            if conn.turn == "l":
                row = ["g" if c == "G" and int(v) == int(SignalState.GO) else c
                       for c, v in zip(row, filled, strict=True)]
            chars.append(row)
        if not any_known:
            programs.append(SignalProgram(node_id, (), "default", len(members)))
            connections = [dataclasses.replace(c, link_index=-1) if c.node_id == node_id else c
                           for c in connections]
            continue
        num_steps = signals.num_steps
        columns = [row if row is not None else [default_state] * num_steps for row in chars]
        states = ["".join(col[t] for col in columns) for t in range(num_steps)]
        phases: list[Phase] = []
        for state in states:
            if phases and phases[-1].state == state:
                phases[-1] = Phase(phases[-1].duration_s + dt_s, state)
            else:
                phases.append(Phase(dt_s, state))
        phases = [Phase(round(p.duration_s, 3), p.state) for p in phases]
        programs.append(SignalProgram(node_id, tuple(phases), "log" if full else "mixed", len(members)))
    return tuple(connections), tuple(programs)


def program_source(programs: tuple[SignalProgram, ...]) -> str:
    """Network-level source: ``none`` without traffic lights, else log / default / mixed."""
    sources = {p.source for p in programs}
    if not sources:
        return "none"
    return sources.pop() if len(sources) == 1 else "mixed"
