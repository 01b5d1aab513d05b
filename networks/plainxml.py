"""A ``NetworkPlan`` -> SUMO plain XML files (nodes, edges, connections, traffic-light programs).

Coordinates are written in the WOMD frame; netconvert's offset (if it normalises) is read back
from the ``.net.xml`` by ``networks.frames``.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from networks.signals import SignalProgram
from networks.topology import NetworkPlan, PlannedConnection, PlannedNode
from scenarios import geometry

_TINY_SQUARE_M = np.array([[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [-0.05, 0.05]])  # (4, 2) [m]
_NETCONVERT_EXTENSION_M = 100.0  # [m] netconvert prolongs a lane by this much when it cuts it at a node
_LANE_END_MARGIN_M = 0.3  # [m] a lane may touch the outline this close to its own end at the node
_OUTLINE_CLEARANCE_M = 0.25  # [m] of the tiny outline's centre from every other part of those lanes


@dataclass(frozen=True)
class PlainFiles:
    nodes: Path
    edges: Path
    connections: Path
    tllogics: Path


def _shape(xy_m: np.ndarray) -> str:
    return " ".join(f"{x:.3f},{y:.3f}" for x, y in np.asarray(xy_m)[:, :2])


def _write(root: ET.Element, path: Path) -> None:
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="UTF-8", xml_declaration=True)


def _forbidden_parts(xy_m: np.ndarray, ends_here: bool) -> list[np.ndarray]:
    """The parts of a lane (prolonged as netconvert does) that a tiny node outline must not touch:
    everything but the last (``ends_here``) or first ``_LANE_END_MARGIN_M`` of the lane and of its
    prolongation beyond that end."""
    ext = _NETCONVERT_EXTENSION_M
    length = geometry.polyline_length_m(xy_m)
    line = geometry.extended(xy_m, ext)
    end_s = ext + length if ends_here else ext  # arc length of the node's end on the prolonged line
    return [geometry.trimmed(line, 0.0, end_s - _LANE_END_MARGIN_M),
            geometry.trimmed(line, end_s + _LANE_END_MARGIN_M, 2.0 * ext + length)]


def _lanes_at_nodes(plan: NetworkPlan) -> dict[str, list[tuple[np.ndarray, bool]]]:
    """Node id -> (lane shape, whether the lane ends there) of every lane of its edges."""
    out: dict[str, list[tuple[np.ndarray, bool]]] = {}
    for edge in plan.edges:
        for lane in edge.lanes:
            out.setdefault(edge.to_node, []).append((lane.xy_m, True))
            out.setdefault(edge.from_node, []).append((lane.xy_m, False))
    return out


def tiny_outline_centre(node: PlannedNode, lanes: list[tuple[np.ndarray, bool]]) -> np.ndarray:
    """(2,) [m] where a node's 10 cm outline goes: its position, or the nearest point clear of its lanes.

    netconvert cuts every lane of the node where it meets the outline and prolongs a lane whose
    straight prolongation meets it, so the outline must lie off every lane of the node (``lanes``:
    shape and whether it ends at the node) and off their prolongations, except right at a lane's
    own end at this node.
    """
    parts = [part for xy, ends_here in lanes for part in _forbidden_parts(xy, ends_here)]
    found = geometry.clear_point(node.xy_m, parts, _OUTLINE_CLEARANCE_M)
    return node.xy_m if found is None else found


def write_plain_xml(plan: NetworkPlan, connections: tuple[PlannedConnection, ...],
                    programs: tuple[SignalProgram, ...], out_dir: str | os.PathLike[str],
                    stem: str = "net", write_node_shapes: bool = False,
                    tiny_plain_node_shapes: bool = True,
                    tiny_junction_outlines: frozenset[str] = frozenset(), nodes_only: bool = False,
                    outline_cache: dict[str, np.ndarray] | None = None) -> PlainFiles:
    """Write ``<stem>.nod.xml``, ``.edg.xml``, ``.con.xml`` and ``.tll.xml`` into ``out_dir``.

    ``write_node_shapes`` gives junctions the convex hull of their connectors as a custom shape;
    netconvert then cuts the lanes at that hull, which shortens lanes that reach into it, so by
    default netconvert builds junction shapes from the lane endpoints instead.
    ``tiny_plain_node_shapes`` gives nodes without connectors (lane continuations, splits and merges
    of ordinary lanes, dead ends) a 10 cm square outline, so netconvert does not cut lanes that
    overlap there (a fan of short lanes leaving one point would otherwise be cut to nothing).
    ``tiny_junction_outlines`` names junctions that get such an outline too: netconvert then keeps
    the WOMD shapes of their connections, which its own junction border would cut where a shape
    turns back across it (U-turns, loops). A tiny outline lies off every lane of its node
    (``tiny_outline_centre``; ``outline_cache`` keeps those points between calls).
    ``nodes_only`` rewrites only the node file (the others do not depend on the outlines).
    """
    out = Path(out_dir)
    files = PlainFiles(out / f"{stem}.nod.xml", out / f"{stem}.edg.xml", out / f"{stem}.con.xml",
                       out / f"{stem}.tll.xml")

    cache = outline_cache if outline_cache is not None else {}
    lanes_at = _lanes_at_nodes(plan)
    nodes = ET.Element("nodes")
    for node in plan.nodes:
        tiny = (not node.connector_ids and tiny_plain_node_shapes) or node.node_id in tiny_junction_outlines
        if tiny and node.node_id not in cache:
            cache[node.node_id] = tiny_outline_centre(node, lanes_at.get(node.node_id, []))
        xy = cache[node.node_id] if tiny else node.xy_m
        attrs = {"id": node.node_id, "x": f"{xy[0]:.3f}", "y": f"{xy[1]:.3f}"}
        if node.node_type:
            attrs["type"] = node.node_type
        if node.node_type == "traffic_light":
            attrs["tl"] = node.node_id
        if tiny:
            attrs["shape"] = _shape(xy + _TINY_SQUARE_M)
        elif write_node_shapes and len(node.shape_m) >= 3:
            attrs["shape"] = _shape(node.shape_m)
        ET.SubElement(nodes, "node", attrs)
    _write(nodes, files.nodes)
    if nodes_only:
        return files

    edges = ET.Element("edges")
    for edge in plan.edges:
        reference = edge.lanes[len(edge.lanes) // 2].xy_m
        element = ET.SubElement(edges, "edge", {
            "id": edge.edge_id, "from": edge.from_node, "to": edge.to_node,
            "numLanes": str(len(edge.lanes)), "priority": str(edge.priority),
            "speed": f"{max(lane.speed_mps for lane in edge.lanes):.3f}",
            "spreadType": "center", "shape": _shape(reference)})
        for index, lane in enumerate(edge.lanes):
            attrs = {"index": str(index), "width": f"{lane.width_m:.2f}", "speed": f"{lane.speed_mps:.3f}",
                     "shape": _shape(lane.xy_m)}
            if lane.bicycle_only:
                attrs["allow"] = "bicycle"
            ET.SubElement(element, "lane", attrs)
    _write(edges, files.edges)

    cons = ET.Element("connections")
    with_outgoing = {c.from_edge for c in connections}
    for edge in plan.edges:
        if edge.edge_id not in with_outgoing:
            ET.SubElement(cons, "connection", {"from": edge.edge_id})  # a dead end: no guessed connections
    for conn in connections:
        attrs = {"from": conn.from_edge, "to": conn.to_edge, "fromLane": str(conn.from_lane),
                 "toLane": str(conn.to_lane)}
        if len(conn.shape_m) >= 2:
            attrs["shape"] = _shape(conn.shape_m)
        if conn.speed_mps > 0:
            attrs["speed"] = f"{conn.speed_mps:.3f}"
        ET.SubElement(cons, "connection", attrs)
    _write(cons, files.connections)

    logics = ET.Element("tlLogics")
    for program in programs:
        if not program.phases:
            continue
        element = ET.SubElement(logics, "tlLogic", {"id": program.node_id, "type": "static",
                                                     "programID": f"womd_{program.source}", "offset": "0"})
        for phase in program.phases:
            ET.SubElement(element, "phase", {"duration": f"{phase.duration_s:g}", "state": phase.state})
    programmed = {p.node_id for p in programs if p.phases}
    for conn in connections:  # netconvert takes link indices from the tllogic file, not the connections
        if conn.link_index >= 0 and conn.node_id in programmed:
            ET.SubElement(logics, "connection", {
                "from": conn.from_edge, "to": conn.to_edge, "fromLane": str(conn.from_lane),
                "toLane": str(conn.to_lane), "tl": conn.node_id, "linkIndex": str(conn.link_index)})
    _write(logics, files.tllogics)
    return files
