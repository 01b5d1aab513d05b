"""How faithful a converted SUMO network is to its WOMD map, read back from the ``.net.xml``.

Measured (``measure``):

1. Lane shape deviation, per lane and both ways: every WOMD centre line (resampled every 0.5 m)
   against the SUMO lanes it became (an ordinary lane's SUMO lane; a connector's internal lanes),
   and every SUMO lane against the WOMD lanes it stands for; mean (WOMD points) and max [m].
2. Links preserved: the share of WOMD successor links that a SUMO connection realises (directly,
   or as part of a connection through a chain of connectors); each lost link with its reason.
3. Tracks matched: each moving vehicle track is map-matched to a SUMO route
   (``networks.trackmatch``); tracks that drive where the WOMD map has no lane (parking lots,
   driveways) are listed apart and not counted; each unmatched track with its reason.
4. Acceptance against ``FidelityThresholds``; each failed threshold is a reason.

The ``.net.xml`` is read back with ElementTree (``read_net``).
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from networks.frames import NetFrame
from networks.lanemap import LaneMap, LaneRef
from networks.trackmatch import TrackMatch, match_tracks
from scenarios import geometry
from scenarios.model import Scenario


def json_ready(value: Any) -> Any:
    """``value`` with non-finite floats as None and tuples as lists, through nested lists and mappings."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, tuple | list):
        return [json_ready(v) for v in value]
    if isinstance(value, Mapping):
        return {k: json_ready(v) for k, v in value.items()}
    return value

@dataclass(frozen=True)
class FidelityThresholds:
    """When a conversion is accepted, and how tracks are matched.

    Attributes:
        max_dev_mean_m: [m] most mean centre-line deviation.
        max_dev_max_m: [m] most maximum centre-line deviation.
        min_links_preserved_frac: least share of WOMD successor links kept as connections.
        min_tracks_matched_frac: least share of moving vehicle tracks on the WOMD lane map that
            follow a SUMO route (only checked where there are such tracks).
        match_radius_m: [m] furthest a box centre may be from the lane it is matched to.
        match_heading_tol_deg: [deg] largest heading difference to the matched lane.
        match_min_frac: least share of a track's on-map positions its SUMO route must explain.
        moving_min_displacement_m: [m] a track is moving when it gets this far from its start.
        max_route_gap_edges: matched edges may skip this many unobserved edges in between.
    """

    max_dev_mean_m: float = 0.25
    max_dev_max_m: float = 1.0
    min_links_preserved_frac: float = 0.95
    min_tracks_matched_frac: float = 0.8
    match_radius_m: float = 3.0
    match_heading_tol_deg: float = 60.0
    match_min_frac: float = 0.8
    moving_min_displacement_m: float = 5.0
    max_route_gap_edges: int = 2

    def __post_init__(self) -> None:
        for name in ("max_dev_mean_m", "max_dev_max_m", "match_radius_m", "match_heading_tol_deg",
                     "moving_min_displacement_m"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"FidelityThresholds.{name} must be finite and > 0, got {value}")
        for name in ("min_links_preserved_frac", "min_tracks_matched_frac", "match_min_frac"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"FidelityThresholds.{name} must lie in [0, 1], got {value}")
        if self.max_route_gap_edges < 0:
            raise ValueError("FidelityThresholds.max_route_gap_edges must be >= 0")


@dataclass(frozen=True)
class FidelityReport:
    """The fidelity of one conversion. Deviations are NaN and fractions 1.0 where nothing was measured;
    ``tracks_matched_frac`` is NaN when the scene has no moving vehicle track on the WOMD lane map.

    The per-item lists (worst first where ordered):

    - ``lanes``: one row per converted WOMD lane: ``womd_id``, ``kind`` (``lane`` or ``connector``),
      ``sumo_lanes``, ``dev_max_m`` (largest distance either way between the WOMD centre line and
      its SUMO lanes), ``dev_mean_m`` (mean distance of the WOMD points to the SUMO lanes),
      ``womd_to_sumo_max_m`` and ``sumo_to_womd_max_m``; sorted by ``dev_max_m``, largest first.
    - ``links_lost``: each WOMD link no SUMO connection realises, with its reason.
    - ``tracks_unmatched``: each moving vehicle track that did not match a SUMO route, with its
      status (``unmatched``, or ``off_map`` where the WOMD lanes do not cover its path) and reason.
    - ``loss_counts``: what could not be represented, counted by reason: ``lanes_dropped``,
      ``links_lost`` and ``tracks`` (``off_map``, ``unmatched``).
    - ``track_routes``: track id -> the SUMO edges of its matched route (for the replay check);
      ``track_spans``: track id -> (first, last) log step its route explains.
    """

    scenario_id: str
    accepted: bool
    reasons: tuple[str, ...]
    num_womd_lanes: int
    num_lanes_converted: int
    lanes_dropped: tuple[dict[str, Any], ...]
    num_edges: int
    num_junctions: int
    num_traffic_lights: int
    lane_shape_dev_mean_m: float
    lane_shape_dev_max_m: float
    num_links: int
    num_links_preserved: int
    links_preserved_frac: float
    num_tracks: int
    num_tracks_matched: int
    tracks_matched_frac: float
    signal_program_source: str
    netconvert_options: tuple[str, ...]
    warnings: tuple[str, ...] = ()
    thresholds: Mapping[str, float] = field(default_factory=dict)
    num_tracks_off_map: int = 0
    lanes: tuple[dict[str, Any], ...] = ()
    links_lost: tuple[dict[str, Any], ...] = ()
    tracks_unmatched: tuple[dict[str, Any], ...] = ()
    track_routes: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    track_spans: Mapping[str, tuple[int, int]] = field(default_factory=dict)
    tiny_outline_junctions: tuple[str, ...] = ()
    loss_counts: Mapping[str, Mapping[str, int]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN -> None)."""
        return {name: json_ready(getattr(self, name)) for name in self.__dataclass_fields__}


@dataclass
class _SumoView:
    """What the metrics need from the ``.net.xml`` (WOMD frame)."""

    lane_shapes: dict[str, np.ndarray]  # SUMO lane id -> (P, 2) [m]
    lane_lengths: dict[str, float]
    lane_allows_cars: dict[str, bool]
    connections: dict[tuple[str, str], list[str]]  # (from lane id, to lane id) -> internal lane chain
    successors: dict[str, set[str]]  # normal edge id -> normal edge ids reachable by one connection
    internal_pair: dict[str, tuple[str, str]]  # internal lane id -> (from edge, to edge)
    num_edges: int
    node_ids: set[str]
    num_traffic_lights: int


def _allows_cars(element: Any) -> bool:
    allow, disallow = element.get("allow"), element.get("disallow")
    if allow is not None and not ({"passenger", "all"} & set(allow.split())):
        return False
    return not (disallow is not None and ({"passenger", "all"} & set(disallow.split())))


def read_net(net_path: str, frame: NetFrame) -> _SumoView:
    """Read what the metrics need from a ``.net.xml`` (internal lanes included) into a plain view.

    The file is read with ElementTree rather than sumolib's reader: the metrics need lanes,
    connections and junction ids only, and sumolib took a fifth of a conversion building its
    full object graph.
    """
    import xml.etree.ElementTree as ET

    shapes: dict[str, np.ndarray] = {}
    lengths: dict[str, float] = {}
    allows: dict[str, bool] = {}
    outgoing: dict[str, list[tuple[str, str, str]]] = {}  # from lane id -> (to edge, to lane id, via)
    normal_edges: list[str] = []
    node_ids: set[str] = set()
    lights: set[str] = set()
    try:
        for _, element in ET.iterparse(str(net_path), events=("end",)):
            tag = element.tag
            if tag == "lane":
                lane_id = element.get("id", "")
                points = [tuple(float(v) for v in point.split(",")[:2]) for point in element.get("shape", "").split()]
                shapes[lane_id] = frame.sumo_to_womd_xy(np.asarray(points, np.float64).reshape(-1, 2))
                lengths[lane_id] = float(element.get("length", "0"))
                allows[lane_id] = _allows_cars(element)
            elif tag == "edge":
                if element.get("function", "normal") == "normal":
                    normal_edges.append(element.get("id", ""))
                element.clear()
            elif tag == "connection":
                source = f"{element.get('from')}_{element.get('fromLane')}"
                target = element.get("to", "")
                outgoing.setdefault(source, []).append(
                    (target, f"{target}_{element.get('toLane')}", element.get("via", "")))
            elif tag == "junction":
                if element.get("type") != "internal":
                    node_ids.add(element.get("id", ""))
                element.clear()
            elif tag == "tlLogic":
                lights.add(element.get("id", ""))
                element.clear()
    except (ET.ParseError, ValueError) as error:
        raise ValueError(f"{net_path}: not a readable .net.xml: {error}") from None
    normal = set(normal_edges)
    connections: dict[tuple[str, str], list[str]] = {}
    successors: dict[str, set[str]] = {edge: set() for edge in normal_edges}
    internal_pair: dict[str, tuple[str, str]] = {}
    for source, targets in outgoing.items():
        from_edge = source.rsplit("_", 1)[0]
        if from_edge not in normal:
            continue
        for to_edge, to_lane, via in targets:
            if to_edge not in normal:
                continue
            successors[from_edge].add(to_edge)
            chain: list[str] = []
            while via and len(chain) < 8:
                chain.append(via)
                internal_pair[via] = (from_edge, to_edge)
                nxt = outgoing.get(via, [])
                via = nxt[0][2] if nxt else ""
            connections[(source, to_lane)] = chain
    return _SumoView(shapes, lengths, allows, connections, successors, internal_pair, len(normal_edges),
                     node_ids, len(lights))


def build_lane_map(scenario: Scenario, build: Mapping[str, Any], view: _SumoView) -> LaneMap:
    """WOMD lane -> SUMO lane refs (offsets from projecting the WOMD lane's first point)."""
    lanes = scenario.road_map.lane_by_id
    refs: dict[int, list[LaneRef]] = {}

    def ref(lane_id: str, point: np.ndarray) -> tuple[LaneRef, float]:
        shape = view.lane_shapes[lane_id]
        dist, s, _ = geometry.project(point[None], shape)
        scale = view.lane_lengths[lane_id] / max(geometry.polyline_length_m(shape), 1e-9)
        edge_id, index = lane_id.rsplit("_", 1)
        return LaneRef(edge_id, int(index), round(float(s[0]) * scale, 3)), float(dist[0])

    for womd_id, (edge_id, index) in build["lane_to_edge"].items():
        lane_id = f"{edge_id}_{index}"
        if lane_id in view.lane_shapes:
            refs[int(womd_id)] = [ref(lane_id, lanes[int(womd_id)].xy_m[0])[0]]
    for conn in build["connections"]:
        chain = view.connections.get((f"{conn['from_edge']}_{conn['from_lane']}",
                                      f"{conn['to_edge']}_{conn['to_lane']}"))
        if not chain:
            continue
        for womd_id in conn["path"][1:-1]:
            start = lanes[womd_id].xy_m[0]
            best = min((ref(lane_id, start) for lane_id in chain), key=lambda pair: pair[1])[0]
            if best not in refs.setdefault(womd_id, []):
                refs[womd_id].append(best)
    return LaneMap({k: tuple(v) for k, v in refs.items()})


def _chains(build: Mapping[str, Any], view: _SumoView) -> list[tuple[list[int], list[str]]]:
    """(WOMD path, SUMO internal lane chain) of every planned connection that netconvert built."""
    out = []
    for conn in build["connections"]:
        chain = view.connections.get((f"{conn['from_edge']}_{conn['from_lane']}",
                                      f"{conn['to_edge']}_{conn['to_lane']}"))
        if chain is not None:
            out.append((list(conn["path"]), list(chain)))
    return out


_SAME_SHAPE_M = 0.01  # [m] a SUMO lane whose points all lie this close to the WOMD lane's has its shape


def _vertex_gap_m(womd_xy: np.ndarray, sumo_xy: np.ndarray) -> float | None:
    """[m] largest distance between corresponding points of two polylines with equally many points
    (after dropping repeated WOMD points), else None. Every point of one polyline then lies within
    this distance of the other (each segment of one is within it of its counterpart)."""
    womd = geometry.dedupe_points(np.asarray(womd_xy)[:, :2])
    if len(womd) != len(sumo_xy):
        return None
    return float(np.max(np.linalg.norm(womd - sumo_xy, axis=1)))


def _lane_rows(scenario: Scenario, lane_map: LaneMap, build: Mapping[str, Any],
               view: _SumoView) -> tuple[list[dict[str, Any]], float, float]:
    """Per-lane deviations both ways, worst first, and the overall mean and max [m].

    WOMD -> SUMO: each WOMD centre line, resampled every 0.5 m, against the SUMO lanes it became
    (an ordinary lane's lane; a connector's internal lanes). SUMO -> WOMD: each SUMO lane,
    resampled likewise, against the WOMD lanes it stands for (an internal lane: the whole WOMD
    chain of its connection, from lane and to lane included, since its ends reach into them); an
    internal lane's figure counts for every connector of the chain, and for the from lane of a
    direct link between ordinary lanes. An ordinary lane whose SUMO lane has its WOMD points (within
    1 cm each) takes the largest point gap as its deviation both ways (an upper bound).
    """
    lanes = scenario.road_map.lane_by_id
    connectors = set(build["connector_ids"])
    internal_of: dict[int, set[str]] = {}
    back: dict[int, float] = {}
    for path, chain in _chains(build, view):
        inner = path[1:-1]
        for womd_id in inner:
            internal_of.setdefault(womd_id, set()).update(chain)
        if not chain:
            continue
        reference = [lanes[i].xy_m for i in path]
        points = np.concatenate([geometry.resample(view.lane_shapes[i], 0.5) for i in chain])
        worst = float(geometry.distance_to_polylines(points, reference).max())
        for womd_id in inner or path[:1]:
            back[womd_id] = max(back.get(womd_id, 0.0), worst)
    rows, forward_all = [], []
    for womd_id, refs in lane_map.womd_to_sumo.items():
        is_connector = womd_id in connectors
        sumo_lanes = sorted(internal_of.get(womd_id) or {r.lane_id for r in refs})
        shapes = [view.lane_shapes[i] for i in sumo_lanes]
        womd_xy = lanes[womd_id].xy_m
        same = None if is_connector or len(shapes) != 1 else _vertex_gap_m(womd_xy, shapes[0])
        if same is not None and same <= _SAME_SHAPE_M:
            # the SUMO lane has the WOMD lane's points: its largest point gap bounds both directions
            forward = np.full(len(geometry.resample(womd_xy, 0.5)), same)
            reverse = max(back.get(womd_id, 0.0), same)
        else:
            forward = geometry.distance_to_polylines(geometry.resample(womd_xy, 0.5), shapes)
            reverse = back.get(womd_id, 0.0)
            if not is_connector:
                points = np.concatenate([geometry.resample(shape, 0.5) for shape in shapes])
                reverse = max(reverse, float(geometry.distance_to_polylines(points, [womd_xy]).max()))
        forward_all.append(forward)
        rows.append({"womd_id": int(womd_id), "kind": "connector" if is_connector else "lane",
                     "sumo_lanes": sumo_lanes, "dev_max_m": round(max(float(forward.max()), reverse), 4),
                     "dev_mean_m": round(float(forward.mean()), 4),
                     "womd_to_sumo_max_m": round(float(forward.max()), 4), "sumo_to_womd_max_m": round(reverse, 4)})
    rows.sort(key=lambda row: (-row["dev_max_m"], row["womd_id"]))
    if not rows:
        return rows, math.nan, math.nan
    return rows, float(np.concatenate(forward_all).mean()), float(rows[0]["dev_max_m"])


def _links(build: Mapping[str, Any], view: _SumoView) -> tuple[int, int, list[dict[str, Any]]]:
    """(number of WOMD links, number realised by a SUMO connection, the lost ones with reasons)."""
    links = sorted({tuple(link) for link in build["links"]})
    realised: set[tuple[int, int]] = set()
    planned: set[tuple[int, int]] = set()
    for conn in build["connections"]:
        pairs = set(itertools.pairwise(conn["path"]))
        planned |= pairs
        key = (f"{conn['from_edge']}_{conn['from_lane']}", f"{conn['to_edge']}_{conn['to_lane']}")
        if key in view.connections:
            realised |= pairs
    for bridge in build.get("bridges", []):  # a -> b joined across dropped lanes: the links through them
        if (bridge[0], bridge[-1]) in realised:
            realised |= set(itertools.pairwise(bridge))
    dropped = {int(d["lane_id"]): d["reason"] for d in build["dropped"]}
    known = {(int(a), int(b)): reason for a, b, reason in build.get("link_losses", [])}
    lost = []
    for a, b in links:
        if (a, b) in realised:
            continue
        if a in dropped or b in dropped:
            which = a if a in dropped else b
            reason = f"lane {which} not converted: {dropped[which]}"
        elif (a, b) in known:
            reason = known[(a, b)]
        elif (a, b) in planned:
            reason = "netconvert did not build the planned connection"
        else:
            reason = "on no planned connection"
        lost.append({"from": a, "to": b, "reason": reason})
    return len(links), len(links) - len(lost), lost


def _match_tracks(scenario: Scenario, view: _SumoView, t: FidelityThresholds) -> list[TrackMatch]:
    return match_tracks(scenario, view.lane_shapes, view.lane_allows_cars, view.internal_pair,
                        view.successors, t)


def measure(scenario: Scenario, build: Mapping[str, Any], view: _SumoView, lane_map: LaneMap,
            thresholds: FidelityThresholds) -> FidelityReport:
    """The fidelity report of a built network (see the module docstring)."""
    lane_rows, dev_mean, dev_max = _lane_rows(scenario, lane_map, build, view)
    num_links, num_kept, lost_links = _links(build, view)
    matches = _match_tracks(scenario, view, thresholds)
    num_tracks = sum(m.status != "off_map" for m in matches)
    num_matched = sum(m.status == "matched" for m in matches)
    links_frac = num_kept / num_links if num_links else 1.0
    tracks_frac = num_matched / num_tracks if num_tracks else math.nan
    reasons = []
    if not len(lane_map):
        reasons.append("no WOMD lane became a SUMO lane")
    if not dev_mean <= thresholds.max_dev_mean_m:
        reasons.append(f"lane_shape_dev_mean_m {dev_mean:.3f} > {thresholds.max_dev_mean_m}")
    if not dev_max <= thresholds.max_dev_max_m:
        reasons.append(f"lane_shape_dev_max_m {dev_max:.3f} > {thresholds.max_dev_max_m}")
    if links_frac < thresholds.min_links_preserved_frac:
        reasons.append(f"links_preserved_frac {links_frac:.3f} < {thresholds.min_links_preserved_frac}")
    if num_tracks and tracks_frac < thresholds.min_tracks_matched_frac:
        reasons.append(f"tracks_matched_frac {tracks_frac:.3f} < {thresholds.min_tracks_matched_frac}")
    junctions = [j for j in build["junction_ids"] if j in view.node_ids]
    return FidelityReport(
        scenario_id=scenario.scenario_id, accepted=not reasons, reasons=tuple(reasons),
        num_womd_lanes=len(scenario.road_map.lanes), num_lanes_converted=len(lane_map),
        lanes_dropped=tuple(build["dropped"]), num_edges=view.num_edges, num_junctions=len(junctions),
        num_traffic_lights=view.num_traffic_lights, lane_shape_dev_mean_m=dev_mean,
        lane_shape_dev_max_m=dev_max, num_links=num_links, num_links_preserved=num_kept,
        links_preserved_frac=links_frac, num_tracks=num_tracks, num_tracks_matched=num_matched,
        tracks_matched_frac=tracks_frac, signal_program_source=build["signal_program_source"],
        netconvert_options=tuple(build["netconvert_options"]), warnings=tuple(build["warnings"]),
        thresholds={k: getattr(thresholds, k) for k in thresholds.__dataclass_fields__},
        num_tracks_off_map=sum(m.status == "off_map" for m in matches), lanes=tuple(lane_rows),
        links_lost=tuple(lost_links),
        tracks_unmatched=tuple(m.to_dict() for m in matches if m.status != "matched"),
        track_routes={str(m.track_id): m.route for m in matches if m.status == "matched"},
        track_spans={str(m.track_id): (m.first_step, m.last_step) for m in matches if m.status == "matched"},
        tiny_outline_junctions=tuple(build.get("tiny_outline_junctions", ())),
        loss_counts=_loss_counts(build, lost_links, matches))


def _reason_kind(reason: str) -> str:
    """The kind of a reason, for counting: its text up to the first colon or bracket, digits dropped."""
    head = re.split(r"[:(]", reason, maxsplit=1)[0]
    return re.sub(r"\s+", " ", re.sub(r"-?\d+(\.\d+)?", "N", head)).strip()


def _loss_counts(build: Mapping[str, Any], lost_links: list[dict[str, Any]],
                 matches: list[TrackMatch]) -> dict[str, dict[str, int]]:
    counts: dict[str, dict[str, int]] = {"lanes_dropped": {}, "links_lost": {}, "tracks": {}}
    for drop in build["dropped"]:
        key = _reason_kind(drop["reason"])
        counts["lanes_dropped"][key] = counts["lanes_dropped"].get(key, 0) + 1
    for link in lost_links:
        reason = link["reason"]
        key = reason.split(": ", 1)[1] if reason.startswith("lane ") and ": " in reason else reason
        key = _reason_kind(key)
        counts["links_lost"][key] = counts["links_lost"].get(key, 0) + 1
    for m in matches:
        if m.status != "matched":
            counts["tracks"][m.status] = counts["tracks"].get(m.status, 0) + 1
    return counts


def empty_report(scenario: Scenario, build: Mapping[str, Any], reason: str,
                 thresholds: FidelityThresholds) -> FidelityReport:
    """The report of a map that yields no network at all (rejected, nothing built)."""
    num_links = len(build["links"])
    return FidelityReport(
        scenario_id=scenario.scenario_id, accepted=False, reasons=(reason,),
        num_womd_lanes=len(scenario.road_map.lanes), num_lanes_converted=0,
        lanes_dropped=tuple(build["dropped"]), num_edges=0, num_junctions=0, num_traffic_lights=0,
        lane_shape_dev_mean_m=math.nan, lane_shape_dev_max_m=math.nan, num_links=num_links,
        num_links_preserved=0, links_preserved_frac=0.0 if num_links else 1.0, num_tracks=0,
        num_tracks_matched=0, tracks_matched_frac=math.nan,
        signal_program_source=build["signal_program_source"],
        netconvert_options=tuple(build["netconvert_options"]), warnings=tuple(build["warnings"]),
        thresholds={k: getattr(thresholds, k) for k in thresholds.__dataclass_fields__},
        links_lost=tuple({"from": int(x), "to": int(y), "reason": "the map has no lane SUMO can use"}
                         for x, y in build["links"]),
        loss_counts=_loss_counts(build, [], []))
