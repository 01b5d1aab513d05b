"""WOMD ``Scenario`` protobuf <-> ``Scenario``, written from ../shared/womd/SCHEMA.md (no TensorFlow).

The decoder reads the protobuf wire format directly. The two messages that make up most of a
record's bytes, ``ObjectState`` and ``MapPoint``, are decoded in bulk with numpy when they have the
regular layout that every writer we know produces, and field by field otherwise. Packed and
unpacked repeated scalars both decode; unknown fields are skipped.

Extension: static occluders and scene metadata, which WOMD does not have, travel in Scenario field
``EXTENSION_FIELD`` (1000), a ``RiskmapExtension`` message that standard readers skip as unknown::

    message RiskmapExtension {
      repeated Occluder occluders = 1;
      optional string metadata_json = 2;
    }
    message Occluder {
      optional int64 id = 1;
      repeated MapPoint polygon = 2;   // z unused
      optional double height_m = 3;
      optional string kind = 4;
    }
"""

from __future__ import annotations

import os
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scenarios import tfrecord
from scenarios.limits import DEFAULT_LIMITS, SceneLimitError, SceneLimits, check_counts, check_limits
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

EXTENSION_FIELD = 1000

_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5
_DOUBLE = struct.Struct("<d")
_FLOAT = struct.Struct("<f")


class DecodeError(ValueError):
    """Bytes that do not decode as a WOMD Scenario; the message says which field and why."""


# --------------------------------------------------------------------------------------------
# Wire-level reading
# --------------------------------------------------------------------------------------------


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    b = buf[pos]
    if b < 0x80:
        return b, pos + 1
    result = b & 0x7F
    shift = 7
    pos += 1
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise DecodeError(f"varint longer than 10 bytes at offset {pos}")


def _signed(value: int) -> int:
    return value - (1 << 64) if value >= 1 << 63 else value


Field = tuple[int, int, int, int]  # (field number, wire type, value or start, end)


def _fields(buf: bytes, pos: int, end: int) -> list[Field]:
    """All fields of the message in ``buf[pos:end]``; varints hold their value in slot 2."""
    out: list[Field] = []
    append = out.append
    while pos < end:
        tag, pos = _varint(buf, pos)
        number, wire = tag >> 3, tag & 7
        if wire == _VARINT:
            value, pos = _varint(buf, pos)
            append((number, wire, value, 0))
        elif wire == _LEN:
            length, pos = _varint(buf, pos)
            append((number, wire, pos, pos + length))
            pos += length
        elif wire == _I64:
            append((number, wire, pos, pos + 8))
            pos += 8
        elif wire == _I32:
            append((number, wire, pos, pos + 4))
            pos += 4
        else:
            raise DecodeError(f"unsupported wire type {wire} for field {number} at offset {pos}")
        if number == 0:
            raise DecodeError(f"field number 0 at offset {pos}")
    if pos != end:
        raise DecodeError(f"message overruns its length by {pos - end} bytes")
    return out


def _expect(f: Field, wire: int, message: str, name: str) -> None:
    if f[1] != wire:
        raise DecodeError(f"{message}.{name} (field {f[0]}) has wire type {f[1]}, expected {wire}")


def _double(buf: bytes, f: Field, message: str, name: str) -> float:
    _expect(f, _I64, message, name)
    return _DOUBLE.unpack_from(buf, f[2])[0]


def _float(buf: bytes, f: Field, message: str, name: str) -> float:
    _expect(f, _I32, message, name)
    return _FLOAT.unpack_from(buf, f[2])[0]


def _int(f: Field, message: str, name: str) -> int:
    _expect(f, _VARINT, message, name)
    return _signed(f[2])


def _string(buf: bytes, f: Field, message: str, name: str) -> str:
    _expect(f, _LEN, message, name)
    try:
        return bytes(buf[f[2]:f[3]]).decode("utf-8")
    except UnicodeDecodeError as error:
        raise DecodeError(f"{message}.{name} is not UTF-8: {error}") from None


def _repeated_ints(buf: bytes, fs: Iterable[Field], message: str, name: str) -> list[int]:
    """A repeated integer field, packed (one LEN field) or unpacked (a tag per value)."""
    values: list[int] = []
    for f in fs:
        if f[1] == _VARINT:
            values.append(_signed(f[2]))
        elif f[1] == _LEN:
            pos, end = f[2], f[3]
            while pos < end:
                value, pos = _varint(buf, pos)
                values.append(_signed(value))
            if pos != end:
                raise DecodeError(f"{message}.{name}: packed varints overrun their length")
        else:
            raise DecodeError(f"{message}.{name} (field {f[0]}) has wire type {f[1]}")
    return values


def _repeated_doubles(buf: bytes, fs: Iterable[Field], message: str, name: str) -> list[float]:
    values: list[float] = []
    for f in fs:
        if f[1] == _I64:
            values.append(_DOUBLE.unpack_from(buf, f[2])[0])
        elif f[1] == _LEN:
            length = f[3] - f[2]
            if length % 8:
                raise DecodeError(f"{message}.{name}: packed doubles of {length} bytes, "
                                  "not a multiple of 8")
            values += np.frombuffer(buf, "<f8", length // 8, f[2]).tolist()
        else:
            raise DecodeError(f"{message}.{name} (field {f[0]}) has wire type {f[1]}")
    return values


def _group(fs: list[Field]) -> dict[int, list[Field]]:
    grouped: dict[int, list[Field]] = {}
    for f in fs:
        grouped.setdefault(f[0], []).append(f)
    return grouped


# MapPoint {x=1 double, y=2 double, z=3 double} in the layout every writer produces:
# 09 <x:8> 11 <y:8> 19 <z:8>, i.e. 27 bytes, and 29 with the enclosing tag and length byte.
_POINT_SIZE = 27
_POINT_VALUE_COLUMNS = np.r_[3:11, 12:20, 21:29]


_XYZ = struct.Struct("<xdxdxd")


def _point_generic(buf: bytes, start: int, end: int, message: str) -> tuple[float, float, float]:
    if end - start == _POINT_SIZE and buf[start] == 0x09 and buf[start + 9] == 0x11 \
            and buf[start + 18] == 0x19:
        return _XYZ.unpack_from(buf, start)
    xyz = [0.0, 0.0, 0.0]
    for f in _fields(buf, start, end):
        if 1 <= f[0] <= 3:
            xyz[f[0] - 1] = _double(buf, f, message, "xyz"[f[0] - 1])
    return xyz[0], xyz[1], xyz[2]


_RUN_STRIDE = _POINT_SIZE + 2  # [bytes] tag + length byte + MapPoint


class _PointBatch:
    """MapPoints of a whole record, decoded in one numpy gather after the scan.

    ``scan`` hops over runs of regular-layout points (a tag and a length byte of 27 every 29
    bytes) and returns placeholders; ``resolve`` then decodes every run at once, checking each
    point's inner tags and falling back to field-by-field decoding where they differ.
    """

    def __init__(self, buf: bytes, arr: np.ndarray) -> None:
        self.buf, self.arr = buf, arr
        self.run_starts: list[int] = []
        self.run_counts: list[int] = []
        self.runs: list[np.ndarray] = []

    def scan(self, pos: int, end: int, point_field: int, message: str) -> tuple[list[Field], list[Any]]:
        """Fields of a message other than ``point_field``, and its points as placeholders."""
        buf = self.buf
        tag = (point_field << 3) | _LEN
        tag_byte, size_byte = bytes([tag]), bytes([_POINT_SIZE])
        pieces: list[Any] = []  # int: index of a run; ndarray: (1, 3) point decoded here
        others: list[Field] = []
        while pos < end:
            if buf[pos] == tag and buf[pos + 1] == _POINT_SIZE:
                start = pos
                # Count the run in C: every 29th byte from here is a tag, the byte after it a length.
                tags = buf[pos:end:_RUN_STRIDE]
                sizes = buf[pos + 1:end:_RUN_STRIDE]
                run = min(len(tags) - len(tags.lstrip(tag_byte)), len(sizes) - len(sizes.lstrip(size_byte)),
                          (end - pos) // _RUN_STRIDE)
                pos += run * _RUN_STRIDE
                if pos > start:
                    pieces.append(len(self.run_starts))
                    self.run_starts.append(start)
                    self.run_counts.append((pos - start) // _RUN_STRIDE)
                    continue
            start = pos
            tag_value, pos = _varint(buf, pos)
            number, wire = tag_value >> 3, tag_value & 7
            if wire == _LEN:
                length, pos = _varint(buf, pos)
                if number == point_field:
                    pieces.append(np.array([_point_generic(buf, pos, pos + length, message)]))
                else:
                    others.append((number, wire, pos, pos + length))
                pos += length
            else:
                pos = _skip(buf, start)
                others += _fields(buf, start, pos)
        if pos != end:
            raise DecodeError(f"{message}: message overruns its length")
        return others, pieces

    def resolve(self) -> None:
        if not self.run_starts:
            return
        counts = np.asarray(self.run_counts)
        first = np.repeat(np.asarray(self.run_starts) - np.cumsum(counts) * _RUN_STRIDE
                          + counts * _RUN_STRIDE, counts)
        starts = first + np.arange(counts.sum()) * _RUN_STRIDE  # (P,) offset of each point's tag
        rows = self.arr[starts[:, None] + np.arange(_RUN_STRIDE)]  # (P, 29) uint8
        values = np.ascontiguousarray(rows[:, _POINT_VALUE_COLUMNS]).view("<f8").reshape(-1, 3)
        irregular = ~((rows[:, 2] == 0x09) & (rows[:, 11] == 0x11) & (rows[:, 20] == 0x19))
        for i in np.flatnonzero(irregular):
            values[i] = _point_generic(self.buf, int(starts[i]) + 2, int(starts[i]) + _RUN_STRIDE,
                                       "MapPoint")
        self.runs = np.split(values, np.cumsum(counts)[:-1])

    def points(self, pieces: list[Any]) -> np.ndarray:
        """(P, 3) float64 [m] of a scanned message, after ``resolve``."""
        chunks = [self.runs[p] if isinstance(p, int) else p for p in pieces]
        if not chunks:
            return np.zeros((0, 3))
        return chunks[0] if len(chunks) == 1 else np.concatenate(chunks)


def _skip(buf: bytes, pos: int) -> int:
    """Offset just after the (non-LEN) field starting at ``pos``."""
    tag, pos = _varint(buf, pos)
    wire = tag & 7
    if wire == _VARINT:
        return _varint(buf, pos)[1]
    if wire == _I64:
        return pos + 8
    if wire == _I32:
        return pos + 4
    if wire == _LEN:
        length, pos = _varint(buf, pos)
        return pos + length
    raise DecodeError(f"unsupported wire type {wire} at offset {pos}")


# --------------------------------------------------------------------------------------------
# Tracks: ObjectState in bulk
# --------------------------------------------------------------------------------------------

# ObjectState with all ten fields in number order: 59 bytes.
# 11 x:8 | 19 y:8 | 21 z:8 | 2d len:4 | 35 wid:4 | 3d hgt:4 | 45 yaw:4 | 4d vx:4 | 55 vy:4 | 58 valid
_STATE_SIZE = 59
_STATE_TAGS = {0: 0x11, 9: 0x19, 18: 0x21, 27: 0x2D, 32: 0x35, 37: 0x3D, 42: 0x45, 47: 0x4D,
               52: 0x55, 57: 0x58}
_STATE_DTYPE = np.dtype([("t_x", "u1"), ("x", "<f8"), ("t_y", "u1"), ("y", "<f8"),
                         ("t_z", "u1"), ("z", "<f8"), ("t_length", "u1"), ("length", "<f4"),
                         ("t_width", "u1"), ("width", "<f4"), ("t_height", "u1"), ("height", "<f4"),
                         ("t_heading", "u1"), ("heading", "<f4"), ("t_vx", "u1"), ("vx", "<f4"),
                         ("t_vy", "u1"), ("vy", "<f4"), ("t_valid", "u1"), ("valid", "u1")])
assert _STATE_DTYPE.itemsize == _STATE_SIZE
_STATE_FIELDS = ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy", "valid")


def _state_generic(buf: bytes, start: int, end: int) -> tuple[float, ...]:
    values = [0.0] * 10
    for f in _fields(buf, start, end):
        number = f[0]
        if 2 <= number <= 4:
            values[number - 2] = _double(buf, f, "ObjectState", _STATE_FIELDS[number - 2])
        elif 5 <= number <= 10:
            values[number - 2] = _float(buf, f, "ObjectState", _STATE_FIELDS[number - 2])
        elif number == 11:
            values[9] = float(_int(f, "ObjectState", "valid") != 0)
    return tuple(values)


def _decode_states(buf: bytes, arr: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """ObjectStates at [start, end) -> (n, 10) float64 in ``_STATE_FIELDS`` order."""
    out = np.zeros((starts.shape[0], 10))
    lengths = ends - starts
    candidates = np.flatnonzero(lengths == _STATE_SIZE)
    regular = np.zeros(starts.shape[0], bool)
    if candidates.size:
        rows = arr[starts[candidates, None] + np.arange(_STATE_SIZE)]  # (n, 59) uint8
        ok = np.ones(candidates.size, bool)
        for column, tag in _STATE_TAGS.items():
            ok &= rows[:, column] == tag
        ok &= rows[:, 58] <= 1
        states = np.ascontiguousarray(rows[ok]).view(_STATE_DTYPE).reshape(-1)
        chosen = candidates[ok]
        for i, name in enumerate(_STATE_FIELDS):
            out[chosen, i] = states[name]
        regular[chosen] = True
    # Invalid states in real shards: only center_z and valid=false, 21 <z:8> 58 00.
    short = np.flatnonzero(~regular & (lengths == 11))
    if short.size:
        rows = arr[starts[short, None] + np.arange(11)]  # (n, 11) uint8
        ok = (rows[:, 0] == 0x21) & (rows[:, 9] == 0x58) & (rows[:, 10] <= 1)
        chosen = short[ok]
        out[chosen, 2] = np.ascontiguousarray(rows[ok, 1:9]).view("<f8").reshape(-1)
        out[chosen, 9] = rows[ok, 10]
        regular[chosen] = True
    for i in np.flatnonzero(~regular):
        out[i] = _state_generic(buf, int(starts[i]), int(ends[i]))
    return out


def _decode_tracks(buf: bytes, arr: np.ndarray, track_fields: list[Field],
                   num_steps: int | None) -> Tracks:
    ids, types, state_ranges = [], [], []
    for index, tf in enumerate(track_fields):
        _expect(tf, _LEN, "Scenario", "tracks")
        track_id, object_type, ranges = 0, 0, []
        pos, end = tf[2], tf[3]
        while pos < end:
            if buf[pos] == 0x1A and buf[pos + 1] < 0x80:  # states (field 3), short length: hop
                ranges.append((pos + 2, pos + 2 + buf[pos + 1]))
                pos += 2 + buf[pos + 1]
                continue
            start = pos
            pos = _skip(buf, pos)
            for f in _fields(buf, start, pos):
                if f[0] == 1:
                    track_id = _int(f, "Track", "id")
                elif f[0] == 2:
                    object_type = _int(f, "Track", "object_type")
                elif f[0] == 3:
                    _expect(f, _LEN, "Track", "states")
                    ranges.append((f[2], f[3]))
        if pos != end:
            raise DecodeError(f"track (index {index}) overruns its length")
        if num_steps is None:
            num_steps = len(ranges)
        if len(ranges) != num_steps:
            raise DecodeError(f"track {track_id} (index {index}) has {len(ranges)} states, "
                              f"the scenario has {num_steps} timestamps")
        ids.append(track_id)
        types.append(object_type)
        state_ranges += ranges
    steps = num_steps or 0
    num_agents = len(ids)
    if num_agents == 0:
        return Tracks.empty(steps)
    bounds = np.asarray(state_ranges, np.int64).reshape(-1, 2)
    values = _decode_states(buf, arr, bounds[:, 0], bounds[:, 1]).reshape(num_agents, steps, 10)
    return Tracks(ids=np.asarray(ids, np.int64), object_type=np.asarray(types, np.int64),
                  xy_m=values[..., 0:2], z_m=values[..., 2], length_m=values[..., 3],
                  width_m=values[..., 4], height_m=values[..., 5], yaw_rad=values[..., 6],
                  vel_mps=values[..., 7:9], valid=values[..., 9] != 0)


# --------------------------------------------------------------------------------------------
# Map features
# --------------------------------------------------------------------------------------------


def _varint_only(buf: bytes, pos: int, end: int) -> dict[int, int] | None:
    """Field number -> value of a message made only of one-byte-tag varint fields, else None."""
    values: dict[int, int] = {}
    while pos < end:
        tag = buf[pos]
        if tag & 7 or tag >= 0x80:
            return None
        values[tag >> 3], pos = _varint(buf, pos + 1)
    return values if pos == end else None


def _boundary(buf: bytes, f: Field, message: str) -> BoundarySegment:
    _expect(f, _LEN, message, "boundaries")
    fast = _varint_only(buf, f[2], f[3])
    if fast is not None:
        return BoundarySegment(_signed(fast.get(1, 0)), _signed(fast.get(2, 0)), _signed(fast.get(3, 0)),
                               _signed(fast.get(4, 0)))
    values = {1: 0, 2: 0, 3: 0, 4: 0}
    for number, wire, value, _ in _fields(buf, f[2], f[3]):
        if number in values:
            if wire != _VARINT:
                raise DecodeError(f"BoundarySegment field {number} has wire type {wire}, expected 0")
            values[number] = _signed(value)
    return BoundarySegment(values[1], values[2], values[3], values[4])


def _neighbor(buf: bytes, f: Field) -> LaneNeighbor:
    _expect(f, _LEN, "LaneCenter", "neighbors")
    values = {1: 0, 2: 0, 3: 0, 4: 0, 5: 0}
    boundaries = []
    # Fast path: one-byte varint tags for fields 1-5 and one-byte-length boundaries (field 6).
    pos, end = f[2], f[3]
    while pos < end:
        tag = buf[pos]
        if tag in (0x08, 0x10, 0x18, 0x20, 0x28):
            values[tag >> 3], pos = _varint(buf, pos + 1)
        elif tag == 0x32 and buf[pos + 1] < 0x80:
            start = pos + 2
            pos = start + buf[pos + 1]
            boundaries.append(_boundary(buf, (6, _LEN, start, pos), "LaneNeighbor"))
        else:
            break
    if pos == end:
        return LaneNeighbor(*(_signed(values[k]) for k in range(1, 6)), tuple(boundaries))
    values = {1: 0, 2: 0, 3: 0, 4: 0, 5: 0}
    boundaries = []
    for g in _fields(buf, f[2], f[3]):
        if g[0] in values:
            if g[1] != _VARINT:
                raise DecodeError(f"LaneNeighbor field {g[0]} has wire type {g[1]}, expected 0")
            values[g[0]] = _signed(g[2])
        elif g[0] == 6:
            boundaries.append(_boundary(buf, g, "LaneNeighbor"))
    return LaneNeighbor(values[1], values[2], values[3], values[4], values[5], tuple(boundaries))


Builder = Callable[[], Any]


def _lane(buf: bytes, batch: _PointBatch, feature_id: int, f: Field) -> Builder:
    message = f"lane {feature_id}"
    others, pieces = batch.scan(f[2], f[3], 8, message)
    g = _group(others)
    first = {number: fs[-1] for number, fs in g.items()}
    fields = dict(
        id=feature_id,
        speed_limit_mph=_double(buf, first[1], message, "speed_limit_mph") if 1 in first else 0.0,
        lane_type=_int(first[2], message, "type") if 2 in first else 0,
        interpolating=bool(_int(first[3], message, "interpolating")) if 3 in first else False,
        entry_lanes=np.asarray(_repeated_ints(buf, g.get(9, []), message, "entry_lanes"), np.int64),
        exit_lanes=np.asarray(_repeated_ints(buf, g.get(10, []), message, "exit_lanes"), np.int64),
        left_neighbors=tuple(_neighbor(buf, n) for n in g.get(11, [])),
        right_neighbors=tuple(_neighbor(buf, n) for n in g.get(12, [])),
        left_boundaries=tuple(_boundary(buf, b, message) for b in g.get(13, [])),
        right_boundaries=tuple(_boundary(buf, b, message) for b in g.get(14, [])),
    )
    return lambda: Lane(xyz_m=batch.points(pieces), **fields)


def _typed_polyline(batch: _PointBatch, f: Field, message: str) -> tuple[int, list[Any]]:
    others, pieces = batch.scan(f[2], f[3], 2, message)
    kind = 0
    for g in others:
        if g[0] == 1:
            kind = _int(g, message, "type")
    return kind, pieces


_POLYGON_KINDS = {8: ("crosswalks", Crosswalk), 9: ("speed_bumps", SpeedBump),
                  10: ("driveways", Driveway)}


def _map_feature(buf: bytes, batch: _PointBatch, f: Field,
                 parts: dict[str, list[Builder]]) -> None:
    _expect(f, _LEN, "Scenario", "map_features")
    fs = _fields(buf, f[2], f[3])
    feature_id = 0
    for g in fs:
        if g[0] == 1:
            feature_id = _int(g, "MapFeature", "id")
    for g in fs:
        number = g[0]
        if number == 3:
            _expect(g, _LEN, "MapFeature", "lane")
            parts["lanes"].append(_lane(buf, batch, feature_id, g))
        elif number in (4, 5):
            name, cls = ("road_lines", RoadLine) if number == 4 else ("road_edges", RoadEdge)
            _expect(g, _LEN, "MapFeature", name)
            kind, pieces = _typed_polyline(batch, g, f"{name[:-1]} {feature_id}")
            parts[name].append(lambda c=cls, i=feature_id, p=pieces, k=kind: c(i, batch.points(p), k))
        elif number == 7:
            _expect(g, _LEN, "MapFeature", "stop_sign")
            inner = _group(_fields(buf, g[2], g[3]))
            lanes = _repeated_ints(buf, inner.get(1, []), f"stop_sign {feature_id}", "lane")
            position = (0.0, 0.0, 0.0)
            if 2 in inner:
                p = inner[2][-1]
                position = _point_generic(buf, p[2], p[3], f"stop_sign {feature_id}")
            sign = StopSign(feature_id, np.asarray(lanes, np.int64), np.asarray(position))
            parts["stop_signs"].append(lambda s=sign: s)
        elif number in _POLYGON_KINDS:
            name, cls = _POLYGON_KINDS[number]
            _expect(g, _LEN, "MapFeature", name)
            _, pieces = batch.scan(g[2], g[3], 1, f"{name[:-1]} {feature_id}")
            parts[name].append(lambda c=cls, i=feature_id, p=pieces: c(i, batch.points(p)))


# --------------------------------------------------------------------------------------------
# Signals, extension, scenario
# --------------------------------------------------------------------------------------------


def _lane_state(buf: bytes, pos: int, end: int) -> tuple[int, int, tuple[float, float, float]]:
    """TrafficSignalLaneState -> (lane id, state, stop point)."""
    # Regular layout: 08 <lane> 10 <state> 1a 1b <MapPoint:27>.
    if buf[pos] == 0x08:
        lane, p = _varint(buf, pos + 1)
        if buf[p] == 0x10:
            state, p = _varint(buf, p + 1)
            if p + _RUN_STRIDE == end and buf[p] == 0x1A and buf[p + 1] == _POINT_SIZE:
                return _signed(lane), state, _point_generic(buf, p + 2, end, "stop_point")
    lane, state, stop = 0, 0, (0.0, 0.0, 0.0)
    for h in _fields(buf, pos, end):
        if h[0] == 1:
            lane = _int(h, "TrafficSignalLaneState", "lane")
        elif h[0] == 2:
            state = _int(h, "TrafficSignalLaneState", "state")
        elif h[0] == 3:
            _expect(h, _LEN, "TrafficSignalLaneState", "stop_point")
            stop = _point_generic(buf, h[2], h[3], "stop_point")
    return lane, state, stop


def _signals(buf: bytes, fs: list[Field], num_steps: int, limits: SceneLimits | None = None) -> TrafficSignals:
    if not fs:
        return TrafficSignals.empty(num_steps)
    if len(fs) > num_steps:
        raise DecodeError(f"{len(fs)} dynamic_map_states for {num_steps} timestamps")
    columns: dict[int, int] = {}
    stop_points: list[tuple[float, float, float]] = []
    entries: list[tuple[int, int, int]] = []  # (step, column, state)
    for step, f in enumerate(fs):
        _expect(f, _LEN, "Scenario", "dynamic_map_states")
        for g in _fields(buf, f[2], f[3]):
            if g[0] != 1:
                continue
            _expect(g, _LEN, "DynamicMapState", "lane_states")
            lane, state, stop = _lane_state(buf, g[2], g[3])
            if lane not in columns:
                columns[lane] = len(columns)
                stop_points.append(stop)
            entries.append((step, columns[lane], state))
    if limits is not None and len(columns) > limits.max_signal_lanes:  # before the (T, S) tables are made
        raise SceneLimitError(f"{len(columns)} signal lanes, beyond the limit of {limits.max_signal_lanes} "
                              "(SceneLimits.max_signal_lanes)")
    state_array = np.zeros((num_steps, len(columns)), np.int64)  # the model checks the range
    reported = np.zeros((num_steps, len(columns)), bool)
    for step, column, state in entries:
        state_array[step, column] = state
        reported[step, column] = True
    return TrafficSignals(lane_ids=np.asarray(list(columns), np.int64), state=state_array,
                          reported=reported, stop_point_m=np.asarray(stop_points).reshape(-1, 3))


def _extension(buf: bytes, batch: _PointBatch, fs: list[Field]) -> tuple[list[Builder], str]:
    occluders: list[Builder] = []
    metadata = ""
    for f in fs:
        _expect(f, _LEN, "Scenario", "riskmap_extension")
        for g in _fields(buf, f[2], f[3]):
            if g[0] == 1:
                _expect(g, _LEN, "RiskmapExtension", "occluders")
                others, pieces = batch.scan(g[2], g[3], 2, "occluder")
                values: dict[int, Field] = {h[0]: h for h in others}
                fields = dict(
                    id=_int(values[1], "Occluder", "id") if 1 in values else 0,
                    height_m=_double(buf, values[3], "Occluder", "height_m") if 3 in values else 10.0,
                    kind=_string(buf, values[4], "Occluder", "kind") if 4 in values else "building")
                occluders.append(lambda p=pieces, f=fields: Occluder(
                    polygon_m=batch.points(p)[:, :2], **f))
            elif g[0] == 2:
                metadata = _string(buf, g, "RiskmapExtension", "metadata_json")
    return occluders, metadata


def decode_scenario(data: bytes, limits: SceneLimits | None = DEFAULT_LIMITS) -> Scenario:
    """Serialized WOMD ``Scenario`` -> ``Scenario``.

    Track and step counts are checked against ``limits`` before arrays of that size are made, and the
    decoded scene against all of them (``scenarios.limits``; None: no limits).

    Raises:
        DecodeError: bytes that are not a Scenario, naming the field that is wrong.
        SceneLimitError: a scene beyond ``limits``, naming the element and the field.
        ValueError: a Scenario whose content is invalid (from the model's checks).
    """
    if not isinstance(data, bytes):
        data = bytes(data)  # the bulk paths slice and strip bytes
    arr = np.frombuffer(data, np.uint8)
    try:
        top = _group(_fields(data, 0, len(data)))
        if 5 not in top:
            raise DecodeError("no scenario_id (field 5): not a WOMD Scenario record")
        scenario_id = _string(data, top[5][-1], "Scenario", "scenario_id")
        timestamps = _repeated_doubles(data, top.get(1, []), "Scenario", "timestamps_seconds")
        if limits is not None:
            check_counts(len(top.get(2, [])), len(timestamps), f"scenario {scenario_id!r}", limits)
        if top.get(2) and not timestamps:
            raise DecodeError("tracks without timestamps_seconds (field 1)")
        tracks = _decode_tracks(data, arr, top.get(2, []), len(timestamps))
        num_steps = len(timestamps) if timestamps else tracks.num_steps
        batch = _PointBatch(data, arr)
        parts: dict[str, list[Builder]] = {kind + "s": [] for kind in RoadMap.FEATURE_KINDS}
        for f in top.get(8, []):
            _map_feature(data, batch, f, parts)
        parts["occluders"], metadata = _extension(data, batch, top.get(EXTENSION_FIELD, []))
        batch.resolve()
        road_map = RoadMap(**{name: tuple(build() for build in builders)
                              for name, builders in parts.items()})
        predictions = []
        for f in top.get(11, []):
            _expect(f, _LEN, "Scenario", "tracks_to_predict")
            values = {1: 0, 2: 0}
            for g in _fields(data, f[2], f[3]):
                if g[0] in values:
                    values[g[0]] = _int(g, "RequiredPrediction", str(g[0]))
            predictions.append((values[1], values[2]))
        prediction_array = np.asarray(predictions, np.int64).reshape(-1, 2)
        scenario = Scenario(
            scenario_id=scenario_id,
            timestamps_s=np.asarray(timestamps, np.float64),
            current_index=_int(top[10][-1], "Scenario", "current_time_index") if 10 in top else 0,
            tracks=tracks,
            sdc_index=_int(top[6][-1], "Scenario", "sdc_track_index") if 6 in top else -1,
            road_map=road_map,
            signals=_signals(data, top.get(7, []), num_steps, limits),
            tracks_to_predict=prediction_array[:, 0],
            prediction_difficulty=prediction_array[:, 1],
            objects_of_interest=np.asarray(
                _repeated_ints(data, top.get(4, []), "Scenario", "objects_of_interest"), np.int64),
            metadata_json=metadata,
        )
    except IndexError:
        raise DecodeError("message ends inside a field: truncated or not a Scenario") from None
    except struct.error as error:
        raise DecodeError(f"message ends inside a field: {error}") from None
    if limits is not None:
        check_limits(scenario, limits)
    return scenario


def peek_scenario_id(data: bytes) -> str | None:
    """The scenario_id of a serialized Scenario without decoding the rest (None if absent)."""
    try:
        pos, end = 0, len(data)
        found = None
        while pos < end:
            start = pos
            tag, pos = _varint(data, pos)
            if tag == (5 << 3) | _LEN:
                length, pos = _varint(data, pos)
                found = bytes(data[pos:pos + length]).decode("utf-8", errors="replace")
                pos += length
            else:
                pos = _skip(data, start)
        return found
    except (IndexError, DecodeError):
        return None


# --------------------------------------------------------------------------------------------
# Wire-level writing
# --------------------------------------------------------------------------------------------


def _put_varint(out: bytearray, value: int) -> None:
    if value < 0:
        value += 1 << 64
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)


def _put_tag(out: bytearray, number: int, wire: int) -> None:
    _put_varint(out, (number << 3) | wire)


def _put_int(out: bytearray, number: int, value: int) -> None:
    _put_tag(out, number, _VARINT)
    _put_varint(out, int(value))


def _put_double(out: bytearray, number: int, value: float) -> None:
    _put_tag(out, number, _I64)
    out += _DOUBLE.pack(value)


def _put_bytes(out: bytearray, number: int, payload: bytes | bytearray) -> None:
    _put_tag(out, number, _LEN)
    _put_varint(out, len(payload))
    out += payload


def _put_packed(out: bytearray, number: int, values: np.ndarray) -> None:
    if values.size:
        packed = bytearray()
        for value in values.tolist():
            _put_varint(packed, value)
        _put_bytes(out, number, packed)


_POINT_RECORD = np.dtype([("tag", "u1"), ("size", "u1"), ("t_x", "u1"), ("x", "<f8"),
                          ("t_y", "u1"), ("y", "<f8"), ("t_z", "u1"), ("z", "<f8")])


def _points_bytes(number: int, xyz: np.ndarray) -> bytes:
    """Repeated MapPoint field ``number`` for (P, 3) points, in the regular layout."""
    records = np.empty(xyz.shape[0], _POINT_RECORD)
    records["tag"], records["size"] = (number << 3) | _LEN, _POINT_SIZE
    records["t_x"], records["t_y"], records["t_z"] = 0x09, 0x11, 0x19
    records["x"], records["y"], records["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return records.tobytes()


def _point_message(xyz: np.ndarray) -> bytes:
    return _points_bytes(1, np.asarray(xyz, np.float64).reshape(1, 3))[2:]


def _boundary_bytes(segment: BoundarySegment) -> bytearray:
    out = bytearray()
    _put_int(out, 1, segment.lane_start_index)
    _put_int(out, 2, segment.lane_end_index)
    _put_int(out, 3, segment.boundary_feature_id)
    _put_int(out, 4, segment.boundary_type)
    return out


def _lane_bytes(lane: Lane) -> bytearray:
    out = bytearray()
    _put_double(out, 1, lane.speed_limit_mph)
    _put_int(out, 2, lane.lane_type)
    _put_int(out, 3, int(lane.interpolating))
    out += _points_bytes(8, lane.xyz_m)
    _put_packed(out, 9, lane.entry_lanes)
    _put_packed(out, 10, lane.exit_lanes)
    for number, neighbors in ((11, lane.left_neighbors), (12, lane.right_neighbors)):
        for n in neighbors:
            inner = bytearray()
            for k, value in enumerate((n.feature_id, n.self_start_index, n.self_end_index,
                                       n.neighbor_start_index, n.neighbor_end_index), start=1):
                _put_int(inner, k, value)
            for segment in n.boundaries:
                _put_bytes(inner, 6, _boundary_bytes(segment))
            _put_bytes(out, number, inner)
    for number, segments in ((13, lane.left_boundaries), (14, lane.right_boundaries)):
        for segment in segments:
            _put_bytes(out, number, _boundary_bytes(segment))
    return out


def _feature(out: bytearray, feature_id: int, number: int, payload: bytes | bytearray) -> None:
    inner = bytearray()
    _put_int(inner, 1, feature_id)
    _put_bytes(inner, number, payload)
    _put_bytes(out, 8, inner)


def _tracks_bytes(out: bytearray, tracks: Tracks) -> None:
    if tracks.num_agents == 0:
        return
    states = np.empty((tracks.num_agents, tracks.num_steps), _STATE_DTYPE)
    for name, (_, offset) in _STATE_DTYPE.fields.items():
        if name.startswith("t_"):
            states[name] = _STATE_TAGS[offset]
    states["x"], states["y"] = tracks.xy_m[..., 0], tracks.xy_m[..., 1]
    states["z"] = tracks.z_m
    states["length"], states["width"], states["height"] = (tracks.length_m, tracks.width_m,
                                                           tracks.height_m)
    states["heading"] = tracks.yaw_rad
    states["vx"], states["vy"] = tracks.vel_mps[..., 0], tracks.vel_mps[..., 1]
    states["valid"] = tracks.valid
    framed = np.empty((tracks.num_agents, tracks.num_steps, _STATE_SIZE + 2), np.uint8)
    framed[..., 0], framed[..., 1] = (3 << 3) | _LEN, _STATE_SIZE
    framed[..., 2:] = states.view(np.uint8).reshape(tracks.num_agents, tracks.num_steps, -1)
    for a in range(tracks.num_agents):
        inner = bytearray()
        _put_int(inner, 1, int(tracks.ids[a]))
        _put_int(inner, 2, int(tracks.object_type[a]))
        inner += framed[a].tobytes()
        _put_bytes(out, 2, inner)


def encode_scenario(scenario: Scenario) -> bytes:
    """``Scenario`` -> serialized WOMD ``Scenario`` (fields in number order, regular layouts)."""
    out = bytearray()
    for t in scenario.timestamps_s.tolist():
        _put_double(out, 1, t)
    _tracks_bytes(out, scenario.tracks)
    for object_id in scenario.objects_of_interest.tolist():
        _put_int(out, 4, object_id)
    _put_bytes(out, 5, scenario.scenario_id.encode("utf-8"))
    _put_int(out, 6, scenario.sdc_index)
    signals = scenario.signals
    for step in range(signals.num_steps if signals.lane_ids.size else 0):
        dynamic = bytearray()
        for column in np.flatnonzero(signals.reported[step]).tolist():
            state = bytearray()
            _put_int(state, 1, int(signals.lane_ids[column]))
            _put_int(state, 2, int(signals.state[step, column]))
            _put_bytes(state, 3, _point_message(signals.stop_point_m[column]))
            _put_bytes(dynamic, 1, state)
        _put_bytes(out, 7, dynamic)
    road_map = scenario.road_map
    for lane in road_map.lanes:
        _feature(out, lane.id, 3, _lane_bytes(lane))
    for number, features, attribute in ((4, road_map.road_lines, "line_type"),
                                        (5, road_map.road_edges, "edge_type")):
        for feature in features:
            inner = bytearray()
            _put_int(inner, 1, getattr(feature, attribute))
            inner += _points_bytes(2, feature.xyz_m)
            _feature(out, feature.id, number, inner)
    for sign in road_map.stop_signs:
        inner = bytearray()
        for lane_id in sign.lanes.tolist():
            _put_int(inner, 1, lane_id)
        _put_bytes(inner, 2, _point_message(sign.position_m))
        _feature(out, sign.id, 7, inner)
    for number, (name, _) in _POLYGON_KINDS.items():
        for feature in getattr(road_map, name):
            _feature(out, feature.id, number, _points_bytes(1, feature.polygon_m))
    _put_int(out, 10, scenario.current_index)
    for index, difficulty in zip(scenario.tracks_to_predict.tolist(),
                                 scenario.prediction_difficulty.tolist(), strict=True):
        inner = bytearray()
        _put_int(inner, 1, index)
        _put_int(inner, 2, difficulty)
        _put_bytes(out, 11, inner)
    if road_map.occluders or scenario.metadata_json:
        extension = bytearray()
        for occluder in road_map.occluders:
            inner = bytearray()
            _put_int(inner, 1, occluder.id)
            polygon = np.column_stack([occluder.polygon_m, np.zeros(len(occluder.polygon_m))])
            inner += _points_bytes(2, polygon)
            _put_double(inner, 3, occluder.height_m)
            _put_bytes(inner, 4, occluder.kind.encode("utf-8"))
            _put_bytes(extension, 1, inner)
        if scenario.metadata_json:
            _put_bytes(extension, 2, scenario.metadata_json.encode("utf-8"))
        _put_bytes(out, EXTENSION_FIELD, extension)
    return bytes(out)


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


@dataclass
class ReadReport:
    """What a tolerant read skipped: one ``RecordError`` per bad record or lost file tail."""

    records_read: int = 0
    skipped: list[tfrecord.RecordError] = field(default_factory=list)

    def summary(self) -> str:
        if not self.skipped:
            return f"read {self.records_read} record(s), skipped none"
        reasons: dict[str, int] = {}
        for error in self.skipped:
            key = error.reason.split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
        why = "; ".join(f"{count} x {reason}" for reason, count in sorted(reasons.items()))
        return f"read {self.records_read} record(s), skipped {len(self.skipped)}: {why}"


@dataclass(frozen=True)
class SceneRef:
    """Where a scenario lives: a shard and a record in it (small and picklable, unlike the scene).

    Attributes:
        path: the shard file.
        record_index: 0-based record index in the shard.
        offset: [bytes] offset of the record's header in the uncompressed stream (for a direct seek).
        scenario_id: the scenario's id.
    """

    path: str
    record_index: int
    offset: int
    scenario_id: str


def iter_scenarios(paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
                   scenario_ids: Iterable[str] | None = None,
                   on_error: str = "raise",
                   report: ReadReport | None = None,
                   check_crc: bool = True) -> Iterator[Scenario]:
    """Scenarios of TFRecord shards (files, directories, globs), lazily, in file order.

    Args:
        paths: one path or many.
        scenario_ids: keep only these (checked before decoding the rest of a record).
        on_error: ``"raise"`` stops at the first bad record with a ``RecordError`` naming the
            file, the record index and what is wrong; ``"skip"`` records it in ``report`` and goes on.
        report: filled with counts and skipped records.
    """
    for _, scenario in iter_scenes_with_refs(paths, scenario_ids, on_error, report, check_crc):
        yield scenario


def iter_scenes_with_refs(paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
                          scenario_ids: Iterable[str] | None = None,
                          on_error: str = "raise",
                          report: ReadReport | None = None,
                          check_crc: bool = True) -> Iterator[tuple[SceneRef, Scenario]]:
    """``iter_scenarios``, each scenario with the ``SceneRef`` that reads it again (``load_scene``)."""
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    wanted = set(scenario_ids) if scenario_ids is not None else None
    report = report if report is not None else ReadReport()
    files: list[Path] = []
    for raw_path in paths:
        try:
            files += tfrecord.expand_paths([raw_path])
        except tfrecord.RecordError as error:
            if on_error == "raise":
                raise
            report.skipped.append(error)
    for path in files:
        records = (tfrecord.iter_records(path, check_crc) if on_error == "raise"
                   else tfrecord.iter_records_resuming(path, report.skipped, check_crc))
        for record in records:
            report.records_read += 1
            if wanted is not None and peek_scenario_id(record.data) not in wanted:
                continue
            try:
                scenario = decode_scenario(record.data)
            except ValueError as error:
                failure = tfrecord.RecordError(path, record.index, f"not a valid Scenario: {error}")
                failure.__cause__ = error  # the typed error (DecodeError, SceneLimitError, ...)
                if on_error == "raise":
                    raise failure from error
                report.skipped.append(failure)
                continue
            yield SceneRef(str(path), record.index, record.offset, scenario.scenario_id), scenario


def load_scene(ref: SceneRef) -> Scenario:
    """The scenario ``ref`` points at, read with one seek; errors name the file and record."""
    record = tfrecord.read_record_at(ref.path, ref.record_index, ref.offset)
    try:
        scenario = decode_scenario(record.data)
    except ValueError as error:
        raise tfrecord.RecordError(Path(ref.path), ref.record_index, f"not a valid Scenario: {error}") from None
    if scenario.scenario_id != ref.scenario_id:
        raise ValueError(f"{ref.path} record {ref.record_index}: holds scenario {scenario.scenario_id!r}, "
                         f"expected {ref.scenario_id!r} (was the file rewritten?)")
    return scenario


def read_scenarios(paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
                   scenario_ids: Iterable[str] | None = None) -> list[Scenario]:
    """Every scenario of ``paths`` (see ``iter_scenarios``); raises on the first bad record."""
    return list(iter_scenarios(paths, scenario_ids))


def write_scenarios(path: str | os.PathLike[str], scenarios: Iterable[Scenario],
                    compress: bool | None = None) -> int:
    """Write scenarios as one TFRecord shard; gzip when ``compress`` (default: name ends ``.gz``)."""
    path = Path(path)
    if compress is None:
        compress = path.name.endswith(".gz")
    return tfrecord.write_records(path, (encode_scenario(s) for s in scenarios), compress=compress)
