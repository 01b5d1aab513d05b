"""The drivable area of a map as a signed-distance raster: OnRoad / OffRoad (Table II) and road guidance.

The paper's road-adherence term and its OnRoad / OffRoad columns need "a signed distance to the
drivable area"; WOMD gives lane centre lines (no widths) and road edges (kerbs, medians). Built here:

1. Candidate road surface: cells within ``lane_half_width_m + shoulder_m`` of a lane centre line
   (WOMD stores no lane width; 1.85 m is half of a 3.7 m US lane; the shoulder covers parking strips
   and the space up to a kerb).
2. Road edges cut the surface: edge cells are walls; a candidate cell is drivable when the straight
   line from it to its nearest lane centre-line cell crosses no wall (so the far side of a kerb stays
   off-road even where a corridor or shoulder reaches over it).
3. Signed distance (Euclidean distance transform): ``d > 0`` [m] outside (distance to the nearest
   drivable cell centre), ``d <= 0`` inside (minus the distance to the nearest off-road cell).
   ``signed_distance_m`` interpolates bilinearly; beyond the raster it adds the distance to it.

Pure numpy + scipy.ndimage. ``scenarios.diffusion`` samples the same raster (``values_m``, ``origin_m``,
``resolution_m``) with torch for its road-adherence guidance, so both use one definition.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from scenarios.model import LaneType, RoadMap

_WALL_SAMPLES_PER_CELL = 3  # polyline samples per cell side when rasterising lines (no gaps)


@dataclass(frozen=True)
class DrivableConfig:
    """How the drivable area is built.

    Attributes:
        resolution_m: [m] cell side (0.5 m, the risk grid's).
        lane_half_width_m: [m] half a lane's width around its centre line (3.7 m US lane / 2).
        shoulder_m: [m] road surface beyond a lane's half width, up to a kerb (a parking strip is about
            2.5 m). Without road edges, the drivable area is every cell within the sum of the two.
        margin_m: [m] the raster covers the lanes' bounding box plus this.
        include_bike_lanes: whether bike lanes are road surface (not for cars: False).
    """

    resolution_m: float = 0.5
    lane_half_width_m: float = 1.85
    shoulder_m: float = 2.5
    margin_m: float = 20.0
    include_bike_lanes: bool = False

    def __post_init__(self) -> None:
        for name in ("resolution_m", "lane_half_width_m"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"DrivableConfig.{name}: expected a finite number > 0, got {value!r}")
        for name in ("shoulder_m", "margin_m"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise ValueError(f"DrivableConfig.{name}: expected a finite number >= 0, got {value!r}")


@dataclass(frozen=True, eq=False)
class DrivableArea:
    """Signed distance to the drivable area on a raster.

    Attributes:
        origin_m: (2,) float64 [m] centre of cell (0, 0).
        resolution_m: [m] cell side.
        values_m: (H, W) float64 [m] signed distance at cell centres, row = y, column = x (> 0 off-road).
        drivable: (H, W) bool, the drivable cells.
    """

    origin_m: np.ndarray
    resolution_m: float
    values_m: np.ndarray
    drivable: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.values_m.shape[0]), int(self.values_m.shape[1]))

    def signed_distance_m(self, points_xy_m: np.ndarray) -> np.ndarray:
        """(...,) float64 [m], bilinear signed distance at ``points_xy_m (..., 2)``; > 0 is off-road."""
        points = np.asarray(points_xy_m, np.float64)
        if points.shape[-1:] != (2,):
            raise ValueError(f"points_xy_m: expected shape (..., 2), got {points.shape}")
        h, w = self.shape
        u = (points[..., 0] - self.origin_m[0]) / self.resolution_m  # column coordinate
        v = (points[..., 1] - self.origin_m[1]) / self.resolution_m  # row coordinate
        uc, vc = np.clip(u, 0.0, w - 1.0), np.clip(v, 0.0, h - 1.0)
        outside_m = np.hypot(u - uc, v - vc) * self.resolution_m  # distance beyond the raster
        u0 = np.minimum(np.floor(uc).astype(np.int64), max(w - 2, 0))
        v0 = np.minimum(np.floor(vc).astype(np.int64), max(h - 2, 0))
        u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
        fu, fv = uc - u0, vc - v0
        grid = self.values_m
        value = ((1 - fu) * (1 - fv) * grid[v0, u0] + fu * (1 - fv) * grid[v0, u1]
                 + (1 - fu) * fv * grid[v1, u0] + fu * fv * grid[v1, u1])
        return value + outside_m

    def on_road(self, points_xy_m: np.ndarray) -> np.ndarray:
        """(...,) bool, signed distance <= 0."""
        return self.signed_distance_m(points_xy_m) <= 0.0


def _sample_polyline(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """(N, 2) points along a (P, 2) polyline at most ``spacing_m`` apart (its vertices included)."""
    if xy.shape[0] < 2:
        return xy.reshape(-1, 2)
    pieces = [xy[:1]]
    for a, b in itertools.pairwise(xy):
        n = max(math.ceil(float(np.hypot(*(b - a))) / spacing_m), 1)
        f = np.arange(1, n + 1)[:, None] / n
        pieces.append(a + f * (b - a))
    return np.concatenate(pieces)


def build_drivable_area(road_map: RoadMap, config: DrivableConfig | None = None,
                        bounds_m: tuple[float, float, float, float] | None = None) -> DrivableArea:
    """The drivable area of ``road_map`` (module docstring, steps 1-3).

    Args:
        road_map: lanes and road edges.
        config: parameters.
        bounds_m: (x_min, y_min, x_max, y_max) [m] raster extent (default: the lanes' box plus margin).
    """
    from scipy import ndimage

    config = config or DrivableConfig()
    lanes = [lane for lane in road_map.lanes
             if config.include_bike_lanes or lane.lane_type != LaneType.BIKE_LANE]
    res = float(config.resolution_m)
    if bounds_m is None:
        if not lanes:
            raise ValueError("build_drivable_area: the map has no lane and no bounds were given")
        points = np.concatenate([lane.xy_m for lane in lanes])
        lo, hi = points.min(axis=0) - config.margin_m, points.max(axis=0) + config.margin_m
    else:
        lo, hi = np.array(bounds_m[:2], np.float64), np.array(bounds_m[2:], np.float64)
        if not np.all(hi > lo):
            raise ValueError(f"bounds_m: expected x_min < x_max and y_min < y_max, got {bounds_m}")
    w = math.ceil((hi[0] - lo[0]) / res) + 1
    h = math.ceil((hi[1] - lo[1]) / res) + 1
    origin = lo.astype(np.float64)

    def cells(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        col = np.rint((xy[:, 0] - origin[0]) / res).astype(np.int64)
        row = np.rint((xy[:, 1] - origin[1]) / res).astype(np.int64)
        keep = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        return row[keep], col[keep]

    spacing = res / _WALL_SAMPLES_PER_CELL
    centre = np.zeros((h, w), bool)
    for lane in lanes:
        centre[cells(_sample_polyline(lane.xy_m, spacing))] = True
    wall = np.zeros((h, w), bool)
    for edge in road_map.road_edges:
        wall[cells(_sample_polyline(edge.xyz_m[:, :2], spacing))] = True

    # 1. Distance to the nearest centre-line cell (and which cell it is), the candidate surface.
    if not centre.any():
        raise ValueError("build_drivable_area: no lane lies inside the raster")
    lane_distance, (near_row, near_col) = ndimage.distance_transform_edt(~centre, return_indices=True)
    lane_distance = lane_distance * res
    candidate = (lane_distance <= config.lane_half_width_m + config.shoulder_m) & ~wall
    # 2. A candidate cell is drivable when the straight line to its nearest centre-line cell meets no wall.
    rows, cols = np.nonzero(candidate & ~centre)  # (C,)
    reach_cells = (config.lane_half_width_m + config.shoulder_m) / res
    fractions = np.linspace(0.0, 1.0, math.ceil(2.0 * reach_cells) + 2)[1:-1]  # (F,) inner samples
    target_row, target_col = near_row[rows, cols], near_col[rows, cols]
    line_row = np.rint(rows[:, None] + fractions[None, :] * (target_row - rows)[:, None]).astype(np.int64)  # (C, F)
    line_col = np.rint(cols[:, None] + fractions[None, :] * (target_col - cols)[:, None]).astype(np.int64)
    blocked = wall[line_row, line_col].any(axis=1)  # (C,)
    drivable = centre & ~wall
    drivable[rows[~blocked], cols[~blocked]] = True
    # 3. Signed distance: + outside, - inside (half a cell so that the boundary sits between cells).
    if drivable.any() and not drivable.all():
        outside = ndimage.distance_transform_edt(~drivable) * res
        inside = ndimage.distance_transform_edt(drivable) * res
        values = np.where(drivable, -(inside - 0.5 * res), outside - 0.5 * res)
    elif drivable.all():
        values = np.full((h, w), -np.inf)
    else:
        values = np.full((h, w), np.inf)
    values = np.nan_to_num(values, posinf=1e6, neginf=-1e6)
    values.setflags(write=False)
    drivable.setflags(write=False)
    return DrivableArea(origin_m=origin, resolution_m=res, values_m=values, drivable=drivable)
