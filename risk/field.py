"""The unified risk field: traffic-flow risk plus collision risk on a 0.5 m grid (paper, "Occlusion
Risk Modeling").

Inputs are multimodal trajectories of every agent, ``agent_xy_m (A, S, K, 2)``, and the ego's planned
path sampled at the same times, ``ego_xy_m (K, 2)``. The paper's equations:

    R_flow(n1, n2)      = sum_{t, j, k in A_active} I(traj_k^j(t), n1, n2) * exp(-lambda * D)
    C_collision         = {(t, x, y) : ||traj_ego(t) - traj_k^j(t)||_2 < delta}
    R_collision(n1, n2) = sum_{C_collision} I((t, x, y), n1, n2) * exp(-lambda * D)
    R_total             = alpha * R_flow + beta * R_collision, then Gaussian filtering and normalisation.

``I(.)`` is generalised to a disc footprint of radius ``splat_radius_m``: a point adds exp(-lambda * D)
to every cell whose centre lies within that radius (D = distance from the point to the cell centre),
and always to the cell that contains it, so ``splat_radius_m = 0`` is the paper's plain indicator.

Grid convention: cell (row, col) covers x in [x0 + col * res, x0 + (col + 1) * res) and y in
[y0 + row * res, y0 + (row + 1) * res); rows run along +y, columns along +x; ``values[row, col]``.
Dimension letters: A agents, S modes, K time steps, H x W grid cells, N query points, M path points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter

from scenarios.bounds import bounded, check_bounds

GAUSSIAN_TRUNCATE_SIGMAS = 3.0  # [-] filter kernel radius in sigmas (99.7 % of the 1-D mass; renormalised)
_MAX_SPLAT_ENTRIES = 1 << 21  # (point, box column) pairs computed at once: bounds the temporaries
# [1/m] lambda range the float32 footprint arithmetic supports without under- / overflow (or lambda = 0)
_MIN_DECAY_PER_M, _MAX_DECAY_PER_M = 1e-6, 1e6
COLLISION_POINTS = ("agent", "midpoint")
"""Where ``RiskFieldConfig.collision_point`` puts a collision event."""


# --------------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------------


def _float_array(value: Any, name: str, shape: tuple[int | None, ...], finite: bool = True) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: cannot be read as float64: {error}") from None
    _check_shape(array, shape, name)
    if finite and not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: holds NaN or infinite values")
    return array


def _check_shape(array: np.ndarray, shape: tuple[int | None, ...], name: str) -> None:
    if array.ndim != len(shape) or any(
        want is not None and have != want for have, want in zip(array.shape, shape, strict=True)
    ):
        expected = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {expected}, got {array.shape}")


def _check_number(value: Any, name: str, minimum: float = 0.0, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number) or number < minimum or (strict and number == minimum):
        relation = ">" if strict else ">="
        raise ValueError(f"{name}: must be finite and {relation} {minimum}, got {value!r}")
    return number


def _check_xy(xy: Any, name: str) -> np.ndarray:
    return _float_array(xy, name, (None, 2))


# --------------------------------------------------------------------------------------------
# Grid
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class GridSpec:
    """A regular grid of square cells in the scenario frame.

    Attributes:
        origin_xy_m: (2,) float64 [m], lower-left corner (x, y) of cell (0, 0).
        height: H, number of rows (along +y).
        width: W, number of columns (along +x).
        resolution_m: [m] side of a cell (paper: 0.5 m).
    """

    origin_xy_m: np.ndarray
    height: int
    width: int
    resolution_m: float = 0.5

    def __post_init__(self) -> None:
        origin = _float_array(self.origin_xy_m, "GridSpec.origin_xy_m", (2,)).copy()
        origin.setflags(write=False)
        object.__setattr__(self, "origin_xy_m", origin)
        for name in ("height", "width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"GridSpec.{name}: expected an integer >= 1, got {value!r}")
            object.__setattr__(self, name, int(value))
        object.__setattr__(self, "resolution_m",
                           _check_number(self.resolution_m, "GridSpec.resolution_m", strict=True))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)

    @classmethod
    def around(cls, points_xy: Any, margin_m: float, resolution_m: float = 0.5) -> GridSpec:
        """The smallest grid whose cells cover every point plus ``margin_m`` on each side.

        The origin snaps to a multiple of ``resolution_m`` so grids built around nearby point sets
        share cell boundaries.
        """
        points = _check_xy(points_xy, "points_xy")
        if points.shape[0] == 0:
            raise ValueError("points_xy: needs at least one point")
        margin = _check_number(margin_m, "margin_m")
        res = _check_number(resolution_m, "resolution_m", strict=True)
        low = np.floor((points.min(axis=0) - margin) / res) * res  # (2,) [m]
        low = np.where(low > points.min(axis=0) - margin, low - res, low)  # guard against rounding up
        high = points.max(axis=0) + margin  # (2,) [m]
        # +1 so that a point exactly on the upper boundary still falls inside the last cell
        cols, rows = (np.floor((high - low) / res).astype(np.int64) + 1).tolist()
        return cls(origin_xy_m=low, height=int(rows), width=int(cols), resolution_m=res)

    def cell_centres_xy(self) -> np.ndarray:
        """(H, W, 2) float64 [m], (x, y) of every cell centre."""
        res = self.resolution_m
        x = self.origin_xy_m[0] + (np.arange(self.width) + 0.5) * res  # (W,)
        y = self.origin_xy_m[1] + (np.arange(self.height) + 0.5) * res  # (H,)
        xx, yy = np.meshgrid(x, y)  # (H, W) each
        return np.stack([xx, yy], axis=-1)  # (H, W, 2)

    def world_to_cell(self, xy: Any) -> np.ndarray:
        """(..., 2) int64 (row, col) of the cell containing each point; may lie outside the grid."""
        points = np.asarray(xy, dtype=np.float64)
        if points.ndim < 1 or points.shape[-1] != 2:
            raise ValueError(f"xy: expected shape (..., 2), got {points.shape}")
        col_row = np.floor((points - self.origin_xy_m) / self.resolution_m)  # (..., 2) (col, row)
        return col_row[..., ::-1].astype(np.int64)  # (..., 2) (row, col)

    def contains(self, xy: Any) -> np.ndarray:
        """(...,) bool, whether each point lies in a cell of the grid (NaN points do not)."""
        with np.errstate(invalid="ignore"):
            points = np.asarray(xy, dtype=np.float64)
            if points.ndim < 1 or points.shape[-1] != 2:
                raise ValueError(f"xy: expected shape (..., 2), got {points.shape}")
            u = (points - self.origin_xy_m) / self.resolution_m  # (..., 2) (col, row) in cells
            return ((u[..., 0] >= 0) & (u[..., 0] < self.width)
                    & (u[..., 1] >= 0) & (u[..., 1] < self.height))


# --------------------------------------------------------------------------------------------
# Config and result
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RiskFieldConfig:
    """Parameters of the unified risk field. The paper gives none of these values; each default says
    why it was chosen.

    Attributes:
        v_min_mps: [m/s] stationary filter: a trajectory whose mean speed is below this is dropped.
            0.5 m/s sits above the position jitter of parked WOMD tracks (a few cm per 0.1 s step)
            and well below walking pace (about 1.4 m/s), so slow pedestrians stay. 0 keeps everything.
        decay_per_m: [1/m] lambda in exp(-lambda * D), 0 or in [1e-6, 1e6]. 1/m puts exp(-1) = 0.37
            at a car's half-width (about 1 m) from its centre line.
        splat_radius_m: [m] radius of the disc over which a point spreads exp(-lambda * D). 1.5 m is
            a little under half a lane (3.5-3.7 m), so a trajectory marks its own lane and not its
            neighbours'; the rim weight exp(-1.5) = 0.22 is softened by the Gaussian filter.
        collision_distance_m: [m] delta: ego and agent centres closer than this at the same time form
            a collision event. Two 4.5 m x 1.8 m cars have overlapping or touching boxes in most
            relative headings once their centres are within 3 m.
        alpha: [-] weight of R_flow in R_total.
        beta: [-] weight of R_collision in R_total. Collision events are sparse (only the few steps of
            a conflicting mode within delta) while flow points lie along every mode; beta = 2 lets a
            conflict of a third of an agent's modes match the flow where all its modes overlap.
        gaussian_sigma_m: [m] standard deviation of the spatial Gaussian filter (0 disables it).
            1 m = 2 cells smooths the footprint rims without blurring across a lane.
        per_time_bins: [-] number of time slices of the per-time field (8 = 1 s slices over the
            paper's 8 s horizon at 10 Hz). Clipped to the number of time steps.
        time_sigma_s: [s] standard deviation of a Gaussian filter across the time slices of a per-time
            field (0, the default, filters in space only). With one slice per 0.1 s step an agent's
            point marks only its own instant; 0.5 s spreads it over about +-1 s, the time a car at
            urban speed needs to cover one or two car lengths. Slices beyond the first and last are
            taken equal to them (``mode="nearest"``). Ignored by a static field.
        collision_point: where a collision event (t, x, y) is placed. ``"agent"`` (default, the
            paper's C_collision): at the agent's point traj_k^j(t) that comes within delta of the
            ego's, so the hotspot marks where the conflicting agent is, a place on the map.
            ``"midpoint"`` (earlier runs): halfway between ego and agent, on the ego's own line.
    """

    v_min_mps: float = bounded(0.5, low=0.0, high=70.0, why="a road speed; 70 m/s = 252 km/h")
    decay_per_m: float = bounded(1.0, low=0.0, high=_MAX_DECAY_PER_M, why="lambda; the float32 footprint "
                                 "arithmetic under- or overflows beyond it")
    splat_radius_m: float = bounded(1.5, low=0.0, high=50.0, why="a footprint radius; each future point splats "
                                    "(2 r / resolution)^2 cells")
    collision_distance_m: float = bounded(3.0, low=0.0, high=50.0, low_open=True, why="a gap between boxes; "
                                          "50 m is no collision")
    alpha: float = bounded(1.0, low=0.0, high=1000.0, why="a weight of the field's flow term")
    beta: float = bounded(2.0, low=0.0, high=1000.0, why="a weight of the field's collision term")
    gaussian_sigma_m: float = bounded(1.0, low=0.0, high=50.0, why="a smoothing length; the kernel spans 3 "
                                      "sigma each way")
    per_time_bins: int = bounded(8, low=1, high=4000, why="the time-indexed field holds (bins, H, W) float64; "
                                 "a label has one bin per step of its episode's window, whose steps are bounded "
                                 "at 3000 (OpenLoopConfig.plan_steps, ClosedLoopConfig.max_steps)")
    time_sigma_s: float = bounded(0.0, low=0.0, high=60.0, why="a smoothing time within a scene")
    collision_point: str = "agent"

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.collision_point not in COLLISION_POINTS:
            raise ValueError(f"RiskFieldConfig.collision_point: expected one of {COLLISION_POINTS}, "
                             f"got {self.collision_point!r}")
        for name in ("v_min_mps", "decay_per_m", "splat_radius_m", "alpha", "beta", "gaussian_sigma_m",
                     "time_sigma_s"):
            _check_number(getattr(self, name), f"RiskFieldConfig.{name}")
        _check_number(self.collision_distance_m, "RiskFieldConfig.collision_distance_m", strict=True)
        if 0 < self.decay_per_m < _MIN_DECAY_PER_M or self.decay_per_m > _MAX_DECAY_PER_M:
            raise ValueError(f"RiskFieldConfig.decay_per_m: must be 0 or in [{_MIN_DECAY_PER_M}, "
                             f"{_MAX_DECAY_PER_M}], got {self.decay_per_m}")
        if self.alpha == 0 and self.beta == 0:
            raise ValueError("RiskFieldConfig.alpha, RiskFieldConfig.beta: both 0 leave the field empty")
        bins = self.per_time_bins
        if isinstance(bins, bool) or not isinstance(bins, int | np.integer) or bins < 1:
            raise ValueError(f"RiskFieldConfig.per_time_bins: expected an integer >= 1, got {bins!r}")


@dataclass(frozen=True, eq=False)
class RiskField:
    """A risk field on a grid, static or sliced in time.

    Attributes:
        grid: the cells.
        values: (H, W) or (K', H, W) float64 [-], risk in [0, 1]; ``values[..., row, col]``; read-only
            (a writeable float64 array passed in is copied).
        times_s: None for a static field, else (K',) float64 [s], strictly increasing centre time of
            each slice.
    """

    grid: GridSpec
    values: np.ndarray
    times_s: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.grid, GridSpec):
            raise ValueError(f"RiskField.grid: expected a GridSpec, got {type(self.grid).__name__}")
        values = np.asarray(self.values, dtype=np.float64)
        if self.times_s is None:
            _check_shape(values, self.grid.shape, "RiskField.values")
        else:
            times = _float_array(self.times_s, "RiskField.times_s", (None,))
            if times.shape[0] == 0 or np.any(np.diff(times) <= 0):
                raise ValueError("RiskField.times_s: must be non-empty and strictly increasing")
            _check_shape(values, (times.shape[0], *self.grid.shape), "RiskField.values")
            times = times.copy()
            times.setflags(write=False)
            object.__setattr__(self, "times_s", times)
        # min / max propagate NaN, which fails both comparisons; +-inf fail one.
        if values.size and not (values.min() >= 0 and values.max() <= 1):
            raise ValueError("RiskField.values: must be finite and in [0, 1]")
        if values.flags.writeable and values is self.values:
            values = values.copy()  # a caller's writeable array: keep our own, frozen copy
        values.setflags(write=False)
        object.__setattr__(self, "values", values)

    @property
    def per_time(self) -> bool:
        return self.times_s is not None

    def sample(self, xy: Any) -> np.ndarray:
        """(N,) float64, bilinear risk between cell centres at ``xy (N, 2)`` [m]; 0 outside the grid."""
        if self.per_time:
            raise ValueError("sample: this field is sliced in time, use sample_at_time")
        points = _check_xy(xy, "xy")
        return _bilinear(self.values[None], np.zeros(points.shape[0], np.int64), points, self.grid)

    def sample_at_time(self, xy: Any, t_s: Any) -> np.ndarray:
        """(N,) float64, bilinear risk at ``xy (N, 2)`` [m] in the slice nearest in time to ``t_s``.

        ``t_s`` is one time [s] or one per point, (N,). Times beyond the first or last slice use that
        slice. Points outside the grid get 0.
        """
        if not self.per_time:
            raise ValueError("sample_at_time: this field is static, use sample")
        points = _check_xy(xy, "xy")
        times = _float_array(t_s, "t_s", ())[None] if np.ndim(t_s) == 0 else _float_array(
            t_s, "t_s", (points.shape[0],))
        slice_times = np.asarray(self.times_s)  # (K',) [s]
        boundaries = 0.5 * (slice_times[1:] + slice_times[:-1])  # (K'-1,) [s]
        slice_index = np.searchsorted(boundaries, times, side="right")  # (N,) or (1,)
        slice_index = np.broadcast_to(slice_index, (points.shape[0],))
        return _bilinear(self.values, slice_index, points, self.grid)


def _bilinear(values: np.ndarray, slice_index: np.ndarray, points: np.ndarray, grid: GridSpec) -> np.ndarray:
    """(N,) bilinear interpolation of ``values (K', H, W)`` in slice ``slice_index (N,)``."""
    height, width = grid.shape
    u = (points - grid.origin_xy_m) / grid.resolution_m - 0.5  # (N, 2) (col, row) in centre units
    col = np.clip(u[:, 0], 0.0, width - 1.0)
    row = np.clip(u[:, 1], 0.0, height - 1.0)
    c0 = np.minimum(np.floor(col).astype(np.int64), max(width - 2, 0))
    r0 = np.minimum(np.floor(row).astype(np.int64), max(height - 2, 0))
    c1 = np.minimum(c0 + 1, width - 1)
    r1 = np.minimum(r0 + 1, height - 1)
    fc = col - c0  # (N,) in [0, 1]
    fr = row - r0
    k = slice_index
    out = ((1 - fr) * ((1 - fc) * values[k, r0, c0] + fc * values[k, r0, c1])
           + fr * ((1 - fc) * values[k, r1, c0] + fc * values[k, r1, c1]))
    return np.where(grid.contains(points), out, 0.0)


def risk_along_path(field: RiskField, path_xy: Any, times_s: Any = None) -> np.ndarray:
    """(M,) float64, risk at each path point ``path_xy (M, 2)`` [m].

    A per-time field also needs ``times_s`` [s], one time or (M,) (the time the ego reaches each point).
    """
    if field.per_time:
        if times_s is None:
            raise ValueError("times_s: a per-time field needs the time of each path point")
        return field.sample_at_time(path_xy, times_s)
    return field.sample(path_xy)


# --------------------------------------------------------------------------------------------
# Footprint splatting
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=32)
def _footprint_kernel(radius_cells: float) -> tuple[int, np.ndarray, tuple[tuple[int, int, int], ...]]:
    """The footprint box of a point, precomputed once per radius.

    A point lies anywhere in its home cell, so it can reach the cells within
    ``reach = floor(radius + 1/2)`` rows and columns: a (B, B) box, B = 2 * reach + 1. In each box row
    only the contiguous run of columns whose nearest approach to the home cell is within the radius
    is kept.

    Returns:
        reach; (B,) float64 row / column offsets of the box [cells], read-only; and per box row that
        reaches anything, (row index a, first column index, end column index) into the box.
    """
    reach = math.floor(radius_cells + 0.5)
    steps = np.arange(-reach, reach + 1)  # (B,)
    rows = []
    for a, dr in enumerate(steps.tolist()):
        reached = [b for b, dc in enumerate(steps.tolist())
                   if math.hypot(max(abs(dr) - 0.5, 0.0), max(abs(dc) - 0.5, 0.0)) <= radius_cells]
        if reached:
            rows.append((a, reached[0], reached[-1] + 1))
    steps = steps.astype(np.float64)
    steps.setflags(write=False)
    return reach, steps, tuple(rows)


def splat_points(points_xy: Any, weights: Any, grid: GridSpec, decay_per_m: float, radius_m: float,
                 bin_index: Any = None, num_bins: int = 1) -> np.ndarray:
    """Sum of ``weight * exp(-decay * D)`` over the disc footprint of every point (R_flow, R_collision).

    Args:
        points_xy: (P, 2) float64 [m] points.
        weights: (P,) float64 [-] per-point factor (mode weight), >= 0.
        grid: the cells; D is the distance from a point to a cell centre.
        decay_per_m: [1/m] lambda.
        radius_m: [m] footprint radius; the cell containing a point always receives it.
        bin_index: (P,) int64 in [0, num_bins), the time slice of each point; None = all in slice 0.
        num_bins: number of slices.

    Returns:
        (num_bins, H, W) float64 raw (unnormalised) sums, accumulated in float32 (relative error
        about 1e-7, far below anything a risk label resolves).
    """
    points = _check_xy(points_xy, "points_xy")
    count = points.shape[0]
    w = _float_array(weights, "weights", (count,))
    if np.any(w < 0):
        raise ValueError("weights: must be >= 0")
    if not isinstance(grid, GridSpec):
        raise ValueError(f"grid: expected a GridSpec, got {type(grid).__name__}")
    decay = _check_number(decay_per_m, "decay_per_m")
    if 0 < decay < _MIN_DECAY_PER_M or decay > _MAX_DECAY_PER_M:
        raise ValueError(f"decay_per_m: must be 0 or in [{_MIN_DECAY_PER_M}, {_MAX_DECAY_PER_M}], got {decay}")
    radius = _check_number(radius_m, "radius_m")
    if isinstance(num_bins, bool) or not isinstance(num_bins, int | np.integer) or num_bins < 1:
        raise ValueError(f"num_bins: expected an integer >= 1, got {num_bins!r}")
    if bin_index is None:
        bins = np.zeros(count, np.int64)
    else:
        bins = np.asarray(bin_index)
        _check_shape(bins, (count,), "bin_index")
        if bins.dtype.kind not in "iu" or (count and (bins.min() < 0 or bins.max() >= num_bins)):
            raise ValueError(f"bin_index: expected integers in [0, {num_bins})")
        bins = bins.astype(np.int64)
    return _splat_float32(points, w, grid, decay, radius, bins, num_bins).astype(np.float64)


def _splat_float32(points: np.ndarray, w: np.ndarray, grid: GridSpec, decay: float, radius: float,
                   bins: np.ndarray, num_bins: int) -> np.ndarray:
    """``splat_points`` on validated inputs: (num_bins, H, W) float32 (a view of the padded canvas)."""
    height, width = grid.shape
    res = grid.resolution_m
    reach, steps, box_rows = _footprint_kernel(radius / res)

    # 1. Home cell of every point; drop points whose box misses the grid, and zero weights.
    u = (points - grid.origin_xy_m) / res  # (P, 2) (col, row) position in cells
    home = np.floor(u)  # (P, 2)
    lo, hi_col, hi_row = -reach, width + reach, height + reach
    near = ((home[:, 0] >= lo) & (home[:, 0] < hi_col) & (home[:, 1] >= lo) & (home[:, 1] < hi_row)
            & (w > 0))  # (P,)
    if not near.all():
        keep = np.flatnonzero(near)
        u, home, w, bins = u[keep], home[keep], w[keep], bins[keep]
    col, row = home[:, 0].astype(np.int64), home[:, 1].astype(np.int64)  # (P,) each
    count = u.shape[0]

    # 2. A canvas padded by 2 * reach cells per side holds every box cell of the kept points, so the
    # accumulation needs no per-entry bounds check; the padding is cropped at the end.
    pad = 2 * reach
    pad_h, pad_w = height + 2 * pad, width + 2 * pad
    # Flat canvas index of each point's box corner (-reach, -reach), >= 0: (P,)
    corner_flat = bins * (pad_h * pad_w) + (row + pad - reach) * pad_w + (col + pad - reach)

    # 3. Point minus each box column's / row's cell centre, per axis, in units of 1 / lambda (so a
    # square root gives lambda * D directly), squared, float32 (the point is within res / 2 of its
    # home centre, so float32 keeps ~1e-8 m here).
    scale = decay if decay > 0 else 1.0  # [1/m]
    rel = ((u - home - 0.5) * (res * scale)).astype(np.float32)  # (P, 2) (x, y) point - home centre
    box_centre = (res * scale * steps).astype(np.float32)[:, None]  # (B, 1)
    dx_sq = np.square(np.subtract(np.ascontiguousarray(rel[:, 0]), box_centre))  # (B, P)
    dy_sq = np.square(np.subtract(np.ascontiguousarray(rel[:, 1]), box_centre))  # (B, P)
    # Squared radius per box column; the home cell always receives its point (the paper's indicator).
    radius_sq = np.full((steps.shape[0], 1), (radius * scale) ** 2, np.float32)  # (B, 1)
    home_radius_sq = radius_sq.copy()
    home_radius_sq[reach] = np.inf
    uniform = bool(count == 0 or np.all(w == w[0]))
    w32 = w.astype(np.float32)

    # 4. Per block of points and box row a: D^2 to that row's reachable cells, exp(-lambda * D) inside
    # the disc, then one scatter-add per box cell (a, b) into the canvas view shifted by that cell's
    # offset from the box corner, indexed by the corners: no (P, B * B) index array is ever built.
    canvas = np.zeros(num_bins * pad_h * pad_w, np.float32)
    block = max(1, _MAX_SPLAT_ENTRIES // steps.shape[0])
    for start in range(0, count, block):
        stop = min(start + block, count)
        corner = corner_flat[start:stop]  # (p,)
        for a, b_lo, b_hi in box_rows:
            dist = np.add(dy_sq[a, None, start:stop], dx_sq[b_lo:b_hi, start:stop])  # (b, p) (lambda D)^2
            inside = np.less_equal(dist, (home_radius_sq if a == reach else radius_sq)[b_lo:b_hi])
            if decay > 0:
                np.sqrt(dist, out=dist)
                with np.errstate(over="ignore"):  # exp(+lambda D) = inf gives 1 / inf = 0 below
                    np.exp(dist, out=dist)
                np.divide(inside, dist, out=dist)  # exp(-lambda * D) inside the disc, 0 outside
            else:
                np.copyto(dist, inside)  # exp(0) = 1 inside the disc
            if not uniform:
                np.multiply(dist, w32[None, start:stop], out=dist)
            for b in range(b_lo, b_hi):
                np.add.at(canvas[a * pad_w + b:], corner, dist[b - b_lo])
    if uniform and count and w[0] != 1:
        canvas *= np.float32(w[0])
    canvas = canvas.reshape(num_bins, pad_h, pad_w)  # (K', H + 2 pad, W + 2 pad)
    return canvas[:, pad:pad + height, pad:pad + width]


# --------------------------------------------------------------------------------------------
# The unified risk field
# --------------------------------------------------------------------------------------------


def _masked_points(xy: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(P, 2) the points ``xy (..., 2)`` where ``mask (...)``, in C order; ``xy[mask]`` but ~10x faster."""
    return np.compress(mask.ravel(), xy.reshape(-1, 2), axis=0)


def trajectory_mean_speed_mps(agent_xy_m: np.ndarray, agent_valid: np.ndarray,
                              times_s: np.ndarray) -> np.ndarray:
    """(A, S) float64 [m/s], path length over elapsed time across consecutive valid steps of each mode.

    A mode with fewer than two consecutive valid steps has speed 0.
    """
    with np.errstate(invalid="ignore"):  # invalid steps may hold NaN / inf; they are masked below
        step = np.diff(agent_xy_m, axis=2)  # (A, S, K-1, 2) [m]
        step_m = np.sqrt(step[..., 0] ** 2 + step[..., 1] ** 2)  # (A, S, K-1)
    pair_valid = agent_valid[..., 1:] & agent_valid[..., :-1]  # (A, S, K-1)
    length_m = np.sum(np.where(pair_valid, step_m, 0.0), axis=2)  # (A, S)
    duration_s = np.sum(np.diff(times_s) * pair_valid, axis=2)  # (A, S)
    return np.divide(length_m, duration_s, out=np.zeros_like(length_m), where=duration_s > 0)


def time_bins(times_s: np.ndarray, num_bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Contiguous, near-equal groups of time steps: ((K,) int64 bin of each step, (K',) [s] bin centres).

    ``K' = min(num_bins, K)``; a bin's centre is the mean of its steps' times.
    """
    groups = np.array_split(np.arange(times_s.shape[0]), min(num_bins, times_s.shape[0]))
    step_bin = np.concatenate([np.full(g.size, i, np.int64) for i, g in enumerate(groups)])  # (K,)
    centres_s = np.array([times_s[g].mean() for g in groups])  # (K',)
    return step_bin, centres_s


def _validate_inputs(agent_xy_m: Any, agent_valid: Any, times_s: Any, ego_xy_m: Any, grid: Any,
                     config: Any, mode_weights: Any) -> tuple[np.ndarray, ...]:
    if not isinstance(grid, GridSpec):
        raise ValueError(f"grid: expected a GridSpec, got {type(grid).__name__}")
    if not isinstance(config, RiskFieldConfig):
        raise ValueError(f"config: expected a RiskFieldConfig, got {type(config).__name__}")
    times = _float_array(times_s, "times_s", (None,))
    k = times.shape[0]
    if k == 0:
        raise ValueError("times_s: needs at least one time step")
    if np.any(np.diff(times) <= 0):
        raise ValueError("times_s: must be strictly increasing")
    valid = np.asarray(agent_valid)
    if valid.dtype != np.bool_:
        raise ValueError(f"agent_valid: expected dtype bool, got {valid.dtype}")
    _check_shape(valid, (None, None, k), "agent_valid")
    a, s = valid.shape[:2]
    xy = _float_array(agent_xy_m, "agent_xy_m", (a, s, k, 2), finite=False)
    if not np.all(np.isfinite(_masked_points(xy, valid))):
        raise ValueError("agent_xy_m: holds NaN or infinite values at valid steps")
    ego = _float_array(ego_xy_m, "ego_xy_m", (k, 2))
    if mode_weights is None:
        weights = np.ones((a, s))
    else:
        weights = _float_array(mode_weights, "mode_weights", (a, s))
        if np.any(weights < 0):
            raise ValueError("mode_weights: must be >= 0")
    return xy, valid, times, ego, weights


def unified_risk_field(agent_xy_m: Any, agent_valid: Any, times_s: Any, ego_xy_m: Any, grid: GridSpec,
                       config: RiskFieldConfig | None = None, mode_weights: Any = None,
                       per_time: bool = False, ego_valid: Any = None) -> RiskField:
    """The paper's unified risk field R_total from multimodal agent trajectories and the ego's path.

    Args:
        agent_xy_m: (A, S, K, 2) float64 [m], position of mode S of agent A at each time step.
        agent_valid: (A, S, K) bool, whether that position exists (values elsewhere are ignored).
        times_s: (K,) float64 [s], strictly increasing times shared by agents and ego.
        ego_xy_m: (K, 2) float64 [m], the ego's planned position at each time.
        grid: the risk grid (paper: 0.5 m cells).
        config: parameters; defaults to ``RiskFieldConfig()``.
        mode_weights: (A, S) float64 [-] >= 0, factor of every point of a mode (e.g. its probability);
            None weighs every mode 1, the paper's plain sum over modes.
        per_time: also split by time: one slice per time bin (``config.per_time_bins``).
        ego_valid: (K,) bool, steps at which the ego's position exists; no collision event is formed
            at the others (None: all).

    Returns:
        A static (H, W) field, or a per-time (K', H, W) field whose slices share one normalisation
        (the global max) so they compare; values in [0, 1], all 0 when nothing contributes.
    """
    config = RiskFieldConfig() if config is None else config
    xy, valid, times, ego, weights = _validate_inputs(agent_xy_m, agent_valid, times_s, ego_xy_m, grid,
                                                      config, mode_weights)

    # 1. Stationary filter (A_active): drop modes whose mean speed along their valid steps < v_min.
    active = trajectory_mean_speed_mps(xy, valid, times) >= config.v_min_mps  # (A, S)
    live = valid & active[..., None] & (weights[..., None] > 0)  # (A, S, K)

    # 2. Flow-risk points: every live trajectory point traj_k^j(t), weighted by its mode (R_flow).
    step_index = np.broadcast_to(np.arange(times.shape[0]), live.shape)  # (A, S, K) step k
    mode_weight = np.broadcast_to(weights[..., None], live.shape)  # (A, S, K)
    flow_xy = _masked_points(xy, live)  # (P_f, 2)
    flow_w = config.alpha * mode_weight[live]  # (P_f,)

    # 3. Collision events C_collision: ||traj_ego(t) - traj_k^j(t)|| < delta at the same step t.
    with np.errstate(invalid="ignore"):  # NaN at invalid steps compares False
        gap = xy - ego  # (A, S, K, 2) [m]
        gap_sq_m2 = gap[..., 0] ** 2 + gap[..., 1] ** 2  # (A, S, K) [m^2]
    event = live & (gap_sq_m2 < config.collision_distance_m ** 2)  # (A, S, K)
    if ego_valid is not None:
        ego_present = np.asarray(ego_valid, dtype=bool)
        if ego_present.shape != (times.shape[0],):
            raise ValueError(f"ego_valid: expected shape ({times.shape[0]},), got {ego_present.shape}")
        event &= ego_present[None, None, :]

    # 4. Collision points (R_collision): the agent's point traj_k^j(t) of each event (paper), or the
    # midpoint of ego and agent (``collision_point = "midpoint"``, within delta / 2 of the ego's line).
    event_step = step_index[event]  # (P_c,)
    event_xy = _masked_points(xy, event)  # (P_c, 2)
    if config.collision_point == "midpoint":
        event_xy = 0.5 * (event_xy + ego[event_step])  # (P_c, 2)
    event_w = config.beta * mode_weight[event]  # (P_c,)

    # 5. R_total = alpha R_flow + beta R_collision: splatting is linear in the weights, so both point
    # sets (weights already scaled by alpha and beta) go through one footprint accumulation.
    if per_time:
        step_bin, slice_times_s = time_bins(times, config.per_time_bins)
        num_bins = slice_times_s.shape[0]
        point_bin = step_bin[np.concatenate([step_index[live], event_step])]  # (P,)
    else:
        slice_times_s, num_bins, point_bin = None, 1, None
    # Splat onto the grid grown by the filter's reach, so step 6 sees the true field beyond the edges.
    sigma_cells = config.gaussian_sigma_m / grid.resolution_m
    grow = math.ceil(GAUSSIAN_TRUNCATE_SIGMAS * sigma_cells) if sigma_cells > 0 else 0
    big = GridSpec(origin_xy_m=grid.origin_xy_m - grow * grid.resolution_m, height=grid.height + 2 * grow,
                   width=grid.width + 2 * grow, resolution_m=grid.resolution_m)
    points = np.concatenate([flow_xy, event_xy])  # (P, 2)
    bins = np.zeros(points.shape[0], np.int64) if point_bin is None else point_bin
    total = _splat_float32(points, np.concatenate([flow_w, event_w]), big, config.decay_per_m,
                           config.splat_radius_m, bins, num_bins)  # (K', H+, W+) float32

    # 6. Gaussian filtering in space (sigma in cells) and, for a per-time field, across its slices
    # (sigma in slices, config.time_sigma_s); crop; max-normalise. float32 throughout (relative error
    # ~1e-7); the result is float64.
    sigma_slices = 0.0
    if per_time and num_bins > 1 and config.time_sigma_s > 0:
        sigma_slices = config.time_sigma_s / float(np.mean(np.diff(slice_times_s)))  # [slices]
    if sigma_cells > 0 or sigma_slices > 0:
        total = gaussian_filter(total, sigma=(sigma_slices, sigma_cells, sigma_cells),
                                mode=("nearest", "constant", "constant"), truncate=GAUSSIAN_TRUNCATE_SIGMAS)
    total = total[:, grow:grow + grid.height, grow:grow + grid.width]  # (K', H, W) view
    # The filter's weights are positive, so total >= 0 and total / peak lies in [0, 1] exactly.
    peak = float(total.max())
    total = np.divide(total, peak, dtype=np.float64) if peak > 0 else np.zeros(total.shape)
    total.setflags(write=False)  # fresh and ours: RiskField need not copy it
    if per_time:
        return RiskField(grid=grid, values=total, times_s=slice_times_s)
    return RiskField(grid=grid, values=total[0])
