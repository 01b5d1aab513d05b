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
from networks.topology import NetworkPlan, PlannedConnection

_TINY_SQUARE_M = np.array([[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [-0.05, 0.05]])  # (4, 2) [m]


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


def write_plain_xml(plan: NetworkPlan, connections: tuple[PlannedConnection, ...],
                    programs: tuple[SignalProgram, ...], out_dir: str | os.PathLike[str],
                    stem: str = "net", write_node_shapes: bool = False,
                    tiny_plain_node_shapes: bool = True) -> PlainFiles:
    """Write ``<stem>.nod.xml``, ``.edg.xml``, ``.con.xml`` and ``.tll.xml`` into ``out_dir``.

    ``write_node_shapes`` gives junctions the convex hull of their connectors as a custom shape;
    netconvert then cuts the lanes at that hull, which shortens lanes that reach into it, so by
    default netconvert builds junction shapes from the lane endpoints instead.
    ``tiny_plain_node_shapes`` gives nodes without connectors (lane continuations, splits and merges
    of ordinary lanes, dead ends) a 10 cm square outline, so netconvert does not cut lanes that
    overlap there (a fan of short lanes leaving one point would otherwise be cut to nothing).
    """
    out = Path(out_dir)
    files = PlainFiles(out / f"{stem}.nod.xml", out / f"{stem}.edg.xml", out / f"{stem}.con.xml",
                       out / f"{stem}.tll.xml")

    nodes = ET.Element("nodes")
    for node in plan.nodes:
        attrs = {"id": node.node_id, "x": f"{node.xy_m[0]:.3f}", "y": f"{node.xy_m[1]:.3f}"}
        if node.node_type:
            attrs["type"] = node.node_type
        if node.node_type == "traffic_light":
            attrs["tl"] = node.node_id
        if write_node_shapes and len(node.shape_m) >= 3:
            attrs["shape"] = _shape(node.shape_m)
        elif not node.connector_ids and tiny_plain_node_shapes:
            attrs["shape"] = _shape(node.xy_m + _TINY_SQUARE_M)
        ET.SubElement(nodes, "node", attrs)
    _write(nodes, files.nodes)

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
