"""A second WOMD decoder, built on the ``protobuf`` package (upb), as a reference for ``scenarios.womd``.

``womd_scenario.proto`` (beside this file) describes the Scenario messages from
../shared/womd/SCHEMA.md. There is no ``protoc`` here: ``load_messages`` reads that file with a
small parser of the proto2 subset it uses (messages, nested enums, ``optional``/``repeated``
fields, ``oneof``, ``reserved``, ``[packed = true]``) into a ``FileDescriptorProto`` and builds
the message classes from it. ``decode_scenario_pb`` parses a record with those classes and makes
the same ``Scenario`` the project's reader makes (``scenarios.womd.decode_scenario``), field for
field, so tests can compare the two and the reader benchmark can time both.

``protobuf`` is imported here only, lazily; it is a development dependency (``pip install
riskmap[dev]``).
"""

from __future__ import annotations

import functools
import re
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.model import (
    BoundarySegment,
    Crosswalk,
    Driveway,
    Lane,
    LaneNeighbor,
    Occluder,
    RoadEdge,
    RoadLine,
    RoadMap,
    Scenario,
    SpeedBump,
    StopSign,
    Tracks,
    TrafficSignals,
)

PROTO_PATH = Path(__file__).with_name("womd_scenario.proto")
_SCALARS = {"double": 1, "float": 2, "int64": 3, "uint64": 4, "int32": 5, "bool": 8, "string": 9,
            "bytes": 12, "uint32": 13, "sint32": 17, "sint64": 18}  # FieldDescriptorProto.Type
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_.]*|-?\d+|\"[^\"]*\"|[{}=;\[\]]")


def _tokens(text: str) -> list[str]:
    text = re.sub(r"//[^\n]*", "", text)
    return _TOKEN.findall(text)


def _parse(text: str) -> Any:
    """The proto2 subset of ``womd_scenario.proto`` -> ``FileDescriptorProto``."""
    from google.protobuf import descriptor_pb2

    tokens = _tokens(text)
    pos = 0
    file = descriptor_pb2.FileDescriptorProto(name=PROTO_PATH.name, syntax="proto2")

    def take(expected: str | None = None) -> str:
        nonlocal pos
        token = tokens[pos]
        if expected is not None and token != expected:
            raise ValueError(f"{PROTO_PATH.name}: expected {expected!r}, found {token!r} (token {pos})")
        pos += 1
        return token

    def enum_body(enum: Any) -> None:
        take("{")
        while tokens[pos] != "}":
            name = take()
            take("=")
            enum.value.add(name=name, number=int(take()))
            take(";")
        take("}")

    def field(message: Any, label: str | None, oneof_index: int | None) -> None:
        type_name = take()
        name = take()
        take("=")
        number = int(take())
        packed = False
        if tokens[pos] == "[":
            take("[")
            option = take()
            take("=")
            packed = option == "packed" and take() == "true"
            take("]")
        take(";")
        labels = {"optional": 1, "required": 2, "repeated": 3}
        f = message.field.add(name=name, number=number, label=labels[label or "optional"])
        if type_name in _SCALARS:
            f.type = _SCALARS[type_name]
        else:
            f.type_name = type_name  # resolved after parsing (message or enum)
        if packed:
            f.options.packed = True
        if oneof_index is not None:
            f.oneof_index = oneof_index

    def message_body(message: Any) -> None:
        take("{")
        while tokens[pos] != "}":
            token = tokens[pos]
            if token == "message":
                take()
                message_body(message.nested_type.add(name=take()))
            elif token == "enum":
                take()
                enum_body(message.enum_type.add(name=take()))
            elif token == "reserved":
                take()
                number = int(take())
                message.reserved_range.add(start=number, end=number + 1)
                take(";")
            elif token == "oneof":
                take()
                index = len(message.oneof_decl)
                message.oneof_decl.add(name=take())
                take("{")
                while tokens[pos] != "}":
                    field(message, None, index)
                take("}")
            elif token in ("optional", "required", "repeated"):
                field(message, take(), None)
            else:
                raise ValueError(f"{PROTO_PATH.name}: unexpected {token!r} in message {message.name}")
        take("}")

    while pos < len(tokens):
        token = take()
        if token == "syntax":
            take("=")
            take()
            take(";")
        elif token == "package":
            file.package = take()
            take(";")
        elif token == "message":
            message_body(file.message_type.add(name=take()))
        elif token == "enum":
            enum_body(file.enum_type.add(name=take()))
        else:
            raise ValueError(f"{PROTO_PATH.name}: unexpected {token!r} at top level")
    _resolve(file)
    return file


def _resolve(file: Any) -> None:
    """Fully qualified type names for message and enum fields (proto scoping: innermost first)."""
    messages: set[str] = set()
    enums: set[str] = set()

    def collect(scope: str, message: Any) -> None:
        full = f"{scope}.{message.name}"
        messages.add(full)
        for enum in message.enum_type:
            enums.add(f"{full}.{enum.name}")
        for nested in message.nested_type:
            collect(full, nested)

    root = f".{file.package}"
    for message in file.message_type:
        collect(root, message)
    enums.update(f"{root}.{e.name}" for e in file.enum_type)

    def fix(scope: str, message: Any) -> None:
        full = f"{scope}.{message.name}"
        for f in message.field:
            if not f.type_name:
                continue
            parts = full.split(".")
            for depth in range(len(parts), 0, -1):
                candidate = ".".join([*parts[:depth], f.type_name])
                if candidate in messages or candidate in enums:
                    f.type_name = candidate
                    f.type = 11 if candidate in messages else 14  # TYPE_MESSAGE / TYPE_ENUM
                    break
            else:
                raise ValueError(f"{PROTO_PATH.name}: unknown type {f.type_name} in {full}")
        for nested in message.nested_type:
            fix(full, nested)

    for message in file.message_type:
        fix(root, message)


@functools.lru_cache(maxsize=1)
def load_messages() -> dict[str, Any]:
    """Message name -> generated class, from ``womd_scenario.proto``."""
    from google.protobuf import descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    file = pool.AddSerializedFile(_parse(PROTO_PATH.read_text()).SerializeToString())
    return {name: message_factory.GetMessageClass(desc) for name, desc in file.message_types_by_name.items()}


def _points(points: Any) -> np.ndarray:
    """(P, 3) float64 of repeated MapPoint."""
    return np.array([(p.x, p.y, p.z) for p in points], dtype=np.float64).reshape(-1, 3)


def _boundary(b: Any) -> BoundarySegment:
    return BoundarySegment(b.lane_start_index, b.lane_end_index, b.boundary_feature_id, b.boundary_type)


def _neighbor(n: Any) -> LaneNeighbor:
    return LaneNeighbor(n.feature_id, n.self_start_index, n.self_end_index, n.neighbor_start_index,
                        n.neighbor_end_index, tuple(_boundary(b) for b in n.boundaries))


def _tracks(message: Any, num_steps: int) -> Tracks:
    if not len(message.tracks):
        return Tracks.empty(num_steps)
    rows = []
    for index, track in enumerate(message.tracks):
        if len(track.states) != num_steps:
            raise ValueError(f"track {track.id} (index {index}) has {len(track.states)} states, "
                             f"the scenario has {num_steps} timestamps")
        rows += [(s.center_x, s.center_y, s.center_z, s.length, s.width, s.height, s.heading, s.velocity_x,
                  s.velocity_y, s.valid) for s in track.states]
    values = np.array(rows, dtype=np.float64).reshape(len(message.tracks), num_steps, 10)  # (A, T, 10)
    return Tracks(ids=np.array([t.id for t in message.tracks], np.int64),
                  object_type=np.array([t.object_type for t in message.tracks], np.int64),
                  xy_m=values[..., 0:2], z_m=values[..., 2], length_m=values[..., 3], width_m=values[..., 4],
                  height_m=values[..., 5], yaw_rad=values[..., 6], vel_mps=values[..., 7:9],
                  valid=values[..., 9] != 0)


def _signals(message: Any, num_steps: int) -> TrafficSignals:
    if not len(message.dynamic_map_states):
        return TrafficSignals.empty(num_steps)
    if len(message.dynamic_map_states) > num_steps:
        raise ValueError(f"{len(message.dynamic_map_states)} dynamic_map_states for {num_steps} timestamps")
    columns: dict[int, int] = {}
    stops: list[tuple[float, float, float]] = []
    entries = []
    for step, dynamic in enumerate(message.dynamic_map_states):
        for state in dynamic.lane_states:
            if state.lane not in columns:
                columns[state.lane] = len(columns)
                p = state.stop_point
                stops.append((p.x, p.y, p.z))
            entries.append((step, columns[state.lane], state.state))
    values = np.zeros((num_steps, len(columns)), np.int64)
    reported = np.zeros((num_steps, len(columns)), bool)
    for step, column, state in entries:
        values[step, column] = state
        reported[step, column] = True
    return TrafficSignals(lane_ids=np.array(list(columns), np.int64), state=values, reported=reported,
                          stop_point_m=np.array(stops, np.float64).reshape(-1, 3))


def decode_scenario_pb(data: bytes) -> Scenario:
    """Serialized WOMD ``Scenario`` -> ``Scenario``, through protobuf (see the module docstring).

    Raises:
        ValueError: bytes protobuf cannot parse (``google.protobuf.message.DecodeError`` is one),
            or content the model refuses.
    """
    scenario_class = load_messages()["Scenario"]
    message = scenario_class()
    message.ParseFromString(data)
    if not message.HasField("scenario_id"):
        raise ValueError("no scenario_id (field 5): not a WOMD Scenario record")
    timestamps = list(message.timestamps_seconds)
    num_steps = len(timestamps) if timestamps else (len(message.tracks[0].states) if len(message.tracks) else 0)
    parts: dict[str, list[Any]] = {name: [] for name in ("lanes", "road_lines", "road_edges", "stop_signs",
                                                         "crosswalks", "speed_bumps", "driveways", "occluders")}
    polygon_kinds = {"crosswalk": ("crosswalks", Crosswalk), "speed_bump": ("speed_bumps", SpeedBump),
                     "driveway": ("driveways", Driveway)}
    for feature in message.map_features:
        kind = feature.WhichOneof("feature_data")
        if kind == "lane":
            lane = feature.lane
            parts["lanes"].append(Lane(
                id=feature.id, xyz_m=_points(lane.polyline), lane_type=lane.type,
                speed_limit_mph=lane.speed_limit_mph, interpolating=lane.interpolating,
                entry_lanes=np.array(lane.entry_lanes, np.int64), exit_lanes=np.array(lane.exit_lanes, np.int64),
                left_neighbors=tuple(_neighbor(n) for n in lane.left_neighbors),
                right_neighbors=tuple(_neighbor(n) for n in lane.right_neighbors),
                left_boundaries=tuple(_boundary(b) for b in lane.left_boundaries),
                right_boundaries=tuple(_boundary(b) for b in lane.right_boundaries)))
        elif kind == "road_line":
            parts["road_lines"].append(RoadLine(feature.id, _points(feature.road_line.polyline),
                                                feature.road_line.type))
        elif kind == "road_edge":
            parts["road_edges"].append(RoadEdge(feature.id, _points(feature.road_edge.polyline),
                                                feature.road_edge.type))
        elif kind == "stop_sign":
            p = feature.stop_sign.position
            parts["stop_signs"].append(StopSign(feature.id, np.array(feature.stop_sign.lane, np.int64),
                                                np.array([p.x, p.y, p.z])))
        elif kind in polygon_kinds:
            name, cls = polygon_kinds[kind]
            parts[name].append(cls(feature.id, _points(getattr(feature, kind).polygon)))
    metadata = ""
    if message.HasField("riskmap_extension"):
        extension = message.riskmap_extension
        metadata = extension.metadata_json
        for occluder in extension.occluders:
            parts["occluders"].append(Occluder(
                id=occluder.id, polygon_m=_points(occluder.polygon)[:, :2],
                height_m=occluder.height_m if occluder.HasField("height_m") else 10.0,
                kind=occluder.kind if occluder.HasField("kind") else "building"))
    predictions = np.array([(p.track_index, p.difficulty) for p in message.tracks_to_predict],
                           np.int64).reshape(-1, 2)
    return Scenario(
        scenario_id=message.scenario_id, timestamps_s=np.array(timestamps, np.float64),
        current_index=message.current_time_index if message.HasField("current_time_index") else 0,
        tracks=_tracks(message, num_steps),
        sdc_index=message.sdc_track_index if message.HasField("sdc_track_index") else -1,
        road_map=RoadMap(**{name: tuple(values) for name, values in parts.items()}),
        signals=_signals(message, num_steps),
        tracks_to_predict=predictions[:, 0], prediction_difficulty=predictions[:, 1],
        objects_of_interest=np.array(message.objects_of_interest, np.int64), metadata_json=metadata)
