"""Physical limits of a scene: what a WOMD record can hold, so that corrupt values are refused, not allocated.

A bit flip in a double can turn a lane point 0.5 m from its neighbour into one 1e7 m away; the
converter then resamples that lane every 0.5 m (13 GiB), and a map scaled by 1e9 asks for 224 GiB.
``check_limits`` refuses such a scene before anything allocates in proportion to its values, with a
``SceneLimitError`` that names the element and the field. The reader applies it to every record
(``scenarios.womd.decode_scenario``) and the converter again before it calls netconvert.

The defaults (``SceneLimits``) are one to two orders of magnitude above what WOMD holds (the three
real scenes in ../shared: coordinates to 7.9 km from the frame origin, extents 200-460 m, lanes up to
272 m, polylines up to 727 points, 83-211 tracks of 91 steps, speeds to 26 m/s, boxes to 15 m), so no
real scene comes near them, while the memory that any downstream 0.5 m resampling or grid can take
stays bounded: ``max_map_length_m`` / 0.5 m = 2e6 resampled points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenarios.model import Scenario


class SceneLimitError(ValueError):
    """A scene beyond ``SceneLimits``: the message names the element, the field, the value and the limit."""


@dataclass(frozen=True)
class SceneLimits:
    """Bounds on a scene's content (each refused above, never clipped).

    Attributes:
        max_abs_coord_m: [m] |x|, |y| of any map point or track state (valid or not).
        max_abs_z_m: [m] |z| of any map point or track state.
        max_extent_m: [m] side of the bounding box of the map and the valid track states.
        max_polyline_points: points of one lane, road line, road edge or polygon.
        max_map_points: points of the whole map.
        max_polyline_length_m: [m] length of one polyline (polygons: their outline).
        max_map_length_m: [m] summed length of every polyline of the map.
        max_tracks: tracks (agents) of a scene.
        max_signal_lanes: lanes with a signal state (a (T, S) table is made of them).
        max_steps: timestamps of a scene.
        max_abs_time_s: [s] |timestamp|.
        max_speed_mps: [m/s] speed of a valid track state.
        max_box_m: [m] length, width and height of a valid track state.
    """

    max_abs_coord_m: float = 1e5
    max_abs_z_m: float = 1e4
    max_extent_m: float = 1e4
    max_polyline_points: int = 100_000
    max_map_points: int = 2_000_000
    max_polyline_length_m: float = 2e4
    max_map_length_m: float = 1e6
    max_tracks: int = 10_000
    max_signal_lanes: int = 2_000
    max_steps: int = 10_000
    max_abs_time_s: float = 1e6
    max_speed_mps: float = 150.0
    max_box_m: float = 100.0


DEFAULT_LIMITS = SceneLimits()


def _first_over(values: np.ndarray, limit: float) -> int | None:
    over = np.flatnonzero(~(np.abs(values) <= limit))  # NaN counts as over
    return int(over[0]) if over.size else None


def check_counts(num_tracks: int, num_steps: int, where: str, limits: SceneLimits = DEFAULT_LIMITS) -> None:
    """Refuse track and step counts before arrays of that size are allocated."""
    if num_tracks > limits.max_tracks:
        raise SceneLimitError(f"{where}: {num_tracks} tracks, beyond the limit of {limits.max_tracks} "
                              "(SceneLimits.max_tracks)")
    if num_steps > limits.max_steps:
        raise SceneLimitError(f"{where}: {num_steps} timestamps, beyond the limit of {limits.max_steps} "
                              "(SceneLimits.max_steps)")


def check_limits(scenario: Scenario, limits: SceneLimits = DEFAULT_LIMITS) -> None:
    """Raise ``SceneLimitError`` naming the first element and field of ``scenario`` beyond ``limits``.

    Cost: one pass over the scene's arrays (no allocation beyond their size).
    """
    where = f"scenario {scenario.scenario_id!r}"
    tracks = scenario.tracks
    check_counts(tracks.num_agents, scenario.num_steps, where, limits)
    i = _first_over(scenario.timestamps_s, limits.max_abs_time_s)
    if i is not None:
        raise SceneLimitError(f"{where}: timestamps_s[{i}] = {scenario.timestamps_s[i]:g} s beyond "
                              f"|t| <= {limits.max_abs_time_s:g} s (SceneLimits.max_abs_time_s)")
    _check_tracks(scenario, limits, where)
    if scenario.signals.lane_ids.size > limits.max_signal_lanes:
        raise SceneLimitError(f"{where}: {scenario.signals.lane_ids.size} signal lanes, beyond the limit of "
                              f"{limits.max_signal_lanes} (SceneLimits.max_signal_lanes)")
    features = [(f"{kind} {feature.id}", name, xyz) for kind in scenario.road_map.FEATURE_KINDS
                for feature in getattr(scenario.road_map, kind + "s")
                for name, xyz in (_points_of(feature),) if xyz is not None]
    low, high = np.full(2, np.inf), np.full(2, -np.inf)
    if features:
        _check_map(features, limits, where)
        xy = np.concatenate([xyz[:, :2] for _, _, xyz in features])  # (P, 2)
        if len(xy):
            low, high = xy.min(axis=0), xy.max(axis=0)
    valid_xy = tracks.xy_m[tracks.valid]  # (V, 2)
    if len(valid_xy):
        low = np.minimum(low, valid_xy.min(axis=0))
        high = np.maximum(high, valid_xy.max(axis=0))
    if np.all(np.isfinite(low)):
        extent = high - low
        axis = int(np.argmax(extent))
        if extent[axis] > limits.max_extent_m:
            raise SceneLimitError(f"{where}: the map and tracks span {extent[axis]:.6g} m in {'xy'[axis]} "
                                  f"({low[axis]:.6g} to {high[axis]:.6g} m), beyond {limits.max_extent_m:g} m "
                                  "(SceneLimits.max_extent_m)")


def _check_map(features: list[tuple[str, str, np.ndarray]], limits: SceneLimits, where: str) -> None:
    """Point counts, coordinates and lengths of every map feature, in a few whole-map numpy passes."""
    counts = np.array([len(xyz) for _, _, xyz in features])  # (F,)
    big = _first_over(counts, limits.max_polyline_points)
    if big is not None:
        name, field_name, _ = features[big]
        raise SceneLimitError(f"{where}: {name}: {counts[big]} points in {field_name}, beyond the limit of "
                              f"{limits.max_polyline_points} (SceneLimits.max_polyline_points)")
    if counts.sum() > limits.max_map_points:
        raise SceneLimitError(f"{where}: the map has {counts.sum()} points, beyond the limit of "
                              f"{limits.max_map_points} (SceneLimits.max_map_points)")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])  # (F,) first point of each feature
    xy = np.concatenate([xyz[:, :2] for _, _, xyz in features])  # (P, 2)
    z = np.concatenate([xyz[:, 2] if xyz.shape[1] > 2 else np.zeros(len(xyz)) for _, _, xyz in features])  # (P,)
    for values, limit, label, bound in ((xy[:, 0], limits.max_abs_coord_m, "x", "max_abs_coord_m"),
                                        (xy[:, 1], limits.max_abs_coord_m, "y", "max_abs_coord_m"),
                                        (z, limits.max_abs_z_m, "z", "max_abs_z_m")):
        k = _first_over(values, limit)
        if k is not None:
            f = int(np.searchsorted(starts, k, side="right") - 1)
            name, field_name, _ = features[f]
            raise SceneLimitError(f"{where}: {name}: {field_name}[{k - starts[f]}] {label} = {values[k]:g} m "
                                  f"beyond |{label}| <= {limit:g} m (SceneLimits.{bound})")
    if len(xy) < 2:
        return
    step = np.hypot(*np.diff(xy, axis=0).T)  # (P-1,) segment i joins points i and i+1
    joins = starts[1:] - 1  # no segment between one feature's last point and the next one's first
    step[joins[(joins >= 0) & (joins < len(step))]] = 0.0
    lengths = np.add.reduceat(np.concatenate([step, [0.0, 0.0]]), starts)  # (F,) (empty features fixed below)
    for f, (_, field_name, xyz) in enumerate(features):
        if field_name == "polygon_m" and len(xyz) > 2:  # the closing edge of a polygon
            lengths[f] += float(np.hypot(*(xyz[-1, :2] - xyz[0, :2])))
    lengths[counts == 0] = 0.0
    long = _first_over(lengths, limits.max_polyline_length_m)
    if long is not None:
        name, field_name, _ = features[long]
        raise SceneLimitError(f"{where}: {name}: {field_name} is {lengths[long]:.6g} m long, beyond "
                              f"{limits.max_polyline_length_m:g} m (SceneLimits.max_polyline_length_m)")
    if lengths.sum() > limits.max_map_length_m:
        raise SceneLimitError(f"{where}: the map's polylines are {lengths.sum():.6g} m long in all, beyond "
                              f"{limits.max_map_length_m:g} m (SceneLimits.max_map_length_m)")


def _points_of(feature: object) -> tuple[str, np.ndarray | None]:
    """(field name, (P, 2 or 3) points) of a map feature."""
    for name in ("xyz_m", "polygon_m", "position_m"):
        value = getattr(feature, name, None)
        if isinstance(value, np.ndarray) and value.ndim:
            return name, value.reshape(-1, value.shape[-1])
    return "", None


def _check_tracks(scenario: Scenario, limits: SceneLimits, where: str) -> None:
    tracks = scenario.tracks
    if tracks.num_agents == 0:
        return
    checks = ((tracks.xy_m, limits.max_abs_coord_m, "xy_m", "m", None),
              (tracks.z_m, limits.max_abs_z_m, "z_m", "m", None),
              (np.hypot(tracks.vel_mps[..., 0], tracks.vel_mps[..., 1]), limits.max_speed_mps, "speed (vel_mps)",
               "m/s", tracks.valid),
              (tracks.length_m, limits.max_box_m, "length_m", "m", tracks.valid),
              (tracks.width_m, limits.max_box_m, "width_m", "m", tracks.valid),
              (tracks.height_m, limits.max_box_m, "height_m", "m", tracks.valid))
    for values, limit, name, unit, mask in checks:
        over = ~(np.abs(values) <= limit)
        if mask is not None:
            over &= mask
        if over.any():
            index = tuple(int(v) for v in np.argwhere(over)[0])
            agent, step = index[0], index[1]
            raise SceneLimitError(f"{where}: track {int(tracks.ids[agent])} step {step}: {name} = "
                                  f"{float(values[index]):g} {unit} beyond {limit:g} {unit} (SceneLimits)")
